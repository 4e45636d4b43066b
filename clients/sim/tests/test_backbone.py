"""The backbone VLA (ata_sim.backbone): grounding data, pretraining, finetuning, export."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
# torch's lazy import of triton (AdamW, ONNX export) crashes once Mesa's EGL is loaded: load it first
pytest.importorskip("torch._dynamo")
from test_policy import write_demos  # noqa: E402

from ata_sim.backbone import BackboneVla  # noqa: E402
from ata_sim.export import TOLERANCE, export_onnx  # noqa: E402
from ata_sim.finetune import main as finetune_main  # noqa: E402
from ata_sim.grounding import (  # noqa: E402
    ANSWERS,
    COUNT0,
    LOC,
    GroundingSet,
    load_grounding,
    render_set,
    sample_questions,
    save_grounding,
)
from ata_sim.pointer_tune import main as pointer_tune_main  # noqa: E402
from ata_sim.policy import load_policy  # noqa: E402
from ata_sim.pretrain import main as pretrain_main  # noqa: E402


@pytest.fixture(scope="module")
def frames() -> GroundingSet:
    """Eight rendered grounding frames (one env per process: a second GL context here crashes)."""
    return render_set(8, 500000, log_every=0)


def test_grounding_questions_are_answerable(tmp_path: Path, frames: GroundingSet) -> None:
    data = frames
    assert data.images.shape == (8, 64, 64, 3) and (data.shape >= 0).sum(axis=1).min() >= 1
    save_grounding(data, tmp_path / "g.npz")
    again = load_grounding([tmp_path / "g.npz"])
    np.testing.assert_array_equal(again.images, data.images)
    texts, answers, uv = sample_questions(data, np.arange(8).repeat(15), np.random.default_rng(0))
    assert len(texts) == 120 and answers.min() >= 0 and answers.max() < ANSWERS
    where = np.isfinite(uv).all(axis=1)
    assert where.any() and (answers[where] < LOC + 64).all() and (answers[~where] >= COUNT0 - 2).all()
    assert any(t.startswith("pick up the ") for t in texts)


def test_pretrain_finetune_export_run(tmp_path: Path, frames: GroundingSet) -> None:
    data = frames
    save_grounding(data, tmp_path / "g.npz")
    bb = tmp_path / "bb.safetensors"
    pretrain_main(["--data", str(tmp_path / "g.npz"), "--val", str(tmp_path / "g.npz"), "--out", str(bb),
                   "--steps", "3", "--batch", "8", "--warmup", "1", "--d-model", "32", "--layers", "2",
                   "--expert-layers", "1", "--log-every", "1"])
    model, info = load_policy(bb)
    assert isinstance(model, BackboneVla) and info["trained_steps"] == 3 and "where" in info["val_accuracy"]
    demos = tmp_path / "demos"
    write_demos(demos, camera=True)
    ft = tmp_path / "ft.safetensors"
    finetune_main(["--init", str(bb), "--demos", str(demos), "--out", str(ft), "--steps", "3", "--batch", "8",
                   "--warmup", "1", "--val-episodes", "1", "--log-every", "1", "--guided-prob", "0.5",
                   "--cone-prob", "0.5"])
    tuned, finfo = load_policy(ft)
    assert isinstance(tuned, BackboneVla) and finfo["trained_steps"] == 3
    # frozen backbone: its weights are the pretrained ones; the expert learned
    before, after = model.state_dict(), tuned.state_dict()
    assert torch.equal(before["blocks.0.attn.qkv.weight"], after["blocks.0.attn.qkv.weight"])
    assert not torch.equal(before["head.weight"], after["head.weight"])
    assert 0 < tuned.cfg.action_scale[0] <= 0.01 + 1e-6
    diff = export_onnx(tuned, tmp_path / "ft.onnx")
    assert diff <= TOLERANCE
    sess = ort.InferenceSession(str(tmp_path / "ft.onnx"), providers=["CPUExecutionProvider"])
    shapes = {o.name: o.shape for o in sess.get_outputs()}
    assert shapes["attention"] == [1, 2, 4, 81] and shapes["actions"] == [1, 4, 4]
    meta = sess.get_modelmeta().custom_metadata_map
    assert meta["ata.num_layers"] == "2" and meta["ata.camera.front.token_offset"] == "0"


def test_fine_stem_pretrains_and_exports(tmp_path: Path, frames: GroundingSet) -> None:
    save_grounding(frames, tmp_path / "g.npz")
    out = tmp_path / "fine.safetensors"
    pretrain_main(["--data", str(tmp_path / "g.npz"), "--out", str(out), "--steps", "2", "--batch", "4",
                   "--warmup", "1", "--d-model", "32", "--layers", "1", "--expert-layers", "1", "--fine-stem"])
    model, _ = load_policy(out)
    assert isinstance(model, BackboneVla) and model.cfg.fine_stem
    convs = [m for m in model.stem if isinstance(m, torch.nn.Conv2d)]
    assert [c.stride[0] for c in convs] == [1, 2, 2, 2]
    assert export_onnx(model, tmp_path / "fine.onnx") <= TOLERANCE


def test_palette_frames_hold_look_alikes() -> None:
    from ata_sim.grounding import COLOURS, SHAPE_NAMES, SPEC, palette_spec
    from ata_sim.spec import load_suite

    spec = palette_spec(load_suite(SPEC), np.random.default_rng(1), 2, 3)
    assert len(spec.target.colors) == 2 and len(spec.target.shapes) == 3
    assert all(g.colors == spec.target.colors and g.shapes == spec.target.shapes for g in spec.distractors)
    dense = Path(__file__).resolve().parents[1] / "suites" / "training" / "pretrain_dense.toml"
    data = render_set(3, 700000, spec=dense, log_every=0, palette=(2, 2))
    for i in range(3):
        present = data.shape[i] >= 0
        assert present.sum() >= 5  # target + at least 4 distractors
        assert len({COLOURS[c] for c in data.colour[i][present]}) <= 2
        assert len({SHAPE_NAMES[s] for s in data.shape[i][present]}) <= 2


def test_pointer_tune_and_cotraining_move_only_what_they_should(tmp_path: Path, frames: GroundingSet) -> None:
    from ata_sim.backbone import BackboneConfig
    from ata_sim.policy import save_policy

    save_grounding(frames, tmp_path / "g.npz")
    torch.manual_seed(0)
    base = BackboneVla(BackboneConfig(layers=2, d_model=32, expert_d=32, expert_layers=1)).eval()
    save_policy(base, tmp_path / "base.safetensors", {"command": "test", "seed": 0})
    out = tmp_path / "pt.safetensors"
    pointer_tune_main(["--init", str(tmp_path / "base.safetensors"), "--data", str(tmp_path / "g.npz"),
                       "--val", str(tmp_path / "g.npz"), "--out", str(out), "--pointer-layers", "1", "--steps", "3",
                       "--batch", "8", "--warmup", "1", "--log-every", "1"])
    tuned, info = load_policy(out)
    assert isinstance(tuned, BackboneVla) and info["trained_steps"] == 3 and "where" in info["val_accuracy"]
    assert info["stage"] == "pointer_tune"
    assert tuned.cfg.pointer_layers == 1 and tuned.cfg.pointer_probe and tuned.cfg.probe_layers == 3
    before, after = base.state_dict(), tuned.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if not k.startswith(("point_", "answer.", "norm.")))
    assert not torch.equal(before["point_q.weight"], after["point_q.weight"])
    x, st = torch.rand(1, 3, 64, 64), torch.zeros(1, base.cfg.state_dim)
    ids = torch.from_numpy(np.frombuffer(b"pick up the red cube".ljust(64, b"\0"), dtype=np.uint8).astype(np.int64))
    ids = ids[: base.cfg.instruction_tokens][None]
    with torch.no_grad():
        act0, rows0 = base(x, ids, st)
        act1, rows1 = tuned(x, ids, st)
    torch.testing.assert_close(act0, act1)  # the policy's actions are untouched
    torch.testing.assert_close(rows0, rows1[:, :2])
    assert export_onnx(tuned, tmp_path / "pt.onnx") <= TOLERANCE
    # co-training: grounding batches move the backbone and the head beside the expert
    demos = tmp_path / "demos"
    write_demos(demos, camera=True)
    co = tmp_path / "co.safetensors"
    finetune_main(["--init", str(tmp_path / "base.safetensors"), "--demos", str(demos), "--out", str(co),
                   "--steps", "3", "--batch", "8", "--warmup", "1", "--val-episodes", "1", "--log-every", "1",
                   "--backbone-lr-scale", "0.5", "--grounding", str(tmp_path / "g.npz"), "--grounding-batch", "4"])
    cot, cinfo = load_policy(co)
    assert cinfo["grounding_frames"] == 8 and np.isfinite(cinfo["grounding_loss"])
    after = cot.state_dict()
    for key in ("blocks.0.attn.qkv.weight", "point_q.weight", "head.weight"):
        assert not torch.equal(before[key], after[key]), key
    with pytest.raises(SystemExit):
        finetune_main(["--init", str(tmp_path / "base.safetensors"), "--demos", str(demos), "--out", str(co),
                       "--steps", "1", "--grounding", str(tmp_path / "g.npz")])
    # a second pretraining stage: the backbone moves, the expert stays as it was
    pre = tmp_path / "pre.safetensors"
    pretrain_main(["--init", str(co), "--data", str(tmp_path / "g.npz"), "--out", str(pre), "--steps", "2",
                   "--batch", "8", "--warmup", "1", "--log-every", "1"])
    again, pinfo = load_policy(pre)
    assert pinfo["trained_steps"] == 2 and "ata_sim.finetune" in pinfo["command"]
    assert again.cfg == cot.cfg
    later = again.state_dict()
    assert not torch.equal(after["blocks.0.attn.qkv.weight"], later["blocks.0.attn.qkv.weight"])
    assert all(torch.equal(after[k], later[k]) for k in ("head.weight", "readout", "action_scale"))


@pytest.mark.parametrize("name", ["vla_bb", "vla_bb_s3"])
def test_shipped_backbone_model_matches_its_weights(name: str) -> None:
    from ata_sim.export import parity

    models = Path(__file__).resolve().parents[1] / "models"
    weights, onnx_file = models / f"{name}.safetensors", models / f"{name}.onnx"
    if not weights.is_file() or not onnx_file.is_file():
        pytest.skip(f"no shipped {name} in clients/sim/models")
    model, info = load_policy(weights)
    assert isinstance(model, BackboneVla)
    assert parity(model, onnx_file, cases=2, seed=3) <= TOLERANCE  # type: ignore[arg-type]
    assert "command" in info and "seed" in info and info["trained_steps"] >= 1


def test_pointer_probe_adds_one_attention_row(tmp_path: Path) -> None:
    from dataclasses import replace

    from ata_sim.backbone import BackboneConfig
    from ata_sim.export import main as export_main

    torch.manual_seed(0)
    model = BackboneVla(BackboneConfig(layers=2, d_model=32, expert_d=32, expert_layers=1)).eval()
    x = torch.randn(1, 3, 64, 64)
    ids = torch.from_numpy(np.frombuffer(b"pick up the red cube".ljust(64, b"\0"), dtype=np.uint8).astype(np.int64))
    ids = ids[: model.cfg.instruction_tokens][None]
    st = torch.zeros(1, model.cfg.state_dim)
    with torch.no_grad():
        act0, rows0 = model(x, ids, st)
        model.cfg = replace(model.cfg, pointer_probe=True)
        act1, rows1 = model(x, ids, st)
    assert model.cfg.probe_layers == 3 and rows1.shape == (1, 3, model.cfg.heads, model.cfg.seq_len)
    torch.testing.assert_close(act0, act1)  # the actions do not change
    torch.testing.assert_close(rows0, rows1[:, :2])
    ptr = rows1[0, 2]
    torch.testing.assert_close(ptr[:, :64].sum(-1), torch.ones(model.cfg.heads))
    assert float(ptr[:, 64:].abs().max()) == 0.0 and torch.equal(ptr[0], ptr[-1])
    # the export CLI writes the extra row and its metadata, and the weights with the flag
    from ata_sim.policy import save_policy

    model.cfg = replace(model.cfg, pointer_probe=False)
    save_policy(model, tmp_path / "w.safetensors", {"command": "test", "seed": 0})
    export_main(["--weights", str(tmp_path / "w.safetensors"), "--out", str(tmp_path / "p.onnx"),
                 "--pointer-probe", "--weights-out", str(tmp_path / "p.safetensors")])
    sess = ort.InferenceSession(str(tmp_path / "p.onnx"), providers=["CPUExecutionProvider"])
    assert sess.get_outputs()[1].shape == [1, 3, 4, 81]
    assert sess.get_modelmeta().custom_metadata_map["ata.num_layers"] == "3"
    again, info = load_policy(tmp_path / "p.safetensors")
    assert again.cfg.pointer_probe and "ata_sim.export" in info["command"]  # type: ignore[attr-defined]
