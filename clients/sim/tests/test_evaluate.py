"""The evaluation harness: statistics, and the quick evaluation end to end through a real `ata serve`."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest

from ata_sim.report import CSV_COLUMNS, paired_diff, wilson

REPO = Path(__file__).resolve().parents[3]


def test_wilson_interval_known_values() -> None:
    lo, hi = wilson(7, 10)
    assert abs(lo - 0.3968) < 1e-3 and abs(hi - 0.8922) < 1e-3
    assert wilson(0, 0) == (0.0, 1.0)
    lo, hi = wilson(0, 20)
    assert lo == 0.0 and abs(hi - 0.1611) < 1e-3


def test_paired_difference_newcombe() -> None:
    # No correlation (a d = b c): Newcombe's method 10 reduces to diff -/+ sqrt of the squared Wilson arms.
    arm = [True] * 5 + [True] * 5 + [False] * 5 + [False] * 5
    base = [True] * 5 + [False] * 5 + [True] * 5 + [False] * 5
    d, lo, hi = paired_diff(arm, base)
    wl, wu = wilson(10, 20)
    assert d == 0.0
    assert abs(lo + ((0.5 - wl) ** 2 + (wu - 0.5) ** 2) ** 0.5) < 1e-12 and abs(hi + lo) < 1e-12
    # Positive correlation narrows the interval against the uncorrelated formula.
    arm = [True] * 12 + [True] * 9 + [False] * 2 + [False] * 21
    base = [True] * 12 + [False] * 9 + [True] * 2 + [False] * 21
    d, lo, hi = paired_diff(arm, base)
    assert abs(d - 7 / 44) < 1e-12 and 0.0 < lo < d < hi < 0.35
    l1, u1 = wilson(21, 44)
    l2, u2 = wilson(14, 44)
    p1, p2 = 21 / 44, 14 / 44
    assert d - lo < ((p1 - l1) ** 2 + (u2 - p2) ** 2) ** 0.5
    assert hi - d < ((u1 - p1) ** 2 + (p2 - l2) ** 2) ** 0.5
    d, lo, hi = paired_diff([True, False], [True, False])
    assert d == 0.0 and lo <= 0.0 <= hi  # all pairs concordant: the interval collapses to 0
    with pytest.raises(ValueError, match="pair by seed"):
        paired_diff([True], [True, False])


def test_seed_ranges_are_disjoint() -> None:
    from ata_sim.evaluate import EVAL_SEEDS, TUNE_SEEDS, seed_list

    tune, ev = seed_list("tune", 300), seed_list("eval", 300)
    assert not set(tune) & set(ev) and min(tune) == TUNE_SEEDS and min(ev) == EVAL_SEEDS
    assert max(tune) < EVAL_SEEDS
    assert seed_list("5:8", 3) == [5, 6, 7]
    with pytest.raises(ValueError, match="--seeds"):
        seed_list("bogus", 3)
    with pytest.raises(ValueError, match="--episodes"):
        seed_list("5:8", 4)


def _model(tmp_path: Path) -> Path:
    shipped = REPO / "clients" / "sim" / "models" / "vla.onnx"
    if shipped.is_file():
        return shipped
    torch = pytest.importorskip("torch")
    from ata_sim.export import export_onnx
    from ata_sim.policy import PolicyConfig, VlaPolicy

    torch.manual_seed(0)
    path = tmp_path / "random.onnx"
    export_onnx(VlaPolicy(PolicyConfig(d_model=32, layers=2, heads=2)).eval(), path)
    return path


def test_quick_evaluation_through_ata_serve(tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    pytest.importorskip("onnxruntime")
    ata_bin = Path(os.environ.get("ATA_BIN", REPO / "target" / "debug" / "ata"))
    if not ata_bin.is_file():
        pytest.skip(f"ATA_BIN {ata_bin} not built (cargo build -p ata)")
    from ata_sim.evaluate import main

    out = tmp_path / "eval"
    rc = main(["--quick", "--episodes", "2", "--model", str(_model(tmp_path)), "--ata-bin", str(ata_bin),
               "--freq", "3", "--action-step", "2", "--layer", "1", "--out", str(out), "--pictures", "2"])
    assert rc == 0
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0].keys()) == CSV_COLUMNS
    assert [(r["suite"], r["arm"]) for r in rows] == [("clean", "baseline"), ("clean", "ata")]
    assert all(r["episodes"] == "2" and r["errors"] == "0" for r in rows)
    md = (out / "results.md").read_text()
    assert "| Method | clean | Avg S.R. | Avg S.I.C.↓ | Avg I.C.↓ |" in md
    assert "Paired difference against baseline" in md

    episodes = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(episodes) == 4
    for ep in episodes:
        assert ep["calls"] == len(ep["log"]) >= 1
        assert [entry[0] for entry in ep["log"]] == list(range(ep["calls"]))  # server steps 0, 1, 2, ...
        for step, att, act, blur, applied in ep["log"]:
            if ep["arm"] == "baseline":
                assert (att, act, blur, applied) == (0, 0, 0, [])
            else:
                assert att == int(step % 3 == 0), (step, att)
                assert act == int(step == 2), (step, act)
                assert ("attention" in applied) == bool(att)  # a trained/random model's attention is not constant
                assert ("action" in applied) == bool(act)  # the gripper is in front of the camera
        if ep["arm"] == "ata":
            assert ep["attention_applied"] == len([s for s in range(ep["calls"]) if s % 3 == 0])
            assert ep["action_applied"] == int(ep["calls"] > 2)
    pics = list((out / "pictures").glob("*.png"))
    assert [p.name for p in pics] == ["clean_ata.png"]
    from PIL import Image

    img = np.asarray(Image.open(pics[0]))
    assert img.shape[1] == 4 * (3 * 64 + 4) and img.shape[0] == 4 * 2 * (64 + 2)  # 2 rows of frame|mask|guided
    run = json.loads((out / "run.json").read_text())
    assert run["wall_s"] > 0 and run["exec"] == 2
    # the table can be rebuilt from the episode log (ata_sim.report merges runs this way)
    from ata_sim.report import results_from_episodes

    rebuilt = results_from_episodes([out])
    assert [(r.suite, r.arm, r.successes, r.n) for r in rebuilt] == [
        (r["suite"], r["arm"], int(r["successes"]), int(r["episodes"])) for r in rows
    ]
    assert rebuilt[1].settings["attention_freq"] == "3" and rebuilt[1].settings["action_step"] == 2


def test_sweep_arms_cover_layers_freqs_and_ata_settings() -> None:
    import argparse

    from ata_sim.evaluate import build_arms

    args = argparse.Namespace(arms=["baseline"], layer=2, freq="5", action_step=0, random_blur_p=0.1, sweep=True,
                              sweep_ata=True, sweep_freqs=["once", "1"], sweep_action_steps=[0, 4], contrast=1.0)
    arms = {a.name: a for a in build_arms(args, 3)}
    assert len(arms) == 1 + 3 * 2 + 2 + 2 * 2
    assert arms["attn_L1_Fonce"].attention_freq == "once" and arms["attn_L1_Fonce"].layer == 1
    ata = arms["ata_L2_F1_i4"]
    assert (ata.attention_freq, ata.layer, ata.action_step) == ("1", 2, 4)
    args.layer = 3
    with pytest.raises(ValueError, match="--layer: 3 out of range"):
        build_arms(args, 3)


def test_oracle_arm_greys_all_but_the_target_and_follows_its_schedule() -> None:
    from types import SimpleNamespace

    from ata_sim.evaluate import _scheduled, make_arm, oracle_guided

    assert [_scheduled("2", i) for i in range(4)] == [True, False, True, False]
    assert [_scheduled("once", i) for i in range(3)] == [True, False, False]
    assert not _scheduled("never", 0)
    assert make_arm("oracle", 2, "5", 0, 0.1).oracle_freq == "5"

    image = np.full((64, 64, 3), 200, dtype=np.uint8)
    where = {"uv": (40.0, 20.0)}
    camera = SimpleNamespace(project=lambda p: np.asarray(where["uv"]))
    env = SimpleNamespace(scene=SimpleNamespace(target=SimpleNamespace(name="t")), object_pos=lambda name: np.zeros(3))
    out = oracle_guided(env, SimpleNamespace(image=image, camera=camera))
    assert out.shape == image.shape and out.dtype == np.uint8
    assert out[20, 40, 0] > 190 and 128 < out[60, 2, 0] < 170  # target kept, far corner greyed (a soft mask)
    where["uv"] = (1e6, 1e6)  # far outside the frame: a flat map, the frame goes unguided
    np.testing.assert_array_equal(oracle_guided(env, SimpleNamespace(image=image, camera=camera)), image)


def test_selfmask_arm_is_attn_at_contrast_one_and_sharper_above() -> None:
    pytest.importorskip("onnxruntime")
    from types import SimpleNamespace

    import onnxruntime as ort

    from ata_sim import evaluate
    from ata_sim.policy import PolicyConfig, preprocess_image, state_vector, tokenize
    from ata_sim.report import load_reference

    model = REPO / "clients" / "sim" / "models" / "vla_attn.onnx"
    if not model.is_file():
        pytest.skip("no shipped model")
    evaluate._W.clear()
    evaluate._W["model"] = str(model)
    rng = np.random.default_rng(4)
    obs = SimpleNamespace(image=rng.integers(0, 256, (64, 64, 3), dtype=np.uint8), instruction="pick up the red cube",
                          eef_pos=np.array([0.0, 0.0, 0.2]), gripper=np.array([1.0]))
    cfg, ref = PolicyConfig(), load_reference(REPO)
    sess = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    att = sess.run(["attention"], {"image_front": preprocess_image(obs.image, cfg)[None],
                                   "instruction": tokenize(obs.instruction)[None],
                                   "state": state_vector(obs.eef_pos, obs.gripper)[None]})[0]
    want = ref.guide_with_attention(obs.image, att[0, 2][:, :64].reshape(4, 8, 8)).image
    np.testing.assert_array_equal(evaluate.self_guided(obs, 2, 1.0), want)
    sharp = evaluate.self_guided(obs, 2, 4.0).astype(np.float64)
    soft = want.astype(np.float64)
    assert np.abs(sharp - 128).mean() < np.abs(soft - 128).mean()  # a higher contrast greys more of the frame
    # selfpeak: the oracle's ideal-map mask, centred on the own map's peak patch
    psi = att[0, 2].mean(axis=0)[:64].reshape(8, 8)
    r, c = np.unravel_index(int(psi.argmax()), psi.shape)
    peaked = evaluate.self_guided(obs, 2, 1.0, peak=True)
    gauss = evaluate.peak_map(psi)
    assert gauss[r, c] == 1.0 and np.isclose(gauss[r, (c + 1) % 8], np.exp(-0.5 if c < 7 else -0.5 * 49))
    np.testing.assert_array_equal(peaked, ref.blend(obs.image, ref.attention_mask(gauss, 64, 64)))
    y, x = r * 8 + 3, c * 8 + 3
    assert np.abs(peaked[y, x].astype(int) - obs.image[y, x].astype(int)).max() <= 8  # the peak patch is kept
    arm = evaluate.make_arm("selfpeak", 2, "1", -1, 0.1)
    assert arm.peak and arm.selfmask_freq == "1"
    assert evaluate.parse_attention_map("raw") is None and evaluate.parse_attention_map("peak:1.5") == (1, 1.5, 0.0)
    assert evaluate.parse_attention_map("peaks:3") == (3, 1.0, 0.0)
    assert evaluate.parse_attention_map("peaks:2:0.5") == (2, 0.5, 0.0)
    assert evaluate.parse_attention_map("peaks:2:1:0.3") == (2, 1.0, 0.3)
    for bad in ("peak:0", "peaks:0", "peaks:17", "peaks:x", "peaks:2:0", "gauss", "peaks:2:1:1.5", "peaks:2:1:"):
        with pytest.raises(ValueError, match="attention-map"):
            evaluate.parse_attention_map(bad)
    evaluate._W.clear()


def test_peaks_map_matches_the_servers_rule() -> None:
    from ata_sim import evaluate

    # The grid of ata-guidance's attention_map test: (1,1), its neighbour (1,2), (3,4), (4,0).
    psi = np.zeros((5, 5))
    psi[1, 1], psi[1, 2], psi[3, 4], psi[4, 0] = 0.9, 0.8, 0.7, 0.6
    assert evaluate.peak_cells(psi, 3) == [(1, 1), (3, 4), (4, 0)]
    two = evaluate.peak_map(psi, 1.0, 2)
    assert two[1, 1] == 1.0 and two[3, 4] == 1.0 and two[4, 0] < 0.01
    assert np.isclose(two[2, 2], np.exp(-1.0))  # the nearer peak wins
    assert evaluate.peak_cells(np.ones((3, 3)), 16) == [(0, 0), (0, 2), (2, 0), (2, 2)]
    np.testing.assert_array_equal(evaluate.peak_map(psi), evaluate.peak_map(psi, 1.0, 1))
    # a later peak only at its share of the first: 0.7 < 0.8 * 0.9, 0.7 >= 0.7 * 0.9
    np.testing.assert_array_equal(evaluate.peak_map(psi, 1.0, 2, 0.8), evaluate.peak_map(psi, 1.0, 1))
    np.testing.assert_array_equal(evaluate.peak_map(psi, 1.0, 2, 0.7), two)
