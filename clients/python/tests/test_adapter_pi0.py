"""transformers' PI0 behind the torch backend (tiny random model saved here; nothing downloaded)."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
if not hasattr(transformers, "PI0ForConditionalGeneration"):
    pytest.skip(f"transformers {transformers.__version__} has no PI0", allow_module_level=True)

import adapter_checks  # noqa: E402
import numpy as np  # noqa: E402
import support  # noqa: E402

from ata_client.adapters.pi0_transformers import PI0Adapter, save_tiny_pi0  # noqa: E402
from ata_client.torch_backend import TorchBackend  # noqa: E402

torch.set_num_threads(1)
INSTRUCTION = "pick up the cube"


@pytest.fixture(scope="module")
def pi0_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_pi0(tmp_path_factory.mktemp("pi0") / "model")


@pytest.fixture(scope="module")
def reference(pi0_dir: Path) -> TorchBackend:
    return TorchBackend(PI0Adapter.from_pretrained(pi0_dir))


def obs(seed: int) -> adapter_checks.Observation:
    return adapter_checks.decoded(support.frames(seed, {"base": (32, 32), "wrist": (32, 32)}), INSTRUCTION)


def test_info_and_self_check(reference: TorchBackend) -> None:
    info = reference.info()
    assert info.camera_names == ["base", "wrist"] and info.num_layers == 2
    assert [(c.tokens.token_offset, c.tokens.grid_rows, c.tokens.grid_cols) for c in info.cameras] == [
        (0, 4, 4),
        (16, 4, 4),
    ]
    assert reference.self_check is not None and reference.self_check.ok and not reference.refused


def test_predict_is_sample_actions(reference: TorchBackend) -> None:
    ad = reference.adapter
    assert isinstance(ad, PI0Adapter)
    o = obs(1)
    a = reference.predict(o)
    enc = ad.encode(o)
    with torch.no_grad():
        own = ad.model.sample_actions(
            state=enc.extra["state"], input_ids=enc.inputs["input_ids"], pixel_values=enc.inputs["pixel_values"],
            noise=ad.noise(), attention_mask=enc.inputs["attention_mask"],
            pixel_attention_mask=enc.inputs["pixel_attention_mask"],
        )  # fmt: skip
    np.testing.assert_array_equal(a, own[0, :4, :6].numpy())
    assert not np.allclose(a, reference.predict(obs(2)))


def test_attention_is_eager_and_exits_early(reference: TorchBackend) -> None:
    adapter_checks.check_attention_is_eager(reference, obs(3))


def test_layout_points_at_the_image_tokens(reference: TorchBackend) -> None:
    ad = reference.adapter
    assert isinstance(ad, PI0Adapter)
    vlm = ad.model.model.vlm
    adapter_checks.check_layout(
        ad,
        obs(4),
        lambda: next(m for n, m in vlm.vision_tower.named_modules() if n.endswith("patch_embedding")),
        lambda: vlm.language_model.layers[0],
    )


def test_through_ata_serve(ata_binary: Path, pi0_dir: Path, reference: TorchBackend, tmp_path: Path) -> None:
    served = TorchBackend(PI0Adapter.from_pretrained(pi0_dir))
    adapter_checks.check_through_ata_serve(served, reference, tmp_path, INSTRUCTION, layer=1)
