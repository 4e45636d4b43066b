"""LeRobot policies behind the torch backend (run in a LeRobot environment; skipped elsewhere).

- SmolVLA (lerobot 0.4.4 in ``.venv-lerobot``, and >= 0.5): a tiny SmolVLM config and a byte-level
  tokenizer written to a local directory, ``load_vlm_weights=False``, saved and loaded back;
- pi0 / pi0.5 / pi0-FAST (lerobot >= 0.5 in ``.venv-lerobot312``; 0.4.4's need LeRobot's
  transformers fork): built in code with tiny Gemma configs chosen here and byte token ids
  (pi0-FAST: its text and FAST action tokenizers built in code).

Nothing is downloaded.
"""

from __future__ import annotations

import importlib.util
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("lerobot")

import adapter_checks  # noqa: E402
import numpy as np  # noqa: E402
import support  # noqa: E402

from ata_client.adapters.lerobot import LeRobotAdapter, save_tiny_smolvla, tiny_pi_policy  # noqa: E402
from ata_client.torch_backend import TorchBackend  # noqa: E402

torch.set_num_threads(1)
INSTRUCTION = "stack the red block"
PI_FAMILY = importlib.util.find_spec("lerobot.policies.common") is not None  # lerobot >= 0.5
KINDS = ["smolvla", "pi0", "pi05", "pi0_fast"]


def sizes(kind: str) -> dict[str, tuple[int, int]]:
    side = 64 if kind == "smolvla" else 56
    return {"base": (side, side), "wrist": (side, side)}


@pytest.fixture(scope="module", params=KINDS)
def kind(request: pytest.FixtureRequest) -> str:
    if request.param != "smolvla" and not PI_FAMILY:
        pytest.skip(
            "lerobot 0.4.x: pi0 / pi0.5 need LeRobot's transformers fork (GitHub only); lerobot >= 0.5 has them"
        )
    return str(request.param)


@pytest.fixture(scope="module")
def make(kind: str, tmp_path_factory: pytest.TempPathFactory) -> Callable[[], TorchBackend]:
    if kind == "smolvla":
        d = save_tiny_smolvla(tmp_path_factory.mktemp("smolvla") / "policy")
        return lambda: TorchBackend(LeRobotAdapter.from_pretrained(d))
    return lambda: TorchBackend(LeRobotAdapter(*tiny_pi_policy(kind)))


@pytest.fixture(scope="module")
def reference(make: Callable[[], TorchBackend]) -> TorchBackend:
    return make()


def obs(kind: str, seed: int) -> adapter_checks.Observation:
    return adapter_checks.decoded(support.frames(seed, sizes(kind)), INSTRUCTION)


def test_info_and_self_check(kind: str, reference: TorchBackend) -> None:
    info = reference.info()
    assert info.camera_names == ["base", "wrist"] and info.num_layers == 2
    assert [(c.tokens.token_offset, c.tokens.grid_rows, c.tokens.grid_cols) for c in info.cameras] == [
        (0, 4, 4),
        (16, 4, 4),
    ]
    assert reference.self_check is not None and reference.self_check.ok, reference.self_check


def test_predict_is_the_policys_own(kind: str, reference: TorchBackend) -> None:
    ad = reference.adapter
    assert isinstance(ad, LeRobotAdapter)
    o = obs(kind, 1)
    a = reference.predict(o)
    torch.manual_seed(0)  # the adapter's seed: the policy's own call with the same noise
    own = ad.policy.predict_action_chunk(ad.batch(o))
    np.testing.assert_array_equal(a, own[0, :4, :6].numpy())
    assert not np.allclose(a, reference.predict(obs(kind, 2)))


def test_attention_is_the_models_and_exits_early(kind: str, reference: TorchBackend) -> None:
    adapter_checks.check_attention_is_eager(reference, obs(kind, 3))
    ad = reference.adapter
    enc = ad.encode(obs(kind, 3))
    res = ad.make_probe(1).run(enc.inputs, enc.spans)
    assert [int(o) for o in res.span_offsets[0]] == [0, 16]  # images first
    # the query: SmolVLA's state token (the prefix's last); pi0's last valid language token; pi0-FAST's BOS
    assert int(res.query_positions[0]) == res.row.shape[-1] - 1


def test_layout_points_at_the_image_tokens(kind: str, reference: TorchBackend) -> None:
    ad = reference.adapter
    assert isinstance(ad, LeRobotAdapter)
    patch: Callable[[], Any]
    if kind == "smolvla":
        vlm = ad.flow.vlm_with_expert.get_vlm_model()
        patch = lambda: vlm.vision_model.embeddings.patch_embedding  # noqa: E731
        first = lambda: vlm.text_model.layers[0].input_layernorm  # noqa: E731  (its layers are never called)
        scale = 2  # the pixel-shuffle connector merges 2x2 patches into one token
    else:
        pg = ad.flow.paligemma_with_expert.paligemma.model
        patch = lambda: next(m for n, m in pg.vision_tower.named_modules() if n.endswith("patch_embedding"))  # noqa: E731
        first = lambda: pg.language_model.layers[0]  # noqa: E731
        scale = 1
    adapter_checks.check_layout(ad, obs(kind, 4), patch, first, patches_per_token=scale)


def test_through_ata_serve(
    ata_binary: Path, make: Callable[[], TorchBackend], reference: TorchBackend, tmp_path: Path
) -> None:
    adapter_checks.check_through_ata_serve(make(), reference, tmp_path, INSTRUCTION, layer=1)
