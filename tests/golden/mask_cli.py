"""Shared by the golden tests of ``ata mask`` (``test_mask_cli*.py``): the binary (skipped when it
is not built), tolerances, file I/O, synthetic frames, camera poses and the checks on the CLI's exit
codes and outputs."""


from __future__ import annotations

import json
import math
import os
import subprocess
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


def attention_args(workdir: Path, *extra: str) -> list[str | Path]:
    """``ata mask attention`` arguments on workdir's in.png and att.npy, out.png, plus ``extra``."""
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


def run_action(
    workdir: Path, image: NDArray[np.uint8], scene: dict[str, Any], bg: tuple[int, int, int] | None
) -> subprocess.CompletedProcess[str]:
    """``ata mask action`` on ``image`` and ``scene`` written to ``workdir`` (out.png, m.npy there)."""
    write_png(workdir / "in.png", image)
    (workdir / "scene.json").write_text(json.dumps(scene))
    args: list[str | Path] = [
        "mask", "action", "--image", workdir / "in.png", "--scene", workdir / "scene.json",
        "--out", workdir / "out.png", "--mask-out", workdir / "m.npy",
    ]  # fmt: skip
    if bg is not None:
        args += ["--bg", ",".join(map(str, bg))]
    return run_cli(*args)
