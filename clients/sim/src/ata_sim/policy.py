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
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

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


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture and I/O conventions of :class:`VlaPolicy` (saved with the weights)."""

    camera: str = "front"
    image_size: int = 64
    grid: int = 8
    d_model: int = 96
    heads: int = 4
    layers: int = 3
    mlp_ratio: int = 2
    instruction_tokens: int = 64
    byte_group: int = 4
    state_layout: str = "eef_pos,gripper:1"
    state_dim: int = 4
    horizon: int = 4
    action_dim: int = 4
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_std: tuple[float, float, float] = (0.25, 0.25, 0.25)
    #: Per action dimension: ``action = raw_output * action_scale + action_offset``.
    action_scale: tuple[float, ...] = (0.01, 0.01, 0.01, 1.0)
    action_offset: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    #: ``state_normalised = (state - state_offset) / state_scale``.
    state_offset: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    state_scale: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    #: Append two pixel-coordinate channels (x, y in [-1, 1]) to the frame before the stem
    #: (CoordConv) and layer-normalise the patch tokens.
    coords: bool = False
    #: An auxiliary head on the readout that predicts the target's pixel position (training only).
    aux_target: bool = False
    #: FiLM: the pooled instruction tokens scale and shift the stem's 16x16 feature map
    #: (RT-1-style language conditioning of the vision stem).
    film: bool = False
    #: An observer token after the readout: no other token attends to it, nothing is read from
    #: its output, and its attention rows are the model's ``attention`` output (what ATA
    #: probes) instead of the readout's. Its attention can then be taught to find the target
    #: without the action path attending the same way (the paper's "attention right, action
    #: distracted" case of a large VLA's middle layer).
    observer: bool = False
    extra: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        checks = [
            ("image_size", self.image_size % self.grid == 0 and self.image_size >= 8,
             f"must be a multiple of grid ({self.grid}) and >= 8"),
            ("grid", self.grid > 0 and self.image_size // self.grid == 8,
             "the conv stem has stride 8: image_size / grid must be 8"),
            ("d_model", self.d_model % self.heads == 0, f"must be divisible by heads ({self.heads})"),
            ("instruction_tokens", self.instruction_tokens % self.byte_group == 0,
             f"must be a multiple of byte_group ({self.byte_group})"),
            ("layers", self.layers >= 1, "must be >= 1"),
            ("horizon", self.horizon >= 1, "must be >= 1"),
            ("action_scale", len(self.action_scale) == self.action_dim, f"needs {self.action_dim} values"),
            ("action_offset", len(self.action_offset) == self.action_dim, f"needs {self.action_dim} values"),
            ("state_offset", len(self.state_offset) == self.state_dim, f"needs {self.state_dim} values"),
            ("state_scale", len(self.state_scale) == self.state_dim and min(self.state_scale) > 0,
             f"needs {self.state_dim} positive values"),
        ]
        for name, ok, why in checks:
            if not ok:
                raise ValueError(f"PolicyConfig.{name}: {why} (got {getattr(self, name)!r})")

    @property
    def image_tokens(self) -> int:
        """Patch tokens of the camera (``grid * grid``), at sequence positions ``0..image_tokens``."""
        return self.grid * self.grid

    @property
    def text_tokens(self) -> int:
        """Instruction tokens after byte grouping."""
        return self.instruction_tokens // self.byte_group

    @property
    def seq_len(self) -> int:
        """Whole sequence: image + instruction + state + readout (+ observer)."""
        return self.image_tokens + self.text_tokens + 2 + int(self.observer)

    def to_json(self) -> str:
        """JSON of every field (tuples as lists)."""
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PolicyConfig:
        """Inverse of :meth:`to_json`; unknown keys are an error naming them."""
        raw = json.loads(text)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(raw) - known)
        if unknown:
            raise ValueError(f"PolicyConfig: unknown key(s) {unknown}")
        for k, v in list(raw.items()):
            if isinstance(v, list):
                raw[k] = tuple(v)
        return cls(**raw)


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


def tokenize(text: str, tokens: int = 64) -> npt.NDArray[np.int64]:
    """The contract's ``bytes`` encoding: UTF-8 byte + 1, right-padded with 0 to ``tokens``."""
    raw = text.encode("utf-8")
    if len(raw) > tokens:
        raise ValueError(f"instruction: {len(raw)} UTF-8 bytes, at most {tokens}")
    ids = np.zeros(tokens, dtype=np.int64)
    ids[: len(raw)] = np.frombuffer(raw, dtype=np.uint8).astype(np.int64) + 1
    return ids


def preprocess_image(image: npt.NDArray[np.uint8], cfg: PolicyConfig) -> npt.NDArray[np.float32]:
    """``H x W x 3`` uint8 -> ``3 x H x W`` float32 ``(v / 255 - mean) / std`` (what the backend does)."""
    if image.shape != (cfg.image_size, cfg.image_size, 3) or image.dtype != np.uint8:
        raise ValueError(
            f"image: expected {cfg.image_size}x{cfg.image_size}x3 uint8, got {image.shape} {image.dtype}"
        )
    x = image.astype(np.float32) / np.float32(255.0)
    x = (x - np.asarray(cfg.image_mean, dtype=np.float32)) / np.asarray(cfg.image_std, dtype=np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def state_vector(eef_pos: npt.ArrayLike, gripper: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """The ``eef_pos,gripper:1`` state layout: ``[x, y, z, gripper]`` float32."""
    pos = np.asarray(eef_pos, dtype=np.float32).reshape(-1)
    grip = np.asarray(gripper, dtype=np.float32).reshape(-1)
    if pos.shape != (3,):
        raise ValueError(f"state.eef_pos: expected 3 values, got {pos.shape}")
    if grip.shape[0] < 1:
        raise ValueError("state.gripper: expected at least 1 value")
    return np.concatenate([pos, grip[:1]]).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Weights on disk: safetensors with the config (and training facts) in the metadata.


def save_policy(model: VlaPolicy, path: Path, info: dict[str, Any] | None = None) -> None:
    """Write the weights as safetensors; ``config`` and ``info`` (JSON) go into the metadata."""
    from safetensors.torch import save_file

    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    meta = {"config": model.cfg.to_json(), "info": json.dumps(info or {}, sort_keys=True)}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata=meta)


def load_policy(path: Path) -> tuple[VlaPolicy, dict[str, Any]]:
    """Load a :func:`save_policy` file (eval mode) and its ``info`` metadata."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights: no such file {path}")
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    if "config" not in meta:
        raise ValueError(f"weights: {path} has no 'config' metadata (not written by ata_sim.policy.save_policy)")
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
