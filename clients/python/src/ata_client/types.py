"""Typed Python views of the ``ata.v1`` messages, with their protobuf conversions.

Controller side: :class:`CameraParams` (:class:`Intrinsics`, ``camera_to_world`` in OpenCV axes,
:class:`ImageTransform`), :class:`EefPose` with an explicit orientation encoding
(:class:`Quaternion`, :class:`AxisAngle`, :class:`RotationMatrix`), :class:`RobotState`,
:class:`GuidanceOverrides`; results :class:`ActResult` (actions ``horizon x dim`` + a
:class:`GuidanceReport`), :class:`EpisodeSummary`, :class:`Description`.

Backend side: :class:`Observation` (decoded frames as numpy), :class:`CallContext`,
:class:`BackendInfo` / :class:`CameraSpec` / :class:`TokenLayout`.

Conventions are those of ``proto/ata/v1/types.proto``: images ``H x W x 3`` uint8 RGB top row
first; pixel ``(u, v)`` = (column, row); right-handed frames, metres, radians.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from .errors import InternalError, InvalidArgumentError
from .images import Encoding, decode_image, encode_image
from .proto import ata_pb2, backend_pb2, types_pb2

__all__ = [
    "ActResult",
    "AxisAngle",
    "BackendInfo",
    "CallContext",
    "CameraFrame",
    "CameraParams",
    "CameraSpec",
    "Description",
    "EefPose",
    "EpisodeSummary",
    "FailMode",
    "GuidanceConfig",
    "GuidanceOverrides",
    "GuidanceReport",
    "ImageTransform",
    "Intrinsics",
    "Limits",
    "Observation",
    "Orientation",
    "Outcome",
    "Quaternion",
    "RobotState",
    "RotationMatrix",
    "StageTimings",
    "Strategy",
    "StrategyReport",
    "TokenLayout",
    "actions_from_proto",
    "actions_to_proto",
    "observation_from_proto",
    "observation_to_proto",
]

FloatArray = npt.NDArray[np.float64]


def _vec(values: npt.ArrayLike, n: int, what: str) -> FloatArray:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.shape != (n,):
        raise InvalidArgumentError(f"{what}: expected {n} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise InvalidArgumentError(f"{what}: values must be finite, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _mat(values: npt.ArrayLike, rows: int, cols: int, what: str) -> FloatArray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.size != rows * cols or (arr.ndim == 2 and arr.shape != (rows, cols)):
        raise InvalidArgumentError(f"{what}: expected a {rows}x{cols} matrix, got shape {arr.shape}")
    arr = arr.reshape(rows, cols).copy()
    if not np.all(np.isfinite(arr)):
        raise InvalidArgumentError(f"{what}: values must be finite")
    arr.setflags(write=False)
    return arr


def _f32(values: npt.ArrayLike | None, what: str) -> npt.NDArray[np.float32]:
    if values is None:
        arr = np.zeros(0, dtype=np.float32)
    else:
        arr = np.asarray(values, dtype=np.float32).reshape(-1).copy()
    arr.setflags(write=False)
    return arr


# ---------------------------------------------------------------------------------------------
# Cameras


class ImageTransform(enum.IntEnum):
    """How the image sent relates to the frame the camera rendered (sizes unchanged)."""

    #: The image is the rendered frame as is.
    NONE = types_pb2.IMAGE_TRANSFORM_NONE
    #: Mirrored left-right: rendered (u, v) is at (W-1-u, v).
    FLIP_H = types_pb2.IMAGE_TRANSFORM_FLIP_H
    #: Mirrored top-bottom: (u, v) -> (u, H-1-v).
    FLIP_V = types_pb2.IMAGE_TRANSFORM_FLIP_V
    #: Rotated 180 degrees (LIBERO's ``img[::-1, ::-1]`` of a top-row-first render).
    ROT180 = types_pb2.IMAGE_TRANSFORM_ROT180


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels at the image's own resolution: ``u = fx x/z + cx``, ``v = fy y/z + cy``."""

    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fovy(cls, fovy_deg: float, width: int, height: int) -> Intrinsics:
        """robosuite / MuJoCo: ``fx = fy = 0.5 H / tan(fovy / 2)``, principal point at ``(W/2, H/2)``."""
        f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
        return cls(fx=f, fy=f, cx=width / 2.0, cy=height / 2.0)

    @classmethod
    def from_matrix(cls, k: npt.ArrayLike) -> Intrinsics:
        """From a 3x3 camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
        m = _mat(k, 3, 3, "intrinsics")
        return cls(fx=float(m[0, 0]), fy=float(m[1, 1]), cx=float(m[0, 2]), cy=float(m[1, 2]))

    def matrix(self) -> FloatArray:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_proto(self) -> types_pb2.Intrinsics:
        return types_pb2.Intrinsics(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy)

    @classmethod
    def from_proto(cls, m: types_pb2.Intrinsics) -> Intrinsics:
        return cls(fx=m.fx, fy=m.fy, cx=m.cx, cy=m.cy)


_GL_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True, eq=False)
class CameraParams:
    """Calibration of one camera (needed only by the action-guided strategy).

    ``camera_to_world`` is the 4x4 rigid transform from camera to world coordinates with the
    camera frame in **OpenCV axes**: x right, y down, z forward (the viewing direction).  Use
    :meth:`from_mujoco` / :meth:`from_opengl` for cameras that look along -z with y up.
    ``image_transform`` says how the image sent relates to the rendered frame the intrinsics
    and pose describe.
    """

    intrinsics: Intrinsics
    camera_to_world: FloatArray
    image_transform: ImageTransform = ImageTransform.NONE

    def __post_init__(self) -> None:
        object.__setattr__(self, "camera_to_world", _mat(self.camera_to_world, 4, 4, "camera_to_world"))
        object.__setattr__(self, "image_transform", ImageTransform(self.image_transform))

    @classmethod
    def from_pose(
        cls,
        intrinsics: Intrinsics,
        rotation: npt.ArrayLike,
        position: npt.ArrayLike,
        image_transform: ImageTransform = ImageTransform.NONE,
    ) -> CameraParams:
        """From the camera-to-world rotation (3x3, OpenCV camera axes) and the camera's position in the world."""
        m = np.eye(4)
        m[:3, :3] = _mat(rotation, 3, 3, "rotation")
        m[:3, 3] = _vec(position, 3, "position")
        return cls(intrinsics, m, image_transform)

    @classmethod
    def from_world_to_camera(
        cls,
        intrinsics: Intrinsics,
        rotation: npt.ArrayLike,
        translation: npt.ArrayLike,
        image_transform: ImageTransform = ImageTransform.NONE,
    ) -> CameraParams:
        """From OpenCV extrinsics ``x_cam = R x_world + t`` (e.g. ``cv2.solvePnP``, RLBench's inverse)."""
        r = _mat(rotation, 3, 3, "rotation")
        t = _vec(translation, 3, "translation")
        return cls.from_pose(intrinsics, r.T, -r.T @ t, image_transform)

    @classmethod
    def from_opengl(
        cls,
        intrinsics: Intrinsics,
        camera_to_world_gl: npt.ArrayLike,
        image_transform: ImageTransform = ImageTransform.NONE,
    ) -> CameraParams:
        """From a camera-to-world pose whose camera looks along -z with y up (OpenGL, MuJoCo, Blender)."""
        m = _mat(camera_to_world_gl, 4, 4, "camera_to_world_gl").copy()
        m[:3, :3] = m[:3, :3] @ _GL_TO_CV
        return cls(intrinsics, m, image_transform)

    @classmethod
    def from_mujoco(
        cls,
        cam_xpos: npt.ArrayLike,
        cam_xmat: npt.ArrayLike,
        fovy_deg: float,
        width: int,
        height: int,
        image_transform: ImageTransform = ImageTransform.NONE,
    ) -> CameraParams:
        """From MuJoCo's ``data.cam_xpos[i]``, ``data.cam_xmat[i]`` and ``model.cam_fovy[i]``.

        The rotation is ``cam_xmat.reshape(3, 3) @ diag(1, -1, -1)``; intrinsics from ``fovy``
        (:meth:`Intrinsics.from_fovy`).  ``mujoco.Renderer`` images are top row first
        (``ImageTransform.NONE``); robosuite's raw bottom-up images flipped back by LIBERO's
        ``img[::-1, ::-1]`` are ``FLIP_H`` of the true view.
        """
        r = _mat(cam_xmat, 3, 3, "cam_xmat") @ _GL_TO_CV
        return cls.from_pose(Intrinsics.from_fovy(fovy_deg, width, height), r, cam_xpos, image_transform)

    def to_proto(self) -> types_pb2.CameraParams:
        return types_pb2.CameraParams(
            intrinsics=self.intrinsics.to_proto(),
            camera_to_world=[float(v) for v in self.camera_to_world.reshape(-1)],
            image_transform=int(self.image_transform),  # type: ignore[arg-type]
        )

    @classmethod
    def from_proto(cls, m: types_pb2.CameraParams) -> CameraParams:
        return cls(
            Intrinsics.from_proto(m.intrinsics),
            np.asarray(list(m.camera_to_world), dtype=np.float64),
            ImageTransform(int(m.image_transform)),
        )


# ---------------------------------------------------------------------------------------------
# Poses and state


@dataclass(frozen=True)
class Quaternion:
    """A rotation quaternion with named components (normalised by the server)."""

    x: float
    y: float
    z: float
    w: float

    @classmethod
    def from_xyzw(cls, q: npt.ArrayLike) -> Quaternion:
        """From ``[x, y, z, w]`` (robosuite ``eef_quat``, scipy ``as_quat()``, ROS)."""
        v = _vec(q, 4, "quaternion")
        return cls(x=float(v[0]), y=float(v[1]), z=float(v[2]), w=float(v[3]))

    @classmethod
    def from_wxyz(cls, q: npt.ArrayLike) -> Quaternion:
        """From ``[w, x, y, z]`` (raw MuJoCo ``xquat``, Eigen's coefficients constructor)."""
        v = _vec(q, 4, "quaternion")
        return cls(x=float(v[1]), y=float(v[2]), z=float(v[3]), w=float(v[0]))

    def as_xyzw(self) -> FloatArray:
        return np.array([self.x, self.y, self.z, self.w])

    def as_wxyz(self) -> FloatArray:
        return np.array([self.w, self.x, self.y, self.z])


@dataclass(frozen=True, eq=False)
class AxisAngle:
    """A rotation vector: unit axis times angle in radians (OpenVLA/openpi LIBERO state)."""

    vector: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "vector", _vec(self.vector, 3, "axis_angle"))

    @classmethod
    def from_axis(cls, axis: npt.ArrayLike, angle: float) -> AxisAngle:
        a = _vec(axis, 3, "axis")
        n = float(np.linalg.norm(a))
        if n < 1e-12:
            raise InvalidArgumentError("axis: must be non-zero")
        return cls(a / n * float(angle))


@dataclass(frozen=True, eq=False)
class RotationMatrix:
    """A 3x3 rotation matrix (orthonormal, determinant +1 within 1e-3)."""

    matrix: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "matrix", _mat(self.matrix, 3, 3, "rotation"))


#: The tool frame's orientation in the world frame, in exactly one encoding.
Orientation = Quaternion | AxisAngle | RotationMatrix


@dataclass(frozen=True, eq=False)
class EefPose:
    """End-effector (tool centre point) pose in the world frame of ``CameraParams.camera_to_world``.

    The action-guided cone points along the tool's +z axis (unless the server is configured with
    another tool axis).
    """

    position: FloatArray
    orientation: Orientation

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec(self.position, 3, "position"))
        if not isinstance(self.orientation, Quaternion | AxisAngle | RotationMatrix):
            raise InvalidArgumentError(
                "orientation: must be a Quaternion, AxisAngle or RotationMatrix "
                f"(got {type(self.orientation).__name__}); use EefPose.from_quat_xyzw/from_quat_wxyz/"
                "from_axis_angle/from_matrix"
            )

    @classmethod
    def from_quat_xyzw(cls, position: npt.ArrayLike, quat_xyzw: npt.ArrayLike) -> EefPose:
        return cls(np.asarray(position, dtype=np.float64), Quaternion.from_xyzw(quat_xyzw))

    @classmethod
    def from_quat_wxyz(cls, position: npt.ArrayLike, quat_wxyz: npt.ArrayLike) -> EefPose:
        return cls(np.asarray(position, dtype=np.float64), Quaternion.from_wxyz(quat_wxyz))

    @classmethod
    def from_axis_angle(cls, position: npt.ArrayLike, rotvec: npt.ArrayLike) -> EefPose:
        return cls(np.asarray(position, dtype=np.float64), AxisAngle(np.asarray(rotvec, dtype=np.float64)))

    @classmethod
    def from_matrix(cls, position: npt.ArrayLike, rotation: npt.ArrayLike) -> EefPose:
        return cls(np.asarray(position, dtype=np.float64), RotationMatrix(np.asarray(rotation, dtype=np.float64)))

    @classmethod
    def from_transform(cls, tool_to_world: npt.ArrayLike) -> EefPose:
        """From a 4x4 tool-to-world matrix."""
        m = _mat(tool_to_world, 4, 4, "tool_to_world")
        return cls.from_matrix(m[:3, 3], m[:3, :3])

    def to_proto(self) -> types_pb2.EefPose:
        p = self.position
        msg = types_pb2.EefPose(position=types_pb2.Vec3(x=float(p[0]), y=float(p[1]), z=float(p[2])))
        o = self.orientation
        if isinstance(o, Quaternion):
            msg.quaternion.CopyFrom(types_pb2.Quaternion(x=o.x, y=o.y, z=o.z, w=o.w))
        elif isinstance(o, AxisAngle):
            v = o.vector
            msg.axis_angle.CopyFrom(types_pb2.Vec3(x=float(v[0]), y=float(v[1]), z=float(v[2])))
        else:
            msg.rotation.CopyFrom(types_pb2.RotationMatrix(row_major=[float(x) for x in o.matrix.reshape(-1)]))
        return msg

    @classmethod
    def from_proto(cls, m: types_pb2.EefPose) -> EefPose:
        pos = np.array([m.position.x, m.position.y, m.position.z])
        which = m.WhichOneof("orientation")
        orientation: Orientation
        if which == "quaternion":
            q = m.quaternion
            orientation = Quaternion(x=q.x, y=q.y, z=q.z, w=q.w)
        elif which == "axis_angle":
            a = m.axis_angle
            orientation = AxisAngle(np.array([a.x, a.y, a.z]))
        elif which == "rotation":
            orientation = RotationMatrix(np.asarray(list(m.rotation.row_major), dtype=np.float64))
        else:
            raise InvalidArgumentError("eef.orientation: one of quaternion, axis_angle, rotation is required")
        return cls(pos, orientation)


@dataclass(frozen=True, eq=False, init=False)
class RobotState:
    """Proprioceptive state; every field optional.  ``extra`` carries any named float vectors.

    ``gripper`` is as the policy expects it (e.g. robosuite's two finger joint positions),
    ``joint_positions`` in radians (metres for prismatic joints).  Arrays are stored as float32.
    """

    eef: EefPose | None
    gripper: npt.NDArray[np.float32]
    joint_positions: npt.NDArray[np.float32]
    extra: Mapping[str, npt.NDArray[np.float32]]

    def __init__(
        self,
        eef: EefPose | None = None,
        gripper: npt.ArrayLike | None = None,
        joint_positions: npt.ArrayLike | None = None,
        extra: Mapping[str, npt.ArrayLike] | None = None,
    ) -> None:
        if eef is not None and not isinstance(eef, EefPose):
            raise InvalidArgumentError(f"state.eef: expected EefPose, got {type(eef).__name__}")
        object.__setattr__(self, "eef", eef)
        object.__setattr__(self, "gripper", _f32(gripper, "gripper"))
        object.__setattr__(self, "joint_positions", _f32(joint_positions, "joint_positions"))
        object.__setattr__(self, "extra", {str(k): _f32(v, f"extra[{k!r}]") for k, v in dict(extra or {}).items()})

    def to_proto(self) -> types_pb2.RobotState:
        msg = types_pb2.RobotState(
            gripper=[float(v) for v in self.gripper],
            joint_positions=[float(v) for v in self.joint_positions],
        )
        if self.eef is not None:
            msg.eef.CopyFrom(self.eef.to_proto())
        for k, v in self.extra.items():
            msg.extra[k].values.extend(float(x) for x in v)
        return msg

    @classmethod
    def from_proto(cls, m: types_pb2.RobotState) -> RobotState:
        return cls(
            eef=EefPose.from_proto(m.eef) if m.HasField("eef") else None,
            gripper=np.asarray(list(m.gripper), dtype=np.float32),
            joint_positions=np.asarray(list(m.joint_positions), dtype=np.float32),
            extra={k: np.asarray(list(v.values), dtype=np.float32) for k, v in sorted(m.extra.items())},
        )


# ---------------------------------------------------------------------------------------------
# Observations


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One decoded camera frame as a policy backend receives it."""

    name: str
    #: ``H x W x 3`` uint8 RGB, top row first.
    image: npt.NDArray[np.uint8]
    params: CameraParams | None = None


@dataclass(frozen=True)
class CallContext:
    """Which step a backend call belongs to (the middleware's episode id, empty in stateless mode)."""

    episode_id: str = ""
    step: int = 0

    @classmethod
    def from_proto(cls, m: backend_pb2.CallContext) -> CallContext:
        return cls(episode_id=m.episode_id, step=int(m.step))


@dataclass(frozen=True, eq=False)
class Observation:
    """Everything the policy sees at one control step, decoded.

    ``cameras`` keeps the observation's order.  ``images`` is the same as a ``{name: array}`` dict.
    """

    cameras: Mapping[str, CameraFrame]
    instruction: str = ""
    state: RobotState = field(default_factory=RobotState)
    context: CallContext = field(default_factory=CallContext)

    @property
    def images(self) -> dict[str, npt.NDArray[np.uint8]]:
        return {name: f.image for name, f in self.cameras.items()}

    def image(self, name: str) -> npt.NDArray[np.uint8]:
        try:
            return self.cameras[name].image
        except KeyError:
            raise InvalidArgumentError(
                f"observation.cameras: no frame from camera {name!r} (got {list(self.cameras)})"
            ) from None


def observation_to_proto(
    images: Mapping[str, npt.ArrayLike],
    instruction: str = "",
    state: RobotState | None = None,
    cameras: Mapping[str, CameraParams] | None = None,
    *,
    encoding: Encoding | Mapping[str, Encoding] = "raw",
    jpeg_quality: int = 90,
) -> types_pb2.Observation:
    """Build an ``ata.v1.Observation`` from ``{camera name: H x W x 3 uint8}`` frames.

    ``cameras`` maps camera names to their :class:`CameraParams` (a name with no frame is an
    error); ``encoding`` is one encoding for every frame or one per camera name.
    """
    if not images:
        raise InvalidArgumentError("observation.cameras: at least one camera frame is required")
    params = dict(cameras or {})
    unknown = sorted(set(params) - set(images))
    if unknown:
        raise InvalidArgumentError(
            f"cameras: camera params for {unknown} but no frame from them (frames: {list(images)})"
        )
    frames = []
    for i, (name, image) in enumerate(images.items()):
        enc = encoding if isinstance(encoding, str) else encoding.get(name, "raw")
        img = encode_image(image, enc, quality=jpeg_quality, field=f"observation.cameras[{i}].image ({name!r})")
        frame = types_pb2.CameraFrame(name=str(name), image=img)
        p = params.get(name)
        if p is not None:
            if not isinstance(p, CameraParams):
                raise InvalidArgumentError(f"cameras[{name!r}]: expected CameraParams, got {type(p).__name__}")
            frame.params.CopyFrom(p.to_proto())
        frames.append(frame)
    obs = types_pb2.Observation(cameras=frames, instruction=instruction)
    if state is not None:
        if not isinstance(state, RobotState):
            raise InvalidArgumentError(f"state: expected RobotState, got {type(state).__name__}")
        obs.state.CopyFrom(state.to_proto())
    return obs


def observation_from_proto(
    m: types_pb2.Observation,
    context: CallContext | None = None,
    *,
    field_prefix: str = "observation",
    max_pixels: int | None = None,
) -> Observation:
    """Decode an ``ata.v1.Observation`` (frames raw/JPEG/PNG -> numpy).  Errors are
    :class:`InvalidArgumentError` naming the field (``observation.cameras[0].image.data: ...``)."""
    frames: dict[str, CameraFrame] = {}
    for i, f in enumerate(m.cameras):
        at = f"{field_prefix}.cameras[{i}]"
        if not f.name:
            raise InvalidArgumentError(f"{at}.name: is required")
        if f.name in frames:
            raise InvalidArgumentError(f"{at}.name: camera {f.name!r} appears more than once")
        if not f.HasField("image"):
            raise InvalidArgumentError(f"{at}.image: is required")
        image = decode_image(f.image, field=f"{at}.image", max_pixels=max_pixels)
        params = None
        if f.HasField("params"):
            try:
                params = CameraParams.from_proto(f.params)
            except InvalidArgumentError as e:
                raise InvalidArgumentError(f"{at}.params.{e.message}") from e
        frames[f.name] = CameraFrame(name=f.name, image=image, params=params)
    try:
        state = RobotState.from_proto(m.state) if m.HasField("state") else RobotState()
    except InvalidArgumentError as e:
        raise InvalidArgumentError(f"{field_prefix}.state.{e.message}") from e
    return Observation(cameras=frames, instruction=m.instruction, state=state, context=context or CallContext())


# ---------------------------------------------------------------------------------------------
# Actions


def actions_from_proto(chunk: types_pb2.ActionChunk) -> npt.NDArray[np.float32]:
    """An ``ata.v1.ActionChunk`` as a ``horizon x dim`` float32 array."""
    horizon, dim = int(chunk.horizon), int(chunk.dim)
    values = np.asarray(chunk.values, dtype=np.float32)
    if values.size != horizon * dim:
        raise InternalError(f"actions: {values.size} values for horizon {horizon} x dim {dim}")
    return values.reshape(horizon, dim)


def actions_to_proto(
    actions: npt.ArrayLike, horizon: int | None = None, dim: int | None = None
) -> types_pb2.ActionChunk:
    """A ``horizon x dim`` array (or a flat one with ``horizon``/``dim`` given) as an ``ata.v1.ActionChunk``."""
    arr = np.asarray(actions, dtype=np.float32)
    if horizon is not None and dim is not None and arr.size == horizon * dim:
        arr = arr.reshape(int(horizon), int(dim))
    elif arr.ndim == 1:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2:
        raise InternalError(f"actions: expected a horizon x dim array, got shape {arr.shape}")
    if (horizon is not None and arr.shape[0] != horizon) or (dim is not None and arr.shape[1] != dim):
        raise InternalError(f"actions: expected shape ({horizon}, {dim}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise InternalError(f"actions[{bad[0]}][{bad[1]}]: must be finite, got {arr[tuple(bad)]}")
    return types_pb2.ActionChunk(horizon=arr.shape[0], dim=arr.shape[1], values=arr.reshape(-1).tolist())


# ---------------------------------------------------------------------------------------------
# Backend description


@dataclass(frozen=True)
class TokenLayout:
    """Where a camera's image tokens sit: ``grid_rows x grid_cols`` tokens from ``token_offset``, row-major."""

    grid_rows: int
    grid_cols: int
    token_offset: int = 0

    @property
    def count(self) -> int:
        return self.grid_rows * self.grid_cols


@dataclass(frozen=True)
class CameraSpec:
    """One camera the model consumes.  ``width``/``height`` 0 = any size."""

    name: str
    tokens: TokenLayout
    width: int = 0
    height: int = 0
    required: bool = False

    def to_proto(self) -> backend_pb2.CameraSpec:
        return backend_pb2.CameraSpec(
            name=self.name,
            width=self.width,
            height=self.height,
            tokens=backend_pb2.TokenLayout(
                grid_rows=self.tokens.grid_rows, grid_cols=self.tokens.grid_cols, token_offset=self.tokens.token_offset
            ),
            required=self.required,
        )

    @classmethod
    def from_proto(cls, m: backend_pb2.CameraSpec) -> CameraSpec:
        return cls(
            name=m.name,
            tokens=TokenLayout(m.tokens.grid_rows, m.tokens.grid_cols, m.tokens.token_offset),
            width=m.width,
            height=m.height,
            required=m.required,
        )


@dataclass(frozen=True)
class BackendInfo:
    """A description of the model behind a policy backend (``ata.v1.BackendInfo``)."""

    name: str
    num_layers: int
    cameras: tuple[CameraSpec, ...]
    action_dim: int
    action_horizon: int
    supports_attention: bool = True
    supports_per_head: bool = False
    version: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))

    def camera(self, name: str) -> CameraSpec | None:
        return next((c for c in self.cameras if c.name == name), None)

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def to_proto(self) -> backend_pb2.BackendInfo:
        return backend_pb2.BackendInfo(
            name=self.name,
            version=self.version,
            num_layers=self.num_layers,
            cameras=[c.to_proto() for c in self.cameras],
            action_dim=self.action_dim,
            action_horizon=self.action_horizon,
            supports_attention=self.supports_attention,
            supports_per_head=self.supports_per_head,
        )

    @classmethod
    def from_proto(cls, m: backend_pb2.BackendInfo) -> BackendInfo:
        return cls(
            name=m.name,
            version=m.version,
            num_layers=m.num_layers,
            cameras=tuple(CameraSpec.from_proto(c) for c in m.cameras),
            action_dim=m.action_dim,
            action_horizon=m.action_horizon,
            supports_attention=m.supports_attention,
            supports_per_head=m.supports_per_head,
        )


# ---------------------------------------------------------------------------------------------
# Guidance


class FailMode(enum.IntEnum):
    """What to do when the attention probe fails or runs past its budget."""

    UNSPECIFIED = ata_pb2.FAIL_MODE_UNSPECIFIED
    #: Forward the unguided frame and report FAILED_OPEN.
    OPEN = ata_pb2.FAIL_MODE_OPEN
    #: Fail the call.
    CLOSED = ata_pb2.FAIL_MODE_CLOSED


class Strategy(enum.IntEnum):
    UNSPECIFIED = ata_pb2.STRATEGY_UNSPECIFIED
    #: Attention-guided mask from the probed attention grid.
    ATTENTION = ata_pb2.STRATEGY_ATTENTION
    #: Action-guided cone mask from the end-effector pose.
    ACTION = ata_pb2.STRATEGY_ACTION
    #: The 9x9 Gaussian blur ablation.
    BLUR = ata_pb2.STRATEGY_BLUR


class Outcome(enum.IntEnum):
    UNSPECIFIED = ata_pb2.OUTCOME_UNSPECIFIED
    #: The frame was masked (or blurred).
    APPLIED = ata_pb2.OUTCOME_APPLIED
    #: The input does not admit the strategy; the frame passed unchanged (not an error).
    NOT_APPLICABLE = ata_pb2.OUTCOME_NOT_APPLICABLE
    #: The probe failed (fail-open): the frame passed unchanged.
    FAILED_OPEN = ata_pb2.OUTCOME_FAILED_OPEN


def _enum(cls: type[enum.IntEnum], v: int) -> Any:
    try:
        return cls(int(v))
    except ValueError:
        return int(v)


@dataclass(frozen=True)
class GuidanceOverrides:
    """Per-episode (or per-call in stateless mode) changes to the server's default guidance.

    ``None`` keeps the default.  ``preset`` is applied first, then the other fields.
    ``attention_freq``: ``"never"``, ``"once"`` or a positive int; ``action_step`` < 0 disables
    the action-guided strategy; ``blur``: ``"never"``, ``"first"`` or ``"random:P:SEED"``.
    """

    preset: str | None = None
    attention_freq: str | int | None = None
    layer: int | None = None
    action_step: int | None = None
    cameras: Sequence[str] | None = None
    fail_mode: FailMode | str | None = None
    probe_budget_ms: int | None = None
    alpha_deg: float | None = None
    z_depth: float | None = None
    blur: str | None = None

    def to_proto(self) -> ata_pb2.GuidanceOverrides:
        m = ata_pb2.GuidanceOverrides()
        if self.preset is not None:
            m.preset = self.preset
        if self.attention_freq is not None:
            m.attention_freq = str(self.attention_freq)
        if self.layer is not None:
            m.layer = int(self.layer)
        if self.action_step is not None:
            m.action_step = int(self.action_step)
        if self.cameras is not None:
            if isinstance(self.cameras, str):
                raise InvalidArgumentError("overrides.cameras: expected a list of camera names, got a string")
            m.cameras.names.extend(str(c) for c in self.cameras)
            m.cameras.SetInParent()
        if self.fail_mode is not None:
            fm = self.fail_mode
            if isinstance(fm, str):
                try:
                    fm = FailMode[fm.upper()]
                except KeyError:
                    raise InvalidArgumentError(f"overrides.fail_mode: {fm!r}: use 'open' or 'closed'") from None
            m.fail_mode = int(fm)  # type: ignore[assignment]
        if self.probe_budget_ms is not None:
            m.probe_budget_ms = int(self.probe_budget_ms)
        if self.alpha_deg is not None:
            m.alpha_deg = float(self.alpha_deg)
        if self.z_depth is not None:
            m.z_depth = float(self.z_depth)
        if self.blur is not None:
            m.blur = self.blur
        return m


@dataclass(frozen=True)
class GuidanceConfig:
    """The guidance in force for an episode or a call (``action_step`` -1 = off)."""

    preset: str
    attention_freq: str
    layer: int
    action_step: int
    cameras: tuple[str, ...]
    fail_mode: FailMode
    probe_budget_ms: int
    alpha_deg: float
    z_depth: float
    blur: str
    background: tuple[int, ...]

    @classmethod
    def from_proto(cls, m: ata_pb2.GuidanceConfig) -> GuidanceConfig:
        return cls(
            preset=m.preset,
            attention_freq=m.attention_freq,
            layer=m.layer,
            action_step=m.action_step,
            cameras=tuple(m.cameras),
            fail_mode=_enum(FailMode, m.fail_mode),
            probe_budget_ms=m.probe_budget_ms,
            alpha_deg=m.alpha_deg,
            z_depth=m.z_depth,
            blur=m.blur,
            background=tuple(m.background),
        )

    def attention_at(self, step: int) -> bool:
        """Whether the schedule fires the attention strategy at ``step`` (``step % freq == 0``; ``once``: step 0)."""
        f = self.attention_freq
        if f == "never":
            return False
        if f == "once":
            return step == 0
        return step % int(f) == 0

    def action_at(self, step: int) -> bool:
        """Whether the action strategy fires at ``step`` (``step == action_step``)."""
        return self.action_step >= 0 and step == self.action_step


@dataclass(frozen=True)
class Limits:
    max_pixels: int
    max_episodes: int
    episode_idle_ttl_s: int
    max_message_bytes: int

    @classmethod
    def from_proto(cls, m: ata_pb2.Limits) -> Limits:
        return cls(m.max_pixels, m.max_episodes, m.episode_idle_ttl_s, m.max_message_bytes)


@dataclass(frozen=True)
class Description:
    """The answer of ``Describe``: the backend, the default guidance, the server's limits."""

    backend: BackendInfo
    default_guidance: GuidanceConfig
    limits: Limits
    server_version: str

    @classmethod
    def from_proto(cls, m: ata_pb2.DescribeResponse) -> Description:
        return cls(
            backend=BackendInfo.from_proto(m.backend),
            default_guidance=GuidanceConfig.from_proto(m.default_guidance),
            limits=Limits.from_proto(m.limits),
            server_version=m.server_version,
        )


@dataclass(frozen=True)
class StageTimings:
    """Per-stage wall time inside the server, microseconds (0 = the stage did not run)."""

    decode_us: int = 0
    probe_us: int = 0
    mask_us: int = 0
    predict_us: int = 0
    total_us: int = 0

    @classmethod
    def from_proto(cls, m: ata_pb2.StageTimings) -> StageTimings:
        return cls(m.decode_us, m.probe_us, m.mask_us, m.predict_us, m.total_us)


@dataclass(frozen=True)
class StrategyReport:
    """What became of one scheduled strategy on one guided camera."""

    strategy: Strategy
    camera: str
    outcome: Outcome
    #: Machine-readable reason when not APPLIED (``constant_attention``, ``no_camera_params``, ...).
    reason_code: str = ""
    reason: str = ""

    @classmethod
    def from_proto(cls, m: ata_pb2.StrategyReport) -> StrategyReport:
        return cls(_enum(Strategy, m.strategy), m.camera, _enum(Outcome, m.outcome), m.reason_code, m.reason)


@dataclass(frozen=True)
class GuidanceReport:
    """What guidance did on one call."""

    step: int
    attention_scheduled: bool
    action_scheduled: bool
    blur_scheduled: bool
    layer: int
    strategies: tuple[StrategyReport, ...]
    timings: StageTimings

    @classmethod
    def from_proto(cls, m: ata_pb2.GuidanceReport) -> GuidanceReport:
        return cls(
            step=int(m.step),
            attention_scheduled=m.attention_scheduled,
            action_scheduled=m.action_scheduled,
            blur_scheduled=m.blur_scheduled,
            layer=m.layer,
            strategies=tuple(StrategyReport.from_proto(s) for s in m.strategies),
            timings=StageTimings.from_proto(m.timings),
        )

    def outcome(self, strategy: Strategy, camera: str) -> Outcome | None:
        """The outcome of ``strategy`` on ``camera`` at this step, or None when it was not scheduled."""
        return next((s.outcome for s in self.strategies if s.strategy == strategy and s.camera == camera), None)

    def applied(self, strategy: Strategy | None = None, camera: str | None = None) -> bool:
        """Whether some strategy (or this one, on this camera) changed a frame."""
        return any(
            s.outcome == Outcome.APPLIED
            and (strategy is None or s.strategy == strategy)
            and (camera is None or s.camera == camera)
            for s in self.strategies
        )

    @property
    def guided_cameras(self) -> list[str]:
        """Cameras whose frame some strategy changed, in report order."""
        out: list[str] = []
        for s in self.strategies:
            if s.outcome == Outcome.APPLIED and s.camera not in out:
                out.append(s.camera)
        return out

    @property
    def failed_open(self) -> list[StrategyReport]:
        return [s for s in self.strategies if s.outcome == Outcome.FAILED_OPEN]


@dataclass(frozen=True, eq=False)
class ActResult:
    """One control step's answer: the backend's action chunk and the guidance report.

    Unpacks as ``actions, report = episode.act(...)``.
    """

    #: ``horizon x dim`` float32, the backend's values unchanged.
    actions: npt.NDArray[np.float32]
    guidance: GuidanceReport
    episode_id: str = ""

    def __iter__(self) -> Iterator[Any]:
        yield self.actions
        yield self.guidance

    @classmethod
    def from_proto(cls, m: ata_pb2.ActResponse) -> ActResult:
        if not m.HasField("actions"):
            raise InternalError("ActResponse without actions")
        return cls(actions_from_proto(m.actions), GuidanceReport.from_proto(m.guidance), m.episode_id)


@dataclass(frozen=True)
class EpisodeSummary:
    """Totals over an episode."""

    episode_id: str
    steps: int
    guided_steps: int
    attention_steps: int
    action_steps: int
    fail_open: int
    total_timings: StageTimings
    errors: int

    @classmethod
    def from_proto(cls, m: ata_pb2.EpisodeSummary) -> EpisodeSummary:
        return cls(
            episode_id=m.episode_id,
            steps=int(m.steps),
            guided_steps=int(m.guided_steps),
            attention_steps=int(m.attention_steps),
            action_steps=int(m.action_steps),
            fail_open=int(m.fail_open),
            total_timings=StageTimings.from_proto(m.total_timings),
            errors=int(m.errors),
        )
