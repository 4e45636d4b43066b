"""Drawing one concrete scene from a :class:`~ata_sim.spec.SceneSpec` and writing its MJCF.

World frame: metres, z up, the table top is the plane z = 0, the workspace is centred on the
origin, the front camera looks from -y toward +y. The gripper's tool axis is its body frame's
+z, which points straight down (world -z): fingers close along world x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .shapes import ShapeGeometry, shape_geometry
from .spec import ObjectGroup, SceneSpec, SpecError

#: tool centre point (between the finger pads) below the gripper body origin, along tool +z
TCP_OFFSET = 0.045
#: opening of each finger at "fully open" (metres from the centre line); the gap is twice this
FINGER_TRAVEL = 0.032
#: lowest allowed TCP height (the finger tips then just touch the table)
TCP_MIN_Z = 0.010
#: the commanded TCP stays inside this box (world metres)
WORKSPACE_LO = (-0.22, -0.22, TCP_MIN_Z)
WORKSPACE_HI = (0.22, 0.22, 0.30)
TIMESTEP = 0.002


@dataclass(frozen=True)
class ObjectInstance:
    """One object of a drawn scene."""

    name: str
    shape: str
    color: str
    rgb: tuple[float, float, float]
    size: float
    pos: tuple[float, float, float]
    yaw: float  # radians
    geometry: ShapeGeometry
    is_target: bool


@dataclass(frozen=True)
class Scene:
    """A concrete scene: objects, look, camera and start pose, all drawn from one seed."""

    objects: tuple[ObjectInstance, ...]
    target: ObjectInstance
    instruction: str
    table_rgb: tuple[float, float, float]
    light_dir: tuple[float, float, float]
    light_diffuse: tuple[float, float, float]
    ambient: tuple[float, float, float]
    shadows: bool
    camera_pos: tuple[float, float, float]
    camera_lookat: tuple[float, float, float]
    camera_fovy_deg: float
    gripper_start: tuple[float, float, float]


def _pick_kind(group: ObjectGroup, rng: np.random.Generator, forbid: tuple[str, str] | None) -> tuple[str, str]:
    kinds = [(c, s) for c in group.colors for s in group.shapes if (c, s) != forbid]
    color, shape = kinds[int(rng.integers(len(kinds)))]
    return color, shape


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _jitter_dir(d: np.ndarray, max_deg: float, rng: np.random.Generator) -> np.ndarray:
    d = d / np.linalg.norm(d)
    if max_deg <= 0:
        return d
    v = rng.normal(size=3)
    v -= v.dot(d) * d
    n = np.linalg.norm(v)
    if n < 1e-9:
        return d
    ang = math.radians(rng.uniform(0.0, max_deg))
    out = d + math.tan(ang) * v / n
    return out / np.linalg.norm(out)


def sample_scene(spec: SceneSpec, seed: int) -> Scene:
    """Draw a scene from ``spec``; the same (spec, seed) always gives the same scene."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x5CE4E]))
    t_color, t_shape = _pick_kind(spec.target, rng, None)
    kinds: list[tuple[ObjectGroup, str, str, bool]] = [(spec.target, t_color, t_shape, True)]
    for g in spec.distractors:
        n = int(rng.integers(g.count[0], g.count[1] + 1))
        for _ in range(n):
            c, s = _pick_kind(g, rng, (t_color, t_shape))
            kinds.append((g, c, s, False))

    drawn = []
    for g, c, s, is_t in kinds:
        size = _uniform(rng, g.size)
        yaw = math.radians(_uniform(rng, g.yaw_deg))
        drawn.append((c, s, size, yaw, shape_geometry(s, size), is_t))

    pl = spec.placement
    positions: list[tuple[float, float]] | None = None
    for _layout in range(200):
        placed: list[tuple[float, float]] = []
        for _c, _s, _size, _yaw, geo, _t in drawn:
            for _try in range(200):
                x, y = _uniform(rng, pl.x), _uniform(rng, pl.y)
                ok = all(
                    math.hypot(x - px, y - py)
                    >= max(pl.min_separation, geo.footprint_radius + drawn[j][4].footprint_radius + 0.004)
                    for j, (px, py) in enumerate(placed)
                )
                if ok:
                    placed.append((x, y))
                    break
            else:
                break
        if len(placed) == len(drawn):
            positions = placed
            break
    if positions is None:
        raise SpecError(
            f"{spec.source}: placement: cannot fit {len(drawn)} objects into x {list(pl.x)}, y {list(pl.y)} "
            f"with min_separation {pl.min_separation} m; widen the ranges or lower the counts"
        )

    order = rng.permutation(len(drawn))
    objects = []
    target = None
    for idx, k in enumerate(order):
        c, s, size, yaw, geo, is_t = drawn[k]
        x, y = positions[k]
        obj = ObjectInstance(
            name=f"obj{idx}_{c}_{s}",
            shape=s,
            color=c,
            rgb=spec.rgb(c),
            size=size,
            pos=(x, y, geo.rest_height + 0.001),
            yaw=yaw,
            geometry=geo,
            is_target=is_t,
        )
        objects.append(obj)
        if is_t:
            target = obj
    assert target is not None

    jt = spec.table_color_jitter
    table_rgb = tuple(float(np.clip(v + rng.uniform(-jt, jt), 0, 1)) for v in spec.table_color)
    li = spec.lighting
    k = _uniform(rng, li.intensity)
    light_dir = _jitter_dir(np.array(li.direction, dtype=float), li.direction_jitter_deg, rng)
    cam = spec.camera
    cam_pos = np.array(cam.pos) + rng.uniform(-cam.pos_jitter, cam.pos_jitter, 3)
    cam_look = np.array(cam.lookat) + rng.uniform(-cam.lookat_jitter, cam.lookat_jitter, 3)
    fovy = cam.fovy_deg + rng.uniform(-cam.fovy_jitter_deg, cam.fovy_jitter_deg)
    gs = spec.gripper
    start = np.array(gs.start) + rng.uniform(-1, 1, 3) * np.array(gs.start_jitter)
    return Scene(
        objects=tuple(objects),
        target=target,
        instruction=f"pick up the {target.color} {target.shape}",
        table_rgb=table_rgb,  # type: ignore[arg-type]
        light_dir=tuple(float(v) for v in light_dir),  # type: ignore[arg-type]
        light_diffuse=tuple(min(1.0, v * k) for v in li.diffuse),  # type: ignore[arg-type]
        ambient=tuple(min(1.0, v * k) for v in li.ambient),  # type: ignore[arg-type]
        shadows=li.shadows,
        camera_pos=tuple(float(v) for v in cam_pos),  # type: ignore[arg-type]
        camera_lookat=tuple(float(v) for v in cam_look),  # type: ignore[arg-type]
        camera_fovy_deg=float(fovy),
        gripper_start=tuple(float(v) for v in start),  # type: ignore[arg-type]
    )


def _f(v: tuple[float, ...] | list[float] | np.ndarray) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _xyaxes(pos: tuple[float, ...], lookat: tuple[float, ...]) -> str:
    fwd = np.asarray(lookat, float) - np.asarray(pos, float)
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:  # looking straight down: image x along world x
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(-fwd, x)
    return _f(np.concatenate([x, y]))


def build_mjcf(scene: Scene, image_size: int, wrist_camera: bool) -> str:
    """The MJCF model of a scene (gripper, table, objects, cameras, lights)."""
    buf = max(image_size, 64)
    sx, sy, sz = scene.gripper_start
    body_z = sz + TCP_OFFSET
    objs = []
    for o in scene.objects:
        half_yaw = o.yaw / 2
        q = (math.cos(half_yaw), 0.0, 0.0, math.sin(half_yaw))
        geoms = "".join(
            f'<geom type="{g.type}" size="{_f(g.size)}" pos="{_f(g.pos)}" quat="{_f(g.quat)}" '
            f'rgba="{_f(o.rgb)} 1" class="object"/>'
            for g in o.geometry.geoms
        )
        objs.append(f'<body name="{o.name}" pos="{_f(o.pos)}" quat="{_f(q)}"><freejoint/>{geoms}</body>')
    wrist = ""
    if wrist_camera:
        wrist = '<camera name="wrist" pos="0 0.03 -0.005" xyaxes="1 0 0 0 -1 0" fovy="75"/>'
    shadow = 1024 if scene.shadows else 0
    cast = "true" if scene.shadows else "false"
    return f"""<mujoco model="ata_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <visual>
    <quality shadowsize="{shadow}"/>
    <global offwidth="{buf}" offheight="{buf}"/>
    <headlight ambient="{_f(scene.ambient)}" diffuse="0.25 0.25 0.25" specular="0 0 0"/>
  </visual>
  <default>
    <geom condim="4" solref="0.01 1"/>
    <default class="object"><geom friction="1 0.005 0.0001" density="400" contype="1" conaffinity="3"/></default>
    <default class="finger">
      <geom friction="2 0.005 0.0001" contype="2" conaffinity="1" rgba="0.25 0.25 0.28 1"/>
    </default>
    <default class="visual"><geom contype="0" conaffinity="0" density="0"/></default>
  </default>
  <worldbody>
    <light directional="true" pos="0 0 1.5" dir="{_f(scene.light_dir)}" diffuse="{_f(scene.light_diffuse)}"
           specular="0.1 0.1 0.1" castshadow="{cast}"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.32 0.33 0.36 1" contype="1" conaffinity="3"/>
    <geom name="table" type="box" pos="0 0 -0.025" size="0.36 0.32 0.025" rgba="{_f(scene.table_rgb)} 1"
          contype="1" conaffinity="3"/>
    <camera name="front" pos="{_f(scene.camera_pos)}" xyaxes="{_xyaxes(scene.camera_pos, scene.camera_lookat)}"
            fovy="{scene.camera_fovy_deg:.6g}"/>
    <body name="eef_target" mocap="true" pos="{sx:.6g} {sy:.6g} {body_z:.6g}" quat="0 1 0 0"/>
    <body name="gripper" pos="{sx:.6g} {sy:.6g} {body_z:.6g}" quat="0 1 0 0" gravcomp="1">
      <joint name="gripper_x" type="slide" axis="1 0 0" damping="2"/>
      <joint name="gripper_y" type="slide" axis="0 -1 0" damping="2"/>
      <joint name="gripper_z" type="slide" axis="0 0 -1" damping="2"/>
      <geom name="palm" type="box" size="0.05 0.016 0.01" rgba="0.3 0.3 0.34 1" contype="2" conaffinity="1"
            density="800"/>
      <geom name="wrist" type="cylinder" size="0.014 0.05" pos="0 0 -0.06" rgba="0.85 0.85 0.88 1" class="visual"/>
      <site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.004" rgba="1 1 1 0"/>
      {wrist}
      <body name="finger_left" pos="-0.006 0 0.03" gravcomp="1">
        <joint name="finger_left" type="slide" axis="-1 0 0" range="0 {FINGER_TRAVEL}" damping="6" armature="0.002"/>
        <geom name="finger_left" type="box" size="0.006 0.011 0.027" class="finger" density="1000"/>
      </body>
      <body name="finger_right" pos="0.006 0 0.03" gravcomp="1">
        <joint name="finger_right" type="slide" axis="1 0 0" range="0 {FINGER_TRAVEL}" damping="6" armature="0.002"/>
        <geom name="finger_right" type="box" size="0.006 0.011 0.027" class="finger" density="1000"/>
      </body>
    </body>
    {"".join(objs)}
  </worldbody>
  <equality>
    <connect body1="gripper" body2="eef_target" anchor="0 0 0" solref="0.01 1"/>
  </equality>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="1000" ctrlrange="0 {FINGER_TRAVEL}" forcerange="-40 40"/>
    <position name="finger_right" joint="finger_right" kp="1000" ctrlrange="0 {FINGER_TRAVEL}" forcerange="-40 40"/>
  </actuator>
</mujoco>
"""
