"""The camera check on real LIBERO renders (EGL on the CPU): projected vs segmented, in px."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ata_libero.camera_check import PointError, check_task, cone_vs_ata, eef_scene, point_geoms, reference_agrees
from ata_libero.env import camera_model, load_task, make_env


@pytest.fixture(scope="module")
def checked() -> Iterator[tuple[list[PointError], Any]]:
    task = load_task("libero_spatial", 0)
    env = make_env(task, 128)
    rows = check_task(task, 0, 128, env=env)
    yield rows, env
    env.close()


def _median(rows: list[PointError], camera: str, frame: str, transform: str) -> float:
    e = [r.error_px for r in rows if (r.camera, r.frame, r.transform) == (camera, frame, transform)]
    assert e, (camera, frame, transform)
    return float(np.median(e))


@pytest.mark.parametrize("camera", ["agentview", "robot0_eye_in_hand"])
def test_model_frame_is_flip_h(checked: tuple[list[PointError], Any], camera: str) -> None:
    rows, _ = checked
    right = _median(rows, camera, "model", "flip_h")
    assert right < 6.0, right  # body origin vs visible centroid: a few px (wrong transforms: 40+)
    for wrong in ("none", "flip_v", "rot180"):
        assert _median(rows, camera, "model", wrong) > 5 * right + 15, wrong
    # the other frames a controller could send pair with their own transforms
    assert _median(rows, camera, "upright", "none") == pytest.approx(right)
    assert _median(rows, camera, "raw", "flip_v") == pytest.approx(right)


def test_camera_model_is_the_reference(checked: tuple[list[PointError], Any]) -> None:
    _, env = checked
    pts = [p for p, _ in point_geoms(env).values()]
    assert reference_agrees(env, 128, pts) < 1e-9


def test_ata_mask_action_matches_on_the_real_camera(checked: tuple[list[PointError], Any], ata_bin: Path) -> None:
    _, env = checked
    obs = env.env._get_observations()
    img = np.ascontiguousarray(obs["agentview_image"][::-1, ::-1])
    for tr in ("flip_h", "rot180"):
        cam = camera_model(env, "agentview", 128, 128, tr)
        assert cone_vs_ata(ata_bin, img, eef_scene(cam, obs)) < 1e-5, tr
