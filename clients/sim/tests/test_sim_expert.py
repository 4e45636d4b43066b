"""The scripted expert and the demo collector."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ata_sim.collect import main as collect_main
from ata_sim.env import TabletopEnv
from ata_sim.expert import ScriptedExpert, evaluate
from ata_sim.expert import main as expert_main
from ata_sim.spec import load_suite


@pytest.mark.parametrize(
    ("suite", "seeds"), [("clean", range(0, 6)), ("clutter", range(0, 3)), ("unseen", range(0, 3))]
)
def test_expert_succeeds(suite: str, seeds: range) -> None:
    env = TabletopEnv(load_suite(suite))
    r = evaluate(env, ScriptedExpert(env), seeds)
    env.close()
    assert r["successes"] == len(seeds), r
    assert r["wrong_lifts"] == 0
    assert r["mean_steps"] < env.max_steps / 2


def test_noisy_expert_still_succeeds_and_differs() -> None:
    env = TabletopEnv(load_suite("clean"))
    noisy = ScriptedExpert(env, noise=0.5, seed=1)
    assert evaluate(env, noisy, range(20, 24))["successes"] == 4
    obs = env.reset(20)
    plain, jittered = ScriptedExpert(env).act(obs), ScriptedExpert(env, noise=0.5, seed=1).act(obs)
    assert not np.array_equal(plain, jittered)
    assert np.all(np.abs(jittered[:3]) <= env.max_delta + 1e-7)
    with pytest.raises(ValueError, match="noise"):
        ScriptedExpert(env, noise=2.0)
    env.close()


def test_expert_cli(capsys: pytest.CaptureFixture[str]) -> None:
    assert expert_main(["--suite", "clean", "--episodes", "2", "--seed-start", "40"]) == 0
    assert "2/2 = 100.0 % success" in capsys.readouterr().out


def test_collector_two_episodes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demos"
    rc = collect_main(
        ["--suite", "clean", "--episodes", "2", "--seed-start", "5", "--out", str(out), "--image-size", "48"]
    )
    assert rc == 0
    printed = capsys.readouterr()
    assert "2/2 expert successes" in printed.out
    assert "2/2 episodes" in printed.err  # the progress line
    files = sorted(out.glob("episode_*.npz"))
    assert [f.name for f in files] == ["episode_000005.npz", "episode_000006.npz"]
    man = json.loads((out / "manifest.json").read_text())
    assert man["successes"] == 2 and man["saved"] == 2 and man["image_size"] == 48
    assert [e["seed"] for e in man["episodes"]] == [5, 6]
    with np.load(files[0], allow_pickle=False) as z:
        t = z["actions"].shape[0]
        assert z["images"].shape == (t, 48, 48, 3) and z["images"].dtype == np.uint8
        assert z["states"].shape == (t, 8) and z["states"].dtype == np.float32
        assert z["actions"].shape == (t, 4) and z["actions"].dtype == np.float32
        assert str(z["instruction"]).startswith("pick up the ")
        assert bool(z["success"]) is True and int(z["seed"]) == 5
        assert z["camera_K"].shape == (3, 3) and z["cam_to_world"].shape == (4, 4)
        assert np.all(np.abs(z["actions"][:, :3]) <= 0.01 + 1e-6)
        assert set(np.unique(z["actions"][:, 3])) <= {-1.0, 1.0}
        # the recording replays: same seed, same actions -> same frames
        env = TabletopEnv(load_suite("clean"), image_size=48)
        obs = env.reset(5)
        np.testing.assert_array_equal(obs.image, z["images"][0])
        for k in range(3):
            obs, _, _ = env.step(z["actions"][k])
        np.testing.assert_array_equal(obs.image, z["images"][3])
        np.testing.assert_allclose(obs.state(), z["states"][3])
        env.close()


def test_collector_rejects_bad_args(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert collect_main(["--suite", "nope", "--episodes", "1", "--out", str(tmp_path)]) == 2
    assert "unknown suite 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        collect_main(["--suite", "clean", "--episodes", "0", "--out", str(tmp_path)])
