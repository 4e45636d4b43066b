"""Locating a model's decoder layers and its image tokens."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from ._types import ImageSpan, ProbeError

_NON_TEXT_WORDS = ("vision", "visual", "image", "vit", "siglip", "dino", "clip", "audio", "speech", "encoder")


ATTENTION_NAMES = ("self_attn", "self_attention", "attn", "attention")


def attention_of(layer: Any) -> nn.Module | None:
    """A decoder layer's self-attention module (``self_attn``, ``self_attention``, ``attn`` or ``attention``)."""
    for name in ATTENTION_NAMES:
        attn = getattr(layer, name, None)
        if isinstance(attn, nn.Module) and not isinstance(attn, nn.ModuleList):
            return attn
    return None


def _has_projections(attn: Any) -> bool:
    return (hasattr(attn, "q_proj") and hasattr(attn, "k_proj")) or hasattr(attn, "qkv_proj")


def find_decoder_layers(model: nn.Module) -> tuple[str, nn.ModuleList]:
    """Find the language model's decoder layers: a ``ModuleList`` whose items all have a self-attention
    module (``self_attn``, ``self_attention``, ``attn`` or ``attention``).

    Hybrid stacks (Mamba or linear-attention layers between attention layers) are taken when no
    stack has attention in every layer; only their attention layers can be probed.
    Vision towers (SigLIP, DINOv2, ...) also have ``layers[i].self_attn``;
    module paths naming a vision/audio/encoder part are skipped, a path
    naming ``language_model``/``text`` is preferred, then lists whose
    attention has q/k projections, then the longest.
    """
    candidates: list[tuple[str, nn.ModuleList]] = []
    hybrids: list[tuple[str, nn.ModuleList]] = []
    for name, module in model.named_modules():
        if not isinstance(module, nn.ModuleList) or len(module) == 0:
            continue
        has = [attention_of(layer) is not None for layer in module]
        if all(has):
            candidates.append((name, module))
        elif any(has) and name.endswith("layers"):
            hybrids.append((name, module))  # hybrid stacks: attention layers between SSM / linear-attention ones
    if not candidates or not [c for c in candidates if not any(w in c[0].lower() for w in _NON_TEXT_WORDS)]:
        candidates += hybrids
    if not candidates:
        raise ProbeError(
            f"{family_of(model)}: no decoder layers with a self-attention module (self_attn, self_attention, "
            "attn or attention); pass layers= explicitly"
        )
    text = [c for c in candidates if not any(w in c[0].lower() for w in _NON_TEXT_WORDS)]
    pool = text or candidates
    if len(pool) > 1:
        preferred = [c for c in pool if "language_model" in c[0] or "text" in c[0].lower()]
        if len(preferred) == 1:
            return preferred[0]
        projected = [c for c in pool if all(_has_projections(attention_of(layer)) for layer in c[1])]
        pool = sorted(projected or pool, key=lambda c: len(c[1]), reverse=True)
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


def family_of(model: nn.Module) -> str:
    """The model family for messages: the text config's ``model_type``, else the class name."""
    cfg: Any = getattr(model, "config", None)
    if cfg is None:  # a wrapper module (an adapter's prefix pass): the first transformers model inside
        inner = next((m for m in model.modules() if hasattr(m, "config") and hasattr(m.config, "model_type")), None)
        cfg = getattr(inner, "config", None)
    if cfg is not None:
        try:
            text = cfg.get_text_config()
        except Exception:
            text = cfg
        mt = getattr(text, "model_type", None) or getattr(cfg, "model_type", None)
        if isinstance(mt, str) and mt:
            top = getattr(cfg, "model_type", None)
            return mt if top in (None, "", mt) else f"{top}/{mt}"
    return type(model).__name__


def check_layers(model: nn.Module, layers: Any) -> nn.ModuleList:
    """``layers=`` given by the caller: a non-empty ``ModuleList`` whose items have an attention ``self_attn``."""
    if not isinstance(layers, nn.ModuleList) or len(layers) == 0:
        raise ProbeError(f"{family_of(model)}: layers= must be a non-empty nn.ModuleList, got {type(layers).__name__}")
    if all(attention_of(layer) is None for layer in layers):
        raise ProbeError(
            f"{family_of(model)}: none of the {len(layers)} layers given ({type(layers[0]).__name__}) has a "
            f"self-attention module ({', '.join(ATTENTION_NAMES)}); the probe cannot read their attention"
        )
    return layers
