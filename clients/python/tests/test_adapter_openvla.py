"""The OpenVLA (Prismatic) adapter on a tiny local stand-in with OpenVLA's layout (nothing downloaded)."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

import adapter_checks  # noqa: E402
import numpy as np  # noqa: E402
import support  # noqa: E402

from ata_client.adapters.openvla import OpenVLAAdapter, save_tiny_openvla  # noqa: E402
from ata_client.torch_backend import TorchBackend  # noqa: E402

torch.set_num_threads(1)
INSTRUCTION = "put the carrot on the plate"


@pytest.fixture(scope="module")
def vla_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_openvla(tmp_path_factory.mktemp("openvla") / "model")


@pytest.fixture(scope="module")
def reference(vla_dir: Path) -> TorchBackend:
    return TorchBackend(OpenVLAAdapter.from_pretrained(vla_dir))


def obs(seed: int) -> adapter_checks.Observation:
    return adapter_checks.decoded(support.frames(seed, {"primary": (32, 32)}), INSTRUCTION)


def test_info_and_self_check(reference: TorchBackend) -> None:
    info = reference.info()
    (cam,) = info.cameras
    assert (cam.name, cam.tokens.token_offset, cam.tokens.grid_rows, cam.tokens.grid_cols) == ("primary", 1, 4, 4)
    assert (info.action_horizon, info.action_dim, info.num_layers) == (1, 7, 2)
    assert reference.self_check is not None and reference.self_check.ok


def test_predict_is_greedy_decoding_of_action_tokens(reference: TorchBackend) -> None:
    ad = reference.adapter
    assert isinstance(ad, OpenVLAAdapter)
    o = obs(1)
    enc = ad.encode(o)
    # the policy's own inference without a cache: 7 greedy steps, each a full forward pass
    ids = enc.inputs["input_ids"]
    pv = enc.inputs["pixel_values"]
    tokens = []
    with torch.no_grad():
        for _ in range(7):
            logits = ad.vla(input_ids=ids, attention_mask=torch.ones_like(ids), pixel_values=pv).logits
            nxt = logits[:, -1].argmax(-1, keepdim=True)
            tokens.append(int(nxt))
            ids = torch.cat([ids, nxt], dim=1)
    assert all(t >= 320 - 32 for t in tokens)
    bins = np.linspace(-1, 1, 33)
    centers = (bins[:-1] + bins[1:]) / 2
    want = 0.5 * (centers[np.clip(320 - np.array(tokens) - 1, 0, 31)] + 1) - 0.5
    a = reference.predict(o)
    assert a.shape == (1, 7)
    np.testing.assert_allclose(a[0], want, atol=1e-6)
    assert not np.array_equal(a, reference.predict(obs(2)))


def test_attention_is_eager_and_exits_early(reference: TorchBackend) -> None:
    adapter_checks.check_attention_is_eager(reference, obs(3))


def test_layout_points_at_the_image_tokens(reference: TorchBackend) -> None:
    ad = reference.adapter
    assert isinstance(ad, OpenVLAAdapter)
    adapter_checks.check_layout(
        ad, obs(4), lambda: ad.vla.vision_backbone[0], lambda: ad.vla.language_model.model.layers[0]
    )


def test_through_ata_serve(ata_binary: Path, vla_dir: Path, reference: TorchBackend, tmp_path: Path) -> None:
    served = TorchBackend(OpenVLAAdapter.from_pretrained(vla_dir))
    adapter_checks.check_through_ata_serve(served, reference, tmp_path, INSTRUCTION, layer=1)
