"""The MuJoCo tabletop environment: reset(seed) -> Observation, step(action) -> (obs, done, info).

Conventions (the ones a real robot would send to ata):

- world frame: metres, z up, the table top is z = 0;
- ``eef_pos`` is the tool centre point (between the finger pads), ``eef_quat_xyzw`` the
  gripper frame's orientation; the **tool axis is the gripper frame's +z**, pointing straight
  down at the table (the quaternion is (1, 0, 0, 0) in xyzw: 180 degrees about world x);
- ``CameraParams.cam_to_world`` is in OpenCV axes (x right, y down, z forward); intrinsics are in
  pixels at the image's own resolution with pixel centres at integer coordinates, i.e. the
  pixel (row r, column c) is at (u, v) = (c, r) and ``u = fx * X / Z + cx``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from .render import OffscreenRenderer
from .scene import (
    FINGER_TRAVEL,
    TCP_OFFSET,
    TIMESTEP,
    WORKSPACE_HI,
    WORKSPACE_LO,
    ObjectInstance,
    Scene,
    build_mjcf,
    sample_scene,
)
from .spec import SceneSpec

#: the commanded TCP may lead the actual one by at most this much per axis (anti wind-up)
MAX_LEAD = 0.03
#: physics seconds the objects get to settle after a reset
SETTLE_S = 0.15


@dataclass(frozen=True)
class CameraParams:
    """A pinhole camera at the image's own resolution, pose in OpenCV axes."""

    fx: float
    fy: float
    cx: float
    cy: float
    image_width: int
    image_height: int
    #: (4, 4) rigid transform camera -> world; camera axes x right, y down, z forward
    cam_to_world: np.ndarray

    def intrinsics(self) -> np.ndarray:
        """The 3x3 matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Pixel coordinates (u, v) of world points, shape (..., 3) -> (..., 2); NaN behind."""
        p = np.asarray(points_world, dtype=float)
        w2c = np.linalg.inv(self.cam_to_world)
        pc = p @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.where(z > 0, self.fx * pc[..., 0] / z + self.cx, np.nan)
            v = np.where(z > 0, self.fy * pc[..., 1] / z + self.cy, np.nan)
        return np.stack([u, v], axis=-1)

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly form (the ``camera`` object of ``ata mask action``'s scene file)."""
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "image_width": self.image_width,
            "image_height": self.image_height,
            "camera_to_world": self.cam_to_world.tolist(),
        }


@dataclass(frozen=True)
class Observation:
    """What the robot sends each step."""

    #: (H, W, 3) uint8, top row first, from the fixed ``front`` camera
    image: np.ndarray
    #: (H, W, 3) uint8 from the ``wrist`` camera, or None when the env has no wrist camera
    wrist_image: np.ndarray | None
    instruction: str
    #: (3,) tool centre point, world metres
    eef_pos: np.ndarray
    #: (4,) gripper frame orientation (x, y, z, w); the tool axis is this frame's +z
    eef_quat_xyzw: np.ndarray
    #: (1,) opening in [0, 1] (0 closed, 1 fully open)
    gripper: np.ndarray
    #: the front camera's parameters
    camera: CameraParams
    #: every camera by name (``front``, and ``wrist`` when enabled)
    cameras: dict[str, CameraParams]
    #: name of the target object (privileged; for logging only)
    target: str
    step: int

    def state(self) -> np.ndarray:
        """The (8,) float32 state [eef_pos 3, eef_quat_xyzw 4, gripper 1]."""
        return np.concatenate([self.eef_pos, self.eef_quat_xyzw, self.gripper]).astype(np.float32)


class TabletopEnv:
    """A language-conditioned pick task drawn from a :class:`SceneSpec`.

    ``action`` is float32 (4,): dx, dy, dz of the commanded tool centre point in world metres
    (each clipped to ``±max_delta``) and the gripper command in [-1 open, +1 close] (the finger
    target opening is ``(1 - g) / 2`` of the full travel).
    """

    def __init__(self, spec: SceneSpec, image_size: int | None = 64, wrist_camera: bool = False) -> None:
        size = spec.image_size if image_size is None else int(image_size)
        if not 16 <= size <= 1024:
            raise ValueError(f"image_size: must be in [16, 1024], got {size}")
        self.spec = spec
        self.image_size = size
        self.wrist_camera = wrist_camera
        self.max_steps: int = spec.max_steps
        self.max_delta: float = spec.max_delta
        self.success_height: float = spec.success_height
        self.substeps = max(1, round(1.0 / (spec.control_hz * TIMESTEP)))
        self._model: mujoco.MjModel | None = None
        self._data: mujoco.MjData | None = None
        self._scene: Scene | None = None
        self._renderer: OffscreenRenderer | None = None
        self._step = 0
        self._done = True
        #: the seed of the current episode
        self.seed = 0
        self._cmd = np.zeros(3)
        self._z0: dict[str, float] = {}

    # ------------------------------------------------------------------ episode control

    def reset(self, seed: int) -> Observation:
        """Draw the scene of ``seed`` (deterministic) and return the first observation."""
        self.seed = int(seed)
        self._scene = sample_scene(self.spec, self.seed)
        xml = build_mjcf(self._scene, self.image_size, self.wrist_camera)
        self._model = mujoco.MjModel.from_xml_string(xml)
        self._data = mujoco.MjData(self._model)
        m, d = self._model, self._data
        self._tcp = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self._gripper_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "gripper")
        self._fingers = [m.joint(n).qposadr[0] for n in ("finger_left", "finger_right")]
        self._obj_body = {o.name: m.body(o.name).id for o in self._scene.objects}
        d.ctrl[:] = FINGER_TRAVEL
        for j in self._fingers:
            d.qpos[j] = FINGER_TRAVEL
        mujoco.mj_forward(m, d)
        self._cmd = d.site_xpos[self._tcp].copy()
        for _ in range(round(SETTLE_S / TIMESTEP)):
            mujoco.mj_step(m, d)
        self._z0 = {n: float(d.xpos[b][2]) for n, b in self._obj_body.items()}
        if self._renderer is None:
            self._renderer = OffscreenRenderer(self.image_size, self.image_size)
        self._renderer.set_model(m)
        self._cam_ids = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, n) for n in ("front", "wrist")}
        self._step = 0
        self._done = False
        return self._observe()

    def step(self, action: np.ndarray) -> tuple[Observation, bool, dict[str, object]]:
        """Apply one action for 1 / control_hz seconds; returns (observation, done, info)."""
        if self._model is None or self._data is None:
            raise RuntimeError("step() before reset(): call env.reset(seed) first")
        if self._done:
            raise RuntimeError("the episode is over (success or step limit); call env.reset(seed)")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (4,):
            raise ValueError(f"action: expected 4 numbers (dx, dy, dz, gripper), got shape {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action: every entry must be finite, got {a.tolist()}")
        m, d = self._model, self._data
        delta = np.clip(a[:3], -self.max_delta, self.max_delta)
        tcp = d.site_xpos[self._tcp]
        cmd = np.clip(self._cmd + delta, tcp - MAX_LEAD, tcp + MAX_LEAD)
        self._cmd = np.clip(cmd, WORKSPACE_LO, WORKSPACE_HI)
        # the mocap body carries the gripper body origin, TCP_OFFSET above the TCP
        d.mocap_pos[0] = self._cmd + np.array([0.0, 0.0, TCP_OFFSET])
        g = float(np.clip(a[3], -1.0, 1.0))
        d.ctrl[:] = FINGER_TRAVEL * (1.0 - g) / 2.0
        for _ in range(self.substeps):
            mujoco.mj_step(m, d)
        self._step += 1
        ok = self.success()
        self._done = ok or self._step >= self.max_steps
        info: dict[str, object] = {
            "success": ok,
            "step": self._step,
            "lifted": self.lifted(),
            "target": self.scene.target.name,
        }
        return self._observe(), self._done, info

    def close(self) -> None:
        """Free the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> TabletopEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ state queries

    @property
    def scene(self) -> Scene:
        """The scene of the current episode (objects, instruction, camera pose drawn)."""
        if self._scene is None:
            raise RuntimeError("no episode yet: call env.reset(seed) first")
        return self._scene

    @property
    def model(self) -> mujoco.MjModel:
        """The compiled MuJoCo model of the current episode."""
        if self._model is None:
            raise RuntimeError("no episode yet: call env.reset(seed) first")
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        """The MuJoCo state of the current episode."""
        if self._data is None:
            raise RuntimeError("no episode yet: call env.reset(seed) first")
        return self._data

    @property
    def step_count(self) -> int:
        """Steps taken in this episode."""
        return self._step

    @property
    def commanded_pos(self) -> np.ndarray:
        """The commanded TCP position (privileged; the mocap target)."""
        return self._cmd.copy()

    def object_pos(self, name: str) -> np.ndarray:
        """World position of an object's body origin (privileged)."""
        return self.data.xpos[self._obj_body[name]].copy()

    def target_object(self) -> ObjectInstance:
        """The target object's description (privileged)."""
        return self.scene.target

    def rise(self, name: str) -> float:
        """How far an object has risen since the episode started (metres)."""
        return float(self.data.xpos[self._obj_body[name]][2]) - self._z0[name]

    def success(self) -> bool:
        """True when the target has risen at least ``success_height`` above where it rested."""
        if self._scene is None:
            return False
        return self.rise(self.scene.target.name) >= self.success_height

    def lifted(self) -> str | None:
        """The name of the object risen highest past ``success_height``, or None."""
        if self._scene is None:
            return None
        best = max(self._obj_body, key=self.rise)
        return best if self.rise(best) >= self.success_height else None

    def gripper_opening(self) -> float:
        """Mean finger opening in [0, 1]."""
        q = float(np.mean([self.data.qpos[j] for j in self._fingers]))
        return float(np.clip(q / FINGER_TRAVEL, 0.0, 1.0))

    # ------------------------------------------------------------------ observation

    def camera_params(self, name: str) -> CameraParams:
        """Exact intrinsics and OpenCV-axes extrinsics of a camera at the current state."""
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cid < 0:
            raise KeyError(f"camera {name!r} not in this env")
        h = w = self.image_size
        f = 0.5 * h / math.tan(math.radians(float(self.model.cam_fovy[cid])) / 2)
        c2w = np.eye(4)
        c2w[:3, :3] = self.data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        c2w[:3, 3] = self.data.cam_xpos[cid]
        return CameraParams(f, f, (w - 1) / 2.0, (h - 1) / 2.0, w, h, c2w)

    def render(self, camera: str = "front", segmentation: bool = False) -> np.ndarray:
        """Render a camera now: (H, W, 3) uint8, top row first (or (H, W) geom ids)."""
        if self._renderer is None:
            raise RuntimeError("no episode yet: call env.reset(seed) first")
        cid = self._cam_ids.get(camera, -1)
        if cid < 0:
            raise KeyError(f"camera {camera!r} not in this env")
        return self._renderer.render(self.data, cid, segmentation)

    def _observe(self) -> Observation:
        d = self.data
        q = d.xquat[self._gripper_body]  # w, x, y, z
        cams = {"front": self.camera_params("front")}
        wrist = None
        if self.wrist_camera:
            cams["wrist"] = self.camera_params("wrist")
            wrist = self.render("wrist")
        return Observation(
            image=self.render("front"),
            wrist_image=wrist,
            instruction=self.scene.instruction,
            eef_pos=d.site_xpos[self._tcp].copy(),
            eef_quat_xyzw=np.array([q[1], q[2], q[3], q[0]]),
            gripper=np.array([self.gripper_opening()]),
            camera=cams["front"],
            cameras=cams,
            target=self.scene.target.name,
            step=self._step,
        )
