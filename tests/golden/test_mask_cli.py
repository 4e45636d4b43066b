"""Golden tests: ``ata mask attention|action`` against the numpy reference in ata_reference.py.

Cases are generated deterministically (fixed seed) at import time, written to a temporary
directory, run through the CLI binary and compared with the reference:

* masks (``--mask-out M.npy``): float32 (H, W), max abs difference <= 1e-4;
* guided images (``--out OUT.png``): every channel within +-1 of the reference;
* "not applicable" inputs: exit 3, a one-line reason on stderr, OUT.png pixel-equal to
  IN.png, M.npy all ones;
* malformed inputs (``test_mask_cli_errors.py``): exit 2, stderr names the bad field, no panic or
  backtrace text.

The binary is taken from ``$ATA_BIN`` (default ``<repo>/target/debug/ata``); the module is
skipped when it does not exist. Run with::

    .venv/bin/python -m pytest tests/golden -q
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ata_reference as ref
import numpy as np
import pytest
from mask_cli import (
    PIXEL_TOL,
    SEED,
    assert_applied,
    assert_bad_input,
    assert_not_applicable,
    attention_args,
    look_at,
    make_image,
    random_bg,
    read_png,
    run_action,
    run_cli,
    write_png,
)
from numpy.typing import NDArray

# ---------------------------------------------------------------------------------------
# Attention cases
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AttentionCase:
    """One generated ``ata mask attention`` input."""

    id: str
    height: int
    width: int
    attention: NDArray[np.floating]
    bg: tuple[int, int, int] | None  # None: let the CLI use its default
    image_seed: int


def _attention_values(rng: np.random.Generator, shape: tuple[int, ...], kind: str) -> NDArray[np.float64]:
    """Attention-like arrays of different character."""
    if kind == "softmax":  # rows of a real attention matrix: positive, sum to 1 per head
        logits = rng.normal(0, 2.0, shape)
        flat = logits.reshape(-1, shape[-2] * shape[-1]) if len(shape) == 3 else logits.reshape(1, -1)
        e = np.exp(flat - flat.max(axis=1, keepdims=True))
        return (e / e.sum(axis=1, keepdims=True)).reshape(shape)
    if kind == "uniform":
        return rng.random(shape)
    if kind == "peaked":  # one hot spot plus faint noise
        a = rng.random(shape) * 1e-3
        a[..., rng.integers(shape[-2]), rng.integers(shape[-1])] += 1.0
        return a
    if kind == "signed":  # logits rather than probabilities: negative values are fine too
        return rng.normal(0, 50.0, shape)
    if kind == "tiny":  # small magnitudes, std ~1e-6 (well above the 1e-12 cut-off)
        return 1e-5 + 1e-6 * rng.random(shape)
    raise ValueError(kind)


def _attention_cases() -> list[AttentionCase]:
    rng = np.random.default_rng(SEED)
    sizes = [(224, 224), (256, 256), (480, 640), (23, 37), (37, 23), (5, 3)]
    grids: list[tuple[int, ...]] = [(16, 16), (8, 8), (7, 9), (1, 16, 16), (8, 16, 16), (3, 7, 9), (4, 8, 8)]
    kinds = ["softmax", "uniform", "peaked", "signed", "tiny"]
    cases = []
    n = 0
    for h, w in sizes:
        # Every size gets a few grids; big frames fewer (they dominate the run time).
        per_size = 6 if h * w > 100_000 else 10
        for _ in range(per_size):
            grid = grids[n % len(grids)]
            kind = kinds[n % len(kinds)]
            dtype = np.float32 if n % 2 == 0 else np.float64
            att = _attention_values(rng, grid, kind).astype(dtype)
            bg = None if n % 3 == 0 else random_bg(rng)
            shape_txt = "x".join(map(str, grid))
            cases.append(AttentionCase(f"{h}x{w}-{shape_txt}-{kind}-{np.dtype(dtype).name}-{n}", h, w, att, bg, SEED + n))
            n += 1
    # The paper's OpenVLA set-up: 224x224 frame, 16x16 grid, gray background.
    att = _attention_values(rng, (32, 16, 16), "softmax").astype(np.float32)
    cases.append(AttentionCase("openvla-224-32heads", 224, 224, att, (128, 128, 128), SEED + 1000))
    # A 1x1 frame and a grid larger than the frame (bilinear *down*-sampling, no antialias).
    cases.append(AttentionCase("1x1-frame", 1, 1, rng.random((16, 16)), (0, 0, 0), SEED + 1001))
    cases.append(AttentionCase("grid-larger-than-frame", 6, 4, rng.random((16, 16)).astype(np.float32), None, SEED + 1002))
    # Extreme background colours.
    cases.append(AttentionCase("bg-white", 64, 48, rng.random((8, 8)), (255, 255, 255), SEED + 1003))
    cases.append(AttentionCase("bg-black", 48, 64, rng.random((8, 8)), (0, 0, 0), SEED + 1004))
    return cases


ATTENTION_CASES = _attention_cases()


@pytest.mark.parametrize("case", ATTENTION_CASES, ids=lambda c: c.id)
def test_attention_matches_reference(case: AttentionCase, workdir: Path) -> None:
    image = make_image(np.random.default_rng(case.image_seed), case.height, case.width)
    in_png, att_npy, out_png, m_npy = (workdir / n for n in ("in.png", "att.npy", "out.png", "m.npy"))
    write_png(in_png, image)
    np.save(att_npy, case.attention)
    args: list[str | Path] = [
        "mask",
        "attention",
        "--image",
        in_png,
        "--attention",
        att_npy,
        "--out",
        out_png,
        "--mask-out",
        m_npy,
    ]
    if case.bg is not None:
        args += ["--bg", ",".join(map(str, case.bg))]
    proc = run_cli(*args)
    expected = ref.guide_with_attention(image, case.attention, case.bg or ref.DEFAULT_BG)
    context = f"attention case {case.id}: image {case.height}x{case.width}, attention {case.attention.dtype} {case.attention.shape}, bg {case.bg}"
    assert_applied(proc, out_png, m_npy, expected, context)


def test_attention_without_mask_out(workdir: Path) -> None:
    """--mask-out is optional; the image must be the same as with it."""
    rng = np.random.default_rng(SEED + 7)
    image = make_image(rng, 40, 50)
    att = rng.random((16, 16)).astype(np.float32)
    write_png(workdir / "in.png", image)
    np.save(workdir / "att.npy", att)
    proc = run_cli(
        "mask", "attention", "--image", workdir / "in.png", "--attention", workdir / "att.npy", "--out", workdir / "out.png"
    )
    assert proc.returncode == 0, proc.stderr
    expected = ref.guide_with_attention(image, att)
    diff = np.abs(read_png(workdir / "out.png").astype(np.int16) - expected.image.astype(np.int16))
    assert diff.max() <= PIXEL_TOL


@pytest.mark.parametrize("layout", ["fortran-order", "big-endian-f8", "big-endian-f4"])
def test_attention_npy_layouts(layout: str, workdir: Path) -> None:
    """Valid .npy files that are not little-endian C-order: same logical array, same mask."""
    rng = np.random.default_rng(SEED + 9)
    logical = rng.random((3, 7, 9))
    if layout == "fortran-order":
        stored = np.asfortranarray(logical)
    elif layout == "big-endian-f8":
        stored = logical.astype(">f8")
    else:
        stored = logical.astype(">f4")
    image = make_image(rng, 33, 47)
    write_png(workdir / "in.png", image)
    np.save(workdir / "att.npy", stored)
    proc = run_cli(*attention_args(workdir, "--mask-out", str(workdir / "m.npy")))
    if proc.returncode == 2:  # rejecting an unsupported layout cleanly is acceptable
        assert_bad_input(proc, ("attention", "att.npy", "npy"), workdir, f"{layout} attention")
        return
    expected = ref.guide_with_attention(image, stored)
    assert_applied(proc, workdir / "out.png", workdir / "m.npy", expected, f"{layout} attention {stored.dtype} {stored.shape}")


@pytest.mark.parametrize(
    "attention",
    [
        pytest.param(np.full((16, 16), 1 / 256, dtype=np.float32), id="constant-1/256-f32"),
        pytest.param(np.full((16, 16), 0.1, dtype=np.float32), id="constant-0.1-f32"),
        pytest.param(np.full((3, 8, 8), 0.5, dtype=np.float64), id="constant-heads-f64"),
        pytest.param(np.zeros((7, 9), dtype=np.float64), id="zeros-7x9"),
        pytest.param(np.full((1, 1), 3.0, dtype=np.float32), id="single-cell"),
    ],
)
def test_attention_not_applicable(attention: NDArray[np.floating], workdir: Path) -> None:
    image = make_image(np.random.default_rng(SEED + 11), 30, 20)
    assert not ref.guide_with_attention(image, attention).applied
    write_png(workdir / "in.png", image)
    np.save(workdir / "att.npy", attention)
    proc = run_cli(
        "mask", "attention", "--image", workdir / "in.png", "--attention", workdir / "att.npy",
        "--out", workdir / "out.png", "--mask-out", workdir / "m.npy",
    )  # fmt: skip
    assert_not_applicable(
        proc, workdir / "in.png", workdir / "out.png", workdir / "m.npy", f"attention {attention.shape} constant"
    )


# ---------------------------------------------------------------------------------------
# Action cases
# ---------------------------------------------------------------------------------------


def random_quaternion_xyzw(rng: np.random.Generator) -> NDArray[np.float64]:
    """Uniformly distributed unit quaternion (x, y, z, w)."""
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def encode_orientation(rng: np.random.Generator, q_xyzw: NDArray[np.float64], encoding: str) -> dict[str, Any]:
    """The ``eef`` orientation entry in one of the four encodings.

    Quaternions are given unnormalised (random scale) and with a random sign: the CLI
    must normalise them, and q and -q are the same rotation.
    """
    if encoding == "quaternion_xyzw":
        scale = rng.uniform(0.5, 2.0) * rng.choice([-1.0, 1.0])
        return {"quaternion_xyzw": (q_xyzw * scale).tolist()}
    if encoding == "quaternion_wxyz":
        scale = rng.uniform(0.5, 2.0) * rng.choice([-1.0, 1.0])
        x, y, z, w = q_xyzw * scale
        return {"quaternion_wxyz": [w, x, y, z]}
    if encoding == "axis_angle":  # robosuite quat2axisangle: angle in [0, pi]
        q = q_xyzw if q_xyzw[3] >= 0 else -q_xyzw
        s = float(np.linalg.norm(q[:3]))
        angle = 2.0 * math.atan2(s, q[3])
        return {"axis_angle": (q[:3] / s * angle).tolist() if s > 0 else [0.0, 0.0, 0.0]}
    if encoding == "rotation":
        return {"rotation": ref.quaternion_xyzw_to_matrix(q_xyzw).tolist()}
    raise ValueError(encoding)


ENCODINGS = ("quaternion_xyzw", "quaternion_wxyz", "axis_angle", "rotation")
TRANSFORMS = ("none", "flip_h", "flip_v", "rot180")


@dataclass
class ActionCase:
    """One generated ``ata mask action`` input."""

    id: str
    height: int
    width: int
    scene: dict[str, Any]
    bg: tuple[int, int, int] | None
    image_seed: int
    notes: dict[str, Any] = field(default_factory=dict)


def random_scene(
    rng: np.random.Generator, height: int, width: int, encoding: str, transform: str, *, libero: bool = False
) -> dict[str, Any]:
    """A camera looking at a tabletop workspace and an EEF somewhere in it."""
    target = np.array([0.0, 0.0, 0.9]) + rng.uniform(-0.1, 0.1, 3)
    azimuth = rng.uniform(0, 2 * math.pi)
    elevation = math.radians(rng.uniform(15, 75))
    dist = rng.uniform(0.9, 2.0)
    eye = target + dist * np.array(
        [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
    )
    roll = 0.0 if libero or rng.random() < 0.5 else rng.uniform(-math.pi, math.pi)
    c2w = look_at(eye, target, roll)
    fovy = math.radians(45.0 if libero else rng.uniform(35, 80))
    fy = 0.5 * height / math.tan(fovy / 2)  # robosuite: f = 0.5 H / tan(fovy / 2)
    fx = fy if libero else fy * rng.uniform(0.95, 1.05)
    cx = width / 2 if libero else width / 2 + rng.uniform(-0.05, 0.05) * width
    cy = height / 2 if libero else height / 2 + rng.uniform(-0.05, 0.05) * height
    camera: dict[str, Any] = {
        "fx": fx,
        "fy": fy,
        "cx": cx,
        "cy": cy,
        "camera_to_world": c2w.tolist() if rng.random() < 0.5 else c2w.reshape(-1).tolist(),
    }
    if transform != "none" or rng.random() < 0.5:  # "none" is sometimes explicit, sometimes the default
        camera["image_transform"] = transform
    eef: dict[str, Any] = {"position": (target + rng.uniform(-0.25, 0.25, 3)).tolist()}
    eef.update(encode_orientation(rng, random_quaternion_xyzw(rng), encoding))
    scene: dict[str, Any] = {"camera": camera, "eef": eef, "z_depth": float(rng.uniform(0.05, 0.3))}
    if rng.random() < 0.5:
        scene["tool_axis"] = (rng.normal(size=3) * rng.uniform(0.5, 3.0)).tolist()  # unnormalised on purpose
    if rng.random() < 0.5:
        scene["alpha_deg"] = float(rng.choice([60.0, 90.0, 120.0, 150.0, 179.0, rng.uniform(60, 180)]))
    return scene


def well_conditioned(scene: dict[str, Any], height: int, width: int) -> bool:
    """Reject draws the mask is numerically hypersensitive to.

    The cone mask is discontinuous at the base pixel and its orientation is ill-defined for a
    projected direction of a few hundredths of a pixel, so require |(du, dv)| >= 2 px, both
    points comfortably in front of the camera, and the base not within 0.05 px of a pixel
    centre.
    """
    s = ref.parse_scene(scene)
    u0, v0, z0 = s.camera.project(s.position, width, height)
    ut, vt, zt = s.camera.project(s.tip, width, height)
    if min(z0, zt) < 0.2:
        return False
    if math.hypot(ut - u0, vt - v0) < 2.0:
        return False
    return math.hypot(u0 - round(u0), v0 - round(v0)) >= 0.05


def _action_cases() -> list[ActionCase]:
    rng = np.random.default_rng(SEED + 1)
    sizes = [(224, 224), (256, 256), (480, 640), (23, 37), (37, 23)]
    cases: list[ActionCase] = []
    n = 0
    for h, w in sizes:
        per_size = 8 if h * w > 100_000 else 16
        for _ in range(per_size):
            encoding = ENCODINGS[n % 4]
            transform = TRANSFORMS[(n // 4 + n) % 4]
            while True:
                scene = random_scene(rng, h, w, encoding, transform)
                if well_conditioned(scene, h, w):
                    break
            bg = None if n % 3 == 0 else random_bg(rng)
            cases.append(ActionCase(f"{h}x{w}-{encoding}-{transform}-{n}", h, w, scene, bg, SEED + 500 + n))
            n += 1
    # LIBERO-style: 256x256 agentview render, policy sees img[::-1, ::-1] (rot180).
    for i in range(3):
        encoding = ("quaternion_xyzw", "axis_angle", "quaternion_wxyz")[i]
        while True:
            scene = random_scene(rng, 256, 256, encoding, "rot180", libero=True)
            if well_conditioned(scene, 256, 256):
                break
        cases.append(ActionCase(f"libero-256-rot180-{encoding}", 256, 256, scene, (128, 128, 128), SEED + 900 + i))
    # Base exactly on a pixel: identity camera, point on the z axis, integer principal point.
    for transform in ("none", "flip_h", "rot180"):
        scene = {
            "camera": {
                "fx": 80.0,
                "fy": 80.0,
                "cx": 20.0,
                "cy": 12.0,
                "camera_to_world": np.eye(4).tolist(),
                "image_transform": transform,
            },
            "eef": {"position": [0.0, 0.0, 2.0], "rotation": np.eye(3).tolist()},
            "tool_axis": [1.0, 0.5, 0.0],
            "z_depth": 0.25,
        }
        cases.append(ActionCase(f"base-on-pixel-centre-{transform}", 25, 41, scene, (10, 200, 30), SEED + 950))
    # A base projected outside the frame still gives a (partial) cone.
    scene = {
        "camera": {"fx": 100.0, "fy": 100.0, "cx": 32.0, "cy": 24.0, "camera_to_world": np.eye(4).reshape(-1).tolist()},
        "eef": {"position": [-0.8, 0.1, 1.0], "axis_angle": [0.0, math.pi / 2, 0.0]},  # d = R e_z = +x
        "z_depth": 0.2,
        "alpha_deg": 90.0,
    }
    cases.append(ActionCase("base-outside-frame", 48, 64, scene, None, SEED + 960))
    return cases


ACTION_CASES = _action_cases()


@pytest.mark.parametrize("case", ACTION_CASES, ids=lambda c: c.id)
def test_action_matches_reference(case: ActionCase, workdir: Path) -> None:
    image = make_image(np.random.default_rng(case.image_seed), case.height, case.width)
    proc = run_action(workdir, image, case.scene, case.bg)
    expected = ref.guide_with_action(image, case.scene, case.bg or ref.DEFAULT_BG)
    s = ref.parse_scene(case.scene)
    u0, v0, du, dv = ref.project_base_and_direction(s, case.width, case.height)
    context = (
        f"action case {case.id}: image {case.height}x{case.width}, bg {case.bg}, "
        f"reference base (u0, v0) = ({u0:.6f}, {v0:.6f}), (du, dv) = ({du:.6f}, {dv:.6f})\n"
        f"scene = {json.dumps(case.scene)}"
    )
    assert_applied(proc, workdir / "out.png", workdir / "m.npy", expected, context)


def _na_scenes() -> dict[str, dict[str, Any]]:
    """Well-formed scenes whose guidance is not applicable."""
    c2w = look_at(np.array([1.5, 0.0, 1.5]), np.array([0.0, 0.0, 0.8]))
    r_cam, eye = c2w[:3, :3], c2w[:3, 3]
    forward = r_cam[:, 2]
    camera = {"fx": 200.0, "fy": 200.0, "cx": 112.0, "cy": 112.0, "camera_to_world": c2w.tolist()}
    base = {"camera": camera, "z_depth": 0.2}
    scenes = {
        "base-behind-camera": {**base, "eef": {"position": (eye - 0.5 * forward).tolist(), "quaternion_xyzw": [0, 0, 0, 1]}},
        # Base 0.1 m in front, tool pointing back through the camera to 0.4 m behind it.
        "tip-behind-camera": {
            **base,
            "eef": {"position": (eye + 0.1 * forward + [0.0, 0.0, 0.01]).tolist(), "rotation": np.eye(3).tolist()},
            "tool_axis": (-forward).tolist(),
            "z_depth": 0.5,
        },
    }
    # Tool axis along the viewing ray through the base: the tip projects onto the base pixel.
    position = np.array([0.1, -0.05, 0.85])
    ray = position - eye
    ray /= np.linalg.norm(ray)
    q = np.array([0.2, -0.4, 0.1, 0.9])
    r_eef = ref.quaternion_xyzw_to_matrix(q)
    for transform in ("none", "rot180"):
        scenes[f"tool-axis-along-ray-{transform}"] = {
            "camera": {**camera, "image_transform": transform},
            "eef": {"position": position.tolist(), "quaternion_xyzw": q.tolist()},
            "tool_axis": (r_eef.T @ ray).tolist(),  # so that d = R tool_axis = ray
            "z_depth": 0.3,
        }
    # Default tool axis (e_z) pointing straight away from an identity camera along its axis.
    scenes["tool-axis-along-optical-axis"] = {
        "camera": {"fx": 50.0, "fy": 50.0, "cx": 10.0, "cy": 10.0, "camera_to_world": np.eye(4).tolist()},
        "eef": {"position": [0.0, 0.0, 1.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]},
        "z_depth": 0.1,
    }
    return scenes


NA_SCENES = _na_scenes()


@pytest.mark.parametrize("name", list(NA_SCENES))
def test_action_not_applicable(name: str, workdir: Path) -> None:
    scene = NA_SCENES[name]
    image = make_image(np.random.default_rng(SEED + 13), 224, 224)
    assert not ref.guide_with_action(image, scene).applied, "test bug: the reference applies this scene"
    proc = run_action(workdir, image, scene, (0, 0, 0))
    assert_not_applicable(
        proc, workdir / "in.png", workdir / "out.png", workdir / "m.npy", f"{name}: scene = {json.dumps(scene)}"
    )
