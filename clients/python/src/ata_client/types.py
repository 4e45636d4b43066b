"""Typed Python views of the ``ata.v1`` messages, with their protobuf conversions.

Controller side: :class:`CameraParams` (:class:`Intrinsics`, ``camera_to_world`` in OpenCV axes,
:class:`ImageTransform`), :class:`EefPose` with an explicit orientation encoding
(:class:`Quaternion`, :class:`AxisAngle`, :class:`RotationMatrix`), :class:`RobotState`,
:class:`GuidanceOverrides`; results :class:`ActResult` (actions ``horizon x dim`` + a
:class:`GuidanceReport`), :class:`EpisodeSummary`, :class:`Description`.

Backend side: :class:`Observation` (decoded frames as numpy), :class:`CallContext`,
:class:`BackendInfo` / :class:`CameraSpec` / :class:`TokenLayout`.

The observation side is defined here; the service side (action chunks, descriptions, guidance
settings and reports) in :mod:`ata_client.service_types`, re-exported here.

Conventions are those of ``proto/ata/v1/types.proto``: images ``H x W x 3`` uint8 RGB top row
first; pixel ``(u, v)`` = (column, row); right-handed frames, metres, radians.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from .errors import InvalidArgumentError
from .images import Encoding, decode_image, encode_image
from .proto import backend_pb2, types_pb2

# the service half of these types, re-exported (ata_client.service_types.__all__)
from .service_types import (
    ActResult,
    BackendInfo,
    CameraSpec,
    Description,
    EpisodeSummary,
    FailMode,
    GuidanceConfig,
    GuidanceOverrides,
    GuidanceReport,
    Limits,
    Outcome,
    StageTimings,
    Strategy,
    StrategyReport,
    TokenLayout,
    actions_from_proto,
    actions_to_proto,
)

# with the names re-exported from ata_client.service_types (the whole of its __all__)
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
        """robosuite / MuJoCo: ``fx = fy = 0.5 H / tan(fovy / 2)``, principal point at the image centre.

        In ata's pixel coordinates (pixel ``(r, c)`` at ``(u, v) = (c, r)``) the centre is
        ``((W - 1) / 2, (H - 1) / 2)``; robosuite's ``get_camera_intrinsic_matrix`` reports
        ``W / 2``, half a pixel off.
        """
        f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
        return cls(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0)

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
