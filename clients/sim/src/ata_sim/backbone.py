"""A VLA built the way VLAs are built, at CPU scale: a vision-language backbone plus an action
expert that reads it (``BackboneVla``), under the same ata ONNX contract as ``VlaPolicy``.

Backbone (pretrained on image-text grounding, :mod:`ata_sim.pretrain`): sequence
``[64 image patch tokens][16 instruction tokens][query]`` = 81 tokens, bidirectional softmax
attention, pre-norm, ``layers`` (4) layers of width ``d_model`` (96), 4 heads.

- image: the 64x64 frame plus two pixel-coordinate channels through a 3-conv stem (stride 2
  each; ``fine_stem``: one stride-1 convolution before them) to an 8x8 grid, one token per
  patch, row-major, at positions ``0..64`` (token_offset 0).
  The vision stem is not conditioned on language: text and image meet only in the transformer;
- instruction: the contract's ``bytes`` encoding, 4 bytes merged into one token (16 tokens,
  all-padding tokens masked as keys);
- query: a learned last token. In pretraining it answers the question (a pointer over the
  final image tokens for "where", a classifier for yes / no / counts); its attention row per
  layer is the model's ``attention`` output, what ATA probes.

Action expert (trained on demos, :mod:`ata_sim.finetune`; pi0 / SmolVLA style): two tokens,
``[state][action readout]``, ``expert_layers`` (2) layers of self-attention, then
cross-attention to the backbone's hidden states after layer ``read_layer`` (all 81 tokens), then
an MLP. The readout predicts the action chunk (``horizon`` x 4). The backbone never sees the
state or the expert: a frame's backbone features and attention depend on image and
instruction only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from .encoding import PolicyConfig
from .policy import MASK_BIAS, Block

__all__ = ["BackboneConfig", "BackboneVla", "ExpertBlock"]


@dataclass(frozen=True)
class BackboneConfig(PolicyConfig):
    """``PolicyConfig`` (``layers`` = backbone layers, the ones whose attention is exported)
    plus the expert's shape."""

    layers: int = 4
    coords: bool = True
    aux_target: bool = True
    expert_layers: int = 2
    expert_d: int = 96
    #: backbone layer whose output the expert reads (negative: from the end)
    read_layer: int = -1
    #: answer classes of the pretraining head (see ata_sim.grounding.ANSWERS)
    answers: int = 78
    arch: str = "backbone"
    #: append the pretraining pointer head's distribution over the 64 image tokens (softmax of
    #: the "where" logits for the instruction, every head alike) as one more ``attention`` row
    #: after the ``layers`` rows: a probe ``ata serve --layer <layers>`` can pick
    pointer_probe: bool = False
    #: transformer layers of the pointer head's own, between the backbone's last layer and the
    #: pointer (0: the pointer reads the last layer directly); trained by
    #: :mod:`ata_sim.pointer_tune` with the backbone frozen, so the actions do not change
    pointer_layers: int = 0
    #: one more convolution at full resolution (stride 1, 32 channels) before the three stride-2
    #: ones: the stem sees shape detail the first stride-2 convolution loses
    fine_stem: bool = False

    @property
    def probe_layers(self) -> int:
        """Rows of the ``attention`` output: the backbone layers, plus the pointer row if on."""
        return self.layers + int(self.pointer_probe)

    @property
    def seq_len(self) -> int:
        return self.image_tokens + self.text_tokens + 1

    @property
    def read_index(self) -> int:
        return self.read_layer if self.read_layer >= 0 else self.layers + self.read_layer


class CrossAttention(nn.Module):
    def __init__(self, d: int, d_kv: int, heads: int) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, d // heads
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d_kv, 2 * d)
        self.proj = nn.Linear(d, d)

    def forward(self, x: torch.Tensor, mem: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        b, s, d = x.shape
        m = mem.shape[1]
        q = self.q(x).reshape(b, s, self.heads, self.head_dim).transpose(1, 2)
        kv = self.kv(mem).reshape(b, m, 2, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        logits = (q @ kv[0].transpose(-1, -2)) * (1.0 / math.sqrt(self.head_dim)) + bias
        out = (logits.softmax(dim=-1) @ kv[1]).transpose(1, 2).reshape(b, s, d)
        return self.proj(out)


class ExpertBlock(nn.Module):
    """Self-attention over the expert's tokens, cross-attention to the backbone, MLP."""

    def __init__(self, d: int, d_kv: int, heads: int, mlp_ratio: int) -> None:
        super().__init__()
        self.self_block = Block(d, heads, mlp_ratio)
        self.norm_x = nn.LayerNorm(d)
        self.norm_mem = nn.LayerNorm(d_kv)
        self.cross = CrossAttention(d, d_kv, heads)
        self.norm_out = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, mlp_ratio * d), nn.GELU(), nn.Linear(mlp_ratio * d, d))

    def forward(self, x: torch.Tensor, mem: torch.Tensor, mem_bias: torch.Tensor) -> torch.Tensor:
        zero = torch.zeros(1, 1, 1, x.shape[1], dtype=x.dtype)
        x, _ = self.self_block(x, zero)
        x = x + self.cross(self.norm_x(x), self.norm_mem(mem), mem_bias)
        return x + self.mlp(self.norm_out(x))


class BackboneVla(nn.Module):
    """Backbone + action expert; ``forward`` is the ONNX graph (actions, query attention rows)."""

    coord_grid: torch.Tensor
    action_scale: torch.Tensor
    action_offset: torch.Tensor
    state_offset: torch.Tensor
    state_scale: torch.Tensor

    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d, de = cfg.d_model, cfg.expert_d
        first = [nn.Conv2d(5, 32, 3, padding=1), nn.GELU(), nn.Conv2d(32, 32, 3, stride=2, padding=1)] \
            if cfg.fine_stem else [nn.Conv2d(5, 32, 3, stride=2, padding=1)]
        self.stem = nn.Sequential(
            *first, nn.GELU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(64, d, 3, stride=2, padding=1),
        )
        lin = torch.linspace(-1.0, 1.0, cfg.image_size)
        yy, xx = torch.meshgrid(lin, lin, indexing="ij")
        self.register_buffer("coord_grid", torch.stack([xx, yy])[None], persistent=False)
        self.img_pos = nn.Parameter(torch.randn(1, cfg.image_tokens, d) * 0.02)
        self.img_norm = nn.LayerNorm(d)
        self.byte = nn.Embedding(257, d)
        self.byte_pos = nn.Parameter(torch.randn(1, cfg.instruction_tokens, d) * 0.02)
        self.group = nn.Linear(cfg.byte_group * d, d)
        self.text_pos = nn.Parameter(torch.randn(1, cfg.text_tokens, d) * 0.02)
        self.query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.blocks = nn.ModuleList([Block(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.layers)])
        self.norm = nn.LayerNorm(d)
        # pretraining answer head: pointer over the image tokens + classes beyond the 64 locations
        self.point_q = nn.Linear(d, d)
        self.point_k = nn.Linear(d, d)
        self.answer = nn.Linear(d, cfg.answers - cfg.image_tokens)
        self.pointer_blocks = nn.ModuleList([Block(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.pointer_layers)])
        # action expert
        self.state = nn.Sequential(nn.Linear(cfg.state_dim, de), nn.GELU(), nn.Linear(de, de))
        self.readout = nn.Parameter(torch.randn(1, 1, de) * 0.02)
        self.expert = nn.ModuleList(
            [ExpertBlock(de, d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.expert_layers)])
        self.expert_norm = nn.LayerNorm(de)
        self.head = nn.Linear(de, cfg.horizon * cfg.action_dim)
        self.aux = nn.Linear(de, 2)
        self.register_buffer("action_scale", torch.tensor(cfg.action_scale, dtype=torch.float32))
        self.register_buffer("action_offset", torch.tensor(cfg.action_offset, dtype=torch.float32))
        self.register_buffer("state_offset", torch.tensor(cfg.state_offset, dtype=torch.float32))
        self.register_buffer("state_scale", torch.tensor(cfg.state_scale, dtype=torch.float32))

    def trunk_parameters(self) -> list[nn.Parameter]:
        """The backbone without its answer head: vision stem, text embedding, layers, positions and
        query token, what the action expert reads."""
        mods = [self.stem, self.img_norm, self.byte, self.group, *self.blocks]
        return [*(p for m in mods for p in m.parameters()), self.img_pos, self.byte_pos, self.text_pos, self.query]

    def backbone_parameters(self) -> list[nn.Parameter]:
        """Trunk and answer head: what pretraining trains."""
        return [*self.trunk_parameters(), *self.head_parameters()]

    def expert_parameters(self) -> list[nn.Parameter]:
        ids = {id(p) for p in self.backbone_parameters()}
        return [p for p in self.parameters() if id(p) not in ids]

    def backbone(
        self, image: torch.Tensor, instruction: torch.Tensor
    ) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
        """Hidden states after each layer ``[B, 81, d]``, query attention rows
        ``[B, layers, heads, 81]`` and the key bias ``[B, 1, 1, 81]``."""
        cfg = self.cfg
        b = image.shape[0]
        image = torch.cat([image, self.coord_grid.expand(b, -1, -1, -1)], dim=1)
        ids = instruction.to(torch.int64)
        tok = (self.byte(ids) + self.byte_pos).reshape(b, cfg.text_tokens, cfg.byte_group * cfg.d_model)
        txt = self.group(tok) + self.text_pos
        is_pad = ids.reshape(b, cfg.text_tokens, cfg.byte_group).sum(dim=-1) == 0
        img = self.img_norm(self.stem(image).flatten(2).transpose(1, 2)) + self.img_pos
        x = torch.cat([img, txt, self.query.expand(b, -1, -1)], dim=1)
        bias = torch.cat([torch.zeros(b, cfg.image_tokens, dtype=x.dtype), is_pad.to(x.dtype) * MASK_BIAS,
                          torch.zeros(b, 1, dtype=x.dtype)], dim=1)[:, None, None, :]
        hidden, rows = [], []
        for block in self.blocks:
            x, row = block(x, bias)
            hidden.append(x)
            rows.append(row)
        return hidden, torch.stack(rows, dim=1), bias

    def head_parameters(self) -> list[nn.Parameter]:
        """The answer head's own parameters (pointer layers, final norm, pointer, classifier):
        what :mod:`ata_sim.pointer_tune` trains; the actions do not depend on them."""
        mods = [*self.pointer_blocks, self.norm, self.point_q, self.point_k, self.answer]
        return [p for m in mods for p in m.parameters()]

    def answer_logits(self, hidden: list[torch.Tensor], bias: torch.Tensor) -> torch.Tensor:
        """Pretraining answers ``[B, answers]``: 64 pointer logits, then the other classes
        (``bias``: the key bias of :meth:`backbone`)."""
        h = hidden[-1]
        for block in self.pointer_blocks:
            h, _ = block(h, bias)
        h = self.norm(h)
        q, img = h[:, -1], h[:, : self.cfg.image_tokens]
        point = (self.point_k(img) @ self.point_q(q).unsqueeze(-1)).squeeze(-1) / math.sqrt(h.shape[-1])
        return torch.cat([point, self.answer(q)], dim=-1)

    def act(self, hidden: list[torch.Tensor], bias: torch.Tensor, state: torch.Tensor
            ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised action chunk and the auxiliary target position from backbone features."""
        cfg = self.cfg
        b = state.shape[0]
        mem = hidden[cfg.read_index]
        st = self.state((state - self.state_offset) / self.state_scale).unsqueeze(1)
        x = torch.cat([st, self.readout.expand(b, -1, -1)], dim=1)
        for block in self.expert:
            x = block(x, mem, bias)
        h = self.expert_norm(x[:, -1])
        return self.head(h).reshape(b, cfg.horizon, cfg.action_dim), self.aux(h)

    def forward_train(
        self, image: torch.Tensor, instruction: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        hidden, rows, bias = self.backbone(image, instruction)
        raw, aux = self.act(hidden, bias, state)
        return raw, rows, aux

    def pointer_row(self, hidden: list[torch.Tensor], bias: torch.Tensor) -> torch.Tensor:
        """The pointer head's softmax over the image tokens as an attention row ``[B, 1, heads, seq]``
        (zero on the text and query tokens)."""
        cfg = self.cfg
        p = torch.softmax(self.answer_logits(hidden, bias)[:, : cfg.image_tokens], dim=-1)
        row = torch.cat([p, p.new_zeros(p.shape[0], cfg.seq_len - cfg.image_tokens)], dim=-1)
        return row[:, None, None, :].expand(-1, 1, cfg.heads, -1)

    def forward_raw(
        self, image: torch.Tensor, instruction: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        hidden, rows, bias = self.backbone(image, instruction)
        raw, _ = self.act(hidden, bias, state)
        if self.cfg.pointer_probe:
            rows = torch.cat([rows, self.pointer_row(hidden, bias)], dim=1)
        return raw, rows

    def forward(
        self, image: torch.Tensor, instruction: torch.Tensor, state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        raw, rows = self.forward_raw(image, instruction, state)
        return raw * self.action_scale + self.action_offset, rows
