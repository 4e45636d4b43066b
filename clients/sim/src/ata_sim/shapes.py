"""The catalogue of object shapes and named colours a scene spec can use.

Every shape is parametrised by one number, its ``size``: the object's full width in metres
(a cube's edge, a cylinder's or sphere's diameter, a bar's short side, ...). A shape knows the
MuJoCo geoms it is made of, how high its centre sits above the table when it rests there, its
footprint radius (used for the minimum separation) and how wide the gripper must open to grasp
it across the gripper's closing axis (world x).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Built-in colour names (RGB in [0, 1]). A spec may add its own under ``[colors]``.
PALETTE: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.10, 0.10),
    "green": (0.10, 0.65, 0.15),
    "blue": (0.10, 0.25, 0.90),
    "yellow": (0.95, 0.85, 0.10),
    "purple": (0.55, 0.20, 0.75),
    "orange": (1.00, 0.50, 0.05),
    "cyan": (0.10, 0.80, 0.85),
    "white": (0.95, 0.95, 0.95),
    "black": (0.08, 0.08, 0.08),
    "pink": (1.00, 0.55, 0.70),
    "brown": (0.45, 0.28, 0.12),
    "gray": (0.50, 0.50, 0.50),
    "magenta": (0.90, 0.10, 0.80),
}


@dataclass(frozen=True)
class Geom:
    """One MuJoCo geom of a shape, in the object's body frame."""

    type: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: quaternion (w, x, y, z) in the body frame
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ShapeGeometry:
    """The concrete geometry of a shape at one size."""

    geoms: tuple[Geom, ...]
    #: height of the body origin above the table top when the object rests upright
    rest_height: float
    #: radius of a circle around the body origin that contains the footprint
    footprint_radius: float
    #: extent along the body's x axis (the gripper's closing axis at yaw 0), metres
    grasp_width: float


_Q_ALONG_Y = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)  # rotates local z onto -y (lying along y)


def _cube(s: float) -> ShapeGeometry:
    h = s / 2
    return ShapeGeometry((Geom("box", (h, h, h)),), h, h * math.sqrt(2), s)


def _cylinder(s: float) -> ShapeGeometry:
    r = s / 2
    return ShapeGeometry((Geom("cylinder", (r, 0.55 * s)),), 0.55 * s, r, s)


def _bar(s: float) -> ShapeGeometry:
    hx, hy, hz = 0.35 * s, 1.3 * s, 0.35 * s
    return ShapeGeometry((Geom("box", (hx, hy, hz)),), hz, math.hypot(hx, hy), 2 * hx)


def _sphere(s: float) -> ShapeGeometry:
    r = s / 2
    return ShapeGeometry((Geom("sphere", (r,)),), r, r, s)


def _capsule(s: float) -> ShapeGeometry:
    r, half = 0.3 * s, 0.7 * s
    return ShapeGeometry((Geom("capsule", (r, half), quat=_Q_ALONG_Y),), r, half + r, 2 * r)


def _ellipsoid(s: float) -> ShapeGeometry:
    rx, ry, rz = 0.4 * s, 0.6 * s, 0.3 * s
    return ShapeGeometry((Geom("ellipsoid", (rx, ry, rz)),), rz, ry, 2 * rx)


def _disc(s: float) -> ShapeGeometry:
    r, hz = 0.65 * s, 0.12 * s
    return ShapeGeometry((Geom("cylinder", (r, hz)),), hz, r, 2 * r)


def _cross(s: float) -> ShapeGeometry:
    arm, w = 0.75 * s, 0.18 * s
    geoms = (Geom("box", (arm, w, w)), Geom("box", (w, arm, w)))
    return ShapeGeometry(geoms, w, arm * math.sqrt(2) * 0.75, 2 * arm)


def _prism(s: float) -> ShapeGeometry:
    # a tall square post
    h = s / 2
    return ShapeGeometry((Geom("box", (0.3 * s, 0.3 * s, h * 1.4)),), h * 1.4, 0.3 * s * math.sqrt(2), 0.6 * s)


#: shape name -> geometry builder; the name is also the word used in instructions
SHAPES = {
    "cube": _cube,
    "cylinder": _cylinder,
    "bar": _bar,
    "sphere": _sphere,
    "capsule": _capsule,
    "ellipsoid": _ellipsoid,
    "disc": _disc,
    "cross": _cross,
    "post": _prism,
}


def shape_geometry(shape: str, size: float) -> ShapeGeometry:
    """The geometry of ``shape`` at full width ``size`` (metres)."""
    try:
        builder = SHAPES[shape]
    except KeyError as exc:
        raise ValueError(f"unknown shape {shape!r}; known: {sorted(SHAPES)}") from exc
    return builder(size)
