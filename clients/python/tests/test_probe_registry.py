"""The registry walk: every causal-LM and image-text-to-text model type of the installed transformers,
tiny and random, probe against eager attention on every layer.  Wrong must be 0: a family the probe
cannot read exactly must be refused with a ``ProbeError``.  The table for the pinned transformers
is docs/probe-registry.md (``python clients/python/tests/registry_walk.py --out docs/probe-registry.md``).
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

import registry_walk  # noqa: E402


def test_registry_walk_has_no_wrong_family() -> None:
    torch.set_num_threads(1)
    transformers.logging.set_verbosity_error()
    verdicts = [registry_walk.walk_one(t, r) for t, r in registry_walk.registries()]
    wrong = [v for v in verdicts if v.verdict == "wrong"]
    assert not wrong, registry_walk.table(wrong)
    exact = [v.model_type for v in verdicts if v.verdict == "exact"]
    # the decoder families VLAs are built on are among the exact ones
    for family in ("llama", "gemma", "gemma2", "qwen2", "qwen3", "paligemma", "smolvlm"):
        if family in dict(registry_walk.registries()):
            assert family in exact, registry_walk.table([v for v in verdicts if v.model_type == family])
    print(registry_walk.table(verdicts).splitlines()[0])
