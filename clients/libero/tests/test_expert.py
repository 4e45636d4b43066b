"""The scripted expert (privileged state) and the npz demo collector on real LIBERO episodes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ata_libero.collect import main as collect
from ata_libero.env import load_task, make_env
from ata_libero.expert import run_expert_episode


# LIBERO-Spatial's expert episode runs (rendered) in the collector test below
@pytest.mark.parametrize(("suite", "task_id"), [("libero_object", 1)])
def test_expert_succeeds_from_an_official_init_state(suite: str, task_id: int) -> None:
    task = load_task(suite, task_id)
    env = make_env(task, render=False)
    try:
        r = run_expert_episode(env, task, 0)
    finally:
        env.close()
    assert r["success"] and r["steps"] < task.max_steps, r


def test_collector_writes_npz_without_pickle(tmp_path: Path) -> None:
    assert collect(["--suite", "libero_spatial", "--tasks", "0", "--inits", "0", "--resolution", "64",
                    "--fast-render", "--out", str(tmp_path)]) == 0
    index = json.loads((tmp_path / "index.json").read_text())
    assert index["episodes"][0]["success"] and index["episodes"][0]["steps"] < 220  # the expert on Spatial
    with np.load(tmp_path / "libero_spatial_t0_i0.npz", allow_pickle=False) as d:
        t = d["action"].shape[0]
        assert d["agentview"].shape == (t, 64, 64, 3) and d["wrist"].dtype == np.uint8
        assert d["state"].shape == (t, 8) and d["action"].shape == (t, 7)
        assert str(d["image_transform"]) == "flip_h" and "black bowl" in str(d["instruction"])
        np.testing.assert_allclose(d["agentview_intrinsics"][2:], [31.5, 31.5])
