#!/usr/bin/env python3
"""Time the "equivalent numpy/PIL pipeline" that the Rust guidance benchmark is compared with.

Pipelines (each is one call per frame, everything computed from scratch on every call):

* ``attention/numpy``: 16x16 attention grid -> z-score (population std) -> sigmoid ->
  bilinear upsample to 224x224 (half-pixel centres, torch ``align_corners=False``,
  separable numpy gather + lerp) -> blend into the 224x224 uint8 frame.
* ``attention/pil``: the same, but the upsampling is PIL's ``Image.resize(BILINEAR)`` of a
  float image (mode ``'F'``); for upsampling it equals the half-pixel formula.
* ``action``: project the EEF base and tip with a pinhole camera, per-pixel cone mask
  (cosine of the angle to the projected tool direction, soft edge), blend; at 224x224 and
  640x480.
* ``frame.copy()``: a plain numpy copy of the uint8 frame, the floor any pipeline pays.

Per-pixel work is float32, as a performance-minded numpy user would write it. Before timing,
each pipeline's output is checked against the golden reference
(``tests/golden/ata_reference.py``: mask within 1e-4, image within +-1); ``--no-check`` skips it.

Usage::

    .venv/bin/python scripts/bench_numpy_pipeline.py [--repeats 300] [--json]

Times are the median (and min / p90) over ``--repeats`` timeit repeats, each repeat timing
``number`` back-to-back calls (``number`` chosen so that a repeat lasts about 2 ms).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import timeit
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image

BG = np.array([128.0, 128.0, 128.0], dtype=np.float32)
ALPHA_DEG = 150.0

# ---------------------------------------------------------------------------------------
# Attention guidance
# ---------------------------------------------------------------------------------------


def _taps(n_in: int, n_out: int) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float32]]:
    """Bilinear taps, half-pixel centres: src = max((dst + 0.5) * in/out - 0.5, 0)."""
    src = np.maximum((np.arange(n_out, dtype=np.float32) + 0.5) * np.float32(n_in / n_out) - 0.5, 0.0)
    i0 = np.minimum(src.astype(np.intp), n_in - 1)  # src >= 0, so truncation == floor
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, (src - i0).astype(np.float32)


def zscore_sigmoid(grid: NDArray[np.floating]) -> NDArray[np.float32]:
    """sigmoid((g - mean) / std) with the population std; mean over heads first if 3-D."""
    g = grid.mean(axis=0) if grid.ndim == 3 else grid
    g = g.astype(np.float64)
    z = (g - g.mean()) / g.std()
    return (1.0 / (1.0 + np.exp(-z))).astype(np.float32)


def upsample_numpy(s: NDArray[np.float32], height: int, width: int) -> NDArray[np.float32]:
    """Separable bilinear resize (torch align_corners=False) with numpy gathers + lerps.

    Interpolates along x on the small grid first (gh x W), then along y (H x W), which
    is the cheaper order; no BLAS, so no hidden threads.
    """
    y0, y1, wy = _taps(s.shape[0], height)
    x0, x1, wx = _taps(s.shape[1], width)
    cols = s[:, x0] * (1.0 - wx) + s[:, x1] * wx  # (gh, W)
    return cols[y0] * (1.0 - wy)[:, None] + cols[y1] * wy[:, None]  # (H, W)


def upsample_pil(s: NDArray[np.float32], height: int, width: int) -> NDArray[np.float32]:
    """PIL bilinear resize of a float ('F') image."""
    return np.asarray(Image.fromarray(s).resize((width, height), Image.Resampling.BILINEAR))


def blend(frame: NDArray[np.uint8], mask: NDArray[np.float32], bg: NDArray[np.float32] = BG) -> NDArray[np.uint8]:
    """o' = o*M + (1-M)*bg = (o - bg)*M + bg, rounded (halves up) and clamped to uint8.

    One channel at a time: broadcasting an (H, W, 1) mask over an (H, W, 3) frame makes
    numpy run inner loops of length 3, which measured ~3x slower here.
    """
    out = np.empty_like(frame)
    for c in range(frame.shape[2]):
        o = frame[:, :, c].astype(np.float32)
        o -= bg[c]
        o *= mask
        o += bg[c] + np.float32(0.5)
        np.floor(o, out=o)
        np.clip(o, 0, 255, out=o)
        out[:, :, c] = o
    return out


def attention_pipeline_numpy(
    frame: NDArray[np.uint8], grid: NDArray[np.floating]
) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """Attention guidance with the numpy upsampler; returns (guided frame, mask)."""
    m = upsample_numpy(zscore_sigmoid(grid), frame.shape[0], frame.shape[1])
    return blend(frame, m), m


def attention_pipeline_pil(frame: NDArray[np.uint8], grid: NDArray[np.floating]) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """Attention guidance with the PIL upsampler; returns (guided frame, mask)."""
    m = upsample_pil(zscore_sigmoid(grid), frame.shape[0], frame.shape[1])
    return blend(frame, m), m


# ---------------------------------------------------------------------------------------
# Action guidance
# ---------------------------------------------------------------------------------------


def quat_xyzw_to_matrix(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrix of a (normalised) quaternion (x, y, z, w)."""
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def action_pipeline(frame: NDArray[np.uint8], scene: dict[str, Any]) -> tuple[NDArray[np.uint8], NDArray[np.float32]] | None:
    """Action guidance (projection + per-pixel cone + blend); None when not applicable."""
    h, w = frame.shape[:2]
    cam = scene["camera"]
    c2w = np.asarray(cam["camera_to_world"], dtype=np.float64).reshape(4, 4)
    r_wc, t_wc = c2w[:3, :3], c2w[:3, 3]
    eef = scene["eef"]
    x = np.asarray(eef["position"], dtype=np.float64)
    axis = np.asarray(scene.get("tool_axis", (0.0, 0.0, 1.0)), dtype=np.float64)
    d = quat_xyzw_to_matrix(np.asarray(eef["quaternion_xyzw"], dtype=np.float64)) @ (axis / np.linalg.norm(axis))
    pts = np.stack([x, x + scene["z_depth"] * d]) - t_wc  # (2, 3) world offsets
    cp = pts @ r_wc  # rows are R^T (p - t)
    if np.any(cp[:, 2] <= 0):
        return None
    u = cam["fx"] * cp[:, 0] / cp[:, 2] + cam["cx"]
    v = cam["fy"] * cp[:, 1] / cp[:, 2] + cam["cy"]
    transform = cam.get("image_transform", "none")
    if transform in ("flip_h", "rot180"):
        u = (w - 1) - u
    if transform in ("flip_v", "rot180"):
        v = (h - 1) - v
    du, dv = u[1] - u[0], v[1] - v[0]
    dlen = math.hypot(du, dv)
    if dlen < 1e-6:
        return None
    cos_half = math.cos(math.radians(scene.get("alpha_deg", ALPHA_DEG)) / 2)
    # Per pixel (float32): psi = (off . d) / (|off| |d|), M = clip((psi - c) / (1 - c), 0, 1).
    ou = np.arange(w, dtype=np.float32) - np.float32(u[0])  # (W,)
    ov = (np.arange(h, dtype=np.float32) - np.float32(v[0]))[:, None]  # (H, 1)
    dot = ov * np.float32(dv / dlen) + ou * np.float32(du / dlen)  # (H, W)
    norm = np.sqrt(ov * ov + ou * ou)
    at_base = norm < 1e-6
    norm[at_base] = 1.0
    dot /= norm
    dot -= np.float32(cos_half)
    dot *= np.float32(1.0 / (1.0 - cos_half))
    m = np.clip(dot, 0.0, 1.0, out=dot)
    m[at_base] = 1.0
    return blend(frame, m), m


def look_at(eye: NDArray[np.float64], target: NDArray[np.float64]) -> NDArray[np.float64]:
    """camera_to_world of an OpenCV camera (x right, y down, z forward) looking at target."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, np.cross(z, x), z, eye
    return m


def make_scene(height: int, width: int) -> dict[str, Any]:
    """A LIBERO-like agentview scene: 45 degree fovy, rot180 model frame, EEF above the table."""
    f = 0.5 * height / math.tan(math.radians(45.0) / 2)
    return {
        "camera": {
            "fx": f,
            "fy": f,
            "cx": width / 2,
            "cy": height / 2,
            "camera_to_world": look_at(np.array([1.0, 0.0, 1.6]), np.array([0.0, 0.0, 0.9])).tolist(),
            "image_transform": "rot180",
        },
        "eef": {"position": [0.05, -0.1, 1.0], "quaternion_xyzw": [0.9, 0.3, 0.1, 0.2]},
        "z_depth": 0.2,
        "alpha_deg": ALPHA_DEG,
    }


# ---------------------------------------------------------------------------------------
# Check against the golden reference, timing, report
# ---------------------------------------------------------------------------------------


def check_against_reference(frame224: NDArray[np.uint8], grid: NDArray[np.float32], frames: dict[str, NDArray[np.uint8]]) -> None:
    """Assert that the benchmarked pipelines compute what the golden reference computes."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "golden"))
    import ata_reference as ref  # the check is optional: import only when it runs

    expected = ref.guide_with_attention(frame224, grid)
    for name, fn in (("numpy", attention_pipeline_numpy), ("pil", attention_pipeline_pil)):
        img, m = fn(frame224, grid)
        assert np.abs(m - expected.mask).max() <= 1e-4, f"attention/{name}: mask differs from the reference"
        assert np.abs(img.astype(int) - expected.image.astype(int)).max() <= 1, f"attention/{name}: image differs"
    for label, frame in frames.items():
        scene = make_scene(*frame.shape[:2])
        exp = ref.guide_with_action(frame, scene)
        got = action_pipeline(frame, scene)
        assert exp.applied and got is not None, "benchmark scene must be applicable"
        img, m = got
        assert np.abs(m - exp.mask).max() <= 1e-4, f"action {label}: mask differs from the reference"
        assert np.abs(img.astype(int) - exp.image.astype(int)).max() <= 1, f"action {label}: image differs"


def time_call(fn: Callable[[], object], repeats: int, target_s: float = 2e-3) -> dict[str, float]:
    """Median/min/p90 microseconds per call over ``repeats`` timeit repeats."""
    timer = timeit.Timer(fn)
    per_call = timer.timeit(number=3) / 3
    number = max(1, int(target_s / max(per_call, 1e-9)))
    samples = sorted(t / number * 1e6 for t in timer.repeat(repeat=repeats, number=number))
    return {
        "median_us": statistics.median(samples),
        "min_us": samples[0],
        "p90_us": samples[min(len(samples) - 1, int(0.9 * len(samples)))],
        "calls_per_repeat": number,
        "repeats": repeats,
    }


def main(argv: list[str] | None = None) -> int:
    """Parse arguments, check, time, print."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=300, help="timeit repeats per row (default 300)")
    parser.add_argument("--json", action="store_true", help="print the results as JSON instead of a table")
    parser.add_argument("--no-check", action="store_true", help="skip the check against tests/golden/ata_reference.py")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(0)
    frame224 = rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
    frame640 = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    logits = rng.normal(0, 2, (16, 16))
    grid = (np.exp(logits) / np.exp(logits).sum()).astype(np.float32)  # one softmax row over 256 patches
    scene224, scene640 = make_scene(224, 224), make_scene(480, 640)

    if not args.no_check:
        check_against_reference(frame224, grid, {"224x224": frame224, "640x480": frame640})

    rows: list[tuple[str, str, Callable[[], object]]] = [
        ("attention (numpy upsample)", "16x16 -> 224x224", lambda: attention_pipeline_numpy(frame224, grid)),
        ("attention (PIL 'F' upsample)", "16x16 -> 224x224", lambda: attention_pipeline_pil(frame224, grid)),
        ("action", "224x224", lambda: action_pipeline(frame224, scene224)),
        ("action", "640x480", lambda: action_pipeline(frame640, scene640)),
        ("frame.copy()", "224x224", frame224.copy),
        ("frame.copy()", "640x480", frame640.copy),
    ]
    results = []
    for name, size, fn in rows:
        results.append({"pipeline": name, "size": size, **time_call(fn, args.repeats)})

    if args.json:
        meta = {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "pillow": Image.__version__,
            "machine": platform.machine(),
            "checked_against_reference": not args.no_check,
        }
        print(json.dumps({"meta": meta, "results": results}, indent=2))
        return 0
    print(
        f"numpy {np.__version__}, Pillow {Image.__version__}, Python {platform.python_version()}; "
        f"median of {args.repeats} repeats" + ("" if args.no_check else "; outputs checked against the golden reference")
    )
    header = f"{'pipeline':<30} {'size':<18} {'median µs':>10} {'min µs':>10} {'p90 µs':>10}"
    print(header)
    print("-" * len(header))
    for r in results:
        print(f"{r['pipeline']:<30} {r['size']:<18} {r['median_us']:>10.1f} {r['min_us']:>10.1f} {r['p90_us']:>10.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
