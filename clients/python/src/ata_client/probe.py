"""FlashAttention-compatible attention probe for Hugging Face decoder models.

ATA's attention guidance needs, at decoder layer ``L``, the attention weights
of the *last query token* over the image tokens, per head and averaged over
heads.  ``output_attentions=True`` only works with the eager attention
implementation; SDPA and FlashAttention never materialise the weights.  This
probe therefore recomputes the one attention row it needs from the layer's
own parameters:

1. a forward pre-hook on ``layers[L].self_attn`` captures the attention
   input (the hidden states after the layer's input norm) together with the
   position embeddings, position ids and attention mask the model passes in;
2. K is recomputed for the whole sequence and Q for the query token only,
   with the layer's own ``q_proj``/``k_proj`` (or fused ``qkv_proj``), its
   own ``q_norm``/``k_norm`` where present (Qwen3, Gemma3, OLMo2, Cohere),
   and the model's own ``apply_rotary_pos_emb`` with the ``(cos, sin)`` the
   model computed for the true positions (left padding, PaliGemma's
   1-based positions, explicit ``position_ids`` all carry over);
3. query heads are mapped to key/value heads (``num_key_value_groups``:
   MHA, GQA and MQA), logits are scaled with the module's own ``scaling``
   (Gemma's ``query_pre_attn_scalar``), soft-capped where the model does
   (Gemma2), the model's own mask row for the query is applied (causal,
   padding, sliding window, PaliGemma's prefix-LM), attention sinks are
   honoured (gpt-oss), and the softmax runs over the full key sequence;
4. the image columns (``ImageSpan``: offset + count per camera) are
   gathered and reshaped to each camera's patch grid.

With ``early_exit=True`` (the default) the hook raises a private exception
right after capturing, so only layers ``0..L`` are entered (layer ``L`` only
up to its input norm) and nothing after layer ``L`` runs: no later decoder
layers, no final norm, no LM head.  ``ProbeResult.layers_run`` counts the
decoder layers entered (``L + 1`` on early exit).

The numbers equal eager ``output_attentions`` (last row, image columns) for
the same inputs; the model itself may run with ``sdpa``,
``flash_attention_2`` or ``eager``.
"""

from __future__ import annotations

import inspect
import math
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Literal, cast

import torch
from torch import nn

__all__ = [
    "AttentionProbe",
    "ImageSpan",
    "ProbeCapture",
    "ProbeError",
    "ProbeResult",
    "find_decoder_layers",
    "probe_attention",
    "spans_from_token_id",
]


class ProbeError(RuntimeError):
    """The probe cannot handle this model or these inputs."""


class _EarlyExit(Exception):
    """Raised from the attention pre-hook to stop the forward pass; never escapes the probe."""


@dataclass(frozen=True)
class ImageSpan:
    """A contiguous run of image tokens in the sequence (one camera).

    ``offset`` is the index of the camera's first image token.  With
    ``relative_to="first_token"`` (default) it is counted from the first
    non-padding token of each row, i.e. it is the offset in the unpadded
    prompt (OpenVLA: ``offset=1`` right after BOS; pi0-FAST / PaliGemma:
    ``offset=0`` and ``256 * k`` for camera ``k``), and the probe adds each
    row's left-padding length from the attention mask.  With
    ``relative_to="sequence"`` it is an absolute index into the padded
    sequence.  ``offset`` may be one int for every row or one per row.

    ``grid`` is the ``(rows, cols)`` patch grid (row-major patch order);
    ``None`` means a square grid of ``count`` tokens.
    """

    offset: int | Sequence[int]
    count: int
    grid: tuple[int, int] | None = None
    name: str = "image"
    relative_to: Literal["first_token", "sequence"] = "first_token"

    def resolved_grid(self) -> tuple[int, int]:
        if self.grid is not None:
            gh, gw = (int(g) for g in self.grid)
            if gh * gw != self.count:
                raise ProbeError(f"span {self.name!r}: grid {gh}x{gw} does not hold {self.count} tokens")
            return gh, gw
        side = math.isqrt(self.count)
        if side * side != self.count:
            raise ProbeError(f"span {self.name!r}: {self.count} tokens is not a square grid; pass grid=(rows, cols)")
        return side, side


@dataclass
class ProbeResult:
    """Attention of the query token to the image tokens at one layer.

    All attention values are softmax-normalised over the *full* key
    sequence (as in the model), then restricted to the image columns.
    """

    layer: int
    #: ``[B, H, N]``: per query head, image tokens of all spans concatenated in span order.
    per_head: torch.Tensor = field(repr=False)
    #: ``[B, H, S]``: the full attention row of the query token.
    row: torch.Tensor = field(repr=False)
    #: ``[B]``: index of the query token in each row.
    query_positions: torch.Tensor = field(repr=False)
    #: ``[B, len(spans)]``: absolute index of each span's first token in each row.
    span_offsets: torch.Tensor = field(repr=False)
    spans: tuple[ImageSpan, ...]
    #: camera name -> ``[B, gh, gw]`` head-mean attention on the patch grid.
    maps: dict[str, torch.Tensor] = field(repr=False)
    #: camera name -> ``[B, H, gh, gw]`` per-head attention on the patch grid.
    maps_per_head: dict[str, torch.Tensor] = field(repr=False)
    #: decoder layers entered during the forward pass (``layer + 1`` with early exit).
    layers_run: int = 0
    early_exit: bool = False
    #: the model's output when ``early_exit=False``.
    output: Any = field(default=None, repr=False)

    @property
    def mean(self) -> torch.Tensor:
        """``[B, N]``: head-mean attention over the image tokens of all spans."""
        return self.per_head.mean(dim=1)

    @property
    def num_heads(self) -> int:
        return int(self.per_head.shape[1])


@dataclass
class ProbeCapture:
    """Filled by :meth:`AttentionProbe.capture`: one result per prefill pass."""

    results: list[ProbeResult] = field(default_factory=list)

    @property
    def result(self) -> ProbeResult:
        if not self.results:
            raise ProbeError("nothing was captured: the model did not run a prefill pass through the probed layer")
        return self.results[0]


# --------------------------------------------------------------------------------------------
# Locating the decoder layers


_NON_TEXT_WORDS = ("vision", "visual", "image", "vit", "siglip", "dino", "clip", "audio", "speech", "encoder")


def _is_attention(module: Any) -> bool:
    return isinstance(module, nn.Module) and (
        (hasattr(module, "q_proj") and hasattr(module, "k_proj")) or hasattr(module, "qkv_proj")
    )


def find_decoder_layers(model: nn.Module) -> tuple[str, nn.ModuleList]:
    """Find the language model's decoder layers (a ``ModuleList`` whose items have ``self_attn``).

    Vision towers (SigLIP, DINOv2, ...) also have ``layers[i].self_attn``;
    module paths naming a vision/audio/encoder part are skipped, and a path
    naming ``language_model``/``text`` is preferred.
    """
    candidates: list[tuple[str, nn.ModuleList]] = []
    for name, module in model.named_modules():
        if not isinstance(module, nn.ModuleList) or len(module) == 0:
            continue
        if all(_is_attention(getattr(layer, "self_attn", None)) for layer in module):
            candidates.append((name, module))
    if not candidates:
        raise ProbeError(
            f"{type(model).__name__}: no decoder layers with a `self_attn` that has q_proj/k_proj (or qkv_proj); "
            "pass layers= explicitly"
        )
    text = [c for c in candidates if not any(w in c[0].lower() for w in _NON_TEXT_WORDS)]
    pool = text or candidates
    if len(pool) > 1:
        preferred = [c for c in pool if "language_model" in c[0] or "text" in c[0].lower()]
        if len(preferred) == 1:
            return preferred[0]
        pool = sorted(pool, key=lambda c: len(c[1]), reverse=True)
    return pool[0]


def spans_from_token_id(
    input_ids: torch.Tensor,
    image_token_id: int,
    tokens_per_image: int,
    *,
    grids: Sequence[tuple[int, int] | None] | None = None,
    names: Sequence[str] | None = None,
) -> list[ImageSpan]:
    """Image spans from placeholder tokens (PaliGemma/LLaVA-style ``image_token_id``).

    Each row must hold the same number of images, each a contiguous run of
    ``tokens_per_image`` placeholders.  Offsets come out absolute
    (``relative_to="sequence"``), one per row.
    """
    if input_ids.dim() == 1:
        input_ids = input_ids[None]
    per_row: list[list[int]] = []
    for row in (input_ids == image_token_id).cpu():
        idx = torch.nonzero(row, as_tuple=False).flatten().tolist()
        if len(idx) % tokens_per_image:
            raise ProbeError(f"{len(idx)} image tokens is not a multiple of {tokens_per_image}")
        starts = idx[::tokens_per_image]
        for k, s in enumerate(starts):
            if idx[k * tokens_per_image : (k + 1) * tokens_per_image] != list(range(s, s + tokens_per_image)):
                raise ProbeError("image tokens are not contiguous runs of tokens_per_image")
        per_row.append(starts)
    n = {len(r) for r in per_row}
    if len(n) != 1:
        raise ProbeError("rows hold different numbers of images")
    n_images = n.pop()
    spans = []
    for k in range(n_images):
        spans.append(
            ImageSpan(
                offset=tuple(r[k] for r in per_row),
                count=tokens_per_image,
                grid=None if grids is None else grids[k],
                name=f"image{k}" if names is None else names[k],
                relative_to="sequence",
            )
        )
    return spans


# --------------------------------------------------------------------------------------------
# The attention row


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
    if isinstance(w, int):
        return w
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
) -> torch.Tensor:
    """Additive mask ``[B, 1 or H, S]`` for the query row (0 or -inf, or the model's own float mask)."""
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
    if getattr(attn, "is_causal", True):
        keep = keep & (j <= qp)
    window = _sliding_window(attn, layer_idx, bound)
    if window is not None:
        keep = keep & (j > qp - window)
    return torch.zeros(keep.shape, dtype=dtype, device=device).masked_fill(~keep, float("-inf"))[:, None, :]


def _attention_row(
    attn: nn.Module,
    layer_idx: int,
    bound: Mapping[str, Any],
    q_pos: torch.Tensor,
    keep_2d: torch.Tensor | None,
    rotary_owner: nn.Module | None,
) -> torch.Tensor:
    """Softmaxed attention row ``[B, Hq, S]`` of the query token at ``q_pos`` (one per batch row)."""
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
        q, k = _apply_rotary(
            _rotary_fn(attn), q, k, cos, sin, q_pos, batch, head_dim, getattr(attn, "rotary_ndims", None)
        )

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


# --------------------------------------------------------------------------------------------
# The probe


def _left_padding(keep: torch.Tensor | None, batch: int, device: torch.device) -> torch.Tensor:
    if keep is None:
        return torch.zeros(batch, dtype=torch.long, device=device)
    keep = keep.to(device).bool()
    return (keep.long().cumsum(-1) == 0).sum(-1)


def _keep_from_4d(mask: Any, batch: int, seq: int) -> torch.Tensor | None:
    """Key padding from a 4D mask: a key is padding iff it may not attend to itself."""
    if not (isinstance(mask, torch.Tensor) and mask.dim() == 4 and mask.shape[-2] == seq and mask.shape[-1] >= seq):
        return None
    diag = torch.diagonal(mask[:, 0, :, :seq], dim1=-2, dim2=-1)  # [B or 1, S]
    keep = diag if diag.dtype == torch.bool else diag == 0
    return keep.expand(batch, seq)


class AttentionProbe:
    """Attention of the last query token to the image tokens at decoder layer ``layer``.

    >>> probe = AttentionProbe(model, layer=20)
    >>> res = probe.run(inputs, [ImageSpan(offset=1, count=256, grid=(16, 16))])
    >>> res.maps["image"]          # [B, 16, 16] head-mean attention
    >>> res.layers_run             # 21: early exit after layer 20's attention input

    ``layers`` overrides the automatic search for the decoder layers
    (:func:`find_decoder_layers`).
    """

    def __init__(self, model: nn.Module, layer: int, *, layers: nn.ModuleList | None = None) -> None:
        self.model = model
        if layers is None:
            name, layers = find_decoder_layers(model)
        else:
            name = next((n for n, m in model.named_modules() if m is layers), "")
        self.layers = layers
        n = len(layers)
        if not -n <= layer < n:
            raise ProbeError(f"layer {layer} out of range for {n} decoder layers")
        self.layer = layer % n
        self.attn: nn.Module = cast(nn.Module, layers[self.layer].self_attn)
        # the module that owns the layers (the decoder model): its inputs carry the 2D padding mask
        parent = name.rsplit(".", 1)[0] if "." in name else ""
        self.decoder: nn.Module = model.get_submodule(parent) if name else model
        self._signature = inspect.signature(self.attn.forward)
        self._var_kw = next(
            (p.name for p in self._signature.parameters.values() if p.kind is inspect.Parameter.VAR_KEYWORD), None
        )

    @property
    def num_layers(self) -> int:
        return len(self.layers)

    # -- running --------------------------------------------------------------------------------

    def run(
        self,
        inputs: Mapping[str, Any],
        spans: Sequence[ImageSpan],
        *,
        early_exit: bool = True,
        query_position: int | None = None,
    ) -> ProbeResult:
        """Run ``model(**inputs)`` and return the attention at the probed layer.

        ``query_position=None`` takes the last non-padding token of each row
        (the last position under left padding); an int picks that index in
        every row (negative counts from the end).  ``use_cache`` defaults
        to False.
        """
        kwargs = dict(inputs)
        kwargs.setdefault("use_cache", False)
        state = _RunState(spans=tuple(spans), query_position=query_position, stop=early_exit, once=True)
        output = None
        with torch.no_grad(), self._hooks(state):
            try:
                output = self.model(**kwargs)
            except _EarlyExit:
                pass
        if state.error is not None:
            raise state.error
        if not state.results:
            raise ProbeError(f"layer {self.layer}'s attention never ran (is the model a decoder with these layers?)")
        res = state.results[0]
        res.layers_run = state.layers_entered
        res.early_exit = early_exit
        res.output = output
        return res

    __call__ = run

    @contextmanager
    def capture(self, spans: Sequence[ImageSpan], *, query_position: int | None = None) -> Iterator[ProbeCapture]:
        """Record the probed attention during the caller's own forward passes (no early exit).

        Every prefill pass (the probed layer's cache is empty) through the
        layer adds one result, e.g. the first step of ``model.generate``;
        decode steps are ignored.
        """
        cap = ProbeCapture()
        state = _RunState(spans=tuple(spans), query_position=query_position, stop=False, once=False)
        state.results = cap.results
        with self._hooks(state):
            yield cap
        if state.error is not None:
            raise state.error

    # -- hooks ----------------------------------------------------------------------------------

    @contextmanager
    def _hooks(self, state: _RunState) -> Iterator[None]:
        handles = []

        def on_outer(module: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
            m = kwargs.get("attention_mask", None)
            state.outer_mask = m if isinstance(m, torch.Tensor) and m.dim() == 2 else None

        def on_decoder(module: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
            m = kwargs.get("attention_mask", None)
            state.decoder_mask = m if isinstance(m, torch.Tensor) and m.dim() == 2 else None
            state.layers_entered = 0

        def on_layer(module: nn.Module, args: tuple[Any, ...]) -> None:
            state.layers_entered += 1

        def on_attn(module: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
            if state.done:
                return
            try:
                bound = self._signature.bind_partial(*args, **kwargs).arguments
                extra = bound.pop(self._var_kw, None) if self._var_kw else None
                if isinstance(extra, dict):
                    bound.update(extra)
                if "hidden_states" not in bound:
                    raise ProbeError("could not find hidden_states among the attention inputs")
                if not self._is_prefill(bound):
                    return
                with torch.no_grad():
                    state.results.append(self._compute(bound, state))
            except ProbeError as e:
                state.error = e
                state.done = True
                if state.stop:
                    raise _EarlyExit() from e
                return
            if state.once:
                state.done = True
            if state.stop:
                raise _EarlyExit()

        handles.append(self.model.register_forward_pre_hook(on_outer, with_kwargs=True))
        if self.decoder is not self.model:
            handles.append(self.decoder.register_forward_pre_hook(on_decoder, with_kwargs=True))
        for layer in self.layers:
            handles.append(layer.register_forward_pre_hook(on_layer))
        handles.append(self.attn.register_forward_pre_hook(on_attn, with_kwargs=True))
        try:
            yield
        finally:
            for h in handles:
                h.remove()

    def _is_prefill(self, bound: Mapping[str, Any]) -> bool:
        for key in ("cache", "past_key_values", "past_key_value"):
            cache = bound.get(key, None)
            if cache is None:
                continue
            get_len = getattr(cache, "get_seq_length", None)
            if get_len is not None:
                try:
                    return int(get_len(self.layer)) == 0
                except Exception:
                    return True
        return True

    def _compute(self, bound: Mapping[str, Any], state: _RunState) -> ProbeResult:
        hidden: torch.Tensor = bound["hidden_states"]
        if hidden.dim() != 3:
            raise ProbeError(f"expected hidden_states [B, S, D], got {tuple(hidden.shape)}")
        batch, seq, _ = hidden.shape
        device = hidden.device

        keep = None
        for m in (state.decoder_mask, state.outer_mask):
            if m is not None and m.shape[-1] == seq:
                keep = m.to(device).bool().expand(batch, seq)
                break
        if keep is None:
            keep = _keep_from_4d(bound.get("attention_mask", None), batch, seq)
            if keep is not None:
                keep = keep.to(device)

        if state.query_position is not None:
            p = state.query_position % seq
            q_pos = torch.full((batch,), p, dtype=torch.long, device=device)
        elif keep is not None:
            idx = torch.arange(seq, device=device).expand(batch, seq)
            q_pos = torch.where(keep, idx, torch.full_like(idx, -1)).max(dim=-1).values
            q_pos = torch.where(q_pos < 0, torch.full_like(q_pos, seq - 1), q_pos)
        else:
            q_pos = torch.full((batch,), seq - 1, dtype=torch.long, device=device)

        row = _attention_row(self.attn, self.layer, bound, q_pos, keep, self.decoder)  # [B, H, S]

        lead = _left_padding(keep, batch, device)
        offsets = []
        for span in state.spans:
            if isinstance(span.offset, int):
                off = torch.full((batch,), int(span.offset), dtype=torch.long, device=device)
            else:
                vals = [int(o) for o in span.offset]
                if len(vals) != batch:
                    raise ProbeError(f"span {span.name!r}: {len(vals)} offsets for a batch of {batch}")
                off = torch.tensor(vals, dtype=torch.long, device=device)
            if span.relative_to == "first_token":
                off = off + lead
            elif span.relative_to != "sequence":
                raise ProbeError(f"span {span.name!r}: unknown relative_to {span.relative_to!r}")
            if bool((off < 0).any()) or bool((off + span.count > seq).any()):
                raise ProbeError(
                    f"span {span.name!r} ({span.count} tokens at {off.tolist()}) exceeds the sequence of {seq}"
                )
            offsets.append(off)

        n_heads = row.shape[1]
        per_head_parts = []
        maps: dict[str, torch.Tensor] = {}
        maps_per_head: dict[str, torch.Tensor] = {}
        for span, off in zip(state.spans, offsets, strict=True):
            gh, gw = span.resolved_grid()
            cols = off[:, None] + torch.arange(span.count, device=device)[None, :]  # [B, N]
            part = row.gather(-1, cols[:, None, :].expand(batch, n_heads, span.count))  # [B, H, N]
            per_head_parts.append(part)
            if span.name in maps:
                raise ProbeError(f"two spans are named {span.name!r}")
            maps_per_head[span.name] = part.reshape(batch, n_heads, gh, gw)
            maps[span.name] = part.mean(dim=1).reshape(batch, gh, gw)
        per_head = torch.cat(per_head_parts, dim=-1) if per_head_parts else row[..., :0]
        span_offsets = torch.stack(offsets, dim=-1) if offsets else torch.zeros(batch, 0, dtype=torch.long)
        return ProbeResult(
            layer=self.layer,
            per_head=per_head,
            row=row,
            query_positions=q_pos,
            span_offsets=span_offsets,
            spans=state.spans,
            maps=maps,
            maps_per_head=maps_per_head,
        )


@dataclass
class _RunState:
    spans: tuple[ImageSpan, ...]
    query_position: int | None
    stop: bool
    once: bool
    done: bool = False
    layers_entered: int = 0
    outer_mask: torch.Tensor | None = None
    decoder_mask: torch.Tensor | None = None
    results: list[ProbeResult] = field(default_factory=list)
    error: ProbeError | None = None


def probe_attention(
    model: nn.Module,
    inputs: Mapping[str, Any],
    layer: int,
    spans: Sequence[ImageSpan],
    *,
    early_exit: bool = True,
    query_position: int | None = None,
    layers: nn.ModuleList | None = None,
) -> ProbeResult:
    """One-shot :class:`AttentionProbe` run."""
    return AttentionProbe(model, layer, layers=layers).run(
        inputs, spans, early_exit=early_exit, query_position=query_position
    )
