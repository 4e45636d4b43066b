"""The probe on the failure classes of earlier versions, the self-check and its refusals.

Each family is built tiny in code (``registry_walk.tiny_config``: 2-4 layers picked to cover every
kind of layer the family has) with values that make the feature bite, and compared on every
layer with eager ``output_attentions`` (batch of 2, one row left-padded).
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from typing import Any

import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

import registry_walk  # noqa: E402

from ata_client.probe import AttentionProbe, ImageSpan, ProbeError  # noqa: E402

torch.set_num_threads(1)

# (model type, config values that make the feature bite, what it exercises)
CLASSES: list[tuple[str, dict[str, Any], str]] = [
    (
        "llama4_text",
        {"floor_scale": 2, "attn_scale": 0.5},
        "NoPE layers, L2 q/k norm after RoPE, attention temperature",
    ),
    ("smollm3", {}, "per-layer use_rope (no_rope_layers)"),
    ("cohere2", {}, "RoPE on sliding layers only"),
    ("exaone4", {}, "RoPE on sliding layers only, q/k norms"),
    ("olmo", {"clip_qkv": 0.05}, "q/k/v clamped after the projection"),
    ("olmoe", {"clip_qkv": 0.05}, "clamped q/k/v, q/k norm over all heads"),
    ("olmo2", {}, "q/k norm over all heads, before the head split"),
    ("gpt_oss", {}, "attention sinks in the softmax"),
    ("granite_swa", {}, "sinks applied after the softmax (eager weights without them)"),
    ("gemma2", {"attn_logit_softcapping": 1.0}, "logit soft-capping"),
    ("phi3", {"partial_rotary_factor": 0.5}, "fused qkv, partial rotary"),
    ("qwen3_vl", {}, "multimodal RoPE (text only here)"),
    ("deepseek_v3", {}, "multi-head latent attention"),
]


@pytest.mark.parametrize("model_type,extra,what", CLASSES, ids=[c[0] for c in CLASSES])
def test_failure_classes_are_exact(model_type: str, extra: dict[str, Any], what: str) -> None:
    if model_type not in transformers.models.auto.configuration_auto.CONFIG_MAPPING_NAMES:
        pytest.skip(f"{model_type} is not in transformers {transformers.__version__}")
    registry = "image-text-to-text" if model_type == "qwen3_vl" else "causal-lm"
    v = registry_walk.walk_one(model_type, registry, extra)
    if v.verdict == "skipped":
        pytest.skip(f"{model_type} ({what}): {v.detail}")
    assert v.verdict != "wrong", (what, v)
    if v.verdict == "refused" and int(transformers.__version__.split(".")[0]) < 5:
        # transformers 4.x: some families (OLMoE) still have their own attention classes that call
        # no attention function; the recomputation refuses what it cannot reproduce (clip_qkv)
        assert "ProbeError" in v.detail, v
        return
    assert v.verdict == "exact", (what, v)
    assert v.max_error is not None and v.max_error <= 1e-5


# ---------------------------------------------------------------------------------------------
# the self-check


def tiny_llama(layers: int = 3) -> Any:
    cfg = transformers.LlamaConfig(
        vocab_size=128, hidden_size=64, intermediate_size=96, num_hidden_layers=layers,
        num_attention_heads=4, num_key_value_heads=2, pad_token_id=0,
    )  # fmt: skip
    torch.manual_seed(0)
    return transformers.LlamaForCausalLM._from_config(cfg, attn_implementation="sdpa").eval()


def llama_inputs() -> dict[str, Any]:
    ids = torch.randint(1, 128, (2, 20), generator=torch.Generator().manual_seed(1))
    mask = torch.ones_like(ids)
    mask[1, :3] = 0
    return {"input_ids": ids, "attention_mask": mask}


class HiddenScaleAttention(torch.nn.Module):
    """Wraps a Llama attention: scales the query inside, and computes attention itself (no
    transformers attention function), so the probe can only recompute, and gets it wrong."""

    def __init__(self, inner: Any) -> None:
        super().__init__()
        self.inner = inner
        self.q_proj, self.k_proj = inner.q_proj, inner.k_proj
        self.config, self.head_dim, self.layer_idx = inner.config, inner.head_dim, inner.layer_idx
        self.num_key_value_groups, self.scaling, self.is_causal = inner.num_key_value_groups, inner.scaling, True

    def forward(self, hidden_states: Any, position_embeddings: Any, attention_mask: Any = None, **kwargs: Any) -> Any:
        from transformers.models.llama.modeling_llama import apply_rotary_pos_emb, repeat_kv

        b, s, _ = hidden_states.shape
        shape = (b, s, -1, self.head_dim)
        q = 50.0 * self.q_proj(hidden_states).view(shape).transpose(1, 2)
        k = self.k_proj(hidden_states).view(shape).transpose(1, 2)
        v = self.inner.v_proj(hidden_states).view(shape).transpose(1, 2)
        q, k = apply_rotary_pos_emb(q, k, *position_embeddings)
        k, v = repeat_kv(k, self.num_key_value_groups), repeat_kv(v, self.num_key_value_groups)
        logits = q @ k.transpose(-1, -2) * self.scaling
        if attention_mask is not None:
            m = attention_mask
            logits = logits.masked_fill(~m, -1e30) if m.dtype == torch.bool else logits + m
        else:
            logits = logits + torch.full((s, s), -1e30).triu(1)
        w = torch.softmax(logits, dim=-1)
        out = (w @ v).transpose(1, 2).reshape(b, s, -1)
        return self.inner.o_proj(out), w


def test_verify_passes_and_costs_two_short_passes() -> None:
    model = tiny_llama()
    probe = AttentionProbe(model, 1)
    rep = probe.verify(llama_inputs(), layers=[0, 1, 2])
    assert rep.ok, rep.message()
    assert set(rep.errors) == {0, 1, 2} and max(rep.errors.values()) < 1e-5
    assert rep.layers_run == 6  # 3 layers in the probe pass + 3 in the eager pass
    assert model.config._attn_implementation == "sdpa"  # switched back after the eager pass
    assert rep.family == "llama" and "matches" in rep.message()
    probe.run(llama_inputs(), [ImageSpan(offset=1, count=9)])  # still serves


def test_verify_refuses_a_wrong_layer() -> None:
    model = tiny_llama()
    model.model.layers[1].self_attn = HiddenScaleAttention(model.model.layers[1].self_attn)
    probe = AttentionProbe(model, 1)
    res = probe.run(llama_inputs(), [])
    assert res.method == "recomputed"  # the module bypasses the attention functions
    rep = probe.verify(llama_inputs(), layers=[0, 1, 2])
    assert not rep.ok and rep.errors[0] < 1e-5 and rep.errors[2] < 1e-5 and rep.errors[1] > 1e-2
    msg = rep.message()
    assert "llama" in msg and "layer 1" in msg and "max error" in msg
    with pytest.raises(ProbeError, match="layer 1"):
        rep.raise_if_failed()
    with pytest.raises(ProbeError, match=r"refused after the self-check.*layer 1"):
        probe.run(llama_inputs(), [])
    # other layers keep working
    AttentionProbe(model, 2).run(llama_inputs(), [])


def test_recompute_refuses_what_it_cannot_reproduce() -> None:
    model = tiny_llama()
    wrapped = HiddenScaleAttention(model.model.layers[0].self_attn)
    wrapped.clip_qkv = 0.5  # type: ignore[assignment]
    model.model.layers[0].self_attn = wrapped
    with pytest.raises(ProbeError, match="clip_qkv"):
        AttentionProbe(model, 0).run(llama_inputs(), [])


def test_explicit_layers_refused_cleanly() -> None:
    model = tiny_llama()
    with pytest.raises(ProbeError, match="self-attention module"):
        AttentionProbe(model, 0, layers=torch.nn.ModuleList([torch.nn.Linear(2, 2)]))
    with pytest.raises(ProbeError, match="ModuleList"):
        AttentionProbe(model, 0, layers=model.model.layers[0])  # type: ignore[arg-type]
    with pytest.raises(ProbeError, match="out of range"):
        AttentionProbe(model, 5, layers=model.model.layers)
    mamba = transformers.AutoModelForCausalLM.from_config(
        registry_walk.tiny_config("mamba"), attn_implementation="eager"
    )
    with pytest.raises(ProbeError, match="mamba"):
        AttentionProbe(mamba, 0)
    with pytest.raises(ProbeError, match="mamba"):
        AttentionProbe(mamba, 0, layers=mamba.backbone.layers)
