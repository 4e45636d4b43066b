"""transformers' own ``PI0ForConditionalGeneration`` (transformers >= 5) behind the torch backend.

    python -m ata_client.torch_backend --model DIR --adapter ata_client.adapters.pi0_transformers:PI0Adapter

``DIR`` holds the model (``save_pretrained``) and ``ata_adapter.json`` (cameras, action shape,
the noise seed; :class:`~ata_client.adapters._common.AdapterConfig`).  :func:`save_tiny_pi0`
writes a tiny random one (the tests').

Where the attention is read: the PaliGemma prefix, ``model.model.vlm.language_model.layers[L]``
(Gemma attention, bidirectional over the prefix), run exactly as ``sample_actions`` runs it
(``embed_prefix`` then the VLM with 1-based positions and ``token_type_ids`` of zeros).  The
prefix is ``[camera 0 image tokens] [camera 1 image tokens] ... [BOS] [instruction] [\\n]``
(PI0Processor's layout): camera ``k``'s ``(image_size / patch_size)^2`` tokens start at
``k * tokens_per_image``; the query is the last prefix token (the ``\\n`` after the
instruction).  The SigLIP tower runs in full before layer 0; early exit saves the rest of the
VLM and the whole flow-matching loop (``num_inference_steps`` passes of the action expert).

Tokens: with ``extra.byte_tokens`` (the tiny model) the instruction is UTF-8 bytes at
``text_token_offset``; otherwise ``DIR`` must hold the PI0 processor's tokenizer files
(``PI0Processor.from_pretrained(DIR)``), never downloaded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from ..probe import ImageSpan
from ..torch_backend import EncodedObservation, VlaAdapter
from ..types import BackendInfo, CameraSpec, Observation, TokenLayout
from ._common import AdapterConfig, byte_tokens, cameras_from, frame, grid_of, state_vector, to_chw

KIND = "transformers-pi0"

__all__ = ["PI0Adapter", "PI0Prefix", "save_tiny_pi0"]


class PI0Prefix(nn.Module):
    """The VLM prefix pass of ``PI0ForConditionalGeneration.sample_actions``, as a module the probe calls."""

    def __init__(self, pi0: Any) -> None:
        super().__init__()
        self.pi0 = pi0

    def forward(
        self,
        input_ids: torch.Tensor,
        pixel_values: torch.Tensor,
        pixel_attention_mask: torch.Tensor,
        attention_mask: torch.Tensor,
        use_cache: bool = False,
        output_attentions: bool = False,
    ) -> Any:
        m = self.pi0.model
        inputs_embeds = m.embed_prefix(input_ids, pixel_values, pixel_attention_mask)
        return m.vlm(
            inputs_embeds=inputs_embeds,
            attention_mask=attention_mask,
            position_ids=attention_mask.cumsum(-1) - 1,
            token_type_ids=torch.zeros_like(inputs_embeds)[:, :, 0],
            use_cache=use_cache,
            output_attentions=output_attentions,
        )


class PI0Adapter(VlaAdapter):
    """``PI0ForConditionalGeneration`` with fixed noise: ``Predict`` = ``sample_actions``."""

    def __init__(self, model: Any, config: AdapterConfig, processor: Any = None) -> None:
        self.model = model
        self.pi0: Any = model  # the same, as transformers' (untyped) model
        self.config = config
        self.processor = processor
        p = next(model.parameters())
        self.device, self.dtype = p.device, p.dtype
        cfg = model.config
        vision = cfg.vlm_config.vision_config
        self.tokens_per_image = (int(vision.image_size) // int(vision.patch_size)) ** 2
        self.image_size = int(vision.image_size)
        self.grid = grid_of(self.tokens_per_image)
        self.image_token_id = int(cfg.vlm_config.image_token_id)
        self.prefix = PI0Prefix(model)
        self.num_layers = int(cfg.vlm_config.text_config.num_hidden_layers)

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        *,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        attn_implementation: str | None = "sdpa",
    ) -> PI0Adapter:
        """Load ``path`` (model + ``ata_adapter.json``; the processor too unless byte tokens)."""
        from transformers import PI0ForConditionalGeneration

        config = AdapterConfig.load(path, KIND)
        kwargs: dict[str, Any] = {"dtype": dtype, "local_files_only": True}
        if attn_implementation:
            kwargs["attn_implementation"] = attn_implementation
        model: Any = PI0ForConditionalGeneration.from_pretrained(str(path), **kwargs)
        processor = None
        if not config.extra.get("byte_tokens"):
            from transformers import PI0Processor

            processor = PI0Processor.from_pretrained(str(path), local_files_only=True)
        return cls(model.to(device).eval(), config, processor)

    @property
    def probe_model(self) -> nn.Module:
        return self.prefix

    @property
    def probe_layers(self) -> nn.ModuleList | None:
        return self.pi0.model.vlm.language_model.layers  # type: ignore[no-any-return]

    def info(self) -> BackendInfo:
        n = self.tokens_per_image
        cams = tuple(
            CameraSpec(c.name, TokenLayout(*self.grid, k * n), c.width, c.height, required=True)
            for k, c in enumerate(self.config.cameras)
        )
        return BackendInfo(
            name=self.config.name or "pi0",
            version=KIND,
            num_layers=self.num_layers,
            cameras=cams,
            action_dim=self.config.action_dim,
            action_horizon=self.config.action_horizon,
            supports_attention=True,
            supports_per_head=True,
        )

    def _pixels(self, obs: Observation) -> torch.Tensor:
        frames = []
        for cam in self.config.cameras:
            x = to_chw(frame(obs, cam), self.device, torch.float32)[None]
            if x.shape[-2:] != (self.image_size, self.image_size):
                x = torch.nn.functional.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear")
            frames.append(x[0] * 2.0 - 1.0)  # SigLIP normalisation: mean 0.5, std 0.5
        return torch.stack(frames)[None].to(self.dtype)  # [1, cams, 3, H, W]

    def _ids(self, instruction: str) -> list[int]:
        ex = self.config.extra
        if self.processor is not None:
            tok = self.processor.tokenizer
            return [int(tok.bos_token_id), *tok(instruction + "\n", add_special_tokens=False).input_ids]
        text = byte_tokens(instruction, int(ex.get("text_token_offset", 3)), int(ex.get("max_instruction_bytes", 64)))
        return [int(ex.get("bos_token_id", 1)), *text, int(ex.get("newline_token_id", 2))]

    def encode(self, obs: Observation) -> EncodedObservation:
        n_cam = len(self.config.cameras)
        ids = [self.image_token_id] * (self.tokens_per_image * n_cam) + self._ids(obs.instruction)
        input_ids = torch.tensor([ids], dtype=torch.long, device=self.device)
        inputs = {
            "input_ids": input_ids,
            "pixel_values": self._pixels(obs),
            "pixel_attention_mask": torch.ones(1, n_cam, dtype=torch.bool, device=self.device),
            "attention_mask": torch.ones_like(input_ids),
        }
        spans = [
            ImageSpan(offset=k * self.tokens_per_image, count=self.tokens_per_image, grid=self.grid, name=c.name)
            for k, c in enumerate(self.config.cameras)
        ]
        state = torch.from_numpy(state_vector(obs, int(self.pi0.config.max_state_dim)))[None]
        return EncodedObservation(inputs=inputs, spans=spans, extra={"state": state.to(self.device, self.dtype)})

    def noise(self) -> torch.Tensor:
        """The fixed flow-matching noise ``[1, chunk, max_action_dim]`` (from ``seed``)."""
        cfg = self.pi0.config
        g = torch.Generator().manual_seed(self.config.seed)
        return torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=g).to(self.device, self.dtype)

    def forward(self, encoded: EncodedObservation) -> Any:
        i = encoded.inputs
        return self.pi0.sample_actions(
            state=encoded.extra["state"],
            input_ids=i["input_ids"],
            pixel_values=i["pixel_values"],
            noise=self.noise(),
            attention_mask=i["attention_mask"],
            pixel_attention_mask=i["pixel_attention_mask"],
        )

    def decode(self, outputs: Any, encoded: EncodedObservation) -> npt.NDArray[np.float32]:
        a = outputs[0, : self.config.action_horizon, : self.config.action_dim]
        return np.asarray(a.float().cpu().numpy(), dtype=np.float32)


def save_tiny_pi0(
    path: str | Path,
    *,
    cameras: tuple[tuple[str, int, int], ...] = (("base", 32, 32), ("wrist", 32, 32)),
    action_dim: int = 6,
    action_horizon: int = 4,
    seed: int = 0,
) -> Path:
    """A tiny random PI0 (Gemma 2 layers, hidden 64, MQA; SigLIP 1 layer, 32x32 images, 8x8
    patches -> 16 tokens per camera; action expert 2 layers) in ``path``.  No download."""
    from transformers import PI0Config, PI0ForConditionalGeneration

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    vocab = 300
    gemma = dict(num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=1, head_dim=16)
    cfg = PI0Config(
        vlm_config={
            "model_type": "paligemma",
            "text_config": {"model_type": "gemma", "hidden_size": 64, "intermediate_size": 128, "vocab_size": vocab,
                            **gemma},
            "vision_config": {"model_type": "siglip_vision_model", "hidden_size": 32, "intermediate_size": 64,
                              "num_hidden_layers": 1, "num_attention_heads": 2, "image_size": 32, "patch_size": 8,
                              "vision_use_head": False},
            "projection_dim": 64,
            "image_token_id": vocab - 1,
        },
        dit_config={"model_type": "gemma", "hidden_size": 32, "intermediate_size": 64, **gemma},
        chunk_size=max(4, action_horizon),
        max_state_dim=8,
        max_action_dim=max(8, action_dim),
        num_inference_steps=3,
    )  # fmt: skip
    torch.manual_seed(seed)
    model = PI0ForConditionalGeneration(cfg).eval()
    with torch.no_grad():  # attention of a visible size
        g = torch.Generator().manual_seed(seed + 1)
        for layer in model.model.vlm.language_model.layers:
            for proj in (layer.self_attn.q_proj, layer.self_attn.k_proj):
                proj.weight.copy_(torch.randn(proj.weight.shape, generator=g) * 0.3)
    model.save_pretrained(str(path))
    AdapterConfig(
        kind=KIND,
        cameras=cameras_from(cameras),
        action_dim=action_dim,
        action_horizon=action_horizon,
        state_dim=8,
        seed=seed,
        name="tiny-pi0",
        extra={"byte_tokens": True, "bos_token_id": 2, "newline_token_id": 1, "text_token_offset": 3,
               "max_instruction_bytes": 40},
    ).save(path)  # fmt: skip
    return path
