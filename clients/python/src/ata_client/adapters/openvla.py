"""OpenVLA (Prismatic) behind the torch backend.

    python -m ata_client.torch_backend --model DIR --adapter ata_client.adapters.openvla:OpenVLAAdapter

Layout (openvla/openvla ``modeling_prismatic.py``): a Llama-2 decoder over
``[BOS] [256 patch tokens, 16x16, fused DINOv2 + SigLIP] [prompt tokens]``, prompt
``In: What action should the robot take to {task}?\\nOut:`` plus token 29871; the action is
``action_dim`` greedily decoded tokens, each the bin ``vocab_size - id`` of ``n_action_bins``
uniform bins over [-1, 1], un-normalised with the dataset's q01/q99.

Where the attention is read: ``language_model.model.layers[L]`` (Llama attention, causal), query
= the last prompt token (29871, the prefill's last position), image tokens at positions 1..256
(``TokenLayout(16, 16, 1)``).  The vision backbone and projector run in full before layer 0;
early exit saves the rest of the prefill and the ``action_dim`` decoding steps.

``DIR`` is either a real OpenVLA checkpoint (``AutoModelForVision2Seq`` with its remote code and
``AutoProcessor``, both from ``DIR`` only; ``ata_adapter.json`` kind ``openvla``, ``extra.unnorm_key``)
or the tests' tiny stand-in (:class:`TinyPrismatic`, kind ``openvla-standin``, written by
:func:`save_tiny_openvla`): the same module layout and forward (``vision_backbone`` ->
``projector`` -> embeddings spliced after BOS -> ``language_model``), a one-layer patch embedding
for the vision backbone, byte tokens for the tokenizer.
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from ..probe import ImageSpan
from ..torch_backend import EncodedObservation, VlaAdapter
from ..types import BackendInfo, CameraSpec, Observation, TokenLayout
from ._common import AdapterConfig, byte_tokens, cameras_from, frame, grid_of, to_chw

__all__ = ["OpenVLAAdapter", "TinyPrismatic", "save_tiny_openvla"]

PROMPT = "In: What action should the robot take to {task}?\nOut:"
ACTION_PREFIX_TOKEN = 29871


class TinyPrismatic(nn.Module):
    """A stand-in with Prismatic's layout: ``vision_backbone`` (patch embedding: ``[B, 3, H, W]`` ->
    ``[B, N, Dv]``), ``projector`` (MLP to the LM width), ``language_model`` (a
    ``LlamaForCausalLM``), and Prismatic's forward: patch embeddings spliced in after BOS; with a
    cache and one new token, the language model alone."""

    def __init__(self, language_model: Any, image_size: int, patch: int, vision_dim: int = 32) -> None:
        super().__init__()
        hidden = int(language_model.config.hidden_size)
        self.vision_backbone = nn.Sequential(nn.Conv2d(3, vision_dim, patch, stride=patch), nn.Flatten(2))
        self.projector = nn.Sequential(nn.Linear(vision_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden))
        self.language_model = language_model
        self.config = language_model.config
        self.num_patches = (image_size // patch) ** 2

    def forward(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor,
        pixel_values: torch.Tensor | None = None,
        past_key_values: Any = None,
        use_cache: bool = False,
        output_attentions: bool = False,
    ) -> Any:
        lm = self.language_model
        # transformers 5 calls the cache argument `cache`, 4.x `past_key_values`
        cache_kw = "cache" if "cache" in inspect.signature(lm.forward).parameters else "past_key_values"
        if past_key_values is not None and input_ids.shape[1] == 1:
            return lm(input_ids=input_ids, attention_mask=attention_mask, use_cache=True, **{cache_kw: past_key_values})
        assert pixel_values is not None
        patches = self.projector(self.vision_backbone(pixel_values).transpose(1, 2))  # [B, N, D]
        embeds = lm.get_input_embeddings()(input_ids)
        embeds = torch.cat([embeds[:, :1], patches.to(embeds.dtype), embeds[:, 1:]], dim=1)
        mask = torch.cat([attention_mask[:, :1], attention_mask.new_ones(patches.shape[:2]), attention_mask[:, 1:]], 1)
        return lm(
            inputs_embeds=embeds,
            attention_mask=mask,
            use_cache=use_cache,
            output_attentions=output_attentions,
            **({cache_kw: past_key_values} if past_key_values is not None else {}),
        )


class OpenVLAAdapter(VlaAdapter):
    """Greedy decoding of ``action_dim`` action tokens with a KV cache, as ``predict_action``."""

    def __init__(self, model: Any, config: AdapterConfig, processor: Any = None) -> None:
        self.model = model
        self.vla: Any = model
        self.config = config
        self.processor = processor
        p = next(model.parameters())
        self.device, self.dtype = p.device, p.dtype
        ex = config.extra
        self.num_patches = int(ex.get("num_patches", getattr(model, "num_patches", 256)))
        self.grid = grid_of(self.num_patches)
        text_cfg = model.config.text_config if hasattr(model.config, "text_config") else model.config
        pad = int(getattr(model.config, "pad_to_multiple_of", 0) or 0)
        self.vocab_size = int(ex.get("vocab_size", int(text_cfg.vocab_size) - pad))
        bins = np.linspace(-1, 1, int(ex.get("n_action_bins", getattr(model.config, "n_action_bins", 256))))
        self.bin_centers = (bins[:-1] + bins[1:]) / 2.0
        stats = ex.get("action_stats")
        if stats is None and ex.get("unnorm_key") and hasattr(model.config, "norm_stats"):
            stats = model.config.norm_stats[ex["unnorm_key"]]["action"]
        self.stats = stats
        self.num_layers = int(text_cfg.num_hidden_layers)

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        *,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        attn_implementation: str | None = "sdpa",
    ) -> OpenVLAAdapter:
        """Load a real OpenVLA checkpoint or the tiny stand-in from ``path`` (never downloaded)."""
        path = Path(path)
        kind = json.loads((path / "ata_adapter.json").read_text(encoding="utf-8")).get("kind")
        config = AdapterConfig.load(path, str(kind))
        processor = None
        if kind == "openvla-standin":
            from safetensors.torch import load_file
            from transformers import AutoModelForCausalLM

            kwargs: dict[str, Any] = {"dtype": dtype, "local_files_only": True}
            if attn_implementation:
                kwargs["attn_implementation"] = attn_implementation
            lm = AutoModelForCausalLM.from_pretrained(str(path / "language_model"), **kwargs)
            ex = config.extra
            model: Any = TinyPrismatic(lm, int(ex["image_size"]), int(ex["patch"]), int(ex["vision_dim"]))
            model.vision_backbone.load_state_dict(load_file(str(path / "vision_backbone.safetensors")))
            model.projector.load_state_dict(load_file(str(path / "projector.safetensors")))
            model = model.to(device, dtype)
        elif kind == "openvla":
            import transformers
            from transformers import AutoProcessor

            # OpenVLA's remote code registers with AutoModelForVision2Seq (transformers 4.x)
            auto: Any = (
                getattr(transformers, "AutoModelForVision2Seq", None) or transformers.AutoModelForImageTextToText
            )
            kw: dict[str, Any] = {"torch_dtype": dtype, "trust_remote_code": True, "local_files_only": True}
            if attn_implementation:
                kw["attn_implementation"] = attn_implementation
            model = auto.from_pretrained(str(path), **kw).to(device)
            processor = AutoProcessor.from_pretrained(str(path), trust_remote_code=True, local_files_only=True)
        else:
            raise ValueError(f"{path}: ata_adapter.json kind {kind!r}: expected openvla or openvla-standin")
        return cls(model.eval(), config, processor)

    @property
    def probe_layers(self) -> nn.ModuleList | None:
        return self.vla.language_model.model.layers  # type: ignore[no-any-return]

    def info(self) -> BackendInfo:
        (cam,) = self.config.cameras
        return BackendInfo(
            name=self.config.name or "openvla",
            version=self.config.kind,
            num_layers=self.num_layers,
            cameras=(CameraSpec(cam.name, TokenLayout(*self.grid, 1), cam.width, cam.height, required=True),),
            action_dim=self.config.action_dim,
            action_horizon=1,
            supports_attention=True,
            supports_per_head=True,
        )

    def encode(self, obs: Observation) -> EncodedObservation:
        (cam,) = self.config.cameras
        image = frame(obs, cam)
        prompt = PROMPT.format(task=obs.instruction.lower())
        if self.processor is not None:
            from PIL import Image

            batch = self.processor(prompt, Image.fromarray(image))
            ids = batch["input_ids"].to(self.device)
            pixel_values = batch["pixel_values"].to(self.device, self.dtype)
            if int(ids[0, -1]) != ACTION_PREFIX_TOKEN:
                ids = torch.cat([ids, torch.tensor([[ACTION_PREFIX_TOKEN]], device=self.device)], dim=1)
        else:
            ex = self.config.extra
            text = byte_tokens(prompt, int(ex.get("text_token_offset", 3)), int(ex.get("max_prompt_bytes", 200)))
            ids = torch.tensor([[int(ex.get("bos_token_id", 1)), *text, int(ex["action_prefix_token_id"])]])
            ids = ids.to(self.device)
            pixel_values = (to_chw(image, self.device, torch.float32) * 2.0 - 1.0)[None].to(self.dtype)
        inputs = {"input_ids": ids, "attention_mask": torch.ones_like(ids), "pixel_values": pixel_values}
        span = ImageSpan(offset=1, count=self.num_patches, grid=self.grid, name=cam.name)
        return EncodedObservation(inputs=inputs, spans=[span])

    def forward(self, encoded: EncodedObservation) -> Any:
        i = encoded.inputs
        ids, mask = i["input_ids"], i["attention_mask"]
        out = self.vla(input_ids=ids, attention_mask=mask, pixel_values=i["pixel_values"], use_cache=True)
        full_mask = torch.cat([mask[:, :1], mask.new_ones(1, self.num_patches), mask[:, 1:]], dim=1)
        tokens = []
        for step in range(self.config.action_dim):
            nxt = out.logits[:, -1].argmax(-1, keepdim=True)
            tokens.append(int(nxt))
            if step + 1 == self.config.action_dim:
                break
            full_mask = torch.cat([full_mask, full_mask.new_ones(1, 1)], dim=1)
            cache = out["cache"] if "cache" in out.keys() else out.past_key_values
            out = self.vla(input_ids=nxt, attention_mask=full_mask, past_key_values=cache, use_cache=True)
        return tokens

    def decode(self, outputs: Any, encoded: EncodedObservation) -> npt.NDArray[np.float32]:
        ids = np.asarray(outputs, dtype=np.int64)
        bins = np.clip(self.vocab_size - ids - 1, 0, self.bin_centers.shape[0] - 1)
        a = self.bin_centers[bins]
        if self.stats is not None:
            lo, hi = np.asarray(self.stats["q01"], np.float64), np.asarray(self.stats["q99"], np.float64)
            mask = np.asarray(self.stats.get("mask", np.ones_like(lo, dtype=bool)), dtype=bool)
            a = np.where(mask, 0.5 * (a + 1) * (hi - lo) + lo, a)
        return np.asarray(a, dtype=np.float32).reshape(1, -1)


def save_tiny_openvla(
    path: str | Path, *, camera: tuple[str, int, int] = ("primary", 32, 32), patch: int = 8, seed: int = 0
) -> Path:
    """The tests' tiny stand-in: Llama 2 layers (hidden 64, 4 heads), 32x32 images in 8x8 patches
    (16 patch tokens after BOS), 7 action tokens from the last 32 ids of a 320-token vocabulary."""
    from safetensors.torch import save_file
    from transformers import LlamaConfig, LlamaForCausalLM

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    cfg = LlamaConfig(
        vocab_size=320, hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=4, max_position_embeddings=512, bos_token_id=1, eos_token_id=2, pad_token_id=0,
    )  # fmt: skip
    lm = LlamaForCausalLM(cfg).eval()
    with torch.no_grad():
        g = torch.Generator().manual_seed(seed + 1)
        for layer in lm.model.layers:
            for proj in (layer.self_attn.q_proj, layer.self_attn.k_proj):
                proj.weight.copy_(torch.randn(proj.weight.shape, generator=g) * 0.3)
        lm.lm_head.weight[:-32].zero_()  # greedy tokens among the action ids, as a trained OpenVLA's
        lm.lm_head.weight[-32:].mul_(20.0)
    model = TinyPrismatic(lm, camera[1], patch)
    lm.save_pretrained(str(path / "language_model"))
    save_file(
        {k: v.contiguous() for k, v in model.vision_backbone.state_dict().items()},
        str(path / "vision_backbone.safetensors"),
    )
    save_file({k: v.contiguous() for k, v in model.projector.state_dict().items()}, str(path / "projector.safetensors"))
    AdapterConfig(
        kind="openvla-standin",
        cameras=cameras_from([camera]),
        action_dim=7,
        action_horizon=1,
        seed=seed,
        name="tiny-openvla",
        extra={"image_size": camera[1], "patch": patch, "vision_dim": 32, "num_patches": (camera[1] // patch) ** 2,
               "n_action_bins": 33, "bos_token_id": 1, "action_prefix_token_id": 290, "text_token_offset": 3,
               "action_stats": {"q01": [-0.5] * 7, "q99": [0.5] * 7}},
    ).save(path)  # fmt: skip
    return path
