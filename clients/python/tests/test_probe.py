"""The attention probe against eager ``output_attentions`` on tiny random models.

Every model is built here from a config (random weights, no downloads).  The
reference is the eager implementation's attention weights; the probe runs
with the model switched to SDPA (except Gemma2, which transformers refuses
to run under SDPA because of its logit soft-capping) and, in one test, with
a FlashAttention-style implementation that only ever sees the 2D padding
mask.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from ata_client.probe import (  # noqa: E402
    AttentionProbe,
    ImageSpan,
    ProbeError,
    find_decoder_layers,
    probe_attention,
    spans_from_token_id,
)

torch.set_num_threads(2)
ATOL = 1e-5
TRANSFORMERS_MAJOR = int(transformers.__version__.split(".")[0])


# ---------------------------------------------------------------------------------------------
# helpers


def eager_attentions(model: Any, inputs: dict[str, Any]) -> tuple[Any, tuple[torch.Tensor, ...]]:
    model.set_attn_implementation("eager")
    with torch.no_grad():
        out = model(**inputs, output_attentions=True, use_cache=False)
    assert out.attentions is not None and len(out.attentions) > 0
    return out, out.attentions


def use_sdpa(model: Any) -> None:
    model.set_attn_implementation("sdpa")
    text_cfg = model.config.get_text_config()
    assert text_cfg._attn_implementation == "sdpa"


@contextmanager
def count_sdpa_calls() -> Iterator[list[int]]:
    """Count calls of torch's scaled_dot_product_attention (what transformers' sdpa path calls)."""
    calls = [0]
    orig = torch.nn.functional.scaled_dot_product_attention

    def wrapped(*args: Any, **kwargs: Any) -> Any:
        calls[0] += 1
        return orig(*args, **kwargs)

    torch.nn.functional.scaled_dot_product_attention = wrapped
    try:
        yield calls
    finally:
        torch.nn.functional.scaled_dot_product_attention = orig


def assert_matches_eager(
    res: Any, attn: torch.Tensor, spans_abs: list[list[tuple[str, int, int, tuple[int, int]]]]
) -> None:
    """``attn`` is eager ``[B, H, S, S]``; ``spans_abs[b]`` lists (name, abs offset, count, grid) per row."""
    batch = attn.shape[0]
    for b in range(batch):
        q = int(res.query_positions[b])
        ref_row = attn[b, :, q, :].float()
        torch.testing.assert_close(res.row[b].float(), ref_row, atol=ATOL, rtol=0)
        cols = torch.cat([torch.arange(o, o + n) for _, o, n, _ in spans_abs[b]])
        ref_heads = ref_row[:, cols]
        torch.testing.assert_close(res.per_head[b].float(), ref_heads, atol=ATOL, rtol=0)
        torch.testing.assert_close(res.mean[b].float(), ref_heads.mean(0), atol=ATOL, rtol=0)
        for name, o, n, (gh, gw) in spans_abs[b]:
            ref = ref_row[:, o : o + n]
            torch.testing.assert_close(res.maps_per_head[name][b].float(), ref.reshape(-1, gh, gw), atol=ATOL, rtol=0)
            torch.testing.assert_close(res.maps[name][b].float(), ref.mean(0).reshape(gh, gw), atol=ATOL, rtol=0)
        assert int(res.span_offsets[b, 0]) == spans_abs[b][0][1]


def generate_style_position_ids(attention_mask: torch.Tensor) -> torch.Tensor:
    pos = attention_mask.long().cumsum(-1) - 1
    return pos.masked_fill(attention_mask == 0, 1)


# ---------------------------------------------------------------------------------------------
# models


def llama_gqa(layers: int = 4) -> Any:
    cfg = transformers.LlamaConfig(
        vocab_size=128,
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=layers,
        num_attention_heads=8,
        num_key_value_heads=2,  # grouped-query attention, 4 query heads per KV head
        max_position_embeddings=256,
        pad_token_id=0,
        bos_token_id=1,
        eos_token_id=None,
    )
    torch.manual_seed(0)
    return transformers.LlamaForCausalLM._from_config(cfg, attn_implementation="eager").eval()


def qwen3_qk_norm() -> Any:
    cfg = transformers.Qwen3Config(
        vocab_size=128,
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=3,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=32,  # != hidden/heads, with q_norm/k_norm over head_dim
        max_position_embeddings=256,
        pad_token_id=0,
    )
    torch.manual_seed(1)
    model = transformers.Qwen3ForCausalLM._from_config(cfg, attn_implementation="eager").eval()
    with torch.no_grad():  # make the norms matter
        for layer in model.model.layers:
            layer.self_attn.q_norm.weight.uniform_(0.5, 1.5)
            layer.self_attn.k_norm.weight.uniform_(0.5, 1.5)
    return model


IMG_TOKEN = 299
TOKENS_PER_IMAGE = 16  # SigLIP 32x32 image, 8x8 patches -> 4x4 grid


def paligemma(text: str = "gemma") -> Any:
    vision = transformers.SiglipVisionConfig(
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=32,
        patch_size=8,
        vision_use_head=False,
    )
    common = dict(
        vocab_size=300,
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=4,
        num_attention_heads=4,
        num_key_value_heads=1,  # multi-query attention, as in PaliGemma / pi0-FAST
        head_dim=32,
        max_position_embeddings=256,
        pad_token_id=0,
    )
    if text == "gemma":
        text_cfg = transformers.GemmaConfig(**common)
    else:  # PaliGemma2: Gemma2 decoder with soft-capping, query_pre_attn_scalar, alternating sliding window
        text_cfg = transformers.Gemma2Config(
            **common,
            query_pre_attn_scalar=24,
            sliding_window=12,
            attn_logit_softcapping=2.0,
            final_logit_softcapping=None,
        )
    cfg = transformers.PaliGemmaConfig(
        vision_config=vision,
        text_config=text_cfg,
        image_token_index=IMG_TOKEN,
        projection_dim=64,
        hidden_size=64,
        vocab_size=300,
    )
    torch.manual_seed(2)
    model = transformers.PaliGemmaForConditionalGeneration._from_config(cfg, attn_implementation="eager").eval()
    if text != "gemma":
        with torch.no_grad():  # logits of a few units, so that the soft-cap (2.0) bites
            for layer in model.model.language_model.layers:
                layer.self_attn.q_proj.weight.mul_(20.0)
    return model


def paligemma_inputs(pads: list[int], cameras: int = 2, text_len: int = 9, suffix: int = 3) -> dict[str, Any]:
    """pi0-FAST-like prefix: [pad]* + camera images (16 tokens each) + BOS + prompt + '\\n', then a suffix."""
    g = torch.Generator().manual_seed(3)
    rows, masks, types = [], [], []
    seq = max(pads) + cameras * TOKENS_PER_IMAGE + 1 + text_len + suffix
    for p in pads:
        real = seq - p
        body = torch.cat(
            [
                torch.full((cameras * TOKENS_PER_IMAGE,), IMG_TOKEN),
                torch.tensor([2]),
                torch.randint(3, 290, (real - cameras * TOKENS_PER_IMAGE - 1,), generator=g),
            ]
        )
        rows.append(torch.cat([torch.zeros(p, dtype=torch.long), body]))
        masks.append(torch.cat([torch.zeros(p, dtype=torch.long), torch.ones(real, dtype=torch.long)]))
        tt = torch.zeros(seq, dtype=torch.long)
        if suffix:
            tt[-suffix:] = 1
        types.append(tt)
    return dict(
        input_ids=torch.stack(rows),
        attention_mask=torch.stack(masks),
        token_type_ids=torch.stack(types),
        pixel_values=torch.randn(len(pads) * cameras, 3, 32, 32, generator=g),
    )


def openvla_inputs(model: Any, pads: list[int], n_img: int = 32, text_len: int = 10) -> dict[str, Any]:
    """OpenVLA/Prismatic layout: BOS, then patch embeddings spliced in at positions 1..n_img, then the prompt."""
    g = torch.Generator().manual_seed(4)
    seq = max(pads) + 1 + n_img + text_len
    emb = model.get_input_embeddings()
    rows, masks = [], []
    for p in pads:
        real = seq - p
        ids = torch.cat(
            [torch.zeros(p, dtype=torch.long), torch.tensor([1]), torch.randint(2, 128, (real - 1,), generator=g)]
        )
        with torch.no_grad():
            e = emb(ids)
            e[p + 1 : p + 1 + n_img] = torch.randn(n_img, e.shape[-1], generator=g) * 0.5  # "projected patches"
        rows.append(e)
        masks.append(torch.cat([torch.zeros(p, dtype=torch.long), torch.ones(real, dtype=torch.long)]))
    return dict(inputs_embeds=torch.stack(rows), attention_mask=torch.stack(masks))


# ---------------------------------------------------------------------------------------------
# equality with eager attention


@pytest.mark.parametrize("position_ids", ["model_default", "generate_style"])
@pytest.mark.parametrize("layer", [0, 1, 3])
def test_llama_gqa_openvla_layout_left_padded(layer: int, position_ids: str) -> None:
    model = llama_gqa()
    inputs = openvla_inputs(model, pads=[0, 5])
    if position_ids == "generate_style":
        inputs["position_ids"] = generate_style_position_ids(inputs["attention_mask"])
    _, attn = eager_attentions(model, inputs)

    use_sdpa(model)
    spans = [
        ImageSpan(offset=1, count=16, grid=(4, 4), name="agentview"),
        ImageSpan(offset=17, count=16, grid=(2, 8), name="wrist"),
    ]
    with count_sdpa_calls() as calls:
        res = AttentionProbe(model, layer).run(inputs, spans)
    assert calls[0] == layer  # the model really ran SDPA, and only for layers 0..L-1
    assert res.layers_run == layer + 1 and res.early_exit
    assert res.num_heads == 8
    assert res.query_positions.tolist() == [inputs["attention_mask"].shape[1] - 1] * 2
    assert res.span_offsets.tolist() == [[1, 17], [6, 22]]  # left padding of 5 shifts the image tokens
    spans_abs = [[("agentview", p + 1, 16, (4, 4)), ("wrist", p + 17, 16, (2, 8))] for p in (0, 5)]
    assert_matches_eager(res, attn[layer], spans_abs)
    assert res.maps["agentview"].shape == (2, 4, 4) and res.maps_per_head["wrist"].shape == (2, 8, 2, 8)


def test_llama_no_padding_uses_is_causal_path() -> None:
    """No padding: SDPA gets no mask at all (is_causal); the probe builds the causal row itself."""
    model = llama_gqa()
    inputs = openvla_inputs(model, pads=[0, 0])
    _, attn = eager_attentions(model, inputs)
    use_sdpa(model)
    for layer in (0, 2):
        res = probe_attention(model, inputs, layer, [ImageSpan(offset=1, count=32, grid=(4, 8))])
        assert_matches_eager(res, attn[layer], [[("image", 1, 32, (4, 8))]] * 2)


@pytest.mark.parametrize("layer", [0, 1, 2])
def test_qwen3_qk_norm(layer: int) -> None:
    model = qwen3_qk_norm()
    g = torch.Generator().manual_seed(5)
    ids = torch.randint(1, 128, (2, 40), generator=g)
    mask = torch.ones_like(ids)
    mask[0, :3] = 0
    inputs = dict(input_ids=ids, attention_mask=mask)
    _, attn = eager_attentions(model, inputs)
    use_sdpa(model)
    res = AttentionProbe(model, layer).run(inputs, [ImageSpan(offset=2, count=25)])
    assert res.layers_run == layer + 1
    assert_matches_eager(res, attn[layer], [[("image", 5, 25, (5, 5))], [("image", 2, 25, (5, 5))]])


@pytest.mark.parametrize("layer", [0, 1, 3])
def test_paligemma_prefix_lm_sdpa(layer: int) -> None:
    """PaliGemma (SigLIP tower + Gemma decoder, MQA), two cameras, prefix-LM mask, left padding."""
    model = paligemma("gemma")
    name, _ = find_decoder_layers(model)
    assert name == "model.language_model.layers"  # not the SigLIP encoder layers
    inputs = paligemma_inputs(pads=[0, 4])
    _, attn = eager_attentions(model, inputs)

    use_sdpa(model)
    spans = [ImageSpan(offset=0, count=16, name="base"), ImageSpan(offset=16, count=16, name="wrist")]
    with count_sdpa_calls() as calls:
        res = AttentionProbe(model, layer).run(inputs, spans)
    # the SigLIP tower (2 layers) runs SDPA too, before the decoder
    assert calls[0] == 2 + layer
    assert res.layers_run == layer + 1
    assert res.num_heads == 4
    spans_abs = [[("base", p, 16, (4, 4)), ("wrist", p + 16, 16, (4, 4))] for p in (0, 4)]
    assert_matches_eager(res, attn[layer], spans_abs)

    # offsets from the placeholder tokens give the same spans
    found = spans_from_token_id(inputs["input_ids"], IMG_TOKEN, TOKENS_PER_IMAGE, names=["base", "wrist"])
    res2 = AttentionProbe(model, layer).run(inputs, found)
    assert res2.span_offsets.tolist() == res.span_offsets.tolist()
    torch.testing.assert_close(res2.per_head, res.per_head, atol=0, rtol=0)


def test_paligemma_bidirectional_prefix_query() -> None:
    """A query inside the prefix sees later prefix tokens (prefix-LM).

    Whether it also sees the suffix depends on the transformers version (5.x masks it; 4.57
    does so only in training, with labels); the probe follows the model's own mask either way.
    """
    model = paligemma("gemma")
    inputs = paligemma_inputs(pads=[0, 2])
    _, attn = eager_attentions(model, inputs)
    use_sdpa(model)
    seq = inputs["input_ids"].shape[1]
    prefix_end = seq - 3  # suffix of 3 tokens
    q = 20  # an image token of the second camera in row 0
    for layer in (0, 2):
        res = AttentionProbe(model, layer).run(inputs, [ImageSpan(offset=0, count=32, grid=(4, 8))], query_position=q)
        assert res.query_positions.tolist() == [q, q]
        row0 = res.row[0, 0]
        assert bool((row0[q + 1 : prefix_end] > 0).all())  # future prefix tokens attended
        suffix_seen = bool((attn[layer][0, :, q, prefix_end:] > 0).any())
        assert bool((row0[prefix_end:] > 0).any()) == suffix_seen
        assert_matches_eager(res, attn[layer], [[("image", 0, 32, (4, 8))], [("image", 2, 32, (4, 8))]])


@pytest.mark.parametrize("layer", [0, 1, 2, 3])
def test_paligemma2_gemma2_softcap_sliding_window(layer: int) -> None:
    """Gemma2 decoder: query_pre_attn_scalar scaling, logit soft-capping, sliding window (12) on even layers.

    transformers refuses SDPA for Gemma2 (soft-capping), so the model runs eager here; the
    probe still never reads attention weights from the model.
    """
    model = paligemma("gemma2")
    inputs = paligemma_inputs(pads=[0, 3], cameras=1, text_len=12)
    _, attn = eager_attentions(model, inputs)
    res = AttentionProbe(model, layer).run(inputs, [ImageSpan(offset=0, count=16)])
    assert res.layers_run == layer + 1
    n_keys = int((attn[layer][0, 0, -1] > 0).sum())
    assert int((res.row[0, 0] > 0).sum()) == n_keys
    if layer % 2 == 0 and TRANSFORMERS_MAJOR >= 5:  # sliding layer: only the last 12 keys (4.57 masks no window here)
        assert n_keys == 12
    assert_matches_eager(res, attn[layer], [[("image", 0, 16, (4, 4))], [("image", 3, 16, (4, 4))]])


def test_flash_style_mask_path() -> None:
    """An attention implementation that, like FlashAttention, gets only the 2D padding mask (or None).

    Mistral with a sliding window smaller than the sequence: the probe must build the causal +
    padding + window row itself.
    """
    from transformers import AttentionInterface
    from transformers.masking_utils import AttentionMaskInterface, flash_attention_mask

    seen: list[Any] = []

    def varlen_like(module, q, k, v, attention_mask, scaling=None, dropout=0.0, sliding_window=None, **kwargs):  # type: ignore[no-untyped-def]
        seen.append(None if attention_mask is None else tuple(attention_mask.shape))
        s = q.shape[2]
        k = k.repeat_interleave(module.num_key_value_groups, 1)
        v = v.repeat_interleave(module.num_key_value_groups, 1)
        i, j = torch.arange(s)[:, None], torch.arange(s)[None, :]
        keep = (j <= i)[None]
        if sliding_window:
            keep = keep & (j > i - sliding_window)
        if attention_mask is not None:
            keep = keep & attention_mask.bool()[:, None, :]
        out = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=keep[:, None], scale=scaling)
        return out.transpose(1, 2).contiguous(), None

    AttentionInterface.register("ata_varlen_like", varlen_like)
    AttentionMaskInterface.register("ata_varlen_like", flash_attention_mask)

    cfg = transformers.MistralConfig(
        vocab_size=128, hidden_size=64, intermediate_size=96, num_hidden_layers=3,
        num_attention_heads=4, num_key_value_heads=2, sliding_window=10, pad_token_id=0,
    )  # fmt: skip
    torch.manual_seed(6)
    model = transformers.MistralForCausalLM._from_config(cfg, attn_implementation="eager").eval()
    ids = torch.randint(1, 128, (2, 30), generator=torch.Generator().manual_seed(7))
    for pads in ([0, 0], [0, 3]):
        mask = torch.ones_like(ids)
        mask[1, : pads[1]] = 0
        inputs = dict(input_ids=ids, attention_mask=mask)
        _, attn = eager_attentions(model, inputs)
        model.set_attn_implementation("ata_varlen_like")
        for layer in (0, 2):
            seen.clear()
            res = AttentionProbe(model, layer).run(inputs, [ImageSpan(offset=1, count=9)])
            assert len(seen) == layer
            assert all(m is None or len(m) == 2 for m in seen)  # never a 4D mask
            assert int((res.row[0, 0] > 0).sum()) == 10
            spans_abs = [[("image", p + 1, 9, (3, 3))] for p in pads]
            assert_matches_eager(res, attn[layer], spans_abs)


# ---------------------------------------------------------------------------------------------
# early exit and capture


@pytest.mark.parametrize("layer", [0, 2, 5])
def test_early_exit_runs_only_l_plus_one_layers(layer: int) -> None:
    model = llama_gqa(layers=6)
    use_sdpa(model)
    inputs = openvla_inputs(model, pads=[0, 2])
    entered, finished, tail = [], [], []
    handles = []
    for i, dec_layer in enumerate(model.model.layers):
        handles.append(dec_layer.register_forward_pre_hook(lambda m, a, i=i: entered.append(i)))
        handles.append(dec_layer.register_forward_hook(lambda m, a, o, i=i: finished.append(i)))
    handles.append(model.model.norm.register_forward_hook(lambda m, a, o: tail.append("norm")))
    handles.append(model.lm_head.register_forward_hook(lambda m, a, o: tail.append("lm_head")))
    try:
        probe = AttentionProbe(model, layer)
        spans = [ImageSpan(offset=1, count=32, grid=(4, 8))]
        res = probe.run(inputs, spans)
        assert entered == list(range(layer + 1))  # L + 1 decoder layers ran (layer L up to its attention input)
        assert finished == list(range(layer))  # layer L itself did not finish
        assert tail == []  # no final norm, no LM head
        assert res.layers_run == layer + 1 and res.early_exit and res.output is None

        entered.clear(), finished.clear()
        full = probe.run(inputs, spans, early_exit=False)
        assert entered == list(range(6)) and finished == list(range(6)) and tail == ["norm", "lm_head"]
        assert (
            full.layers_run == 6
            and not full.early_exit
            and full.output.logits.shape[:2] == inputs["attention_mask"].shape
        )
        torch.testing.assert_close(full.per_head, res.per_head, atol=0, rtol=0)
    finally:
        for h in handles:
            h.remove()
    # nothing is left hooked on the model
    assert all(len(m._forward_pre_hooks) == 0 and len(m._forward_hooks) == 0 for m in model.modules())


def test_capture_during_generate() -> None:
    """capture() records the prefill pass of generate() and ignores the decode steps."""
    model = llama_gqa()
    use_sdpa(model)
    g = torch.Generator().manual_seed(8)
    ids = torch.randint(2, 128, (2, 30), generator=g)
    mask = torch.ones_like(ids)
    mask[0, :4] = 0
    ids[0, :4] = 0
    spans = [ImageSpan(offset=1, count=16)]
    probe = AttentionProbe(model, 2)
    with probe.capture(spans) as cap:
        out = model.generate(input_ids=ids, attention_mask=mask, max_new_tokens=3, do_sample=False, pad_token_id=0)
    assert out.shape == (2, 33)
    assert len(cap.results) == 1
    # generate uses position_ids = cumsum(mask) - 1
    inputs = dict(input_ids=ids, attention_mask=mask, position_ids=generate_style_position_ids(mask))
    _, attn = eager_attentions(model, inputs)
    assert_matches_eager(cap.result, attn[2], [[("image", 5, 16, (4, 4))], [("image", 1, 16, (4, 4))]])


# ---------------------------------------------------------------------------------------------
# errors


def test_errors() -> None:
    model = llama_gqa(layers=2)
    use_sdpa(model)
    inputs = openvla_inputs(model, pads=[0, 0], n_img=16)
    with pytest.raises(ProbeError, match="out of range"):
        AttentionProbe(model, 2)
    assert AttentionProbe(model, -1).layer == 1
    with pytest.raises(ProbeError, match="exceeds"):
        probe_attention(model, inputs, 0, [ImageSpan(offset=20, count=16)])
    with pytest.raises(ProbeError, match="square"):
        probe_attention(model, inputs, 0, [ImageSpan(offset=1, count=15)])
    with pytest.raises(ProbeError, match="grid"):
        probe_attention(model, inputs, 0, [ImageSpan(offset=1, count=16, grid=(3, 4))])
    with pytest.raises(ProbeError, match="offsets for a batch"):
        probe_attention(model, inputs, 0, [ImageSpan(offset=(1, 1, 1), count=16)])
    # an error raised inside the hook leaves no hooks behind
    assert all(len(m._forward_pre_hooks) == 0 for m in model.modules())


# ---------------------------------------------------------------------------------------------
# a wider set of decoder families (each: eager reference, probe under SDPA where transformers allows it)

_TEXT = dict(
    vocab_size=128, hidden_size=64, intermediate_size=96, num_hidden_layers=3,
    num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=256, pad_token_id=0,
)  # fmt: skip

ZOO: dict[str, dict[str, Any]] = {
    "mistral": dict(sliding_window=12),  # sliding window below the sequence length
    "qwen2": dict(use_sliding_window=True, sliding_window=12, max_window_layers=1),
    "gemma": dict(head_dim=16),
    "gemma3_text": dict(head_dim=16, sliding_window=12, query_pre_attn_scalar=20),  # q/k norms, local/global RoPE
    "phi3": dict(),  # fused qkv_proj
    "olmo2": dict(),  # q/k norm over all heads, before the head split
    "cohere": dict(use_qk_norm=True),  # q/k norm weights shaped [heads, head_dim]
    "phi": dict(),  # partial rotary (rotary_ndims), q/k split in the attention
    "stablelm": dict(qk_layernorm=True),  # one LayerNorm per head, partial rotary
    "granite": dict(attention_multiplier=0.3),  # scaling from the config, not 1/sqrt(d)
    "gpt_oss": dict(num_local_experts=4, num_experts_per_tok=2, sliding_window=12, head_dim=16),  # attention sinks
}


@pytest.mark.parametrize("model_type", list(ZOO))
def test_decoder_zoo(model_type: str) -> None:
    try:
        cfg = transformers.AutoConfig.for_model(model_type, **{**_TEXT, **ZOO[model_type]})
    except (KeyError, ValueError) as e:  # model type unknown to this transformers version
        pytest.skip(f"{model_type}: {e}")
    torch.manual_seed(9)
    try:
        model = transformers.AutoModelForCausalLM.from_config(cfg, attn_implementation="eager").eval()
    except Exception as e:
        pytest.skip(f"{model_type}: this transformers version cannot build it: {e}")
    g = torch.Generator().manual_seed(10)
    ids = torch.randint(1, 128, (2, 30), generator=g)
    mask = torch.ones_like(ids)
    mask[1, :4] = 0
    inputs = dict(input_ids=ids, attention_mask=mask)
    _, attn = eager_attentions(model, inputs)
    try:
        use_sdpa(model)
    except ValueError:  # e.g. gpt-oss / Gemma2: transformers has no SDPA path; stay eager
        model.set_attn_implementation("eager")
    spans_abs = [[("image", 1, 16, (4, 4))], [("image", 5, 16, (4, 4))]]
    for layer in (0, 2):
        res = AttentionProbe(model, layer).run(inputs, [ImageSpan(offset=1, count=16)])
        assert res.layers_run == layer + 1
        assert_matches_eager(res, attn[layer], spans_abs)


def test_llava_and_gemma3_multimodal() -> None:
    """Two more image-in-sequence layouts: LLaVA (CLIP + Llama) and Gemma3 (SigLIP + Gemma3)."""
    vision = dict(
        hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, image_size=32, patch_size=8
    )
    text = dict(
        vocab_size=300, hidden_size=64, intermediate_size=96, num_hidden_layers=3, num_attention_heads=4,
        num_key_value_heads=2, head_dim=16, max_position_embeddings=256, pad_token_id=0,
    )  # fmt: skip
    g = torch.Generator().manual_seed(11)
    cases = []
    llava = transformers.LlavaConfig(
        vision_config=transformers.CLIPVisionConfig(**vision, projection_dim=32),
        text_config=transformers.LlamaConfig(**text),
        image_token_index=IMG_TOKEN, vision_feature_layer=-1, projector_hidden_act="gelu",
    )  # fmt: skip
    ids = torch.cat(
        [
            torch.ones(2, 1, dtype=torch.long),
            torch.full((2, 16), IMG_TOKEN),
            torch.randint(2, 290, (2, 8), generator=g),
        ],
        1,
    )
    cases.append(
        (
            llava,
            dict(
                input_ids=ids, pixel_values=torch.randn(2, 3, 32, 32, generator=g), attention_mask=torch.ones_like(ids)
            ),
            16,
        )
    )
    gemma3 = transformers.Gemma3Config(
        vision_config=transformers.SiglipVisionConfig(**vision),
        text_config=transformers.Gemma3TextConfig(**text, sliding_window=8, query_pre_attn_scalar=16),
        mm_tokens_per_image=4, image_token_index=IMG_TOKEN, boi_token_index=297, eoi_token_index=298,
    )  # fmt: skip
    ids = torch.cat(
        [torch.full((2, 1), 2), torch.full((2, 4), IMG_TOKEN), torch.randint(3, 290, (2, 8), generator=g)], 1
    )
    inputs = dict(
        input_ids=ids, pixel_values=torch.randn(2, 3, 32, 32, generator=g),
        attention_mask=torch.ones_like(ids), token_type_ids=(ids == IMG_TOKEN).long(),
    )  # fmt: skip
    cases.append((gemma3, inputs, 4))
    for cfg, inputs, n in cases:
        torch.manual_seed(12)
        model = transformers.AutoModelForImageTextToText.from_config(cfg, attn_implementation="eager").eval()
        assert find_decoder_layers(model)[0] == "model.language_model.layers"
        _, attn = eager_attentions(model, inputs)
        use_sdpa(model)
        spans = spans_from_token_id(inputs["input_ids"], IMG_TOKEN, n)
        for layer in (0, 2):
            res = AttentionProbe(model, layer).run(inputs, spans)
            side = int(n**0.5)
            assert_matches_eager(res, attn[layer], [[("image0", 1, n, (side, side))]] * 2)
