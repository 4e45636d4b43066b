"""LeRobot policies behind the torch backend (in the LeRobot environment, ``.venv-lerobot``).

    .venv-lerobot/bin/python -m ata_client.torch_backend --model DIR \\
        --adapter ata_client.adapters.lerobot:LeRobotAdapter

``DIR`` holds a LeRobot policy (``policy.save_pretrained``: ``config.json`` + ``model.safetensors``;
its VLM backbone named by a local path) and ``ata_adapter.json`` (kind ``lerobot``:
``extra.policy`` = ``smolvla``, cameras in the policy's image-feature order, action shape, noise
seed, tokens).  ``Predict`` is the policy's own ``predict_action_chunk`` on a batch built from the
observation (frames as ``observation.images.<camera>`` in [0, 1], the state vector as
``observation.state``, the instruction as ``observation.language.tokens``), with the flow-matching
noise drawn from ``seed`` in a forked RNG.  Normalisation: the policy's own processors are not
applied (the tiny models have none); a real checkpoint's normaliser is the user's to add.

SmolVLA -- where the attention is read: ``model.vlm_with_expert`` text layers; its layers never
call ``self_attn.forward`` (they use the projections, their own RoPE and a boolean mask and call
``SmolVLMWithExpertModel.eager_attention_forward``), so :class:`SmolVLAProbe` wraps that method
for the prefix pass (the first ``vlm_with_expert.forward`` of ``sample_actions``, run alone by
:class:`SmolVLAPrefix`) and reads the query/key it is handed at layer ``L``, then stops.  The
prefix is ``[camera 0 tokens] [camera 1 tokens] ... [language] [state]`` (64 tokens per camera at
SmolVLA's size, 8x8 after the pixel-shuffle connector; 16 = 4x4 for the tiny model); the query
is the state token, the prefix's last.  The vision tower runs in full before layer 0.  Its
self-check compares the probe's row, applied to the values, with the attention output the model
itself computes at the query (its attention function returns no weights).

pi0 / pi0.5 / pi0-FAST (lerobot >= 0.5; in 0.4.4, the newest for Python 3.11, they refuse to build
on PyPI's transformers: they check for LeRobot's patched transformers fork, which only GitHub has):
the attention is read in ``paligemma_with_expert.paligemma.model.language_model.layers[L]``
(transformers' Gemma attention, so the ordinary probe) during the prefix pass, run alone by
:class:`PiPrefix` (pi0, pi0.5: ``[images] [language]``, bidirectional, query = the last valid
language token) or :class:`PiFastPrefix` (pi0-FAST: ``[images] [language] [BOS]``, query = BOS).
256 tokens (16x16) per camera at ``256 * k`` at 224 px.  :func:`tiny_pi_policy` builds tiny ones
in code.  docs/adapters.md has the details and the costs.
"""

from __future__ import annotations

import inspect
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from ..probe import AttentionProbe, ImageSpan, ProbeError, ProbeResult, VerifyReport
from ..probe._probe import TOLERANCE, _Pending, _result
from ..probe._types import _EarlyExit
from ..torch_backend import EncodedObservation, VlaAdapter
from ..types import BackendInfo, CameraSpec, Observation, TokenLayout
from ._common import AdapterConfig, byte_tokens, cameras_from, frame, grid_of, state_vector, to_chw

KIND = "lerobot"

__all__ = [
    "LeRobotAdapter",
    "PiFastPrefix",
    "PiPrefix",
    "SmolVLAPrefix",
    "SmolVLAProbe",
    "save_tiny_smolvla",
    "tiny_pi_policy",
]


class SmolVLAPrefix(nn.Module):
    """The prefix pass of SmolVLA's ``sample_actions``, as a module the probe calls."""

    def __init__(self, flow: Any) -> None:
        super().__init__()
        self.flow = flow

    def forward(
        self,
        images: list[torch.Tensor],
        img_masks: list[torch.Tensor],
        lang_tokens: torch.Tensor,
        lang_masks: torch.Tensor,
        state: torch.Tensor,
        use_cache: bool = False,
    ) -> Any:
        from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks

        f = self.flow
        embs, pad_masks, att_masks = f.embed_prefix(images, img_masks, lang_tokens, lang_masks, state=state)
        att_2d = make_att_2d_masks(pad_masks, att_masks)
        position_ids = torch.cumsum(pad_masks, dim=1) - 1
        vwe = f.vlm_with_expert
        extra = {"fill_kv_cache": True} if "fill_kv_cache" in inspect.signature(vwe.forward).parameters else {}
        return vwe.forward(
            attention_mask=att_2d,
            position_ids=position_ids,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=f.config.use_cache,
            **extra,  # lerobot 0.4.x
        )


class PiPrefix(nn.Module):
    """The prefix pass of pi0 / pi0.5's ``sample_actions`` (lerobot >= 0.5), as a module the probe calls:
    ``embed_prefix`` -> the 2D prefix mask (bidirectional) -> its 4D float form -> the PaliGemma
    language model alone, eager, as ``sample_actions`` sets it."""

    def __init__(self, flow: Any) -> None:
        super().__init__()
        self.flow = flow

    def forward(
        self,
        images: list[torch.Tensor],
        img_masks: list[torch.Tensor],
        lang_tokens: torch.Tensor,
        lang_masks: torch.Tensor,
        use_cache: bool = False,
    ) -> Any:
        from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

        f = self.flow
        embs, pad_masks, att_masks = f.embed_prefix(images, img_masks, lang_tokens, lang_masks)
        att_4d = prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks))
        pwe = f.paligemma_with_expert
        pwe.paligemma.model.language_model.config._attn_implementation = "eager"
        return pwe.forward(
            attention_mask=att_4d,
            position_ids=torch.cumsum(pad_masks, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=False,
        )


class PiFastPrefix(nn.Module):
    """The prefill of pi0-FAST's ``sample_actions_fast_kv_cache`` (lerobot >= 0.5), as a module the
    probe calls: ``[images] [language] [BOS]`` (the BOS appended as there), bidirectional over the
    images and language, through the PaliGemma language model alone."""

    def __init__(self, flow: Any) -> None:
        super().__init__()
        self.flow = flow

    def forward(
        self,
        images: list[torch.Tensor],
        img_masks: list[torch.Tensor],
        lang_tokens: torch.Tensor,
        lang_masks: torch.Tensor,
        use_cache: bool = False,
    ) -> Any:
        from lerobot.policies.common.vla_utils import prepare_attention_masks_4d

        f = self.flow
        b = lang_tokens.shape[0]
        bos = torch.full((b, 1), f._paligemma_tokenizer.bos_token_id, dtype=torch.long, device=lang_tokens.device)
        tokens = torch.cat([lang_tokens, bos], dim=1)
        masks = torch.cat([lang_masks, torch.ones((b, 1), dtype=torch.bool, device=lang_masks.device)], dim=1)
        embs, pad_masks, att_masks, _, _ = f.embed_prefix_fast(images, img_masks, tokens, masks)
        return f.paligemma_with_expert.forward(
            attention_mask=prepare_attention_masks_4d(att_masks, dtype=embs.dtype),
            position_ids=torch.cumsum(pad_masks, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=False,
            adarms_cond=[None, None],
        )


class SmolVLAProbe(AttentionProbe):
    """The probe for SmolVLA: reads the query/key handed to ``eager_attention_forward`` at layer ``L``."""

    def __init__(self, prefix: SmolVLAPrefix, layer: int) -> None:
        self.vwe = prefix.flow.vlm_with_expert
        super().__init__(prefix, layer, layers=self.vwe.get_vlm_model().text_model.layers)
        cfg = self.vwe.config.text_config
        self.groups = int(cfg.num_attention_heads) // int(cfg.num_key_value_heads)

    def run_layers(
        self,
        inputs: Mapping[str, Any],
        spans: Sequence[ImageSpan],
        layers: Sequence[int],
        *,
        early_exit: bool = True,
        query_position: int | None = None,
    ) -> dict[int, ProbeResult]:
        return self._run(inputs, spans, layers, early_exit, query_position, None)

    def _run(
        self,
        inputs: Mapping[str, Any],
        spans: Sequence[ImageSpan],
        layers: Sequence[int],
        early_exit: bool,
        query_position: int | None,
        outputs: dict[int, tuple[torch.Tensor, torch.Tensor]] | None,
    ) -> dict[int, ProbeResult]:
        wanted = sorted({int(i) % self.num_layers for i in layers})
        for i in wanted:
            if i in self.refused:
                raise ProbeError(self.refused[i])
        last = wanted[-1]
        calls = [0]
        results: dict[int, ProbeResult] = {}
        original = self.vwe.eager_attention_forward

        def wrapped(
            attention_mask: torch.Tensor,
            batch_size: int,
            head_dim: int,
            q: torch.Tensor,
            k: torch.Tensor,
            v: torch.Tensor,
        ) -> torch.Tensor:
            i = calls[0]
            calls[0] += 1
            if i in wanted and i not in results and q.shape[1] == k.shape[1]:
                seq = q.shape[1]
                keep = torch.diagonal(attention_mask, dim1=-2, dim2=-1).bool()  # [B, S]
                if query_position is not None:
                    q_pos = torch.full((q.shape[0],), query_position % seq, dtype=torch.long, device=q.device)
                else:
                    idx = torch.arange(seq, device=q.device).expand_as(keep)
                    q_pos = torch.where(keep, idx, torch.full_like(idx, -1)).max(dim=-1).values
                row = self._row(attention_mask, q, k, q_pos, head_dim)
                res = _result(i, row, _Pending(bound={}, q_pos=q_pos, keep=keep, seq=seq), tuple(spans))
                res.method = "intercepted"
                res.layers_run = i + 1
                results[i] = res
                if early_exit and i == last and outputs is None:
                    raise _EarlyExit()
            out = original(attention_mask, batch_size, head_dim, q, k, v)
            if outputs is not None and i in results:
                outputs[i] = (out.detach(), v.detach())
                if i == last:
                    raise _EarlyExit()
            return out

        self.vwe.eager_attention_forward = wrapped
        try:
            with torch.no_grad():
                self.model(**inputs)
        except _EarlyExit:
            pass
        finally:
            del self.vwe.eager_attention_forward  # back to the class's method
        for i in wanted:
            if i not in results:
                raise ProbeError(f"{self.family}: layer {i}'s attention never ran in the prefix pass")
            results[i].early_exit = early_exit
        return results

    def _row(
        self, mask: torch.Tensor, q: torch.Tensor, k: torch.Tensor, q_pos: torch.Tensor, head_dim: int
    ) -> torch.Tensor:
        """As ``eager_attention_forward``: float32, ``head_dim**-0.5``, boolean mask, GQA expand."""
        b = torch.arange(q.shape[0], device=q.device)
        qr = q[b, q_pos].to(torch.float32)  # [B, Hq, D]
        kk = k.to(torch.float32).repeat_interleave(self.groups, dim=2)  # [B, S, Hq, D]
        logits = torch.einsum("bhd,bshd->bhs", qr, kk) * head_dim**-0.5
        allowed = mask[b, q_pos][:, None, :]  # [B, 1, S]
        logits = torch.where(allowed, logits, torch.finfo(torch.float32).min)
        return torch.softmax(logits, dim=-1)

    def verify(
        self,
        inputs: Mapping[str, Any],
        spans: Sequence[ImageSpan] = (),
        *,
        layers: Sequence[int] | None = None,
        tolerance: float | None = None,
        query_position: int | None = None,
        refuse: bool = True,
    ) -> VerifyReport:
        """The probe's row applied to the values against the attention output the model computes at
        the query, per layer (SmolVLA's attention function returns no weights)."""
        import time

        t0 = time.perf_counter()
        wanted = sorted({int(i) % self.num_layers for i in (layers if layers is not None else [self.layer])})
        if tolerance is None:
            p = next(self.layers.parameters(), None)
            tolerance = TOLERANCE.get(p.dtype if p is not None else torch.float32, 3e-2)
        report = VerifyReport(family=self.family, errors={}, tolerance=float(tolerance))
        for i in wanted:
            self.refused.pop(i, None)
        outputs: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        try:
            results = self._run(inputs, spans, wanted, True, query_position, outputs)
        except ProbeError as e:
            report.failures = {i: str(e) for i in wanted}
            results = {}
        for i, res in results.items():
            out, v = outputs[i]
            b = torch.arange(out.shape[0])
            vv = v.to(torch.float32).repeat_interleave(self.groups, dim=2)  # [B, S, Hq, D]
            mine = torch.einsum("bhs,bshd->bhd", res.row.to(torch.float32), vv).reshape(out.shape[0], -1)
            theirs = out[b, res.query_positions].to(torch.float32)
            report.errors[i] = float((mine - theirs).abs().max())
            if abs(float(res.row.sum(-1).mean()) - 1.0) > 1e-4:
                report.failures[i] = "the row does not sum to 1"
        report.layers_run = 2 * (wanted[-1] + 1)
        report.seconds = time.perf_counter() - t0
        if refuse and not report.ok:
            for i in wanted:
                if i in report.failures or report.errors.get(i, 0.0) > report.tolerance:
                    self.refused[i] = f"refused after the self-check: {report.message()}"
        return report


class LeRobotAdapter(VlaAdapter):
    """A LeRobot policy (SmolVLA) with its prefix pass probed."""

    def __init__(self, policy: Any, config: AdapterConfig, tokenizer: Any = None) -> None:
        self.policy = policy
        self.model = policy
        self.config = config
        self.tokenizer = tokenizer
        self.kind = str(config.extra.get("policy", ""))
        p = next(policy.parameters())
        self.device, self.dtype = p.device, p.dtype
        self.flow = policy.model
        self.image_keys = list(policy.config.image_features)
        if len(self.image_keys) != len(config.cameras):
            raise ValueError(f"{len(config.cameras)} cameras for the policy's image features {self.image_keys}")
        self.special = 0
        self.prefix: nn.Module
        if self.kind == "smolvla":
            self.prefix = SmolVLAPrefix(self.flow)
            size = tuple(policy.config.resize_imgs_with_padding)
            embed = self.flow.vlm_with_expert.embed_image
            self.special = 1 if self.flow.add_image_special_tokens else 0
            self.layers = self.flow.vlm_with_expert.get_vlm_model().text_model.layers
        elif self.kind in ("pi0", "pi05", "pi0_fast"):
            self.prefix = PiFastPrefix(self.flow) if self.kind == "pi0_fast" else PiPrefix(self.flow)
            size = tuple(policy.config.image_resolution)
            embed = self.flow.paligemma_with_expert.embed_image
            self.layers = self.flow.paligemma_with_expert.paligemma.model.language_model.layers
        else:
            raise ValueError(f"lerobot policy {self.kind!r}: this adapter serves smolvla, pi0, pi05 and pi0_fast")
        with torch.no_grad():
            self.tokens_per_image = int(embed(torch.zeros(1, 3, *size, device=self.device)).shape[1])
        self.grid = grid_of(self.tokens_per_image)
        self.num_layers = len(self.layers)

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        *,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        attn_implementation: str | None = None,
    ) -> LeRobotAdapter:
        """Load the policy in ``path`` (``policy.save_pretrained``) and ``ata_adapter.json``."""
        from lerobot.policies.factory import get_policy_class

        config = AdapterConfig.load(path, KIND)
        policy_cls: Any = get_policy_class(str(config.extra["policy"]))
        policy = policy_cls.from_pretrained(str(path), local_files_only=True)
        policy = policy.to(device).eval()
        tokenizer = None
        if not config.extra.get("byte_tokens"):
            tokenizer = policy.model.vlm_with_expert.processor.tokenizer
        return cls(policy, config, tokenizer)

    @property
    def probe_model(self) -> nn.Module:
        return self.prefix

    def make_probe(self, layer: int) -> AttentionProbe:
        if isinstance(self.prefix, SmolVLAPrefix):
            return SmolVLAProbe(self.prefix, layer)
        return AttentionProbe(self.prefix, layer, layers=self.layers)

    def info(self) -> BackendInfo:
        n = self.tokens_per_image
        cams = tuple(
            CameraSpec(
                c.name, TokenLayout(*self.grid, k * (n + 2 * self.special) + self.special), c.width, c.height, True
            )
            for k, c in enumerate(self.config.cameras)
        )
        return BackendInfo(
            name=self.config.name or f"lerobot-{self.kind}",
            version=f"{KIND}/{self.kind}",
            num_layers=self.num_layers,
            cameras=cams,
            action_dim=self.config.action_dim,
            action_horizon=self.config.action_horizon,
            supports_attention=True,
            supports_per_head=True,
        )

    def batch(self, obs: Observation) -> dict[str, Any]:
        """The policy's input batch for ``obs``."""
        b: dict[str, Any] = {}
        for key, cam in zip(self.image_keys, self.config.cameras, strict=True):
            b[key] = to_chw(frame(obs, cam), self.device, torch.float32)[None]
        dim = int(self.policy.config.input_features["observation.state"].shape[0])
        b["observation.state"] = torch.from_numpy(state_vector(obs, dim))[None].to(self.device)
        text = obs.instruction + "\n"
        if self.kind == "pi05":  # pi0.5 puts the discretised state into the prompt; the tiny model: bytes
            text = (
                f"Task: {obs.instruction}, State: " + " ".join(str(int(x)) for x in b["observation.state"][0]) + ";\n"
            )
        if self.tokenizer is not None:
            ids = list(self.tokenizer(text, add_special_tokens=False).input_ids)
        else:
            ex = self.config.extra
            ids = byte_tokens(text, int(ex.get("text_token_offset", 9)), int(ex.get("max_instruction_bytes", 48)))
        tokens = torch.tensor([ids], dtype=torch.long, device=self.device)
        b["observation.language.tokens"] = tokens
        b["observation.language.attention_mask"] = torch.ones_like(tokens, dtype=torch.bool)
        return b

    def encode(self, obs: Observation) -> EncodedObservation:
        b = self.batch(obs)
        pol = self.policy
        inputs: dict[str, Any] = {
            "lang_tokens": b["observation.language.tokens"],
            "lang_masks": b["observation.language.attention_mask"],
        }
        if self.kind == "smolvla":
            inputs["images"], inputs["img_masks"] = pol.prepare_images(b)
            inputs["state"] = pol.prepare_state(b)
        else:
            inputs["images"], inputs["img_masks"] = pol._preprocess_images(b)
        n = self.tokens_per_image
        spans = [
            ImageSpan(offset=k * (n + 2 * self.special) + self.special, count=n, grid=self.grid, name=c.name)
            for k, c in enumerate(self.config.cameras)
        ]
        return EncodedObservation(inputs=inputs, spans=spans, extra={"batch": b})

    def forward(self, encoded: EncodedObservation) -> Any:
        devices = [self.device] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(self.config.seed)
            return self.policy.predict_action_chunk(encoded.extra["batch"])

    def decode(self, outputs: Any, encoded: EncodedObservation) -> npt.NDArray[np.float32]:
        a = outputs[0, : self.config.action_horizon, : self.config.action_dim]
        return np.asarray(a.float().cpu().numpy(), dtype=np.float32)


def _tiny_smolvlm(path: Path, image_size: int) -> None:
    """A tiny SmolVLM config + processor (a byte-level word tokenizer) written to ``path``."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import (
        PreTrainedTokenizerFast,
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )

    specials = ["<pad>", "<s>", "</s>", "<unk>", "<fake_token_around_image>", "<global-img>", "<image>",
                "<end_of_utterance>", "<row_1_col_1>"]  # fmt: skip
    vocab = {t: i for i, t in enumerate(specials)}
    for b in range(256):
        vocab[f"<0x{b:02X}>"] = len(vocab)
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", bos_token="<s>", eos_token="</s>", unk_token="<unk>",
        extra_special_tokens={"fake_image_token": "<fake_token_around_image>", "global_image_token": "<global-img>",
                              "image_token": "<image>", "end_of_utterance_token": "<end_of_utterance>"},
    )  # fmt: skip
    size = {"longest_edge": image_size}
    images = SmolVLMImageProcessor(do_resize=False, do_image_splitting=False, max_image_size=size, size=size)
    SmolVLMProcessor(
        image_processor=images, tokenizer=fast, video_processor=SmolVLMVideoProcessor(), image_seq_len=16
    ).save_pretrained(str(path))
    SmolVLMConfig(
        text_config={"model_type": "llama", "vocab_size": len(vocab), "hidden_size": 64, "intermediate_size": 128,
                     "num_hidden_layers": 2, "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 16,
                     "max_position_embeddings": 512},
        vision_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2,
                       "image_size": image_size, "patch_size": 8},
        scale_factor=2,
        image_token_id=vocab["<image>"],
    ).save_pretrained(str(path))  # fmt: skip


def save_tiny_smolvla(
    path: str | Path,
    *,
    cameras: tuple[tuple[str, int, int], ...] = (("base", 64, 64), ("wrist", 64, 64)),
    action_dim: int = 6,
    action_horizon: int = 4,
    seed: int = 0,
) -> Path:
    """A tiny random SmolVLA in ``path``: a tiny SmolVLM (2 text layers, hidden 64, GQA 4/2; SigLIP
    1 layer, 64x64 images, 8x8 patches, pixel shuffle 2 -> 16 tokens = 4x4 per camera) written to
    ``path/vlm`` with a byte-level tokenizer, ``load_vlm_weights=False``.  No download."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    size = cameras[0][1]
    _tiny_smolvlm(path / "vlm", size)
    feats = {f"observation.images.{n}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w)) for n, w, h in cameras}
    feats["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(6,))
    cfg = SmolVLAConfig(
        vlm_model_name=str(path / "vlm"), load_vlm_weights=False, num_vlm_layers=2,
        resize_imgs_with_padding=(size, size), input_features=feats,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
        chunk_size=max(4, action_horizon), n_action_steps=max(4, action_horizon), max_state_dim=8,
        max_action_dim=max(8, action_dim), num_steps=2, device="cpu",
    )  # fmt: skip
    torch.manual_seed(seed)
    policy = SmolVLAPolicy(cfg).eval()
    with torch.no_grad():  # attention of a visible size
        g = torch.Generator().manual_seed(seed + 1)
        for layer in policy.model.vlm_with_expert.get_vlm_model().text_model.layers:
            for proj in (layer.self_attn.q_proj, layer.self_attn.k_proj):
                proj.weight.copy_(torch.randn(proj.weight.shape, generator=g) * 0.3)
    policy.save_pretrained(str(path))
    AdapterConfig(
        kind=KIND, cameras=cameras_from(cameras), action_dim=action_dim, action_horizon=action_horizon,
        state_dim=6, seed=seed, name="tiny-smolvla",
        extra={"policy": "smolvla", "byte_tokens": True, "text_token_offset": 9, "max_instruction_bytes": 48},
    ).save(path)  # fmt: skip
    json.loads((path / "ata_adapter.json").read_text(encoding="utf-8"))
    return path


class _FastActionTokenizer:
    """The part of the FAST action tokenizer pi0-FAST's decoding uses: ``bpe_tokenizer`` (one token
    per character ``chr(coefficient - min_token)``), ``min_token`` and ``scale`` (DCT quantisation)."""

    def __init__(self, bpe_tokenizer: Any, min_token: int, scale: float) -> None:
        self.bpe_tokenizer = bpe_tokenizer
        self.min_token = min_token
        self.scale = scale


def _tiny_fast_tokenizers(vocab_size: int) -> tuple[Any, Any]:
    """A PaliGemma-sized word-level text tokenizer (``<bos>``, ``Action``, ``:``, ``|``, bytes, then
    filler to ``vocab_size`` ids) and a 64-symbol FAST action tokenizer, built in code."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {t: i for i, t in enumerate(["<pad>", "<eos>", "<bos>", "<unk>", "Action", ":", "|", " "])}
    for b in range(256):
        vocab[f"<0x{b:02X}>"] = len(vocab)
    for i in range(len(vocab), vocab_size):
        vocab[f"<t{i}>"] = i
    words = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    words.pre_tokenizer = pre_tokenizers.Split(pattern=" ", behavior="removed")
    text = PreTrainedTokenizerFast(
        tokenizer_object=words, pad_token="<pad>", bos_token="<bos>", eos_token="<eos>", unk_token="<unk>"
    )
    chars = Tokenizer(models.BPE(vocab={chr(i): i for i in range(64)}, merges=[]))
    chars.decoder = decoders.Fuse()
    return text, _FastActionTokenizer(PreTrainedTokenizerFast(tokenizer_object=chars), min_token=-32, scale=10.0)


def tiny_pi_policy(
    kind: str = "pi0",
    *,
    cameras: tuple[tuple[str, int, int], ...] = (("base", 56, 56), ("wrist", 56, 56)),
    action_dim: int = 6,
    action_horizon: int = 4,
    seed: int = 0,
) -> tuple[Any, AdapterConfig]:
    """A tiny random pi0 / pi0.5 / pi0-FAST (lerobot >= 0.5) built in code: its Gemma configs chosen
    here (PaliGemma 2 layers, hidden 64, MQA, head_dim 16; expert hidden 32) -- lerobot names only
    ``gemma_2b`` / ``gemma_300m`` -- and a 1-layer SigLIP at 56x56 (14-px patches: 16 = 4x4 tokens
    per camera); pi0-FAST's text and FAST action tokenizers built in code, its LM head leaning to
    the action-token ids.  Token ids are bytes; nothing is downloaded.  Returns (policy, config)."""
    import importlib
    from types import SimpleNamespace

    from lerobot.configs.types import FeatureType, PolicyFeature

    mp: Any = importlib.import_module(f"lerobot.policies.{kind}.modeling_{kind}")
    cfg_mod: Any = importlib.import_module(f"lerobot.policies.{kind}.configuration_{kind}")
    tiny = {
        "gemma_2b": mp.GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=16),
        "gemma_300m": mp.GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=16),
    }
    size = cameras[0][1]
    saved = {k: getattr(mp, k) for k in ("get_gemma_config", "PaliGemmaForConditionalGenerationWithPiGemma")}
    original_vlm = saved["PaliGemmaForConditionalGenerationWithPiGemma"]

    def small_vlm(config: Any) -> Any:
        vc = config.vision_config
        vc.hidden_size, vc.intermediate_size, vc.num_hidden_layers, vc.num_attention_heads = 32, 64, 1, 2
        vc.image_size = size
        vc.projection_dim = config.projection_dim = config.text_config.hidden_size
        return original_vlm(config)

    feats = {f"observation.images.{n}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w)) for n, w, h in cameras}
    feats["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(6,))
    common: dict[str, Any] = dict(
        image_resolution=(size, size), input_features=feats,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
        chunk_size=max(4, action_horizon), n_action_steps=max(4, action_horizon), max_state_dim=8,
        max_action_dim=max(8, action_dim), device="cpu", dtype="float32",
    )  # fmt: skip
    if kind == "pi0_fast":
        text, fast = _tiny_fast_tokenizers(257152)
        saved.update({"AutoProcessor": mp.AutoProcessor, "AutoTokenizer": mp.AutoTokenizer})
        mp.AutoProcessor = SimpleNamespace(from_pretrained=lambda *a, **k: fast)
        mp.AutoTokenizer = SimpleNamespace(from_pretrained=lambda *a, **k: text)
        cfg = cfg_mod.PI0FastConfig(
            **common, max_action_tokens=12, max_decoding_steps=12, validate_action_token_prefix=False
        )
        policy_cls = mp.PI0FastPolicy
    else:
        cfg = (cfg_mod.PI0Config if kind == "pi0" else cfg_mod.PI05Config)(**common, num_inference_steps=2)
        policy_cls = mp.PI0Policy if kind == "pi0" else mp.PI05Policy
    mp.get_gemma_config = lambda variant: tiny[variant]
    mp.PaliGemmaForConditionalGenerationWithPiGemma = small_vlm
    try:
        torch.manual_seed(seed)
        policy = policy_cls(cfg).eval()
    finally:
        for k, v in saved.items():
            setattr(mp, k, v)
    pg = policy.model.paligemma_with_expert.paligemma
    with torch.no_grad():  # attention of a visible size
        g = torch.Generator().manual_seed(seed + 1)
        for layer in pg.model.language_model.layers:
            for proj in (layer.self_attn.q_proj, layer.self_attn.k_proj):
                proj.weight.copy_(torch.randn(proj.weight.shape, generator=g) * 0.3)
        if kind == "pi0_fast":  # greedy tokens among the FAST action ids, as a trained pi0-FAST's
            top = 257152 - 1 - int(cfg.fast_skip_tokens)
            w = pg.lm_head.weight
            keep = w[top - 63 : top + 1].clone() * 20.0
            w.zero_()
            w[top - 63 : top + 1] = keep
    config = AdapterConfig(
        kind=KIND, cameras=cameras_from(cameras), action_dim=action_dim, action_horizon=action_horizon,
        state_dim=6, seed=seed, name=f"tiny-{kind}",
        extra={"policy": kind, "byte_tokens": True, "text_token_offset": 8, "max_instruction_bytes": 80},
    )  # fmt: skip
    return policy, config
