"""LeRobot's SmolVLA behind the torch backend (runs in .venv-lerobot: lerobot 0.4.4, transformers 4.57).

The tiny SmolVLA is built in code (a tiny SmolVLM config and a byte-level tokenizer written to a
local directory, ``load_vlm_weights=False``); nothing is downloaded.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lerobot")

import adapter_checks  # noqa: E402
import numpy as np  # noqa: E402
import support  # noqa: E402

from ata_client.adapters.lerobot import LeRobotAdapter, save_tiny_smolvla  # noqa: E402
from ata_client.torch_backend import TorchBackend  # noqa: E402

torch.set_num_threads(1)
INSTRUCTION = "stack the red block"
SIZES = {"base": (64, 64), "wrist": (64, 64)}


@pytest.fixture(scope="module")
def smolvla_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_smolvla(tmp_path_factory.mktemp("smolvla") / "policy")


@pytest.fixture(scope="module")
def reference(smolvla_dir: Path) -> TorchBackend:
    return TorchBackend(LeRobotAdapter.from_pretrained(smolvla_dir))


def obs(seed: int) -> adapter_checks.Observation:
    return adapter_checks.decoded(support.frames(seed, SIZES), INSTRUCTION)


def test_info_and_self_check(reference: TorchBackend) -> None:
    info = reference.info()
    assert info.camera_names == ["base", "wrist"] and info.num_layers == 2
    assert [(c.tokens.token_offset, c.tokens.grid_rows) for c in info.cameras] == [(0, 4), (16, 4)]
    assert reference.self_check is not None and reference.self_check.ok, reference.self_check


def test_predict_is_the_policys_own(reference: TorchBackend) -> None:
    ad = reference.adapter
    assert isinstance(ad, LeRobotAdapter)
    o = obs(1)
    a = reference.predict(o)
    torch.manual_seed(0)  # the adapter's seed: the policy's own call, same noise
    own = ad.policy.predict_action_chunk(ad.batch(o))
    np.testing.assert_array_equal(a, own[0, :4, :6].numpy())
    assert not np.allclose(a, reference.predict(obs(2)))


def test_attention_is_the_models_and_exits_early(reference: TorchBackend) -> None:
    adapter_checks.check_attention_is_eager(reference, obs(3))
    # the query is the state token, the prefix's last; image tokens first
    ad = reference.adapter
    enc = ad.encode(obs(3))
    res = ad.make_probe(1).run(enc.inputs, enc.spans)
    seq = res.row.shape[-1]
    assert int(res.query_positions[0]) == seq - 1 and [int(o) for o in res.span_offsets[0]] == [0, 16]


def test_layout_points_at_the_image_tokens(reference: TorchBackend) -> None:
    ad = reference.adapter
    assert isinstance(ad, LeRobotAdapter)
    vlm = ad.flow.vlm_with_expert.get_vlm_model()
    adapter_checks.check_layout(
        ad,
        obs(4),
        lambda: vlm.vision_model.embeddings.patch_embedding,
        lambda: vlm.text_model.layers[0].input_layernorm,  # its layers are never called as modules
        patches_per_token=2,
    )


def test_through_ata_serve(ata_binary: Path, smolvla_dir: Path, reference: TorchBackend, tmp_path: Path) -> None:
    served = TorchBackend(LeRobotAdapter.from_pretrained(smolvla_dir))
    adapter_checks.check_through_ata_serve(served, reference, tmp_path, INSTRUCTION, layer=1)
