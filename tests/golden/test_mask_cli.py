"""Golden tests: ``ata mask attention|action`` against the numpy reference in ata_reference.py.

Cases are generated deterministically (fixed seed) at import time, written to a temporary
directory, run through the CLI binary and compared with the reference:

* masks (``--mask-out M.npy``): float32 (H, W), max abs difference <= 1e-4;
* guided images (``--out OUT.png``): every channel within +-1 of the reference;
* "not applicable" inputs: exit 3, a one-line reason on stderr, OUT.png pixel-equal to
  IN.png, M.npy all ones;
* malformed inputs: exit 2, stderr names the bad field, no panic or backtrace text.

The binary is taken from ``$ATA_BIN`` (default ``<repo>/target/debug/ata``); the module is
skipped when it does not exist. Run with::

    .venv/bin/python -m pytest tests/golden -q
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ata_reference as ref
import numpy as np
import pytest
from numpy.typing import NDArray
from PIL import Image

REPO = Path(__file__).resolve().parents[2]
ATA_BIN = Path(os.environ.get("ATA_BIN", str(REPO / "target" / "debug" / "ata")))

if not (ATA_BIN.is_file() and os.access(ATA_BIN, os.X_OK)):
    pytest.skip(
        f"ata binary not found at {ATA_BIN}: build it with `cargo build -p ata` or point ATA_BIN at it",
        allow_module_level=True,
    )

MASK_TOL = 1e-4
"""Max abs difference allowed between the CLI's M.npy and the reference mask."""

PIXEL_TOL = 1
"""Max per-channel difference allowed between the CLI's OUT.png and the reference image."""

SEED = 20250613
CLI_TIMEOUT_S = 60

# ---------------------------------------------------------------------------------------
# Plumbing
# ---------------------------------------------------------------------------------------


@pytest.fixture()
def workdir() -> Iterator[Path]:
    """A fresh temporary directory whose path contains no field names.

    pytest's ``tmp_path`` embeds the test id (e.g. ``..._fx_zero0``), which would make
    "stderr names the field" checks pass vacuously whenever the CLI echoes a path.
    """
    path = Path(tempfile.mkdtemp(prefix="ata-golden-"))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def run_cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    """Run ``ata <args>``; never raises on a non-zero exit."""
    env = dict(os.environ)
    env.pop("RUST_BACKTRACE", None)
    env.pop("RUST_LIB_BACKTRACE", None)
    return subprocess.run(
        [str(ATA_BIN), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=CLI_TIMEOUT_S,
        env=env,
        check=False,
    )


def write_png(path: Path, image: NDArray[np.uint8]) -> None:
    """Write an RGB uint8 image as PNG."""
    Image.fromarray(image).save(path, format="PNG", compress_level=1)


def read_png(path: Path) -> NDArray[np.uint8]:
    """Read an image written by the CLI; it must be 8-bit RGB."""
    with Image.open(path) as im:
        assert im.mode == "RGB", f"{path.name}: expected an RGB image, got mode {im.mode}"
        return np.asarray(im).copy()


def read_mask(path: Path, shape: tuple[int, int]) -> NDArray[np.float32]:
    """Read M.npy and check its dtype and shape."""
    m = np.load(path)
    assert m.dtype == np.float32, f"M.npy dtype is {m.dtype}, expected float32"
    assert m.shape == shape, f"M.npy shape is {m.shape}, expected {shape}"
    return m


def make_image(rng: np.random.Generator, height: int, width: int) -> NDArray[np.uint8]:
    """A synthetic frame: colour gradients, a few flat rectangles and mild noise."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    img = np.empty((height, width, 3), dtype=np.float64)
    for ch in range(3):
        a, b, c = rng.uniform(-1, 1, 3)
        img[..., ch] = 128 + 100 * np.sin(a * xx / max(width, 1) * 6 + b * yy / max(height, 1) * 6 + c * 3)
    for _ in range(4):
        r0, r1 = sorted(rng.integers(0, height + 1, 2))
        c0, c1 = sorted(rng.integers(0, width + 1, 2))
        img[r0:r1, c0:c1] = rng.integers(0, 256, 3)
    img += rng.normal(0, 6, img.shape)
    img[rng.random((height, width)) < 0.01] = 255  # a few saturated pixels
    img[rng.random((height, width)) < 0.01] = 0
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def random_bg(rng: np.random.Generator) -> tuple[int, int, int]:
    """A random --bg colour."""
    r, g, b = (int(c) for c in rng.integers(0, 256, 3))
    return (r, g, b)


def describe_diff(got: NDArray[Any], want: NDArray[Any]) -> str:
    """Where and how much two arrays differ (for assertion messages)."""
    diff = np.abs(got.astype(np.float64) - want.astype(np.float64))
    idx = np.unravel_index(int(np.argmax(diff)), diff.shape)
    n_bad = int(np.count_nonzero(diff > (MASK_TOL if got.dtype.kind == "f" else PIXEL_TOL)))
    return f"max |diff| = {diff.max():.6g} at {tuple(int(i) for i in idx)}: cli {got[idx]!r} vs reference {want[idx]!r}; {n_bad} entries out of tolerance"


def assert_applied(
    proc: subprocess.CompletedProcess[str],
    out_png: Path,
    mask_npy: Path,
    expected: ref.GuidanceResult,
    context: str,
) -> None:
    """Exit 0 and outputs matching the reference within tolerance."""
    assert expected.applied, f"test bug: reference did not apply ({expected.reason})"
    assert proc.returncode == 0, f"{context}\nexit {proc.returncode}, stderr:\n{proc.stderr}"
    h, w = expected.mask.shape
    m = read_mask(mask_npy, (h, w))
    mask_err = float(np.max(np.abs(m.astype(np.float64) - expected.mask.astype(np.float64))))
    assert mask_err <= MASK_TOL, f"{context}\nmask mismatch: {describe_diff(m, expected.mask)}"
    out = read_png(out_png)
    assert out.shape == expected.image.shape, f"{context}\nOUT.png shape {out.shape}, expected {expected.image.shape}"
    px_err = int(np.max(np.abs(out.astype(np.int16) - expected.image.astype(np.int16))))
    assert px_err <= PIXEL_TOL, f"{context}\nimage mismatch: {describe_diff(out, expected.image)}"


def assert_not_applicable(
    proc: subprocess.CompletedProcess[str], in_png: Path, out_png: Path, mask_npy: Path, context: str
) -> None:
    """Exit 3, one-line reason, OUT.png == IN.png (pixels), M.npy all ones."""
    assert proc.returncode == 3, f"{context}\nexpected exit 3 (not applicable), got {proc.returncode}; stderr:\n{proc.stderr}"
    reason = proc.stderr.strip()
    assert reason, f"{context}\nexit 3 without a reason on stderr"
    assert len(reason.splitlines()) == 1, f"{context}\nreason should be one line, got:\n{proc.stderr}"
    assert "panicked" not in reason.lower()
    original = read_png(in_png)
    out = read_png(out_png)
    assert out.shape == original.shape and np.array_equal(out, original), f"{context}\nOUT.png differs from IN.png"
    m = read_mask(mask_npy, original.shape[:2])
    assert np.all(m == 1.0), f"{context}\nM.npy is not all ones (min {m.min()})"


def assert_bad_input(proc: subprocess.CompletedProcess[str], names: tuple[str, ...], workdir: Path, context: str) -> None:
    """Exit 2 with a message naming one of ``names`` and no panic/backtrace text."""
    assert proc.returncode == 2, f"{context}\nexpected exit 2 (malformed input), got {proc.returncode}; stderr:\n{proc.stderr}"
    stderr = proc.stderr
    assert stderr.strip(), f"{context}\nexit 2 without a message on stderr"
    lowered = stderr.lower()
    for banned in ("panicked", "backtrace", "rust_backtrace"):
        assert banned not in lowered, f"{context}\nstderr contains {banned!r}:\n{stderr}"
    # The temporary directory's random name must not be what satisfies the check.
    without_dir = lowered.replace(str(workdir).lower(), "<dir>")
    assert any(n.lower() in without_dir for n in names), f"{context}\nstderr should name one of {names}, got:\n{stderr}"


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
    proc = run_cli(*_attention_args(workdir, "--mask-out", str(workdir / "m.npy")))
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


def look_at(eye: NDArray[np.float64], target: NDArray[np.float64], roll: float = 0.0) -> NDArray[np.float64]:
    """camera_to_world (4x4) of an OpenCV camera at ``eye`` looking at ``target``.

    z forward (towards the target), x right, y down (world up is +z), optionally rolled
    about the viewing axis by ``roll`` radians.
    """
    z = target - eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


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


def _run_action(
    workdir: Path, image: NDArray[np.uint8], scene: dict[str, Any], bg: tuple[int, int, int] | None
) -> subprocess.CompletedProcess[str]:
    write_png(workdir / "in.png", image)
    (workdir / "scene.json").write_text(json.dumps(scene))
    args: list[str | Path] = [
        "mask", "action", "--image", workdir / "in.png", "--scene", workdir / "scene.json",
        "--out", workdir / "out.png", "--mask-out", workdir / "m.npy",
    ]  # fmt: skip
    if bg is not None:
        args += ["--bg", ",".join(map(str, bg))]
    return run_cli(*args)


@pytest.mark.parametrize("case", ACTION_CASES, ids=lambda c: c.id)
def test_action_matches_reference(case: ActionCase, workdir: Path) -> None:
    image = make_image(np.random.default_rng(case.image_seed), case.height, case.width)
    proc = _run_action(workdir, image, case.scene, case.bg)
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
    proc = _run_action(workdir, image, scene, (0, 0, 0))
    assert_not_applicable(
        proc, workdir / "in.png", workdir / "out.png", workdir / "m.npy", f"{name}: scene = {json.dumps(scene)}"
    )


# ---------------------------------------------------------------------------------------
# Malformed input (exit 2)
# ---------------------------------------------------------------------------------------

GOOD_SCENE: dict[str, Any] = {
    "camera": {
        "fx": 200.0,
        "fy": 210.0,
        "cx": 20.0,
        "cy": 15.0,
        "camera_to_world": look_at(np.array([1.2, 0.3, 1.4]), np.array([0.0, 0.0, 0.8])).tolist(),
        "image_transform": "none",
    },
    "eef": {"position": [0.05, 0.02, 0.85], "quaternion_xyzw": [0.1, 0.2, 0.3, 0.9]},
    "tool_axis": [0.0, 0.0, 1.0],
    "z_depth": 0.15,
    "alpha_deg": 150.0,
}


def _mutate(
    path: tuple[str, ...], value: Any = None, *, delete: bool = False, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    """A deep copy of GOOD_SCENE with one entry replaced, deleted or added."""
    scene = json.loads(json.dumps(GOOD_SCENE))
    node = scene
    for key in path[:-1]:
        node = node[key]
    if delete:
        del node[path[-1]]
    elif path:
        node[path[-1]] = value
    for key, v in (extra or {}).items():
        scene["eef"][key] = v
    return scene


def _c2w(transform: NDArray[np.float64]) -> list[list[float]]:
    return transform.tolist()


_GOOD_C2W = np.array(GOOD_SCENE["camera"]["camera_to_world"])
_SCALED = _GOOD_C2W.copy()
_SCALED[:3, :3] *= 2.0
_BAD_LAST_ROW = _GOOD_C2W.copy()
_BAD_LAST_ROW[3] = [0.0, 0.0, 1.0, 1.0]
_REFLECTION = _GOOD_C2W.copy()
_REFLECTION[:3, 0] *= -1.0  # orthonormal but det -1

BAD_SCENES: dict[str, tuple[dict[str, Any], tuple[str, ...]]] = {
    "missing-camera": (_mutate(("camera",), delete=True), ("camera",)),
    "missing-fx": (_mutate(("camera", "fx"), delete=True), ("fx",)),
    "missing-cy": (_mutate(("camera", "cy"), delete=True), ("cy",)),
    "missing-camera_to_world": (_mutate(("camera", "camera_to_world"), delete=True), ("camera_to_world",)),
    "missing-eef": (_mutate(("eef",), delete=True), ("eef",)),
    "missing-position": (_mutate(("eef", "position"), delete=True), ("position",)),
    "missing-z_depth": (_mutate(("z_depth",), delete=True), ("z_depth",)),
    "quaternion-and-axis-angle": (
        _mutate((), extra={"axis_angle": [0.1, 0.2, 0.3]}),
        ("quaternion_xyzw", "axis_angle", "orientation"),
    ),
    "no-orientation": (_mutate(("eef", "quaternion_xyzw"), delete=True), ("quaternion", "axis_angle", "rotation", "orientation")),
    "nan-position": (_mutate(("eef", "position"), [0.05, float("nan"), 0.85]), ("position",)),
    "nan-quaternion": (_mutate(("eef", "quaternion_xyzw"), [float("nan"), 0.0, 0.0, 1.0]), ("quaternion_xyzw",)),
    "zero-quaternion": (_mutate(("eef", "quaternion_xyzw"), [0.0, 0.0, 0.0, 0.0]), ("quaternion",)),
    "fx-zero": (_mutate(("camera", "fx"), 0.0), ("fx",)),
    "fx-negative": (_mutate(("camera", "fx"), -200.0), ("fx",)),
    "c2w-scaled-rotation": (_mutate(("camera", "camera_to_world"), _c2w(_SCALED)), ("camera_to_world",)),
    "c2w-bad-last-row": (_mutate(("camera", "camera_to_world"), _c2w(_BAD_LAST_ROW)), ("camera_to_world",)),
    "c2w-reflection": (_mutate(("camera", "camera_to_world"), _c2w(_REFLECTION)), ("camera_to_world",)),
    "c2w-15-numbers": (_mutate(("camera", "camera_to_world"), _GOOD_C2W.reshape(-1)[:15].tolist()), ("camera_to_world",)),
    "image_transform-rot90": (_mutate(("camera", "image_transform"), "rot90"), ("image_transform",)),
    # Beyond the brief's list, but malformed by any reading of the spec:
    "rotation-not-orthonormal": (
        _mutate(("eef", "quaternion_xyzw"), delete=True, extra={"rotation": [[2.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]}),
        ("rotation",),
    ),
    "tool_axis-zero": (_mutate(("tool_axis",), [0.0, 0.0, 0.0]), ("tool_axis",)),
    "z_depth-negative": (_mutate(("z_depth",), -0.1), ("z_depth",)),
    "alpha_deg-zero": (_mutate(("alpha_deg",), 0.0), ("alpha_deg",)),
    "fy-string": (_mutate(("camera", "fy"), "210"), ("fy",)),
}


def test_good_scene_is_good(workdir: Path) -> None:
    """The scene the bad cases are derived from is itself accepted (so each mutation is what fails)."""
    image = make_image(np.random.default_rng(SEED + 17), 30, 40)
    assert ref.guide_with_action(image, GOOD_SCENE).applied
    proc = _run_action(workdir, image, GOOD_SCENE, None)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("name", list(BAD_SCENES))
def test_action_bad_scene(name: str, workdir: Path) -> None:
    scene, names = BAD_SCENES[name]
    with pytest.raises(ref.InvalidInput):  # the reference agrees that the input is malformed
        ref.parse_scene(scene)
    image = make_image(np.random.default_rng(SEED + 19), 30, 40)
    proc = _run_action(workdir, image, scene, None)
    assert_bad_input(proc, names, workdir, f"bad scene {name}: {json.dumps(scene)}")


def test_action_scene_not_json(workdir: Path) -> None:
    write_png(workdir / "in.png", make_image(np.random.default_rng(1), 10, 10))
    (workdir / "scene.json").write_text('{"camera": {"fx": 1.0,')
    proc = run_cli(
        "mask", "action", "--image", workdir / "in.png", "--scene", workdir / "scene.json", "--out", workdir / "out.png"
    )
    # The CLI reports the JSON path where parsing stopped ("camera.?: EOF while parsing ...").
    assert_bad_input(proc, ("scene", "json", "camera"), workdir, "truncated scene JSON")


def test_action_scene_missing_file(workdir: Path) -> None:
    write_png(workdir / "in.png", make_image(np.random.default_rng(1), 10, 10))
    proc = run_cli(
        "mask", "action", "--image", workdir / "in.png", "--scene", workdir / "nope.json", "--out", workdir / "out.png"
    )
    assert_bad_input(proc, ("scene", "nope.json"), workdir, "nonexistent scene file")


def _attention_args(workdir: Path, *extra: str) -> list[str | Path]:
    return [
        "mask",
        "attention",
        "--image",
        workdir / "in.png",
        "--attention",
        workdir / "att.npy",
        "--out",
        workdir / "out.png",
        *extra,
    ]


def _good_attention_inputs(workdir: Path) -> None:
    write_png(workdir / "in.png", make_image(np.random.default_rng(SEED + 23), 20, 30))
    np.save(workdir / "att.npy", np.random.default_rng(SEED + 29).random((8, 8)).astype(np.float32))


def _nan_grid() -> NDArray[np.float32]:
    a = np.random.default_rng(3).random((16, 16)).astype(np.float32)
    a[3, 4] = np.nan
    return a


def _inf_heads() -> NDArray[np.float64]:
    a = np.random.default_rng(4).random((4, 8, 8))
    a[2, 1, 1] = np.inf
    return a


BAD_ATTENTION: dict[str, tuple[NDArray[Any], tuple[str, ...]]] = {
    "1-D": (np.random.default_rng(5).random(256).astype(np.float32), ("attention", "ndim", "dimension", "shape")),
    "4-D": (np.random.default_rng(6).random((1, 2, 16, 16)).astype(np.float32), ("attention", "ndim", "dimension", "shape")),
    "nan": (_nan_grid(), ("attention",)),
    "inf-in-a-head": (_inf_heads(), ("attention",)),
}


@pytest.mark.parametrize("name", list(BAD_ATTENTION))
def test_attention_bad_array(name: str, workdir: Path) -> None:
    attention, names = BAD_ATTENTION[name]
    with pytest.raises(ref.InvalidInput):
        ref.head_mean(attention)
    _good_attention_inputs(workdir)
    np.save(workdir / "att.npy", attention)
    proc = run_cli(*_attention_args(workdir))
    assert_bad_input(proc, names, workdir, f"attention {name}: {attention.dtype} {attention.shape}")


@pytest.mark.parametrize("bg", ["1,2", "300,0,0", "-1,0,0", "1,2,3,4", "a,b,c", ""])
def test_bad_bg(bg: str, workdir: Path) -> None:
    with pytest.raises(ref.InvalidInput):
        ref.parse_bg(bg)
    _good_attention_inputs(workdir)
    proc = run_cli(*_attention_args(workdir, f"--bg={bg}"))
    assert_bad_input(proc, ("bg",), workdir, f"--bg {bg!r}")


def test_bad_bg_action(workdir: Path) -> None:
    image = make_image(np.random.default_rng(SEED + 31), 30, 40)
    proc = _run_action(workdir, image, GOOD_SCENE, None)
    assert proc.returncode == 0
    proc = run_cli(
        "mask",
        "action",
        "--image",
        workdir / "in.png",
        "--scene",
        workdir / "scene.json",
        "--out",
        workdir / "out.png",
        "--bg",
        "300,0,0",
    )
    assert_bad_input(proc, ("bg",), workdir, "--bg 300,0,0 (action)")


def _write_corrupt_png(path: Path) -> None:
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)


def _write_truncated_png(path: Path) -> None:
    write_png(path, make_image(np.random.default_rng(7), 40, 40))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _write_text_as_png(path: Path) -> None:
    path.write_text("this is not an image\n")


IMAGE_BREAKERS = {"corrupt": _write_corrupt_png, "truncated": _write_truncated_png, "text": _write_text_as_png}


@pytest.mark.parametrize("subcommand", ["attention", "action"])
@pytest.mark.parametrize("breaker", list(IMAGE_BREAKERS))
def test_bad_image(subcommand: str, breaker: str, workdir: Path) -> None:
    _good_attention_inputs(workdir)
    (workdir / "scene.json").write_text(json.dumps(GOOD_SCENE))
    IMAGE_BREAKERS[breaker](workdir / "in.png")
    if subcommand == "attention":
        args = _attention_args(workdir)
    else:
        args = ["mask", "action", "--image", workdir / "in.png", "--scene", workdir / "scene.json", "--out", workdir / "out.png"]
    proc = run_cli(*args)
    assert_bad_input(proc, ("image", "in.png"), workdir, f"{breaker} image file ({subcommand})")


def test_nonexistent_image(workdir: Path) -> None:
    _good_attention_inputs(workdir)
    proc = run_cli(
        "mask", "attention", "--image", workdir / "missing.png", "--attention", workdir / "att.npy", "--out", workdir / "out.png"
    )
    assert_bad_input(proc, ("image", "missing.png"), workdir, "nonexistent image")


def test_nonexistent_attention(workdir: Path) -> None:
    _good_attention_inputs(workdir)
    proc = run_cli(
        "mask", "attention", "--image", workdir / "in.png", "--attention", workdir / "missing.npy", "--out", workdir / "out.png"
    )
    assert_bad_input(proc, ("attention", "missing.npy"), workdir, "nonexistent attention file")


def test_corrupt_attention_file(workdir: Path) -> None:
    _good_attention_inputs(workdir)
    (workdir / "att.npy").write_bytes(b"\x93NUMPY\x01\x00garbage")
    proc = run_cli(*_attention_args(workdir))
    assert_bad_input(proc, ("attention", "att.npy", "npy"), workdir, "corrupt attention file")
