"""Independent numpy reference implementation of the ATA guidance masks.

This module is the specification of ``ata mask`` written as code. It follows the
"Attention-Guided" and "Action-Guided" sections of the ATA paper
(``/work/shared/reference/ata-paper.tex``) plus the conventions fixed by the CLI spec.
It is deliberately written for clarity, not speed: every step is a small function that
mirrors one equation. Everything is computed in float64; the mask that is handed out
(``M.npy``) is float32, shape (H, W).

Conventions
-----------
* Images are uint8 arrays of shape (H, W, 3) (RGB). Pixel (row ``r``, column ``c``)
  sits at image-plane coordinates ``(u, v) = (c, r)``.
* Attention guidance (paper Eq. M_attn, o_attn)::

      Psi = mean over heads of ATT                  (gh, gw)
      z   = (Psi - mean(Psi)) / std(Psi)            population std (ddof = 0)
      s   = sigmoid(z)                              on the patch grid
      M   = bilinear_upsample(s, H, W)              torch "bilinear", align_corners=False

  ``std < 1e-12`` means the map carries no information: guidance is *not applicable*.
* Action guidance (paper Eq. M_act, o_act)::

      R    = rotation of the end effector (one of four encodings)
      d    = R @ normalise(tool_axis)
      base = position,  tip = position + z_depth * d
      (u0, v0), (ut, vt) = project(base), project(tip)      in the model frame
      (du, dv) = (ut - u0, vt - v0)
      psi(u, v) = cos angle between (u - u0, v - v0) and (du, dv)
      M = clip((psi - cos(alpha/2)) / (1 - cos(alpha/2)), 0, 1)

  The base pixel itself (offset shorter than 1e-6 px) gets M = 1. If base or tip is not
  in front of the camera (camera Z <= 0) or the projected direction is shorter than
  1e-6 px, guidance is *not applicable*.
* Camera: ``camera_to_world`` is a rigid 4x4 transform [R t; 0 0 0 1] whose camera axes
  follow OpenCV (x right, y down, z forward). A world point p maps to the camera point
  ``c = R^T (p - t)`` and projects to ``u = fx X/Z + cx``, ``v = fy Y/Z + cy``. The
  intrinsics describe the frame *as rendered*; ``image_transform`` maps rendered pixel
  coordinates to the model frame (the image the CLI is given):
  ``flip_h: u -> W-1-u``, ``flip_v: v -> H-1-v``, ``rot180``: both.
* Blend (both strategies): ``o' = o*M + (1-M)*bg`` per channel, rounded to the nearest
  integer and clamped to [0, 255]. ``bg`` defaults to (128, 128, 128).

Outcomes mirror the CLI exit codes: a successful computation (exit 0) returns a
:class:`GuidanceResult` with ``applied=True``; "not applicable" (exit 3) returns
``applied=False`` with the original image and an all-ones mask; malformed input (exit 2)
raises :class:`InvalidInput` naming the offending field.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DEFAULT_ALPHA_DEG",
    "DEFAULT_BG",
    "DEFAULT_TOOL_AXIS",
    "DIRECTION_EPS_PX",
    "IMAGE_TRANSFORMS",
    "ORIENTATION_KEYS",
    "RIGID_TOL",
    "STD_EPS",
    "Camera",
    "GuidanceResult",
    "InvalidInput",
    "NotApplicable",
    "Scene",
    "action_mask",
    "attention_mask",
    "axis_angle_to_matrix",
    "bilinear_upsample",
    "blend",
    "cone_mask",
    "guide_with_action",
    "guide_with_attention",
    "head_mean",
    "parse_bg",
    "parse_scene",
    "project_base_and_direction",
    "quaternion_xyzw_to_matrix",
    "rotation_from_eef",
    "sigmoid",
    "zscore",
]

FloatArray: TypeAlias = NDArray[np.float64]
"""A float64 numpy array."""

DEFAULT_BG: tuple[int, int, int] = (128, 128, 128)
"""Neutral gray background used when ``--bg`` is not given."""

DEFAULT_ALPHA_DEG: float = 150.0
"""Opening angle of the action cone, the paper's choice."""

DEFAULT_TOOL_AXIS: tuple[float, float, float] = (0.0, 0.0, 1.0)
"""Local tool axis of the end effector (the local z axis, ``d = R e_z``)."""

STD_EPS: float = 1e-12
"""Attention maps whose population std is below this are "not applicable"."""

DIRECTION_EPS_PX: float = 1e-6
"""Projected directions (and per-pixel offsets) shorter than this, in pixels, are degenerate."""

RIGID_TOL: float = 1e-6
"""Tolerance used by this reference to decide that a 4x4 matrix is a rigid transform.

The spec only says "rigid transform"; the golden tests use matrices that are either
rigid to machine precision or grossly non-rigid, so the exact tolerance does not matter.
"""

IMAGE_TRANSFORMS: tuple[str, ...] = ("none", "flip_h", "flip_v", "rot180")
"""Allowed values of ``camera.image_transform``."""

ORIENTATION_KEYS: tuple[str, ...] = ("quaternion_xyzw", "quaternion_wxyz", "axis_angle", "rotation")
"""Exactly one of these keys must be present in ``eef``."""


# ---------------------------------------------------------------------------------------
# Outcomes
# ---------------------------------------------------------------------------------------


class InvalidInput(ValueError):
    """Malformed input (CLI exit code 2). ``field`` names the offending input field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class NotApplicable(Exception):
    """Guidance cannot be computed for well-formed input (CLI exit code 3)."""


@dataclass(frozen=True)
class GuidanceResult:
    """What ``ata mask`` produces for one input.

    Attributes:
        applied: True when guidance applied (exit 0), False when not applicable (exit 3).
        mask: float32 (H, W) mask that was applied; all ones when ``applied`` is False.
        image: uint8 (H, W, 3) guided image; equal to the input when ``applied`` is False.
        reason: Why guidance did not apply (empty when it applied).
    """

    applied: bool
    mask: NDArray[np.float32]
    image: NDArray[np.uint8]
    reason: str = ""


# ---------------------------------------------------------------------------------------
# Blend
# ---------------------------------------------------------------------------------------


def parse_bg(text: str) -> tuple[int, int, int]:
    """Parse a ``--bg R,G,B`` argument: exactly three integers in 0..255.

    Raises:
        InvalidInput: (field ``bg``) for anything else, e.g. ``"1,2"`` or ``"300,0,0"``.
    """
    parts = text.split(",")
    if len(parts) != 3:
        raise InvalidInput("bg", f"expected R,G,B (three integers), got {text!r}")
    values = []
    for part in parts:
        try:
            value = int(part.strip())
        except ValueError:
            raise InvalidInput("bg", f"not an integer: {part!r}") from None
        if not 0 <= value <= 255:
            raise InvalidInput("bg", f"channel value {value} outside 0..255")
        values.append(value)
    return (values[0], values[1], values[2])


def blend(image: NDArray[np.uint8], mask: NDArray[np.floating], bg: Sequence[int] = DEFAULT_BG) -> NDArray[np.uint8]:
    """Apply ``o' = o * M + (1 - M) * bg`` per channel (paper Eqs. o_attn / o_act).

    Args:
        image: uint8 array (H, W, 3).
        mask: float array (H, W), broadcast over the channels.
        bg: Background colour (R, G, B), integers 0..255.

    Returns:
        uint8 array (H, W, 3): the blend rounded to the nearest integer (halves up) and
        clamped to [0, 255].
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InvalidInput("image", f"expected uint8 (H, W, 3), got {image.dtype} {image.shape}")
    if mask.shape != image.shape[:2]:
        raise ValueError(f"mask shape {mask.shape} does not match image {image.shape[:2]}")
    m = np.asarray(mask, dtype=np.float64)[:, :, None]
    o = image.astype(np.float64)
    background = np.asarray(bg, dtype=np.float64).reshape(1, 1, 3)
    blended = o * m + (1.0 - m) * background
    return np.clip(np.floor(blended + 0.5), 0, 255).astype(np.uint8)


def _not_applicable(image: NDArray[np.uint8], reason: str) -> GuidanceResult:
    """The CLI's "not applicable" outcome: image unchanged, mask all ones."""
    ones = np.ones(image.shape[:2], dtype=np.float32)
    return GuidanceResult(applied=False, mask=ones, image=image.copy(), reason=reason)


# ---------------------------------------------------------------------------------------
# Attention guidance
# ---------------------------------------------------------------------------------------


def head_mean(attention: NDArray[np.floating]) -> FloatArray:
    """Aggregate an attention array over heads: Psi = (1/H) sum_h Attn_h.

    Args:
        attention: float32/float64 array of shape (gh, gw) or (heads, gh, gw).

    Returns:
        float64 (gh, gw) grid.

    Raises:
        InvalidInput: (field ``attention``) on a wrong dtype, ndim, empty shape, or a
            non-finite entry.
    """
    a = np.asarray(attention)
    if a.dtype.kind != "f" or a.dtype.itemsize not in (4, 8):  # either byte order
        raise InvalidInput("attention", f"dtype must be float32 or float64, got {a.dtype}")
    if a.ndim not in (2, 3):
        raise InvalidInput("attention", f"expected shape (gh, gw) or (heads, gh, gw), got ndim {a.ndim}")
    if a.size == 0:
        raise InvalidInput("attention", f"empty attention array of shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidInput("attention", "contains NaN or infinite values")
    a = a.astype(np.float64)
    return a if a.ndim == 2 else a.mean(axis=0)


def zscore(grid: FloatArray) -> FloatArray:
    """Standardise a grid: (Psi - mean) / std with the population std (ddof = 0).

    Raises:
        NotApplicable: when std < STD_EPS (a constant map has no spatial information).
    """
    mean = grid.mean()
    std = grid.std(ddof=0)
    if not std >= STD_EPS:
        raise NotApplicable(f"attention map is constant (std {std:.3g} < {STD_EPS:g})")
    return (grid - mean) / std


def sigmoid(x: FloatArray) -> FloatArray:
    """Logistic sigmoid 1 / (1 + exp(-x)), evaluated without overflow warnings."""
    e = np.exp(-np.abs(x))  # in (0, 1]: never overflows
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


def _bilinear_taps(n_in: int, n_out: int) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]:
    """1-D source taps of torch-style bilinear resampling (align_corners=False).

    For every output index ``dst`` in 0..n_out-1::

        src    = max((dst + 0.5) * (n_in / n_out) - 0.5, 0)
        i0     = floor(src)
        i1     = min(i0 + 1, n_in - 1)
        weight = src - i0          (weight of i1; i0 gets 1 - weight)
    """
    scale = n_in / n_out
    dst = np.arange(n_out, dtype=np.float64)
    src = np.maximum((dst + 0.5) * scale - 0.5, 0.0)
    i0 = np.floor(src).astype(np.intp)
    i0 = np.minimum(i0, n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    weight = src - i0
    return i0, i1, weight


def bilinear_upsample(grid: FloatArray, height: int, width: int) -> FloatArray:
    """Resize a 2-D grid to (height, width) exactly like
    ``torch.nn.functional.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)``.

    The interpolation is separable: first along rows (y), then along columns (x); the
    result is the same as the 2x2-tap formula because bilinear interpolation is a tensor
    product of two linear interpolations.
    """
    gh, gw = grid.shape
    y0, y1, wy = _bilinear_taps(gh, height)
    x0, x1, wx = _bilinear_taps(gw, width)
    rows = grid[y0, :] * (1.0 - wy)[:, None] + grid[y1, :] * wy[:, None]  # (height, gw)
    return rows[:, x0] * (1.0 - wx)[None, :] + rows[:, x1] * wx[None, :]  # (height, width)


def attention_mask(attention: NDArray[np.floating], height: int, width: int) -> FloatArray:
    """The attention-guided mask M_attn (paper Eq. M_attn), upsampled to the image.

    Args:
        attention: (gh, gw) or (heads, gh, gw) float32/float64 attention weights.
        height: Image height H.
        width: Image width W.

    Returns:
        float64 (H, W) mask with values in (0, 1).

    Raises:
        InvalidInput: malformed attention array.
        NotApplicable: constant attention map.
    """
    psi = head_mean(attention)
    s = sigmoid(zscore(psi))
    return bilinear_upsample(s, height, width)


def guide_with_attention(
    image: NDArray[np.uint8], attention: NDArray[np.floating], bg: Sequence[int] = DEFAULT_BG
) -> GuidanceResult:
    """Everything ``ata mask attention`` does, given the decoded inputs."""
    height, width = image.shape[:2]
    try:
        m = attention_mask(attention, height, width).astype(np.float32)
    except NotApplicable as exc:
        return _not_applicable(image, str(exc))
    return GuidanceResult(applied=True, mask=m, image=blend(image, m, bg))


# ---------------------------------------------------------------------------------------
# Rotations
# ---------------------------------------------------------------------------------------


def quaternion_xyzw_to_matrix(q: Sequence[float]) -> FloatArray:
    """Rotation matrix of a quaternion given as (x, y, z, w); it is normalised first.

    Raises:
        InvalidInput: (field ``eef.quaternion``) for a zero-length quaternion.
    """
    x, y, z, w = (float(c) for c in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 1e-12:
        raise InvalidInput("eef.quaternion", "quaternion has zero length")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def axis_angle_to_matrix(rotvec: Sequence[float]) -> FloatArray:
    """Rodrigues' formula for a rotation vector (unit axis times angle in radians).

    ``R = I + sin(t) K + (1 - cos(t)) K^2`` with ``K`` the cross-product matrix of the
    unit axis and ``t`` the vector's length; a zero vector is the identity.
    """
    r = np.asarray(rotvec, dtype=np.float64)
    theta = float(np.linalg.norm(r))
    if theta < 1e-15:
        return np.eye(3)
    kx, ky, kz = r / theta
    k = np.array([[0.0, -kz, ky], [kz, 0.0, -kx], [-ky, kx, 0.0]])
    return np.eye(3) + math.sin(theta) * k + (1.0 - math.cos(theta)) * (k @ k)


def _is_rotation(r: FloatArray, tol: float = RIGID_TOL) -> bool:
    """True when ``r`` is orthonormal with determinant +1 (within ``tol``)."""
    return bool(np.allclose(r.T @ r, np.eye(3), atol=tol, rtol=0.0) and abs(np.linalg.det(r) - 1.0) <= tol)


def rotation_from_eef(eef: Mapping[str, Any]) -> FloatArray:
    """The end-effector rotation R from exactly one of the four orientation encodings.

    * ``quaternion_xyzw``: [x, y, z, w] (robosuite / RLBench order), normalised.
    * ``quaternion_wxyz``: [w, x, y, z] (MuJoCo order), normalised.
    * ``axis_angle``: [rx, ry, rz], axis times angle in radians.
    * ``rotation``: 3x3 rotation matrix, row-major (list of 3 rows or flat 9).

    Raises:
        InvalidInput: none or several encodings given, wrong lengths, non-finite values,
            or a ``rotation`` that is not a proper rotation.
    """
    present = [k for k in ORIENTATION_KEYS if k in eef]
    if len(present) != 1:
        what = "none" if not present else ", ".join(present)
        raise InvalidInput("eef orientation", f"exactly one of {', '.join(ORIENTATION_KEYS)} is required, got {what}")
    key = present[0]
    if key == "rotation":
        r = _float_array(eef[key], f"eef.{key}", (9,), (3, 3)).reshape(3, 3)
        if not _is_rotation(r):
            raise InvalidInput(f"eef.{key}", "not a proper rotation matrix")
        return r
    if key == "axis_angle":
        return axis_angle_to_matrix(_float_array(eef[key], f"eef.{key}", (3,)))
    q = _float_array(eef[key], f"eef.{key}", (4,))
    if key == "quaternion_wxyz":
        q = np.array([q[1], q[2], q[3], q[0]])
    try:
        return quaternion_xyzw_to_matrix(q)
    except InvalidInput:
        raise InvalidInput(f"eef.{key}", "quaternion has zero length") from None


# ---------------------------------------------------------------------------------------
# Scene (camera + end effector), with the validation the CLI performs
# ---------------------------------------------------------------------------------------


def _float_array(value: Any, field: str, *shapes: tuple[int, ...]) -> FloatArray:
    """Convert JSON numbers to a finite float64 array of one of the allowed shapes."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInput(field, f"expected numbers, got {value!r}") from None
    if a.shape not in shapes:
        raise InvalidInput(field, f"expected shape {' or '.join(map(str, shapes))}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidInput(field, "contains NaN or infinite values")
    return a


def _float(container: Mapping[str, Any], key: str, field: str, default: float | None = None) -> float:
    """Read one finite JSON number (``default`` when the key is absent and a default exists)."""
    if key not in container:
        if default is None:
            raise InvalidInput(field, "missing")
        return default
    value = container[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InvalidInput(field, f"expected a number, got {value!r}")
    if not math.isfinite(value):
        raise InvalidInput(field, "must be finite")
    return float(value)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera of the rendered frame, plus the rendered -> model image transform.

    Attributes:
        fx, fy, cx, cy: Intrinsics in pixels of the rendered frame (fx, fy > 0).
        camera_to_world: 4x4 rigid transform, OpenCV camera axes (x right, y down, z forward).
        image_transform: One of ``IMAGE_TRANSFORMS``.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    camera_to_world: FloatArray
    image_transform: str = "none"

    def to_camera(self, p_world: FloatArray) -> FloatArray:
        """World point -> camera coordinates: ``c = R^T (p - t)``."""
        r = self.camera_to_world[:3, :3]
        t = self.camera_to_world[:3, 3]
        return r.T @ (np.asarray(p_world, dtype=np.float64) - t)

    def project(self, p_world: FloatArray, width: int, height: int) -> tuple[float, float, float]:
        """Project a world point into the *model* frame of size (width, height).

        Returns:
            (u, v, Z): pixel coordinates after ``image_transform`` and the camera depth Z.
            ``u, v`` are only meaningful when Z > 0.
        """
        x, y, z = self.to_camera(p_world)
        if z <= 0.0:
            return (math.nan, math.nan, float(z))
        u = self.fx * x / z + self.cx
        v = self.fy * y / z + self.cy
        if self.image_transform in ("flip_h", "rot180"):
            u = (width - 1) - u
        if self.image_transform in ("flip_v", "rot180"):
            v = (height - 1) - v
        return (float(u), float(v), float(z))


@dataclass(frozen=True)
class Scene:
    """Parsed SCENE.json.

    Attributes:
        camera: The camera.
        position: EEF position x in world coordinates (metres).
        rotation: EEF rotation R (3x3).
        tool_axis: Unit local tool axis.
        z_depth: Length of the direction segment in metres.
        alpha_deg: Cone opening angle in degrees.
    """

    camera: Camera
    position: FloatArray
    rotation: FloatArray
    tool_axis: FloatArray
    z_depth: float
    alpha_deg: float = DEFAULT_ALPHA_DEG

    @property
    def direction(self) -> FloatArray:
        """World-frame tool direction d = R @ tool_axis."""
        return self.rotation @ self.tool_axis

    @property
    def tip(self) -> FloatArray:
        """World point x + z_depth * d."""
        return self.position + self.z_depth * self.direction


def _parse_camera(cam: Any) -> Camera:
    """Validate and parse the ``camera`` object of SCENE.json."""
    if not isinstance(cam, Mapping):
        raise InvalidInput("camera", "must be an object")
    fx = _float(cam, "fx", "camera.fx")
    fy = _float(cam, "fy", "camera.fy")
    cx = _float(cam, "cx", "camera.cx")
    cy = _float(cam, "cy", "camera.cy")
    if fx <= 0:
        raise InvalidInput("camera.fx", f"must be > 0, got {fx}")
    if fy <= 0:
        raise InvalidInput("camera.fy", f"must be > 0, got {fy}")
    if "camera_to_world" not in cam:
        raise InvalidInput("camera.camera_to_world", "missing")
    m = _float_array(cam["camera_to_world"], "camera.camera_to_world", (4, 4), (16,)).reshape(4, 4)
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=RIGID_TOL, rtol=0.0):
        raise InvalidInput("camera.camera_to_world", f"last row must be [0, 0, 0, 1], got {m[3].tolist()}")
    if not _is_rotation(m[:3, :3]):
        raise InvalidInput("camera.camera_to_world", "rotation block is not orthonormal with det +1")
    transform = cam.get("image_transform", "none")
    if transform not in IMAGE_TRANSFORMS:
        raise InvalidInput("camera.image_transform", f"must be one of {IMAGE_TRANSFORMS}, got {transform!r}")
    return Camera(fx=fx, fy=fy, cx=cx, cy=cy, camera_to_world=m, image_transform=transform)


def parse_scene(scene: Mapping[str, Any]) -> Scene:
    """Validate and parse a SCENE.json document (already decoded from JSON).

    Raises:
        InvalidInput: naming the first bad field (missing key, wrong type or shape,
            non-finite number, fx/fy <= 0, non-rigid camera_to_world, unknown
            image_transform, zero-length tool_axis, z_depth <= 0, alpha_deg outside
            (0, 360], ...). Unknown keys are ignored here.
    """
    if not isinstance(scene, Mapping):
        raise InvalidInput("scene", "must be a JSON object")
    if "camera" not in scene:
        raise InvalidInput("camera", "missing")
    camera = _parse_camera(scene["camera"])
    eef = scene.get("eef")
    if eef is None:
        raise InvalidInput("eef", "missing")
    if not isinstance(eef, Mapping):
        raise InvalidInput("eef", "must be an object")
    if "position" not in eef:
        raise InvalidInput("eef.position", "missing")
    position = _float_array(eef["position"], "eef.position", (3,))
    rotation = rotation_from_eef(eef)
    tool_axis = _float_array(scene.get("tool_axis", list(DEFAULT_TOOL_AXIS)), "tool_axis", (3,))
    norm = float(np.linalg.norm(tool_axis))
    if not norm > 1e-12:
        raise InvalidInput("tool_axis", "has zero length")
    z_depth = _float(scene, "z_depth", "z_depth")
    if not z_depth > 0.0:  # a length along the tool axis
        raise InvalidInput("z_depth", f"must be > 0 metres, got {z_depth}")
    alpha_deg = _float(scene, "alpha_deg", "alpha_deg", DEFAULT_ALPHA_DEG)
    if not 0.0 < alpha_deg <= 360.0:  # alpha = 360 is the widest cone: M = (psi + 1) / 2
        raise InvalidInput("alpha_deg", f"must be in (0, 360], got {alpha_deg}")
    return Scene(
        camera=camera,
        position=position,
        rotation=rotation,
        tool_axis=tool_axis / norm,
        z_depth=z_depth,
        alpha_deg=alpha_deg,
    )


# ---------------------------------------------------------------------------------------
# Action guidance
# ---------------------------------------------------------------------------------------


def project_base_and_direction(scene: Scene, width: int, height: int) -> tuple[float, float, float, float]:
    """Project base and tip into the model frame.

    Returns:
        (u0, v0, du, dv): base pixel and projected direction tip - base.

    Raises:
        NotApplicable: base or tip not in front of the camera, or |(du, dv)| < 1e-6 px.
    """
    u0, v0, z0 = scene.camera.project(scene.position, width, height)
    if z0 <= 0.0:
        raise NotApplicable(f"EEF base is not in front of the camera (Z = {z0:.4g})")
    ut, vt, zt = scene.camera.project(scene.tip, width, height)
    if zt <= 0.0:
        raise NotApplicable(f"tool tip is not in front of the camera (Z = {zt:.4g})")
    du, dv = ut - u0, vt - v0
    if math.hypot(du, dv) < DIRECTION_EPS_PX:
        raise NotApplicable("tool axis projects to a point (it points along the viewing ray)")
    return u0, v0, du, dv


def cone_mask(
    u0: float, v0: float, du: float, dv: float, width: int, height: int, alpha_deg: float = DEFAULT_ALPHA_DEG
) -> FloatArray:
    """Soft conic-sector mask (paper Eq. M_act) on an image of size (height, width).

    For each pixel (row r, column c) at (u, v) = (c, r)::

        psi = ((u-u0, v-v0) . (du, dv)) / (|(u-u0, v-v0)| |(du, dv)|)
        M   = clip((psi - cos(alpha/2)) / (1 - cos(alpha/2)), 0, 1)

    A pixel whose offset from the base is shorter than 1e-6 px gets M = 1.
    """
    u = np.arange(width, dtype=np.float64)[None, :] - u0  # (1, W)
    v = np.arange(height, dtype=np.float64)[:, None] - v0  # (H, 1)
    offset_len = np.hypot(u, v)  # (H, W)
    at_base = offset_len < DIRECTION_EPS_PX
    dir_len = math.hypot(du, dv)
    psi = (u * du + v * dv) / (np.where(at_base, 1.0, offset_len) * dir_len)  # no 0/0 at the base
    c = math.cos(math.radians(alpha_deg) / 2.0)
    m = np.clip((psi - c) / (1.0 - c), 0.0, 1.0)
    return np.where(at_base, 1.0, m)


def action_mask(scene: Scene, height: int, width: int) -> FloatArray:
    """The action-guided mask M_act for an image of size (height, width).

    Raises:
        NotApplicable: see :func:`project_base_and_direction`.
    """
    u0, v0, du, dv = project_base_and_direction(scene, width, height)
    return cone_mask(u0, v0, du, dv, width, height, scene.alpha_deg)


def guide_with_action(
    image: NDArray[np.uint8], scene: Scene | Mapping[str, Any], bg: Sequence[int] = DEFAULT_BG
) -> GuidanceResult:
    """Everything ``ata mask action`` does, given the decoded image and scene."""
    if not isinstance(scene, Scene):
        scene = parse_scene(scene)
    height, width = image.shape[:2]
    try:
        m = action_mask(scene, height, width).astype(np.float32)
    except NotApplicable as exc:
        return _not_applicable(image, str(exc))
    return GuidanceResult(applied=True, mask=m, image=blend(image, m, bg))
