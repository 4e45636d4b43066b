"""The attention row of the query token: from the query/key a model hands to its attention function
(the exact path), or recomputed from a layer's parameters (the fallback for modules that bypass
transformers' attention functions)."""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import nn

from ._intercept import AttentionCall, eager_function_of
from ._types import ProbeError


def _head_dim(attn: nn.Module) -> int:
    hd = getattr(attn, "head_dim", None)
    if isinstance(hd, int) and hd > 0:
        return hd
    cfg = getattr(attn, "config", None)
    hd = getattr(cfg, "head_dim", None) if cfg is not None else None
    if isinstance(hd, int) and hd > 0:
        return hd
    if cfg is not None:
        return int(cfg.hidden_size // cfg.num_attention_heads)
    raise ProbeError(f"{type(attn).__name__}: cannot tell the head dimension")


def _project_qk(attn: Any, x_q: torch.Tensor, x_k: torch.Tensor, head_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat projections ``[B, Sq, Hq*hd]`` and ``[B, Sk, Hkv*hd]`` (before norms)."""
    if hasattr(attn, "q_proj") and hasattr(attn, "k_proj"):
        return attn.q_proj(x_q), attn.k_proj(x_k)
    # fused projection (Phi-3 layout: [q | k | v] along the output features)
    qkv_proj = attn.qkv_proj
    cfg = attn.config
    n_q = int(getattr(attn, "num_heads", None) or cfg.num_attention_heads)
    n_kv = int(getattr(attn, "num_key_value_heads", None) or cfg.num_key_value_heads)
    qs, ks = n_q * head_dim, n_kv * head_dim
    w, b = qkv_proj.weight, qkv_proj.bias
    q = nn.functional.linear(x_q, w[:qs], None if b is None else b[:qs])
    k = nn.functional.linear(x_k, w[qs : qs + ks], None if b is None else b[qs : qs + ks])
    return q, k


def _qk_norm(attn: nn.Module, which: str) -> nn.Module | None:
    for name in (f"{which}_norm", f"{which}_layernorm"):
        norm = getattr(attn, name, None)
        if isinstance(norm, nn.Module):
            return norm
    return None


def _apply_norm(norm: nn.Module | None, flat: torch.Tensor, head_dim: int) -> torch.Tensor:
    """Apply q_norm/k_norm (if any) to ``[B, S, H*hd]``; return ``[B, H, S, hd]``."""
    b, s, f = flat.shape
    heads = flat.view(b, s, f // head_dim, head_dim)
    if norm is None:
        return heads.transpose(1, 2)
    weight = getattr(norm, "weight", None)
    if isinstance(weight, torch.Tensor) and weight.dim() == 1 and weight.numel() == f and f != head_dim:
        # OLMo2: one norm over all heads, before splitting them
        return norm(flat).view(b, s, f // head_dim, head_dim).transpose(1, 2)
    if isinstance(weight, torch.Tensor) and weight.dim() == 2:
        # Cohere: weight [H, hd], applied on [B, S, H, hd]
        return norm(heads).transpose(1, 2)
    # Qwen3 / Gemma3: over head_dim (layout-agnostic); StableLM: one norm per head along dim 1 of [B, H, S, hd]
    return norm(heads.transpose(1, 2))


def _select_positions(t: torch.Tensor, q_pos: torch.Tensor, batch: int) -> torch.Tensor:
    """Pick the query positions out of cos/sin laid out ``[..., S, d]``."""
    if bool((q_pos == q_pos[0]).all()):
        p = int(q_pos[0])
        return t[..., p : p + 1, :]
    if t.dim() != 3:
        raise ProbeError("per-row query positions need (cos, sin) shaped [B, S, d]")
    t = t.expand(batch, -1, -1)
    return t[torch.arange(batch, device=t.device), q_pos.to(t.device)].unsqueeze(1)


def _rotary_fn(attn: nn.Module) -> Callable[..., Any]:
    module = sys.modules.get(type(attn).__module__)
    fn: Callable[..., Any] | None = getattr(module, "apply_rotary_pos_emb", None)
    if fn is None:  # the usual rotate-half RoPE
        from transformers.models.llama.modeling_llama import apply_rotary_pos_emb

        fn = apply_rotary_pos_emb
    return fn


def _apply_rotary(
    fn: Callable[..., Any],
    q: torch.Tensor,
    k: torch.Tensor,
    cos: torch.Tensor,
    sin: torch.Tensor,
    q_pos: torch.Tensor,
    batch: int,
    head_dim: int,
    rotary_ndims: int | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotate q (at the query positions) and k (all positions) with the model's own function.

    Attention modules that split partial rotary themselves (``rotary_ndims``:
    Phi, StableLM, Persimmon) rotate the leading dims and pass the rest;
    elsewhere (GLM, Phi-3) the model's function handles it.
    """
    cos_q, sin_q = _select_positions(cos, q_pos, batch), _select_positions(sin, q_pos, batch)
    if isinstance(rotary_ndims, int) and 0 < rotary_ndims < head_dim:
        rd = rotary_ndims
        q_rot = fn(q[..., :rd], q[..., :rd], cos_q, sin_q)[0]
        k_rot = fn(k[..., :rd], k[..., :rd], cos, sin)[1]
        return torch.cat([q_rot, q[..., rd:]], dim=-1), torch.cat([k_rot, k[..., rd:]], dim=-1)
    return fn(q, q, cos_q, sin_q)[0], fn(k, k, cos, sin)[1]


_MISSING = object()


def _sliding_window(attn: nn.Module, layer_idx: int, bound: Mapping[str, Any]) -> int | None:
    w = bound.get("sliding_window", None)
    if isinstance(w, (tuple, list)) and w:
        w = w[0]
    if isinstance(w, int):
        return w if w > 0 else None
    w = getattr(attn, "sliding_window", _MISSING)
    if w is not _MISSING:
        return w if isinstance(w, int) and w > 0 else None
    cfg = getattr(attn, "config", None)
    if cfg is None:
        return None
    layer_types = getattr(cfg, "layer_types", None)
    if layer_types is not None and layer_idx < len(layer_types):
        return getattr(cfg, "sliding_window", None) if layer_types[layer_idx] == "sliding_attention" else None
    if getattr(cfg, "use_sliding_window", True) is False:
        return None
    w = getattr(cfg, "sliding_window", None)
    return w if isinstance(w, int) and w > 0 else None


def _mask_bias(
    attn: nn.Module,
    layer_idx: int,
    bound: Mapping[str, Any],
    keep_2d: torch.Tensor | None,
    q_pos: torch.Tensor,
    batch: int,
    seq: int,
    dtype: torch.dtype,
    device: torch.device,
    causal: bool | None = None,
) -> torch.Tensor:
    """Additive mask ``[B, 1 or H, S]`` for the query row (0 or -inf, or the model's own float mask).

    Without a 4D mask the row is causal when ``causal`` (default: the module's ``is_causal``) and
    windowed by the layer's sliding window."""
    mask = bound.get("attention_mask", None)
    if isinstance(mask, torch.Tensor) and mask.dim() == 4:
        m = mask.expand(batch, -1, -1, -1)
        rows = q_pos.to(m.device) if m.shape[-2] > 1 else torch.zeros_like(q_pos, device=m.device)
        r = m[torch.arange(batch, device=m.device), :, rows, :seq]  # [B, Hm, S]
        r = r.to(device)
        if r.dtype == torch.bool:
            return torch.zeros(r.shape, dtype=dtype, device=device).masked_fill(~r, float("-inf"))
        return r.to(dtype)
    if isinstance(mask, torch.Tensor) and mask.dim() == 2 and mask.shape[-1] >= seq:
        keep = mask[:, :seq].to(device).bool()
    elif keep_2d is not None:
        keep = keep_2d.to(device).bool()
    else:
        keep = torch.ones(batch, seq, dtype=torch.bool, device=device)
    keep = keep.expand(batch, seq)
    j = torch.arange(seq, device=device)[None, :]
    qp = q_pos.to(device)[:, None]
    if causal is None:
        causal = bool(getattr(attn, "is_causal", True))
    if causal:
        keep = keep & (j <= qp)
    window = _sliding_window(attn, layer_idx, bound)
    if window is not None:
        keep = keep & (j > qp - window)
    return torch.zeros(keep.shape, dtype=dtype, device=device).masked_fill(~keep, float("-inf"))[:, None, :]


def _mask_row(
    attn: nn.Module,
    layer_idx: int,
    call: AttentionCall,
    q_pos: torch.Tensor,
    keep_2d: torch.Tensor | None,
    batch: int,
    sk: int,
    dtype: torch.dtype,
    device: torch.device,
) -> torch.Tensor:
    """The additive mask row ``[B, 1 or H, Sk]`` of the query (``-inf`` where masked)."""
    kw = call.arguments
    bound = {"attention_mask": call.attention_mask, "sliding_window": kw.get("sliding_window", None)}
    causal = kw.get("is_causal", None)
    return _mask_bias(
        attn, layer_idx, bound, keep_2d, q_pos, batch, sk, dtype, device, None if causal is None else bool(causal)
    )


def _eager_on_row(
    eager: Callable[..., Any],
    module: nn.Module,
    call: AttentionCall,
    q_pos: torch.Tensor,
    mask: torch.Tensor,
    dtype: torch.dtype,
) -> torch.Tensor | None:
    """The model's own eager function on the query row alone: ``[B, Hq, Sk]`` weights, or None.

    Tensors laid out per query (``[B, H, Sq, ...]``: the mask, an expanded sink, a position bias)
    are cut to the query's row; the mask is the additive row (the minimum float where masked, as
    transformers' eager masks are)."""
    query = call.query
    batch, _, sq, _ = query.shape
    bidx = torch.arange(batch, device=query.device)
    qp = q_pos.to(query.device)

    def row_of(t: Any) -> Any:
        if isinstance(t, torch.Tensor) and t.dim() == 4 and t.shape[2] == sq and sq > 1 and t is not call.key:
            e = t.expand(batch, -1, -1, -1)
            return e[bidx, :, qp].unsqueeze(2)
        return t

    m = mask.to(dtype).clamp(min=torch.finfo(dtype).min)[:, :, None, :]  # [B, 1 or H, 1, Sk]
    args = list(call.args)
    kwargs = dict(call.kwargs)
    q1 = query[bidx, :, qp].unsqueeze(2).to(dtype)
    k, v = call.key.to(dtype), call.value.to(dtype) if isinstance(call.value, torch.Tensor) else call.value
    args[:3] = [q1, k, v]
    if len(args) > 3:
        args[3] = m
    else:
        kwargs["attention_mask"] = m
    args[4:] = [row_of(a) for a in args[4:]]
    kwargs = {name: row_of(a) for name, a in kwargs.items()}
    if "dropout" in kwargs:
        kwargs["dropout"] = 0.0
    # keyword arguments the model passed to another implementation (sdpa: is_causal, ...) are
    # absorbed by the eager function's **kwargs
    try:
        out = eager(module, *args, **kwargs)
    except Exception:
        return None
    w = out[1] if isinstance(out, (tuple, list)) and len(out) > 1 else None
    if not isinstance(w, torch.Tensor) or w.dim() != 4 or w.shape[0] != batch or w.shape[2] != 1:
        return None
    return w[:, :, 0, :].to(dtype)


def row_from_call(
    attn: nn.Module,
    layer_idx: int,
    call: AttentionCall,
    q_pos: torch.Tensor,
    keep_2d: torch.Tensor | None,
) -> torch.Tensor:
    """Softmaxed row ``[B, Hq, Sk]`` from what the model passed to its attention function.

    ``query`` ``[B, Hq, Sq, d]`` and ``key`` ``[B, Hkv, Sk, d]`` are the model's own, after every
    model-specific step (projections, q/k norms, RoPE or none, clipping, temperature).  The row
    is the model's own eager attention function (its file's ``eager_attention_forward``: sinks,
    soft-caps, biases as that model does them) run on the query row alone, in float32, with the
    mask row the model gave (or, for FlashAttention-style calls with a 2D mask or none, the
    causal + padding + sliding-window row).  Without an eager function (or if it does not take a
    single row) the function's usual part is done here: scaling (``scaling``, else ``d**-0.5``
    as SDPA), soft-capping (``softcap``), an additive ``position_bias``, the mask, GQA/MQA head
    grouping and attention sinks (``s_aux``).
    """
    query, key = call.query, call.key
    if not isinstance(query, torch.Tensor) or not isinstance(key, torch.Tensor) or query.dim() != 4 or key.dim() != 4:
        raise ProbeError(
            f"attention function got query {tuple(getattr(query, 'shape', ()))} / key "
            f"{tuple(getattr(key, 'shape', ()))}, not 4D tensors"
        )
    batch, n_q, _, d = query.shape
    n_kv, sk = key.shape[1], key.shape[2]
    if key.shape[0] != batch:
        raise ProbeError(f"query {tuple(query.shape)} and key {tuple(key.shape)} do not pair")
    if n_q % n_kv:
        raise ProbeError(f"{n_q} query heads do not group over {n_kv} key/value heads")
    dtype = torch.float64 if query.dtype == torch.float64 else torch.float32
    mask = _mask_row(attn, layer_idx, call, q_pos, keep_2d, batch, sk, dtype, query.device)
    eager = eager_function_of(attn)
    if eager is not None:
        w = _eager_on_row(eager, attn, call, q_pos, mask, dtype)
        if w is not None and tuple(w.shape) == (batch, n_q, sk):
            return w
    if key.shape[-1] != d:
        raise ProbeError(f"query {tuple(query.shape)} and key {tuple(key.shape)} do not pair")
    kw = call.arguments
    bidx = torch.arange(batch, device=query.device)
    q = query[bidx, :, q_pos.to(query.device)]  # [B, Hq, d]
    groups = n_q // n_kv
    qg = q.to(dtype).reshape(batch, n_kv, groups, d)
    scaling = kw.get("scaling", None)
    if scaling is None:
        scaling = d**-0.5
    logits = torch.matmul(qg, key.to(dtype).transpose(-1, -2)) * float(scaling)  # [B, Hkv, g, Sk]
    logits = logits.reshape(batch, n_q, sk)
    softcap = kw.get("softcap", None)
    if softcap:
        logits = torch.tanh(logits / softcap) * softcap
    bias = kw.get("position_bias", None)
    if isinstance(bias, torch.Tensor) and bias.dim() == 4:
        b = bias.expand(batch, -1, -1, -1)
        rows = q_pos.to(b.device) if b.shape[-2] > 1 else torch.zeros_like(q_pos, device=b.device)
        logits = logits + b[torch.arange(batch, device=b.device), :, rows, :sk].to(logits.device, dtype)
    logits = logits + mask.to(logits.device)
    sinks = kw.get("s_aux", None)
    if not isinstance(sinks, torch.Tensor):
        sinks = getattr(attn, "sinks", None)
    if isinstance(sinks, torch.Tensor) and sinks.numel() == n_q:
        sink = sinks.to(logits.device, dtype).reshape(1, n_q, 1).expand(batch, -1, -1)
        return torch.softmax(torch.cat([logits, sink], dim=-1), dim=-1)[..., :sk]
    return torch.softmax(logits, dim=-1)


#: what makes a layer's math differ from the recomputation below (each of these is handled by
#: the exact path, which reads the model's own query/key): config or module attributes.
_RECOMPUTE_HAZARDS = (
    ("clip_qkv", "q/k/v clamped after the projection"),
    ("use_rope", "per-layer RoPE switch"),
    ("no_rope_layers", "layers without RoPE"),
    ("attn_temperature_tuning", "position-dependent query scale"),
    ("use_qk_norm", "q/k norm of its own kind"),
)


def recompute_row(
    attn: nn.Module,
    layer_idx: int,
    bound: Mapping[str, Any],
    q_pos: torch.Tensor,
    keep_2d: torch.Tensor | None,
    rotary_owner: nn.Module | None,
) -> torch.Tensor:
    """Softmaxed attention row ``[B, Hq, S]`` recomputed from the layer's parameters (the fallback).

    Used only when the attention module never calls transformers' attention functions.  Refuses
    (``ProbeError``) modules without q/k projections and the known cases it would get wrong.
    """
    if not (hasattr(attn, "q_proj") and hasattr(attn, "k_proj")) and not hasattr(attn, "qkv_proj"):
        raise ProbeError(
            f"{type(attn).__name__} calls no transformers attention function and has no q_proj/k_proj (or "
            "qkv_proj) to recompute its attention from"
        )
    cfg = getattr(attn, "config", None)
    for name, what in _RECOMPUTE_HAZARDS:
        for owner in (attn, cfg):
            value = getattr(owner, name, None) if owner is not None else None
            if value not in (None, False, 0, [], ()):
                raise ProbeError(
                    f"{type(attn).__name__} bypasses transformers' attention functions and has {name} ({what}), "
                    "which the recomputation cannot reproduce"
                )
    hidden = bound["hidden_states"]
    batch, seq, _ = hidden.shape
    head_dim = _head_dim(attn)
    bidx = torch.arange(batch, device=hidden.device)
    x_q = hidden[bidx, q_pos.to(hidden.device)].unsqueeze(1)  # [B, 1, D]

    q_flat, k_flat = _project_qk(attn, x_q, hidden, head_dim)
    q = _apply_norm(_qk_norm(attn, "q"), q_flat, head_dim)  # [B, Hq, 1, hd]
    k = _apply_norm(_qk_norm(attn, "k"), k_flat, head_dim)  # [B, Hkv, S, hd]
    n_q, n_kv = q.shape[1], k.shape[1]
    if n_q % n_kv:
        raise ProbeError(f"{n_q} query heads do not group over {n_kv} key/value heads")

    # Rotary embedding: the model's own (cos, sin) at the true positions, applied with its own function.
    pe = bound.get("position_embeddings", None)
    if pe is None:
        rope = getattr(attn, "rotary_emb", None) or getattr(rotary_owner, "rotary_emb", None)
        if rope is not None:
            pos = bound.get("position_ids", None)
            if pos is None:
                pos = torch.arange(seq, device=hidden.device)[None]
            pe = rope(hidden, pos)
    if pe is not None:
        if not (isinstance(pe, (tuple, list)) and len(pe) == 2):
            raise ProbeError(f"unsupported position_embeddings of type {type(pe).__name__}")
        cos, sin = pe
        try:
            q, k = _apply_rotary(
                _rotary_fn(attn), q, k, cos, sin, q_pos, batch, head_dim, getattr(attn, "rotary_ndims", None)
            )
        except (TypeError, RuntimeError, ValueError) as e:
            raise ProbeError(
                f"{type(attn).__name__}: the model's rotary function does not take (q, k, cos, sin): {e}"
            ) from e

    dtype = torch.float64 if hidden.dtype == torch.float64 else torch.float32
    scaling = getattr(attn, "scaling", None)
    if scaling is None:
        scalar = getattr(getattr(attn, "config", None), "query_pre_attn_scalar", None)
        scaling = (scalar if scalar else head_dim) ** -0.5
    groups = n_q // n_kv
    qg = q.to(dtype).reshape(batch, n_kv, groups, head_dim)  # query head h -> kv head h // groups
    logits = torch.matmul(qg, k.to(dtype).transpose(-1, -2)) * float(scaling)  # [B, Hkv, g, S]
    logits = logits.reshape(batch, n_q, seq)

    softcap = getattr(attn, "attn_logit_softcapping", None)
    if softcap is None:
        softcap = getattr(getattr(attn, "config", None), "attn_logit_softcapping", None)
    if softcap:
        logits = torch.tanh(logits / softcap) * softcap

    bias = bound.get("position_bias", None)
    if isinstance(bias, torch.Tensor) and bias.dim() == 4:
        b = bias.expand(batch, -1, -1, -1)
        rows = q_pos.to(b.device) if b.shape[-2] > 1 else torch.zeros_like(q_pos, device=b.device)
        logits = logits + b[torch.arange(batch, device=b.device), :, rows, :seq].to(logits.device, dtype)

    logits = logits + _mask_bias(attn, layer_idx, bound, keep_2d, q_pos, batch, seq, dtype, logits.device)

    sinks = getattr(attn, "sinks", None)
    if isinstance(sinks, torch.Tensor) and sinks.numel() == n_q:
        sink = sinks.to(logits.device, dtype).reshape(1, n_q, 1).expand(batch, -1, -1)
        return torch.softmax(torch.cat([logits, sink], dim=-1), dim=-1)[..., :seq]
    return torch.softmax(logits, dim=-1)


def left_padding(keep: torch.Tensor | None, batch: int, device: torch.device) -> torch.Tensor:
    """Number of leading padding tokens per row."""
    if keep is None:
        return torch.zeros(batch, dtype=torch.long, device=device)
    keep = keep.to(device).bool()
    return (keep.long().cumsum(-1) == 0).sum(-1)


def keep_from_4d(mask: Any, batch: int, seq: int) -> torch.Tensor | None:
    """Key padding from a 4D mask: a key is padding iff it may not attend to itself."""
    if not (isinstance(mask, torch.Tensor) and mask.dim() == 4 and mask.shape[-2] == seq and mask.shape[-1] >= seq):
        return None
    diag = torch.diagonal(mask[:, 0, :, :seq], dim1=-2, dim2=-1)  # [B or 1, S]
    keep = diag if diag.dtype == torch.bool else diag == 0
    return keep.expand(batch, seq)
