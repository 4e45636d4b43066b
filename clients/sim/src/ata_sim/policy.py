"""A small VLA-style transformer policy (PyTorch, CPU) that follows the ata ONNX contract.

Sequence (``PolicyConfig`` defaults): ``[64 image patch tokens][16 instruction tokens]
[state][readout]`` = 82 tokens.

- image: a 3-conv stem (stride 2 each) maps the 64x64 RGB frame (with ``coords``: plus two
  pixel-coordinate channels, and layer-normalised tokens) to an 8x8 grid of ``d_model``
  features, one token per patch, row-major, at sequence positions ``0..64`` (``token_offset``
  0); with ``film`` the pooled instruction tokens scale and shift the stem's 16x16 features;
- instruction: the contract's ``bytes`` encoding (UTF-8 byte + 1, right-padded with 0 to
  ``instruction_tokens`` = 64); each byte gets an embedding plus a position embedding, and
  every ``byte_group`` (4) consecutive bytes are merged by one linear layer into one token
  (16 tokens). A token whose bytes are all padding is masked out as a key;
- state: ``eef_pos`` (3) + ``gripper`` (1), one token through a linear layer;
- readout: a learned token, last in the sequence; its final hidden state predicts the action
  chunk (``horizon`` x 4: dx, dy, dz in metres, gripper in [-1, 1]).

Attention is standard softmax attention (bidirectional, with the padding mask), written out
so that each layer returns the readout token's attention row (``heads x seq``): that row over
the image tokens is the signal ATA's attention-guided strategy uses.

With ``aux_target`` a training-only head on the readout predicts the target's pixel position
(not part of the exported graph). The shipped model uses ``coords``, ``film`` and ``aux_target``.

Inputs are what the ONNX backend feeds: ``image`` float32 ``[B, 3, 64, 64]`` already
normalised ``(v / 255 - mean) / std``, ``instruction`` int64 ``[B, T]``, ``state`` float32
``[B, 4]``. Outputs: ``actions`` ``[B, horizon, 4]`` in environment units (the normalisation
of the training data is part of the model) and ``attention`` ``[B, layers, heads, seq]``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from .encoding import PolicyConfig, preprocess_image, state_vector, tokenize

if TYPE_CHECKING:
    from .backbone import BackboneVla

__all__ = [
    "PolicyConfig",
    "VlaPolicy",
    "load_policy",
    "preprocess_image",
    "save_policy",
    "state_vector",
    "tokenize",
    "with_observer",
]

#: Additive logit bias of masked (padding) keys. Far enough below any logit for the weight to
#: vanish (exp(-1e4) underflows to 0), and the same value in torch and ONNX Runtime.
MASK_BIAS = -1.0e4


class Attention(nn.Module):
    """Multi-head softmax self-attention that also returns the last query's weight row."""

    def __init__(self, d: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = d // heads
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, s, d = x.shape
        qkv = self.qkv(x).reshape(b, s, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        logits = (q @ k.transpose(-1, -2)) * (1.0 / math.sqrt(self.head_dim)) + bias
        weights = logits.softmax(dim=-1)
        out = (weights @ v).transpose(1, 2).reshape(b, s, d)
        return self.proj(out), weights[:, :, -1, :]


class Block(nn.Module):
    """Pre-norm transformer layer."""

    def __init__(self, d: int, heads: int, mlp_ratio: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(d)
        self.attn = Attention(d, heads)
        self.norm2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, mlp_ratio * d), nn.GELU(), nn.Linear(mlp_ratio * d, d))

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h, row = self.attn(self.norm1(x), bias)
        x = x + h
        return x + self.mlp(self.norm2(x)), row


class VlaPolicy(nn.Module):
    """The policy; see the module docstring for the sequence layout."""

    # Buffers (``register_buffer``), declared for type checkers.
    coord_grid: torch.Tensor
    observer_hide: torch.Tensor
    action_scale: torch.Tensor
    action_offset: torch.Tensor
    state_offset: torch.Tensor
    state_scale: torch.Tensor

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.stem = nn.Sequential(
            nn.Conv2d(5 if cfg.coords else 3, 32, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(64, d, 3, stride=2, padding=1),
        )
        self.film = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 2 * 64)) if cfg.film else None
        if self.film is not None:
            film_out = self.film[2]
            assert isinstance(film_out, nn.Linear)
            nn.init.zeros_(film_out.weight)
            nn.init.zeros_(film_out.bias)
        self.img_pos = nn.Parameter(torch.randn(1, cfg.image_tokens, d) * 0.02)
        self.img_norm = nn.LayerNorm(d) if cfg.coords else nn.Identity()
        if cfg.coords:
            lin = torch.linspace(-1.0, 1.0, cfg.image_size)
            yy, xx = torch.meshgrid(lin, lin, indexing="ij")
            self.register_buffer("coord_grid", torch.stack([xx, yy])[None], persistent=False)
        self.aux = nn.Linear(d, 2) if cfg.aux_target else None
        self.byte = nn.Embedding(257, d)
        self.byte_pos = nn.Parameter(torch.randn(1, cfg.instruction_tokens, d) * 0.02)
        self.group = nn.Linear(cfg.byte_group * d, d)
        self.text_pos = nn.Parameter(torch.randn(1, cfg.text_tokens, d) * 0.02)
        self.state = nn.Sequential(nn.Linear(cfg.state_dim, d), nn.GELU(), nn.Linear(d, d))
        self.readout = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.observer = nn.Parameter(torch.randn(1, 1, d) * 0.02) if cfg.observer else None
        if cfg.observer:  # no query but the observer's own sees the observer
            hide = torch.zeros(cfg.seq_len, cfg.seq_len)
            hide[:-1, -1] = MASK_BIAS
            self.register_buffer("observer_hide", hide, persistent=False)
        self.blocks = nn.ModuleList([Block(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.layers)])
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, cfg.horizon * cfg.action_dim)
        self.register_buffer("action_scale", torch.tensor(cfg.action_scale, dtype=torch.float32))
        self.register_buffer("action_offset", torch.tensor(cfg.action_offset, dtype=torch.float32))
        self.register_buffer("state_offset", torch.tensor(cfg.state_offset, dtype=torch.float32))
        self.register_buffer("state_scale", torch.tensor(cfg.state_scale, dtype=torch.float32))

    def forward_raw(
        self, image: torch.Tensor, instruction: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised action chunk ``[B, horizon, dim]`` and attention ``[B, layers, heads, seq]``."""
        raw, attention, _ = self.forward_train(image, instruction, state)
        return raw, attention

    def forward_train(
        self, image: torch.Tensor, instruction: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """:meth:`forward_raw` plus the auxiliary target-position prediction (or None)."""
        cfg = self.cfg
        b = image.shape[0]
        if cfg.coords:
            image = torch.cat([image, self.coord_grid.expand(b, -1, -1, -1)], dim=1)
        ids = instruction.to(torch.int64)
        tok = self.byte(ids) + self.byte_pos
        tok = tok.reshape(b, cfg.text_tokens, cfg.byte_group * cfg.d_model)
        txt = self.group(tok) + self.text_pos
        # A text token is padding when all its bytes are 0.
        group_ids = ids.reshape(b, cfg.text_tokens, cfg.byte_group)
        is_pad = group_ids.sum(dim=-1) == 0
        if self.film is not None:
            keep = (~is_pad).to(txt.dtype).unsqueeze(-1)
            pooled = (txt * keep).sum(dim=1) / keep.sum(dim=1).clamp(min=1.0)
            gamma, beta = self.film(pooled).chunk(2, dim=-1)
            f = self.stem[3](self.stem[2](self.stem[1](self.stem[0](image))))
            f = f * (1.0 + gamma[:, :, None, None]) + beta[:, :, None, None]
            feat = self.stem[4](f)
        else:
            feat = self.stem(image)
        img = self.img_norm(feat.flatten(2).transpose(1, 2)) + self.img_pos
        st = self.state((state - self.state_offset) / self.state_scale).unsqueeze(1)
        parts = [img, txt, st, self.readout.expand(b, -1, -1)]
        if self.observer is not None:
            parts.append(self.observer.expand(b, -1, -1))
        x = torch.cat(parts, dim=1)
        pad = is_pad.to(x.dtype) * MASK_BIAS
        tail = 2 + int(self.observer is not None)
        bias = torch.cat(
            [torch.zeros(b, cfg.image_tokens, dtype=x.dtype), pad, torch.zeros(b, tail, dtype=x.dtype)],
            dim=1,
        )[:, None, None, :]
        if self.observer is not None:
            bias = bias + self.observer_hide
        rows = []
        for block in self.blocks:
            x, row = block(x, bias)
            rows.append(row)
        h = self.norm(x[:, -1 - int(self.observer is not None)])
        raw = self.head(h).reshape(b, cfg.horizon, cfg.action_dim)
        aux = self.aux(h) if self.aux is not None else None
        return raw, torch.stack(rows, dim=1), aux

    def forward(
        self, image: torch.Tensor, instruction: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Action chunk in environment units and the readout's attention rows (the ONNX graph)."""
        raw, attention = self.forward_raw(image, instruction, state)
        return raw * self.action_scale + self.action_offset, attention


# ---------------------------------------------------------------------------------------------
# Pre-processing shared by training, the Python backend and the parity tests.


# ---------------------------------------------------------------------------------------------
# Weights on disk: safetensors with the config (and training facts) in the metadata.


def save_policy(model: VlaPolicy | BackboneVla, path: Path, info: dict[str, Any] | None = None) -> None:
    """Write the weights as safetensors; ``config`` and ``info`` (JSON) go into the metadata."""
    from safetensors.torch import save_file

    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    meta = {"config": model.cfg.to_json(), "info": json.dumps(info or {}, sort_keys=True)}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata=meta)


def load_policy(path: Path) -> tuple[Any, dict[str, Any]]:
    """Load a :func:`save_policy` file (eval mode) and its ``info`` metadata: a
    :class:`VlaPolicy`, or an :class:`ata_sim.backbone.BackboneVla` when the config says
    ``"arch": "backbone"``."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights: no such file {path}")
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    if "config" not in meta:
        raise ValueError(f"weights: {path} has no 'config' metadata (not written by ata_sim.policy.save_policy)")
    if json.loads(meta["config"]).get("arch") == "backbone":
        from .backbone import BackboneConfig, BackboneVla

        bcfg = BackboneConfig.from_json(meta["config"])
        assert isinstance(bcfg, BackboneConfig)
        vla = BackboneVla(bcfg)
        vla.load_state_dict(load_file(str(path)))
        return vla.eval(), json.loads(meta.get("info", "{}"))
    cfg = PolicyConfig.from_json(meta["config"])
    model = VlaPolicy(cfg)
    model.load_state_dict(load_file(str(path)))
    return model.eval(), json.loads(meta.get("info", "{}"))


def with_observer(model: VlaPolicy) -> VlaPolicy:
    """``model`` with an observer token added (``PolicyConfig.observer``), started as a copy of
    the readout so that it first attends as the readout does; the rest is unchanged."""
    if model.cfg.observer:
        return model
    from dataclasses import replace

    out = VlaPolicy(replace(model.cfg, observer=True))
    missing, unexpected = out.load_state_dict(model.state_dict(), strict=False)
    if unexpected or missing != ["observer"]:
        raise ValueError(f"with_observer: unexpected weights {unexpected}, missing {missing}")
    with torch.no_grad():
        assert out.observer is not None
        out.observer.copy_(model.readout)
    return out.train(model.training)
