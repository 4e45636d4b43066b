"""The torch backend on a tiny random Llama-style VLA (saved here with save_pretrained; nothing downloaded).

- the adapter contract and the probe inside the backend against eager ``output_attentions``;
- end to end: Python controller client -> Rust ``ata serve`` -> the torch backend, in this process
  (so what the backend received can be inspected) and as ``python -m ata_client.torch_backend``.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import support

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from ata_client.backend import BackendServer  # noqa: E402
from ata_client.client import AtaClient  # noqa: E402
from ata_client.probe import AttentionProbe  # noqa: E402
from ata_client.torch_backend import (  # noqa: E402
    ActionHeadAdapter,
    TorchBackend,
    VlaAdapter,
    load_adapter,
    save_action_head_vla,
)
from ata_client.types import Observation, Outcome, Strategy, observation_from_proto, observation_to_proto  # noqa: E402

SIZES = {"agentview": (64, 64), "wrist": (32, 32)}
INSTRUCTION = "put the bowl on the plate"


@pytest.fixture(scope="module")
def vla_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_action_head_vla(tmp_path_factory.mktemp("tiny-vla") / "model", seed=3)


@pytest.fixture(scope="module")
def reference(vla_dir: Path) -> TorchBackend:
    """An independent load of the same model directory, to recompute actions."""
    return TorchBackend(ActionHeadAdapter.from_pretrained(vla_dir))


def decoded(images: dict[str, np.ndarray], instruction: str = INSTRUCTION) -> Observation:
    return observation_from_proto(observation_to_proto(images, instruction))


# ---------------------------------------------------------------------------------------------
# the adapter and the backend


def test_model_directory_and_info(vla_dir: Path, reference: TorchBackend) -> None:
    files = {p.name for p in vla_dir.iterdir()}
    assert {"config.json", "model.safetensors", "ata_vla.json", "ata_vla.safetensors"} <= files
    assert not any(name.endswith((".bin", ".pt", ".pkl")) for name in files)  # no pickles
    info = reference.info()
    assert info.num_layers == 4 and (info.action_horizon, info.action_dim) == (4, 7)
    assert info.camera_names == ["agentview", "wrist"]
    agent, wrist = info.cameras
    assert (agent.width, agent.height, agent.tokens.grid_rows, agent.tokens.grid_cols, agent.tokens.token_offset) == (
        64,
        64,
        8,
        8,
        1,
    )
    assert (wrist.tokens.grid_rows, wrist.tokens.token_offset) == (4, 65) and agent.required
    assert info.supports_attention and info.supports_per_head
    assert isinstance(reference.adapter, VlaAdapter)


def test_predict_is_a_function_of_the_pixels(reference: TorchBackend) -> None:
    imgs = support.frames(0, SIZES)
    a = reference.predict(decoded(imgs))
    assert a.shape == (4, 7) and a.dtype == np.float32 and np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, reference.predict(decoded(imgs)))
    other = dict(imgs, agentview=imgs["agentview"] // 2)
    assert not np.allclose(a, reference.predict(decoded(other)))
    assert not np.allclose(a, reference.predict(decoded(imgs, "pick up the block")))


@pytest.mark.parametrize("layer", [0, 1, 3])
def test_backend_attention_equals_eager_attention(vla_dir: Path, reference: TorchBackend, layer: int) -> None:
    obs = decoded(support.frames(1, SIZES))
    grids = reference.attention(obs, layer, cameras=["agentview", "wrist"], per_head=True)
    mean = reference.attention(obs, layer, cameras=["agentview"], per_head=False)
    assert grids["agentview"].shape == (4, 8, 8) and grids["wrist"].shape == (4, 4, 4)
    eager = ActionHeadAdapter.from_pretrained(vla_dir, attn_implementation="eager")
    enc = eager.encode(obs)
    with torch.no_grad():
        att = eager.model(**enc.inputs, output_attentions=True).attentions[layer][0, :, -1]  # [H, S]
    np.testing.assert_allclose(grids["agentview"], att[:, 1:65].reshape(4, 8, 8).numpy(), atol=1e-6)
    np.testing.assert_allclose(grids["wrist"], att[:, 65:81].reshape(4, 4, 4).numpy(), atol=1e-6)
    np.testing.assert_allclose(mean["agentview"], att[:, 1:65].mean(0).reshape(8, 8).numpy(), atol=1e-6)


def test_probe_exits_early(reference: TorchBackend) -> None:
    obs = decoded(support.frames(2, SIZES))
    enc = reference.adapter.encode(obs)
    for layer in (0, 2):
        res = AttentionProbe(reference.adapter.probe_model, layer).run(enc.inputs, enc.spans)
        assert res.layers_run == layer + 1 and res.early_exit


def test_load_adapter_by_name(vla_dir: Path) -> None:
    ad = load_adapter(vla_dir, "ata_client.torch_backend:ActionHeadAdapter", dtype="float32")
    assert isinstance(ad, ActionHeadAdapter)
    with pytest.raises(ValueError, match="module:Class"):
        load_adapter(vla_dir, "ata_client.torch_backend")
    with pytest.raises(ValueError, match="--dtype"):
        load_adapter(vla_dir, dtype="int8")


# ---------------------------------------------------------------------------------------------
# end to end


class Recording:
    """Wraps a backend and keeps what it received and answered."""

    def __init__(self, inner: TorchBackend) -> None:
        self.inner = inner
        self.lock = threading.Lock()
        self.predicts: list[tuple[Observation, np.ndarray]] = []
        self.attentions: list[tuple[Observation, int, list[str], dict[str, np.ndarray]]] = []

    def info(self) -> Any:
        return self.inner.info()

    def predict(self, obs: Observation) -> np.ndarray:
        a = self.inner.predict(obs)
        with self.lock:
            self.predicts.append((obs, a))
        return a

    def attention(
        self, obs: Observation, layer: int, *, cameras: Sequence[str], per_head: bool
    ) -> dict[str, np.ndarray]:
        g = self.inner.attention(obs, layer, cameras=cameras, per_head=per_head)
        with self.lock:
            self.attentions.append((obs, layer, list(cameras), g))
        return g


@pytest.fixture(scope="module")
def torch_stack(
    ata_binary: Path, vla_dir: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[Recording, str]]:
    rec = Recording(TorchBackend(ActionHeadAdapter.from_pretrained(vla_dir)))
    with (
        BackendServer(rec) as server,
        support.ata_serve(
            f"grpc://{server.target}", tmp_path_factory.mktemp("ata-serve-torch"), "--preset", "none"
        ) as addr,
    ):
        yield rec, addr


def mask_estimate(sent: np.ndarray, guided: np.ndarray, grid: tuple[int, int], bg: int = 128) -> np.ndarray:
    """Per patch, the blend weight M in guided = M * sent + (1 - M) * bg, estimated where sent differs from bg."""
    s, g = sent.astype(np.float64), guided.astype(np.float64)
    den = s - bg
    ok = np.abs(den) > 20
    m = np.where(ok, (g - bg) / np.where(ok, den, 1), np.nan)
    h, w = sent.shape[:2]
    gh, gw = grid
    return np.nanmean(m.reshape(gh, h // gh, gw, w // gw, 3), axis=(1, 3, 4))


@pytest.mark.parametrize("mode", ["unary", "stream"])
def test_episode_through_ata_serve(torch_stack: tuple[Recording, str], reference: TorchBackend, mode: str) -> None:
    rec, addr = torch_stack
    with rec.lock:
        rec.predicts.clear()
        rec.attentions.clear()
    overrides: dict[str, Any] = dict(attention_freq=2, layer=1, action_step=3, cameras=["agentview"])
    with AtaClient(addr, timeout=30) as client:
        client.wait_until_ready(10)
        d = client.describe()
        assert d.backend.name == "action-head-vla" and d.backend.num_layers == 4
        assert d.default_guidance.preset == "none"
        ep: Any = client.episode(**overrides) if mode == "unary" else client.stream(**overrides)
        with ep:
            g = ep.guidance
            n_att = 0
            for t in range(5):
                images = support.frames(40 + t, SIZES)
                state = support.robot_state(t)
                res = ep.act(images, INSTRUCTION, state, {"agentview": support.top_down_camera(64, 64)})
                rep = res.guidance
                att, act = g.attention_at(t), g.action_at(t)
                assert (rep.step, rep.attention_scheduled, rep.action_scheduled) == (t, att, act)
                assert rep.outcome(Strategy.ATTENTION, "agentview") == (Outcome.APPLIED if att else None), (
                    rep.strategies
                )
                assert rep.outcome(Strategy.ACTION, "agentview") == (Outcome.APPLIED if act else None), rep.strategies
                assert all(s.camera == "agentview" for s in rep.strategies)
                got, actions = rec.predicts[-1]
                assert len(rec.predicts) == t + 1 and got.context.step == t
                assert np.array_equal(got.image("wrist"), images["wrist"])
                assert np.array_equal(got.image("agentview"), images["agentview"]) == (not (att or act))
                n_att += int(att)
                assert len(rec.attentions) == n_att
                if att:
                    a_obs, layer, cams, grids = rec.attentions[-1]
                    assert layer == 1 and cams == ["agentview"] and a_obs.context.step == t
                    assert support.same_frames(a_obs, images)  # probed on the unguided frames
                    # the probe's grid is the model's attention on those frames ...
                    np.testing.assert_allclose(
                        grids["agentview"], reference.attention(a_obs, 1, cameras=["agentview"])["agentview"], atol=1e-6
                    )
                    # ... and the mask follows it: patches with more attention keep more of the image
                    if not act:
                        m = mask_estimate(images["agentview"], got.image("agentview"), (8, 8))
                        grid = grids["agentview"]
                        assert np.corrcoef(m.reshape(-1), grid.reshape(-1))[0, 1] > 0.8
                # the actions returned are the backend's, and recomputing them on what it received agrees
                np.testing.assert_array_equal(res.actions, actions)
                np.testing.assert_allclose(res.actions, reference.predict(got), rtol=1e-5, atol=1e-6)
                if not (att or act):
                    np.testing.assert_allclose(res.actions, reference.predict(decoded(images)), rtol=1e-5, atol=1e-6)
    s = ep.summary
    assert s is not None and (s.steps, s.attention_steps, s.action_steps, s.errors) == (5, 3, 1, 0)


def test_cli_backend_process(ata_binary: Path, vla_dir: Path, reference: TorchBackend, tmp_path: Path) -> None:
    """`python -m ata_client.torch_backend --model DIR` behind `ata serve`, one streamed episode."""
    with (
        support.python_backend_process(
            "ata_client.torch_backend", tmp_path, "--model", str(vla_dir), "--threads", "1", name="torch-backend"
        ) as backend_addr,
        support.ata_serve(f"grpc://{backend_addr}", tmp_path, "--preset", "none") as addr,
        AtaClient(addr, timeout=60) as client,
    ):
        client.wait_until_ready(30)
        assert client.describe().backend.camera_names == ["agentview", "wrist"]
        with client.stream(attention_freq="once", layer=2, action_step=-1) as st:
            for t in range(3):
                images = support.frames(70 + t, SIZES)
                res = st.act(images, INSTRUCTION, encoding="png")
                assert res.guidance.attention_scheduled == (t == 0)
                assert res.guidance.applied(Strategy.ATTENTION, "agentview") == (t == 0)
                assert res.guidance.layer == 2 or t > 0
                if t > 0:  # unguided: the backend saw exactly these frames
                    np.testing.assert_allclose(res.actions, reference.predict(decoded(images)), rtol=1e-5, atol=1e-6)
        assert st.summary is not None and st.summary.attention_steps == 1 and st.summary.steps == 3
