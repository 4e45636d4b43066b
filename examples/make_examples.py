"""Writes the small example inputs of `scripts/demo.sh` (a synthetic tabletop frame, an
attention grid peaked on the target cube, and the scene of the camera and gripper).

Run from the repository root: `.venv/bin/python examples/make_examples.py`. The outputs are
committed; rerunning reproduces them exactly.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

HERE = Path(__file__).resolve().parent
SIZE = 224
GRID = 16


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world 4x4 with OpenCV axes (x right, y down, z forward)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


def project(m: np.ndarray, f: float, c: float, p: np.ndarray) -> tuple[float, float]:
    pc = m[:3, :3].T @ (p - m[:3, 3])
    return f * pc[0] / pc[2] + c, f * pc[1] / pc[2] + c


def main() -> None:
    cam = look_at(np.array([0.9, 0.0, 1.2]), np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    f, c = 0.5 * SIZE / np.tan(np.radians(45.0) / 2), SIZE / 2
    rng = np.random.default_rng(7)
    img = np.full((SIZE, SIZE, 3), (181, 150, 112), np.uint8)  # wooden table
    img = np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
    cubes = {"red": ((0.05, -0.15), (200, 40, 40)), "green": ((-0.1, 0.12), (40, 170, 60)),
             "blue": ((0.15, 0.2), (40, 70, 200))}
    centres = {}
    for name, ((x, y), colour) in cubes.items():
        u, v = project(cam, f, c, np.array([x, y, 0.025]))
        centres[name] = (u, v)
        img[int(v) - 9:int(v) + 9, int(u) - 9:int(u) + 9] = colour
    # The model sees the rendered frame rotated by 180 degrees, as LIBERO policies do.
    model_img = img[::-1, ::-1].copy()
    Image.fromarray(model_img).save(HERE / "frame.png")

    # Attention peaked on the red cube (in model-frame patch coordinates) plus noise.
    u, v = centres["red"]
    mu, mv = (SIZE - 1 - u) / SIZE * GRID, (SIZE - 1 - v) / SIZE * GRID
    rows, cols = np.mgrid[0:GRID, 0:GRID] + 0.5
    att = np.exp(-((cols - mu) ** 2 + (rows - mv) ** 2) / 4.0) + rng.uniform(0, 0.15, (GRID, GRID))
    att = np.stack([att / att.sum()] * 4).astype(np.float32)  # 4 heads
    np.save(HERE / "attention.npy", att)

    # Gripper above the scene, its tool axis pointing down and towards the red cube.
    eef = np.array([0.25, -0.05, 0.3])
    target = np.array([0.05, -0.15, 0.0])
    d = (target - eef) / np.linalg.norm(target - eef)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    angle = np.arccos(np.clip(z @ d, -1, 1))
    scene = {
        "camera": {"fx": f, "fy": f, "cx": c, "cy": c,
                   "camera_to_world": cam.round(9).tolist(), "image_transform": "rot180"},
        "eef": {"position": eef.tolist(),
                "axis_angle": (axis / np.linalg.norm(axis) * angle).round(9).tolist()},
        "tool_axis": [0.0, 0.0, 1.0],
        "z_depth": 0.15,
        "alpha_deg": 150.0,
    }
    (HERE / "scene.json").write_text(json.dumps(scene, indent=2) + "\n")


if __name__ == "__main__":
    main()
