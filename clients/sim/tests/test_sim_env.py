"""The tabletop env: observations, determinism, exact camera parameters, action handling."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from ata_sim.env import CameraParams, Observation, TabletopEnv
from ata_sim.spec import SUITES_DIR, load_suite, parse_spec, read_spec_data


@pytest.fixture(scope="module")
def env() -> Iterator[TabletopEnv]:
    e = TabletopEnv(load_suite("clean"), image_size=64)
    yield e
    e.close()


def quat_rotate_xyzw(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    u = np.array([x, y, z])
    return 2 * u.dot(v) * u + (w * w - u.dot(u)) * v + 2 * w * np.cross(u, v)


def test_observation_fields(env: TabletopEnv) -> None:
    obs = env.reset(0)
    assert isinstance(obs, Observation)
    assert obs.image.shape == (64, 64, 3) and obs.image.dtype == np.uint8
    assert obs.wrist_image is None
    assert obs.instruction.startswith("pick up the ")
    assert obs.instruction == env.scene.instruction
    assert obs.eef_pos.shape == (3,) and obs.eef_quat_xyzw.shape == (4,)
    assert obs.gripper.shape == (1,) and obs.gripper[0] == pytest.approx(1.0, abs=0.02)
    assert obs.state().shape == (8,) and obs.state().dtype == np.float32
    assert obs.target == env.scene.target.name
    assert set(obs.cameras) == {"front"} and obs.cameras["front"] is obs.camera
    cam = obs.camera
    assert isinstance(cam, CameraParams)
    assert (cam.image_width, cam.image_height) == (64, 64)
    assert cam.cx == pytest.approx(31.5) and cam.cy == pytest.approx(31.5)
    r = cam.cam_to_world[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(r) == pytest.approx(1.0)
    # the tool axis (gripper +z) points straight down at the table
    np.testing.assert_allclose(quat_rotate_xyzw(obs.eef_quat_xyzw, np.array([0.0, 0, 1])), [0, 0, -1], atol=1e-6)
    # the camera looks forward and down at the table: its z axis has a negative world z
    assert cam.cam_to_world[2, 2] < -0.5
    assert env.max_steps == 80 and env.max_delta == pytest.approx(0.01)


def run_fixed(env: TabletopEnv, seed: int, n: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    obs = env.reset(seed)
    imgs, states = [obs.image], [obs.state()]
    for k in range(n):
        a = np.array([0.01 * np.sin(k), 0.01 * np.cos(k), -0.01, -1 if k < 6 else 1], np.float32)
        obs, _, _ = env.step(a)
        imgs.append(obs.image)
        states.append(obs.state())
    return imgs, states


def test_deterministic_by_seed(env: TabletopEnv) -> None:
    a_imgs, a_states = run_fixed(env, 11, 10)
    other = TabletopEnv(load_suite("clean"), image_size=64)
    run_fixed(other, 12, 3)  # a different episode first must not matter
    b_imgs, b_states = run_fixed(other, 11, 10)
    other.close()
    for x, y in zip(a_imgs, b_imgs, strict=True):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(a_states, b_states, strict=True):
        np.testing.assert_array_equal(x, y)
    c_imgs, _ = run_fixed(env, 12, 0)
    assert not np.array_equal(a_imgs[0], c_imgs[0])


def test_projection_is_exact() -> None:
    """Project each object centre with the observation's camera and find it in the image."""
    d = read_spec_data(SUITES_DIR / "clean.toml")
    d["target"].update(shapes=["sphere"], colors=["magenta"], size=[0.02, 0.02])
    e = TabletopEnv(parse_spec(d, "spheres"), image_size=256)
    for seed in range(4):
        obs = e.reset(seed)
        seg = e.render(segmentation=True)
        name = e.scene.target.name
        gid = int(e.model.body(name).geomadr[0])
        rows, cols = np.nonzero(seg == gid)
        assert len(rows) > 50
        u, v = obs.camera.project(e.object_pos(name))
        # a small sphere's silhouette is centred on its projected centre (sub-pixel)
        assert abs(cols.mean() - u) < 0.35 and abs(rows.mean() - v) < 0.35, (cols.mean(), rows.mean(), u, v)
        # and the RGB frame shows the target's colour there
        px = obs.image[round(v), round(u)].astype(int)
        assert px[0] > 120 and px[2] > 100 and px[1] < 90, px
    e.close()


def test_projection_64_pixel_colour(env: TabletopEnv) -> None:
    for seed in range(5):
        obs = env.reset(seed)
        seg = env.render(segmentation=True)
        for o in env.scene.objects:
            u, v = obs.camera.project(env.object_pos(o.name) + np.array([0, 0, 0.3 * o.geometry.rest_height]))
            r, c = round(v), round(u)
            gids = set(
                range(
                    env.model.body(o.name).geomadr[0],
                    env.model.body(o.name).geomadr[0] + env.model.body(o.name).geomnum[0],
                )
            )
            hit = int(seg[r, c])
            if hit in gids:
                px = obs.image[r, c].astype(float) / 255
                # the brightest channel at the projected pixel is the object's brightest colour channel
                assert int(np.argmax(px)) == int(np.argmax(o.rgb)), (o.name, px)
            else:  # only occlusion by another object or the gripper may hide it
                assert hit not in (0, 1), (o.name, hit)


def test_actions_clip_and_validate(env: TabletopEnv) -> None:
    obs = env.reset(3)
    z0 = obs.eef_pos[2]
    for _ in range(5):
        obs, done, info = env.step(np.array([0, 0, 1.0, -1], np.float32))  # asks for +1 m, gets max_delta
    assert obs.eef_pos[2] - z0 == pytest.approx(5 * env.max_delta, abs=0.01)
    assert info["step"] == 5 and info["success"] is False and info["lifted"] is None and not done
    with pytest.raises(ValueError, match="action: expected 4 numbers"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="action: every entry must be finite"):
        env.step(np.array([0, np.nan, 0, 0]))


def test_gripper_closes_and_limit_ends_episode(env: TabletopEnv) -> None:
    obs = env.reset(4)
    done = False
    steps = 0
    while not done:
        obs, done, info = env.step(np.array([0, 0, 0.01, 1.0], np.float32))
        steps += 1
    assert steps == env.max_steps and info["step"] == env.max_steps and not info["success"]
    assert obs.gripper[0] < 0.05
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(np.zeros(4))
    with pytest.raises(RuntimeError, match="before reset"):
        TabletopEnv(load_suite("clean")).step(np.zeros(4))


def test_wrist_camera_and_sizes() -> None:
    e = TabletopEnv(load_suite("unseen"), image_size=96, wrist_camera=True)
    obs = e.reset(0)
    assert obs.image.shape == (96, 96, 3) and obs.wrist_image is not None
    assert obs.wrist_image.shape == (96, 96, 3)
    assert set(obs.cameras) == {"front", "wrist"}
    w = obs.cameras["wrist"].cam_to_world
    np.testing.assert_allclose(w[:3, 2], [0, 0, -1], atol=1e-6)  # the wrist camera looks along the tool axis
    e.close()
    with pytest.raises(ValueError, match="image_size"):
        TabletopEnv(load_suite("clean"), image_size=8)


def test_renders_when_mujoco_was_imported_first() -> None:
    """mujoco picks its GL backend at import; ata_sim must still render offscreen (EGL)."""
    code = (
        "import mujoco\n"
        "from ata_sim.env import TabletopEnv\n"
        "from ata_sim.spec import load_suite\n"
        "print(TabletopEnv(load_suite('clean')).reset(0).image.shape)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(64, 64, 3)"
