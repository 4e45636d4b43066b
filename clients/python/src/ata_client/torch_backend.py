"""A torch policy backend: a Hugging Face VLA served as ``ata.v1.PolicyBackend``, with the
FlashAttention-compatible attention probe (:mod:`ata_client.probe`) for ``Attention``.

    python -m ata_client.torch_backend --model PATH [--adapter module:Class] [--listen 127.0.0.1:50052]
        [--device cpu|cuda] [--dtype float32|bfloat16|float16] [--attn-implementation sdpa|eager|flash_attention_2]
        [--no-self-check] [--self-check-tolerance TOL]

``PATH`` is a local model directory (``save_pretrained``); nothing is downloaded
(``HF_HUB_OFFLINE=1`` is set).  Then ``ata serve --backend grpc://127.0.0.1:50052``.

How a model plugs in: a :class:`VlaAdapter` turns an :class:`~ata_client.types.Observation`
into model inputs plus the image-token spans (``encode``), runs the model (``forward``) and
turns the outputs into the action chunk (``decode``).  :class:`TorchBackend` uses it for
``Predict`` (encode -> forward -> decode) and ``Attention`` (encode -> probe at layer L, early
exit after layer L -- the model itself may run with SDPA or FlashAttention).  At start-up the
backend checks the probe on the model it serves (:meth:`TorchBackend.check`: the probe's row on
every attention layer against one eager pass, on the adapter's sample observation) and refuses
``Attention`` on the layers where they differ, naming the family, the layer and the error
(``--no-self-check`` skips it; docs/probe.md has what it costs).

The built-in adapter, :class:`ActionHeadAdapter`, is the documented simple contract: a
directory holding

- a causal-LM decoder saved with ``save_pretrained`` (any ``AutoModelForCausalLM`` the probe
  supports: Llama, Qwen, Gemma, ...),
- ``ata_vla.json``: cameras (name, width, height, patch grid), ``action_dim``,
  ``action_horizon`` and the token ids (see :class:`ActionHeadConfig`),
- ``ata_vla.safetensors``: a ViT-style linear patch embedding and a positional embedding per
  camera, and a linear action head on the decoder's last hidden state.

The sequence is ``[BOS] [camera 0 patches] [camera 1 patches] ... [instruction bytes] [QUERY]``
(OpenVLA's layout: image tokens right after BOS).  The actions are
``action_head(last_hidden_state[QUERY]).reshape(horizon, dim)``.  :func:`save_action_head_vla`
writes a randomly initialised one (the tests' tiny model).

A real VLA: subclass :class:`VlaAdapter` (see the README for an OpenVLA sketch) with a
``from_pretrained(path, *, device, dtype, attn_implementation)`` classmethod, and pass
``--adapter my_pkg.my_module:MyAdapter``.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import argparse
import importlib
import json
import logging
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from .errors import InternalError, InvalidArgumentError
from .probe import AttentionProbe, ImageSpan, ProbeError, VerifyReport
from .types import BackendInfo, CameraSpec, Observation, TokenLayout, observation_from_proto, observation_to_proto

__all__ = [
    "ActionHeadAdapter",
    "ActionHeadCamera",
    "ActionHeadConfig",
    "EncodedObservation",
    "TorchBackend",
    "VlaAdapter",
    "load_adapter",
    "main",
    "save_action_head_vla",
]

log = logging.getLogger("ata_client.torch_backend")

CONFIG_FILE = "ata_vla.json"
WEIGHTS_FILE = "ata_vla.safetensors"
FORMAT = "ata-action-head-vla/1"

_DTYPES: dict[str, torch.dtype] = {
    "float32": torch.float32,
    "float16": torch.float16,
    "bfloat16": torch.bfloat16,
    "float64": torch.float64,
}


# ---------------------------------------------------------------------------------------------
# The adapter contract


@dataclass
class EncodedObservation:
    """Model inputs for one observation and where each camera's image tokens are.

    ``inputs`` are the keyword arguments of the model call (``input_ids`` / ``inputs_embeds``,
    ``attention_mask``, ``pixel_values``, ...), batch size 1.  ``spans`` has one
    :class:`~ata_client.probe.ImageSpan` per camera, **named by the camera name**, with its patch
    grid (the backend's ``TokenLayout``).  ``extra`` is free for the adapter (e.g. the prompt
    length for ``decode``).
    """

    inputs: dict[str, Any]
    spans: list[ImageSpan]
    extra: dict[str, Any] = field(default_factory=dict)


class VlaAdapter(ABC):
    """How a VLA plugs into :class:`TorchBackend`.

    - :attr:`model`: the ``nn.Module`` the probe hooks (its decoder layers are found by
      :func:`~ata_client.probe.find_decoder_layers`; override :attr:`probe_layers` otherwise);
    - :meth:`info`: cameras (with the token grid of each), action shape, number of layers;
    - :meth:`encode`: observation -> :class:`EncodedObservation` (inputs + image spans);
    - :meth:`forward`: runs the policy (default ``model(**inputs)``; override for generation,
      e.g. OpenVLA's ``generate`` of action tokens);
    - :meth:`decode`: outputs -> ``horizon x dim`` actions.

    The attention probe runs ``probe_model(**encode(obs).inputs)`` and stops after layer L, so
    ``encode`` must give the same prefix the policy's own forward pass sees (for generation:
    the prefill).
    """

    model: nn.Module

    @abstractmethod
    def info(self) -> BackendInfo: ...

    @abstractmethod
    def encode(self, obs: Observation) -> EncodedObservation: ...

    def forward(self, encoded: EncodedObservation) -> Any:
        return self.model(**encoded.inputs)

    @abstractmethod
    def decode(self, outputs: Any, encoded: EncodedObservation) -> npt.NDArray[np.float32]: ...

    @property
    def probe_model(self) -> nn.Module:
        """The module the attention probe calls with ``encode(obs).inputs``."""
        return self.model

    @property
    def probe_layers(self) -> nn.ModuleList | None:
        """The decoder layers to probe (None: found automatically)."""
        return None

    def make_probe(self, layer: int) -> AttentionProbe:
        """The probe for ``layer`` (override for models whose layers need a probe variant)."""
        return AttentionProbe(self.probe_model, layer, layers=self.probe_layers)

    def sample_observation(self) -> Observation:
        """An observation for the start-up self-check: fixed pseudo-random frames of each camera's
        size (64x64 where the size is free) and a short instruction."""
        rng = np.random.default_rng(0)
        images = {
            c.name: rng.integers(0, 256, (c.height or 64, c.width or 64, 3), dtype=np.uint8)
            for c in self.info().cameras
        }
        return observation_from_proto(observation_to_proto(images, "pick up the red block and put it in the bowl"))


class TorchBackend:
    """A :class:`~ata_client.backend.Policy` around a :class:`VlaAdapter`.

    ``predict`` = ``decode(forward(encode(obs)))`` under ``torch.inference_mode``;
    ``attention`` = the probe at the requested layer (early exit), head-mean or per-head grids
    per camera.  Serve it with :class:`ata_client.backend.BackendServer` (``serialize=True``).
    """

    def __init__(
        self,
        adapter: VlaAdapter,
        *,
        early_exit: bool = True,
        self_check: bool = True,
        tolerance: float | None = None,
    ) -> None:
        self.adapter = adapter
        self.early_exit = early_exit
        self._probes: dict[int, AttentionProbe] = {}
        self._info = adapter.info()
        #: layer -> why Attention is refused there (from the self-check)
        self.refused: dict[int, str] = {}
        #: the start-up self-check's report (None when skipped)
        self.self_check: VerifyReport | None = None
        if self_check and self._info.supports_attention:
            self.self_check = self.check(tolerance=tolerance)

    def check(self, obs: Observation | None = None, *, tolerance: float | None = None) -> VerifyReport:
        """The self-check: on ``obs`` (default: the adapter's sample observation), the probe's row
        at every attention layer against one eager forward of the model up to the last layer
        (:meth:`AttentionProbe.verify`).  Layers above tolerance are refused from then on: their
        ``Attention`` calls fail with the family, the layer and the error, and the middleware
        fails open or closed as configured."""
        obs = obs if obs is not None else self.adapter.sample_observation()
        with torch.inference_mode():
            enc = self.adapter.encode(obs)
            try:
                probe = self.adapter.make_probe(0)
            except ProbeError as e:
                report = VerifyReport(family=type(self.adapter).__name__, errors={}, tolerance=0.0)
                report.failures = {i: str(e) for i in range(self._info.num_layers)}
            else:
                layers = getattr(probe, "attention_layers", list(range(probe.num_layers)))
                report = probe.verify(enc.inputs, enc.spans, layers=layers, tolerance=tolerance)
        self.refused = {}
        if report.ok:
            log.info("self-check: %s (%.0f ms)", report.message(), report.seconds * 1e3)
        else:
            msg = report.message()
            log.error("self-check failed: %s; Attention is refused on those layers", msg)
            for i in range(self._info.num_layers):
                if i in report.failures or report.errors.get(i, 0.0) > report.tolerance:
                    self.refused[i] = f"attention refused after the start-up self-check: {msg}"
        return report

    def info(self) -> BackendInfo:
        return self._info

    def predict(self, obs: Observation) -> npt.NDArray[np.float32]:
        with torch.inference_mode():
            enc = self.adapter.encode(obs)
            out = self.adapter.forward(enc)
            actions = self.adapter.decode(out, enc)
        return np.asarray(actions, dtype=np.float32)

    def _probe(self, layer: int) -> AttentionProbe:
        probe = self._probes.get(layer)
        if probe is None:
            probe = self.adapter.make_probe(layer)
            self._probes[layer] = probe
        return probe

    def attention(
        self, obs: Observation, layer: int, *, cameras: Sequence[str] = (), per_head: bool = False
    ) -> dict[str, npt.NDArray[np.float32]]:
        if layer in self.refused:
            raise InternalError(self.refused[layer])
        with torch.inference_mode():
            enc = self.adapter.encode(obs)
            try:
                res = self._probe(layer).run(enc.inputs, enc.spans, early_exit=self.early_exit)
            except ProbeError as e:
                raise InternalError(f"attention probe: {e}") from e
        wanted = list(cameras) or [s.name for s in enc.spans]
        out: dict[str, npt.NDArray[np.float32]] = {}
        for name in wanted:
            maps = res.maps_per_head if per_head else res.maps
            if name not in maps:
                raise InvalidArgumentError(f"cameras: the model has no image tokens for camera {name!r}")
            out[name] = maps[name][0].detach().float().cpu().numpy()
        return out


# ---------------------------------------------------------------------------------------------
# The built-in contract: decoder + patch embedding + linear action head


@dataclass(frozen=True)
class ActionHeadCamera:
    """One camera of an :class:`ActionHeadAdapter`: input size and patch grid (``height % grid_rows == 0``)."""

    name: str
    width: int
    height: int
    grid_rows: int
    grid_cols: int

    @property
    def patch_dim(self) -> int:
        return (self.height // self.grid_rows) * (self.width // self.grid_cols) * 3


@dataclass(frozen=True)
class ActionHeadConfig:
    """``ata_vla.json``.

    Token ids: ``bos_token_id`` first; instruction byte ``b`` (UTF-8, at most
    ``max_instruction_bytes``) is token ``text_token_offset + b``; ``query_token_id`` last (its
    hidden state feeds the action head, and it is the probe's query token).
    """

    cameras: tuple[ActionHeadCamera, ...]
    action_dim: int
    action_horizon: int
    bos_token_id: int = 1
    query_token_id: int = 2
    text_token_offset: int = 3
    max_instruction_bytes: int = 256
    name: str = "action-head-vla"
    format: str = FORMAT

    @classmethod
    def load(cls, path: Path) -> ActionHeadConfig:
        raw = json.loads((path / CONFIG_FILE).read_text(encoding="utf-8"))
        if raw.get("format") != FORMAT:
            raise ValueError(f"{path / CONFIG_FILE}: format {raw.get('format')!r}, expected {FORMAT!r}")
        raw["cameras"] = tuple(ActionHeadCamera(**c) for c in raw["cameras"])
        return cls(**raw)

    def save(self, path: Path) -> None:
        d = asdict(self)
        d["cameras"] = [asdict(c) for c in self.cameras]
        (path / CONFIG_FILE).write_text(json.dumps(d, indent=2) + "\n", encoding="utf-8")


class ActionHeadAdapter(VlaAdapter):
    """The built-in adapter (see the module doc): ``[BOS] [patches...] [instruction bytes] [QUERY]``."""

    def __init__(self, model: nn.Module, config: ActionHeadConfig, weights: dict[str, torch.Tensor]) -> None:
        self.model = model  # a transformers PreTrainedModel
        hf: Any = model
        self.config = config
        p = next(model.parameters())
        self.device, self.dtype = p.device, p.dtype
        self.weights = {k: v.to(self.device, self.dtype) for k, v in weights.items()}
        for i, cam in enumerate(config.cameras):
            if cam.height % cam.grid_rows or cam.width % cam.grid_cols:
                raise ValueError(f"camera {cam.name!r}: {cam.width}x{cam.height} is not a multiple of its grid")
            w = self.weights[f"cameras.{i}.patch.weight"]
            if tuple(w.shape) != (self._hidden, cam.patch_dim):
                raise ValueError(
                    f"camera {cam.name!r}: patch weight {tuple(w.shape)}, expected ({self._hidden}, {cam.patch_dim})"
                )
        n = config.action_dim * config.action_horizon
        if tuple(self.weights["action_head.weight"].shape) != (n, self._hidden):
            raise ValueError(
                f"action_head.weight: {tuple(self.weights['action_head.weight'].shape)}, expected ({n}, {self._hidden})"
            )
        self.num_layers = int(hf.config.get_text_config().num_hidden_layers)

    @property
    def _hf(self) -> Any:
        """The model as a transformers ``PreTrainedModel`` (its helpers are untyped)."""
        return self.model

    @property
    def _hidden(self) -> int:
        return int(self._hf.get_input_embeddings().weight.shape[1])

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        *,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        attn_implementation: str | None = "sdpa",
    ) -> ActionHeadAdapter:
        from safetensors.torch import load_file
        from transformers import AutoModelForCausalLM

        path = Path(path)
        config = ActionHeadConfig.load(path)
        kwargs: dict[str, Any] = {"dtype": dtype, "local_files_only": True}
        if attn_implementation:
            kwargs["attn_implementation"] = attn_implementation
        model: Any = AutoModelForCausalLM.from_pretrained(str(path), **kwargs)
        model = model.to(device).eval()
        weights = load_file(str(path / WEIGHTS_FILE))
        return cls(model, config, weights)

    def info(self) -> BackendInfo:
        specs = []
        offset = 1
        for cam in self.config.cameras:
            specs.append(
                CameraSpec(
                    cam.name, TokenLayout(cam.grid_rows, cam.grid_cols, offset), cam.width, cam.height, required=True
                )
            )
            offset += cam.grid_rows * cam.grid_cols
        return BackendInfo(
            name=self.config.name,
            version=str(getattr(self.model.config, "model_type", "")),
            num_layers=self.num_layers,
            cameras=tuple(specs),
            action_dim=self.config.action_dim,
            action_horizon=self.config.action_horizon,
            supports_attention=True,
            supports_per_head=True,
        )

    def patch_tokens(self, index: int, image: npt.NDArray[np.uint8]) -> torch.Tensor:
        """``[gh*gw, hidden]``: the camera's patch embeddings (row-major patch order)."""
        cam = self.config.cameras[index]
        if image.shape != (cam.height, cam.width, 3):
            raise InvalidArgumentError(
                f"observation.cameras[{cam.name!r}].image: {image.shape[1]}x{image.shape[0]} but the model expects "
                f"{cam.width}x{cam.height}"
            )
        gh, gw = cam.grid_rows, cam.grid_cols
        ph, pw = cam.height // gh, cam.width // gw
        x = torch.from_numpy(np.ascontiguousarray(image)).to(self.device, torch.float32) / 255.0 - 0.5
        patches = x.reshape(gh, ph, gw, pw, 3).permute(0, 2, 1, 3, 4).reshape(gh * gw, ph * pw * 3)
        w = self.weights[f"cameras.{index}.patch.weight"]
        b = self.weights[f"cameras.{index}.patch.bias"]
        pos = self.weights[f"cameras.{index}.position"]
        return patches.to(self.dtype) @ w.T + b + pos

    def encode(self, obs: Observation) -> EncodedObservation:
        cfg = self.config
        embed = self._hf.get_input_embeddings()
        ids = lambda v: torch.tensor(v, dtype=torch.long, device=self.device)  # noqa: E731
        parts = [embed(ids([cfg.bos_token_id]))]
        spans = []
        offset = 1
        for i, cam in enumerate(cfg.cameras):
            parts.append(self.patch_tokens(i, obs.image(cam.name)))
            spans.append(
                ImageSpan(
                    offset=offset,
                    count=cam.grid_rows * cam.grid_cols,
                    grid=(cam.grid_rows, cam.grid_cols),
                    name=cam.name,
                )
            )
            offset += cam.grid_rows * cam.grid_cols
        text = list(obs.instruction.encode("utf-8")[: cfg.max_instruction_bytes])
        parts.append(embed(ids([cfg.text_token_offset + b for b in text] + [cfg.query_token_id])))
        embeds = torch.cat(parts, dim=0)[None]
        mask = torch.ones(embeds.shape[:2], dtype=torch.long, device=self.device)
        return EncodedObservation(
            inputs={"inputs_embeds": embeds, "attention_mask": mask, "use_cache": False}, spans=spans
        )

    def forward(self, encoded: EncodedObservation) -> Any:
        # the decoder only: its last hidden state (after the final norm); no LM head needed
        decoder = self._hf.get_decoder()
        return decoder(**encoded.inputs)

    def decode(self, outputs: Any, encoded: EncodedObservation) -> npt.NDArray[np.float32]:
        h = outputs.last_hidden_state[0, -1]
        a = self.weights["action_head.weight"] @ h + self.weights["action_head.bias"]
        return a.float().cpu().numpy().reshape(self.config.action_horizon, self.config.action_dim)


def save_action_head_vla(
    path: str | Path,
    *,
    cameras: Sequence[ActionHeadCamera] = (
        ActionHeadCamera("agentview", 64, 64, 8, 8),
        ActionHeadCamera("wrist", 32, 32, 4, 4),
    ),
    action_dim: int = 7,
    action_horizon: int = 4,
    hidden_size: int = 64,
    num_layers: int = 4,
    num_heads: int = 4,
    num_kv_heads: int = 2,
    seed: int = 0,
) -> Path:
    """Write a randomly initialised :class:`ActionHeadAdapter` model (a tiny Llama with grouped-query
    attention and rotary embeddings) to ``path``: ``save_pretrained`` files + ``ata_vla.json`` +
    ``ata_vla.safetensors``.  No download."""
    from safetensors.torch import save_file
    from transformers import LlamaConfig, LlamaForCausalLM

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    config = ActionHeadConfig(cameras=tuple(cameras), action_dim=action_dim, action_horizon=action_horizon)
    seq_max = 1 + sum(c.grid_rows * c.grid_cols for c in cameras) + config.max_instruction_bytes + 1
    llama = LlamaConfig(
        vocab_size=config.text_token_offset + 256,
        hidden_size=hidden_size,
        intermediate_size=2 * hidden_size,
        num_hidden_layers=num_layers,
        num_attention_heads=num_heads,
        num_key_value_heads=num_kv_heads,
        max_position_embeddings=max(512, seq_max),
        bos_token_id=config.bos_token_id,
        eos_token_id=config.query_token_id,
        pad_token_id=0,
        tie_word_embeddings=False,
    )
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = LlamaForCausalLM(llama).eval()
    model.save_pretrained(str(path))
    weights: dict[str, torch.Tensor] = {}
    for i, cam in enumerate(cameras):
        n = cam.grid_rows * cam.grid_cols
        weights[f"cameras.{i}.patch.weight"] = (
            torch.randn(hidden_size, cam.patch_dim, generator=gen) / cam.patch_dim**0.5
        )
        weights[f"cameras.{i}.patch.bias"] = torch.zeros(hidden_size)
        weights[f"cameras.{i}.position"] = torch.randn(n, hidden_size, generator=gen) * 0.5
    k = action_dim * action_horizon
    weights["action_head.weight"] = torch.randn(k, hidden_size, generator=gen) / hidden_size**0.5
    weights["action_head.bias"] = torch.zeros(k)
    save_file({k2: v.contiguous() for k2, v in weights.items()}, str(path / WEIGHTS_FILE))
    config.save(path)
    return path


# ---------------------------------------------------------------------------------------------
# Command line


def load_adapter(
    model_path: str | Path,
    adapter: str | None = None,
    *,
    device: str = "cpu",
    dtype: str = "float32",
    attn_implementation: str | None = "sdpa",
) -> VlaAdapter:
    """Load ``model_path`` with the adapter class named ``module:Class`` (default: :class:`ActionHeadAdapter`).

    The class needs ``from_pretrained(path, *, device, dtype, attn_implementation)``.
    """
    if dtype not in _DTYPES:
        raise ValueError(f"--dtype {dtype!r}: use one of {sorted(_DTYPES)}")
    cls: Any = ActionHeadAdapter
    if adapter:
        mod_name, _, cls_name = adapter.partition(":")
        if not cls_name:
            raise ValueError(f"--adapter {adapter!r}: expected module:Class")
        cls = getattr(importlib.import_module(mod_name), cls_name)
    obj = cls.from_pretrained(model_path, device=device, dtype=_DTYPES[dtype], attn_implementation=attn_implementation)
    if not isinstance(obj, VlaAdapter):
        raise TypeError(f"{adapter}.from_pretrained returned {type(obj).__name__}, not a VlaAdapter")
    return obj


def main(argv: list[str] | None = None) -> int:
    from .backend import LISTEN_HELP, default_listen

    parser = argparse.ArgumentParser(
        prog="python -m ata_client.torch_backend",
        description="Serve a local Hugging Face VLA as ata.v1.PolicyBackend with the FlashAttention-compatible probe.",
    )
    parser.add_argument("--model", required=True, help="model directory (save_pretrained); never downloaded")
    parser.add_argument(
        "--adapter", default=None, help="module:Class of a VlaAdapter (default: the action-head contract)"
    )
    parser.add_argument(
        "--listen",
        default=default_listen(),
        help=LISTEN_HELP,
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtype", default="float32", choices=sorted(_DTYPES))
    parser.add_argument("--attn-implementation", default="sdpa", help="sdpa, eager or flash_attention_2")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--no-early-exit", action="store_true", help="run the whole forward pass for Attention")
    parser.add_argument(
        "--no-self-check",
        action="store_true",
        help="skip the start-up self-check (the probe against one eager pass of the model; refuses "
        "Attention on the layers where they differ)",
    )
    parser.add_argument(
        "--self-check-tolerance", type=float, default=None, help="max attention difference (default: per dtype)"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    from .backend import serve

    adapter = load_adapter(
        args.model, args.adapter, device=args.device, dtype=args.dtype, attn_implementation=args.attn_implementation
    )
    backend = TorchBackend(
        adapter,
        early_exit=not args.no_early_exit,
        self_check=not args.no_self_check,
        tolerance=args.self_check_tolerance,
    )
    info = backend.info()
    log.info(
        "model %s: %d layers, cameras %s, actions %dx%d",
        info.name,
        info.num_layers,
        info.camera_names,
        info.action_horizon,
        info.action_dim,
    )
    serve(backend, args.listen, serialize=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
