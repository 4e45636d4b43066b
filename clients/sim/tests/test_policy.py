"""The VLA policy: training runs, weights round-trip, ONNX export matches torch, Python backend serves."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from ata_sim.export import TOLERANCE, export_onnx, parity  # noqa: E402
from ata_sim.policy import PolicyConfig, VlaPolicy, load_policy, save_policy, tokenize  # noqa: E402
from ata_sim.train import load_demos  # noqa: E402
from ata_sim.train import main as train_main  # noqa: E402

SMALL = {"d_model": 32, "layers": 2, "heads": 2}


def _camera() -> dict[str, np.ndarray]:
    """A front camera 0.6 m before and 0.5 m above the origin, looking at it (OpenCV axes)."""
    eye = np.array([0.0, -0.6, 0.5])
    z = -eye / np.linalg.norm(eye)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    c2w[:3, 3] = eye
    return {"camera_K": np.array([[80.0, 0, 31.5], [0, 80.0, 31.5], [0, 0, 1]]), "cam_to_world": c2w}


def write_demos(folder: Path, episodes: int = 4, steps: int = 12, seed: int = 0, camera: bool = False) -> None:
    """Tiny synthetic demos in the collector's format (random frames, a simple action rule)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for e in range(episodes):
        images = rng.integers(0, 256, size=(steps, 64, 64, 3), dtype=np.uint8)
        states = np.zeros((steps, 8), dtype=np.float32)
        states[:, :3] = rng.normal(scale=0.05, size=(steps, 3))
        states[:, 3] = 1.0
        states[:, 7] = 1.0
        actions = np.zeros((steps, 4), dtype=np.float32)
        actions[:, :3] = np.clip(-states[:, :3], -0.01, 0.01)
        actions[:, 3] = np.where(np.arange(steps) > steps // 2, 1.0, -1.0)
        np.savez(folder / f"episode_{e:06d}.npz", images=images, states=states, actions=actions,
                 instruction=np.array(["pick up the red cube", "pick up the blue cylinder"][e % 2]),
                 success=np.array(True), seed=np.array(e, dtype=np.int64), **(_camera() if camera else {}))
    # a failed episode is skipped by the loader
    np.savez(folder / "episode_999999.npz", images=images, states=states, actions=actions,
             instruction=np.array("x"), success=np.array(False), seed=np.array(999999, dtype=np.int64))


def test_tokenize_is_the_contract_bytes_encoding() -> None:
    ids = tokenize("ab", 6)
    assert ids.tolist() == [ord("a") + 1, ord("b") + 1, 0, 0, 0, 0]
    with pytest.raises(ValueError, match="instruction: 7 UTF-8 bytes, at most 6"):
        tokenize("abcdefg", 6)


def test_config_rejects_bad_values_naming_the_field() -> None:
    with pytest.raises(ValueError, match=r"PolicyConfig\.d_model"):
        PolicyConfig(d_model=30, heads=4)
    with pytest.raises(ValueError, match=r"PolicyConfig\.instruction_tokens"):
        PolicyConfig(instruction_tokens=62)
    with pytest.raises(ValueError, match="unknown key"):
        PolicyConfig.from_json('{"bogus": 1}')


def test_forward_shapes_and_attention_rows_are_softmax() -> None:
    torch.manual_seed(0)
    cfg = PolicyConfig(**SMALL)
    model = VlaPolicy(cfg).eval()
    img = torch.randn(2, 3, 64, 64)
    ids = torch.from_numpy(np.stack([tokenize("pick up the red cube"), tokenize("")]))
    with torch.no_grad():
        actions, att = model(img, ids, torch.zeros(2, 4))
    assert actions.shape == (2, cfg.horizon, 4)
    assert att.shape == (2, cfg.layers, cfg.heads, cfg.seq_len)
    np.testing.assert_allclose(att.sum(-1).detach().numpy(), 1.0, atol=1e-5)
    # padding instruction tokens get no attention
    text = slice(cfg.image_tokens, cfg.image_tokens + cfg.text_tokens)
    assert float(att[1, :, :, text].abs().max()) == 0.0
    assert float(att[0, :, :, cfg.image_tokens : cfg.image_tokens + 5].min()) > 0.0


def test_train_script_runs_and_weights_round_trip(tmp_path: Path) -> None:
    demos = tmp_path / "demos"
    write_demos(demos)
    data = load_demos([demos], 64)
    assert data.episodes == 4 and len(data) == 48
    chunk = data.chunk(np.array([11, 0]), 4)
    assert chunk.shape == (2, 4, 4)
    np.testing.assert_array_equal(chunk[0], np.repeat(data.actions[11:12], 4, axis=0))  # past the end
    out = tmp_path / "w.safetensors"
    train_main(["--demos", str(demos), "--out", str(out), "--steps", "6", "--batch", "8", "--log-every", "3",
                "--save-every", "3", "--val-episodes", "1", "--d-model", "32", "--layers", "2", "--heads", "2",
                "--warmup", "2"])
    model, info = load_policy(out)
    assert info["trained_steps"] == 6 and info["seed"] == 0 and "command" in info
    assert model.cfg.d_model == 32 and model.cfg.camera == "front"
    # the action scale comes from the data: xyz max |a| = 0.01 at most, gripper 1
    assert model.cfg.action_scale[3] == 1.0 and 0 < model.cfg.action_scale[0] <= 0.01 + 1e-6
    # same seed, same data -> same weights
    out2 = tmp_path / "w2.safetensors"
    train_main(["--demos", str(demos), "--out", str(out2), "--steps", "6", "--batch", "8", "--log-every", "3",
                "--save-every", "3", "--val-episodes", "1", "--d-model", "32", "--layers", "2", "--heads", "2",
                "--warmup", "2"])
    model2, _ = load_policy(out2)
    for (k, a), (_, b) in zip(model.state_dict().items(), model2.state_dict().items(), strict=True):
        assert torch.equal(a, b), k


def test_attention_training_and_guided_frames_run(tmp_path: Path) -> None:
    demos = tmp_path / "demos"
    write_demos(demos, camera=True)
    data = load_demos([demos], 64)
    # before the first close action the target is where the gripper closes, then it moves with the TCP
    first = data.frame_uv[: data.episode_len[0]]
    close = int(np.flatnonzero(data.actions[: data.episode_len[0], 3] > 0)[0])
    assert np.isfinite(first).all() and np.allclose(first[:close], first[close])
    assert np.allclose(first[close], data.target_uv[0])
    assert not np.allclose(first[close + 1], first[close])
    out = tmp_path / "g.safetensors"
    train_main(["--demos", str(demos), "--out", str(out), "--steps", "4", "--batch", "8", "--log-every", "2",
                "--val-episodes", "1", "--d-model", "32", "--layers", "2", "--heads", "2", "--warmup", "1",
                "--attn-weight", "0.5", "--guided-prob", "1", "--cone-prob", "1"])
    _, info = load_policy(out)
    assert info["attn_layer"] == 1 and info["guided_prob"] == 1.0 and info["cone_prob"] == 1.0
    assert np.isfinite(info["attn_ce"]) and info["attn_ce"] > 0
    with pytest.raises(ValueError, match="guided_prob"):
        from ata_sim.train import train

        train(data, PolicyConfig(**SMALL), steps=1, guided_prob=1.5)


def test_attention_only_demos_feed_the_attention_term_only(tmp_path: Path) -> None:
    from ata_sim.train import train

    demos, dense = tmp_path / "demos", tmp_path / "dense"
    write_demos(demos, camera=True)
    write_demos(dense, camera=True)
    data, extra = load_demos([demos], 64), load_demos([dense], 64)
    out = tmp_path / "d.safetensors"
    train_main(["--demos", str(demos), "--attn-demos", str(dense), "--attn-batch", "4", "--out", str(out),
                "--steps", "3", "--batch", "8", "--log-every", "3", "--val-episodes", "1", "--d-model", "32",
                "--layers", "2", "--heads", "2", "--warmup", "1", "--attn-weight", "0.5"])
    _, info = load_policy(out)
    assert info["attn_batch"] == 4 and info["attn_episodes"] == extra.episodes and np.isfinite(info["attn_ce"])
    # the behaviour-cloning set is unchanged by them
    assert info["episodes"] == data.episodes and info["frames"] == len(data)
    with pytest.raises(ValueError, match="attn_data"):
        train(data, PolicyConfig(**SMALL), steps=1, attn_data=extra, attn_batch=4)  # attn_weight 0


def test_train_rejects_missing_demos(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="demos: no such file"):
        load_demos([tmp_path / "nope"], 64)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"no \*\.npz files"):
        load_demos([tmp_path / "empty"], 64)


@pytest.mark.parametrize("coords", [False, True])
def test_export_matches_torch_and_follows_the_contract(tmp_path: Path, coords: bool) -> None:
    import onnx

    torch.manual_seed(1)
    model = VlaPolicy(PolicyConfig(**SMALL, coords=coords, aux_target=coords, film=coords)).eval()
    path = tmp_path / "p.onnx"
    diff = export_onnx(model, path)
    assert diff <= TOLERANCE
    assert parity(model, path, cases=3, seed=7) <= TOLERANCE
    proto = onnx.load(str(path))
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["ata.contract"] == "1" and meta["ata.cameras"] == "front"
    assert meta["ata.camera.front.token_offset"] == "0" and meta["ata.camera.front.grid_rows"] == "8"
    assert meta["ata.state_layout"] == "eef_pos,gripper:1" and meta["ata.instruction"] == "bytes"
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["image_front", "instruction", "state"]
    assert [o.name for o in sess.get_outputs()] == ["actions", "attention"]
    assert sess.get_outputs()[1].shape == [1, 2, 2, model.cfg.seq_len]


@pytest.mark.parametrize("name", ["vla", "vla_attn", "vla_dense"])
def test_shipped_model_matches_its_weights(name: str) -> None:
    models = Path(__file__).resolve().parents[1] / "models"
    weights, onnx_file = models / f"{name}.safetensors", models / f"{name}.onnx"
    if not weights.is_file() or not onnx_file.is_file():
        pytest.skip("no shipped model in clients/sim/models")
    model, info = load_policy(weights)
    assert parity(model, onnx_file, cases=3, seed=3) <= TOLERANCE
    assert "command" in info and "seed" in info
    card = models / "README.md"
    assert card.is_file(), "clients/sim/models/README.md documents how the shipped files were made"


def test_python_backend_serves_predict_and_attention(tmp_path: Path) -> None:
    pytest.importorskip("ata_client")
    import grpc
    from ata_client.backend import BackendServer
    from ata_client.proto import backend_pb2, backend_pb2_grpc
    from ata_client.types import EefPose, RobotState, observation_to_proto

    from ata_sim.serve import TorchSimPolicy

    torch.manual_seed(2)
    model = VlaPolicy(PolicyConfig(**SMALL)).eval()
    save_policy(model, tmp_path / "w.safetensors")
    model, _ = load_policy(tmp_path / "w.safetensors")
    policy = TorchSimPolicy(model)
    img = np.random.default_rng(0).integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
    state = RobotState(eef=EefPose.from_quat_xyzw([0.0, 0.0, 0.15], [1.0, 0.0, 0.0, 0.0]), gripper=[1.0])
    obs = observation_to_proto({"front": img}, "pick up the red cube", state)
    with BackendServer(policy, "127.0.0.1:0") as server:
        stub = backend_pb2_grpc.PolicyBackendStub(grpc.insecure_channel(server.target))
        info = stub.Info(backend_pb2.InfoRequest(), timeout=10)
        assert info.num_layers == 2 and info.cameras[0].name == "front" and info.supports_attention
        pred = stub.Predict(backend_pb2.PredictRequest(observation=obs), timeout=10)
        att = stub.Attention(backend_pb2.AttentionRequest(observation=obs, layer=1, cameras=["front"]), timeout=10)
        with pytest.raises(grpc.RpcError) as e:
            stub.Attention(backend_pb2.AttentionRequest(observation=obs, layer=5, cameras=["front"]), timeout=10)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "layer" in e.value.details()
    got = np.asarray(pred.actions.values, dtype=np.float32).reshape(model.cfg.horizon, 4)
    x = torch.from_numpy(((img.astype(np.float32) / 255 - 0.5) / 0.25).transpose(2, 0, 1)[None].copy())
    with torch.no_grad():
        ref_actions, ref_att = model(x, torch.from_numpy(tokenize("pick up the red cube"))[None],
                                     torch.tensor([[0.0, 0.0, 0.15, 1.0]]))
    np.testing.assert_allclose(got, ref_actions[0].numpy(), atol=1e-5)
    grid = np.asarray(att.cameras[0].values).reshape(8, 8)
    np.testing.assert_allclose(grid, ref_att[0, 1, :, :64].mean(0).numpy().reshape(8, 8), atol=1e-6)
    json.dumps(policy.info().camera_names)


def test_observer_token_is_probed_but_never_seen(tmp_path: Path) -> None:
    from ata_sim.policy import with_observer

    torch.manual_seed(1)
    base = VlaPolicy(PolicyConfig(**SMALL)).eval()
    obs = with_observer(base).eval()
    assert obs.cfg.observer and obs.cfg.seq_len == base.cfg.seq_len + 1
    img = torch.randn(2, 3, 64, 64)
    ids = torch.from_numpy(np.stack([tokenize("pick up the red cube"), tokenize("")]))
    st = torch.randn(2, 4)
    with torch.no_grad():
        a, _ = base(img, ids, st)
        b, att = obs(img, ids, st)
        torch.manual_seed(2)
        obs.observer.copy_(torch.randn_like(obs.observer))  # whatever the observer holds,
        c, att2 = obs(img, ids, st)
    torch.testing.assert_close(a, b, rtol=0, atol=0)  # the actions do not depend on it
    torch.testing.assert_close(b, c, rtol=0, atol=0)
    assert att.shape == (2, 2, 2, obs.cfg.seq_len) and not torch.allclose(att, att2)  # its rows are the output
    np.testing.assert_allclose(att.sum(-1).numpy(), 1.0, atol=1e-5)
    path = tmp_path / "o.safetensors"
    save_policy(obs, path)
    again, _ = load_policy(path)
    assert again.cfg.observer
    assert export_onnx(again, tmp_path / "o.onnx") <= TOLERANCE
