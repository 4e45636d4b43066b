"""Walk every model type in the installed transformers' causal-LM and image-text-to-text registries.

For each: build a tiny random config (2 decoder layers, hidden 64; vision towers cut to 1 layer),
run text-only inputs (batch of 2, the second row left-padded) and compare, on every decoder
layer, the probe's row (the model under SDPA where it has it) with the eager implementation's
``output_attentions``.  Verdicts:

- ``exact``: every layer within 1e-5;
- ``wrong``: the probe returned numbers off by more (must never happen);
- ``refused``: the probe raised ``ProbeError`` (it names why);
- ``skipped``: the tiny model cannot be built or run here, or eager gives no attention weights
  to compare with (not a probe verdict).

    python clients/python/tests/registry_walk.py [--out docs/probe-registry.md] [TYPE ...]
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import argparse
import contextlib
import io
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch

from ata_client.probe import AttentionProbe, ProbeError, attention_of, find_decoder_layers

ATOL = 1e-5
MAX_PARAMS = 60_000_000
BUDGET_S = 45
SEQ, PAD, BATCH = 24, 3, 2

_LAYERS = ("num_hidden_layers", "num_layers", "n_layer", "n_layers", "num_decoder_layers")
_SIZES: dict[str, int] = {
    "hidden_size": 64, "n_embd": 64, "d_model": 64, "embed_dim": 64,
    "intermediate_size": 128, "ffn_hidden_size": 128, "n_inner": 128, "d_ff": 128, "ffn_dim": 128,
    "num_attention_heads": 4, "n_head": 4, "n_heads": 4, "num_heads": 4,
    "num_key_value_heads": 2, "num_kv_heads": 2, "n_kv_heads": 2, "multi_query_group_num": 2,
    "head_dim": 16, "kv_channels": 16, "attention_head_dim": 16,
    "moe_intermediate_size": 32, "shared_expert_intermediate_size": 32, "expert_intermediate_size": 32,
    "num_experts": 4, "num_local_experts": 4, "n_routed_experts": 4, "moe_num_experts": 4,
    "num_experts_per_tok": 2, "moe_topk": 2, "top_k": 2, "n_shared_experts": 1, "n_group": 1, "topk_group": 1,
    "kv_lora_rank": 16, "qk_rope_head_dim": 8, "qk_nope_head_dim": 8, "v_head_dim": 16,
    "first_k_dense_replace": 1, "num_dense_layers": 1,
}  # fmt: skip
_PER_LAYER = ("layer_types", "layers_block_type", "no_rope_layers", "rope_layers", "attention_chunk_size_layers")


@dataclass
class Verdict:
    """One family's result."""

    model_type: str
    registry: str
    verdict: str
    max_error: float | None = None
    layers: int = 0
    method: str = ""
    detail: str = ""
    seconds: float = 0.0


def _pick_layers(d: dict[str, Any], n: int) -> list[int] | None:
    """Layer indices covering each kind of layer in every per-layer list (2 to 4 of them)."""
    picks: set[int] = set()
    for key in _PER_LAYER:
        v = d.get(key)
        if isinstance(v, (list, tuple)) and len(v) >= n > 0:
            seen: list[Any] = []
            for i, x in enumerate(v[:n]):
                if x not in seen:
                    seen.append(x)
                    picks.add(i)
    if not picks:
        return None
    while len(picks) < 2 and len(picks) < n:
        picks.add(next(i for i in range(n) if i not in picks))
    return sorted(picks)[:4]


def _shrink(d: dict[str, Any], vision: bool, widths: bool = True) -> dict[str, Any]:
    out = dict(d)
    n = next((int(out[k]) for k in _LAYERS if isinstance(out.get(k), int)), 0)
    picks = _pick_layers(out, n)
    n_new = 1 if vision else (len(picks) if picks else 2)
    chosen = picks or list(range(n_new))
    for k in (*_LAYERS, "depth", "encoder_layers", "decoder_layers"):
        if isinstance(out.get(k), int) and out[k] > 0:
            out[k] = n_new
    # every per-layer list follows the layers kept
    for k, v in list(out.items()):
        if isinstance(v, (list, tuple)) and n > 2 and len(v) == n and k not in ("architectures",):
            out[k] = [v[i] for i in chosen]
    if vision:
        if widths:
            for k, size in (("hidden_size", 32), ("intermediate_size", 64), ("num_attention_heads", 2),
                            ("num_heads", 2), ("embed_dim", 32), ("head_dim", 16)):  # fmt: skip
                if isinstance(out.get(k), int) and out[k] > 0:
                    out[k] = size
        return out
    for k, v in _SIZES.items():
        if k in out and ((isinstance(out[k], int) and out[k] > 0) or (k == "head_dim" and out[k] is None)):
            out[k] = v
    for k in ("encoder_attention_heads", "decoder_attention_heads"):
        if isinstance(out.get(k), int):
            out[k] = 4
    for k in ("encoder_ffn_dim", "decoder_ffn_dim"):
        if isinstance(out.get(k), int):
            out[k] = 128
    if isinstance(out.get("qk_rope_head_dim"), int):  # MLA: the rotary part is head_dim, one KV head per head
        out["head_dim"] = out["qk_rope_head_dim"]
        if "num_key_value_heads" in out:
            out["num_key_value_heads"] = out.get("num_attention_heads", 4)
        if "qk_head_dim" in out:
            out["qk_head_dim"] = out["qk_rope_head_dim"] + out.get("qk_nope_head_dim", 0)
    if isinstance(out.get("rotary_dim"), int):
        out["rotary_dim"] = 8
    if out.get("q_lora_rank"):
        out["q_lora_rank"] = 16
    rope = out.get("rope_parameters")
    if isinstance(rope, dict) and isinstance(rope.get("mrope_section"), list):
        hd = out.get("head_dim") or 16
        sec = rope["mrope_section"]
        half = int(hd) // 2
        new = [max(1, round(x * half / sum(sec))) for x in sec]
        new[0] += half - sum(new)
        out["rope_parameters"] = {**rope, "mrope_section": new}
    if isinstance(out.get("sliding_window"), int) and out["sliding_window"] > 0:
        out["sliding_window"] = 10
    return out


def tiny_config(model_type: str, vision_widths: bool = True, extra: dict[str, Any] | None = None) -> Any:
    """A tiny config of ``model_type`` built in code (no hub), or raise."""
    from transformers import AutoConfig

    base = AutoConfig.for_model(model_type)
    d = base.to_dict()
    kwargs: dict[str, Any] = {}
    for key, value in d.items():
        sub = getattr(base, key, None)
        if hasattr(sub, "to_dict") and isinstance(value, dict):
            is_vision = any(w in key for w in ("vision", "visual", "audio", "image", "vq", "speech", "encoder"))
            kwargs[key] = _shrink(sub.to_dict(), vision=is_vision, widths=vision_widths)
    kwargs.update({k: v for k, v in _shrink(d, vision=False).items() if k not in kwargs and v != d.get(k)})
    kwargs.update(extra or {})
    return AutoConfig.for_model(model_type, **kwargs)


def _special_ids(cfg: Any) -> set[int]:
    ids: set[int] = set()
    for c in (cfg, getattr(cfg, "get_text_config", lambda: cfg)()):
        for k, v in vars(c).items():
            if ("token" in k and ("id" in k or "index" in k)) and isinstance(v, int):
                ids.add(v)
            elif "token" in k and isinstance(v, (list, tuple)):
                ids.update(x for x in v if isinstance(x, int))
    return ids


def _inputs(cfg: Any) -> dict[str, Any]:
    text = cfg.get_text_config()
    vocab = int(getattr(text, "vocab_size", 0) or getattr(cfg, "vocab_size", 0) or 1000)
    bad = _special_ids(cfg)
    pool = torch.tensor([t for t in range(3, min(vocab, 400)) if t not in bad])
    g = torch.Generator().manual_seed(0)
    ids = pool[torch.randint(0, len(pool), (BATCH, SEQ), generator=g)]
    mask = torch.ones_like(ids)
    mask[1, :PAD] = 0
    return {"input_ids": ids, "attention_mask": mask}


def _make_it_matter(model: Any, layers: Any) -> None:
    """Random weights of a visible size in the attention (so a wrong row shows)."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for layer in layers:
            for name, p in layer.named_parameters():
                if not any(w in name for w in ("attn", "attention")):
                    continue
                if p.dim() >= 2:
                    p.copy_(torch.randn(p.shape, generator=g) * (1.5 / p.shape[-1] ** 0.5))
                elif "norm" in name or "layernorm" in name:
                    p.copy_(p + torch.rand(p.shape, generator=g) * 0.5)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    with (
        warnings.catch_warnings(),
        contextlib.redirect_stderr(io.StringIO()),
        contextlib.redirect_stdout(io.StringIO()),
    ):
        warnings.simplefilter("ignore")
        yield


def _short(e: BaseException) -> str:
    s = f"{type(e).__name__}: {e}".replace("\n", " ").replace("|", "/")
    return s[:160]


class _OverBudget(BaseException):  # not caught by the walk's `except Exception`
    pass


def walk_one(model_type: str, registry: str, extra: dict[str, Any] | None = None) -> Verdict:
    """Build, run and judge one family (``extra``: config values over the tiny ones); a family
    that takes more than ``BUDGET_S`` is skipped (SIGALRM, main thread only)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return _walk_one(model_type, registry, extra)

    def over(signum: int, frame: Any) -> None:
        raise _OverBudget()

    previous = signal.signal(signal.SIGALRM, over)
    signal.alarm(BUDGET_S)
    try:
        return _walk_one(model_type, registry, extra)
    except _OverBudget:
        return Verdict(model_type, registry, "skipped", detail=f"over the walk's {BUDGET_S} s budget per family")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _walk_one(model_type: str, registry: str, extra: dict[str, Any] | None = None) -> Verdict:
    import transformers

    t0 = time.perf_counter()
    v = Verdict(model_type, registry, "skipped")
    auto = transformers.AutoModelForCausalLM if registry == "causal-lm" else transformers.AutoModelForImageTextToText
    model, cfg, why = None, None, ""
    for vision_widths in (True, False):
        try:
            with _quiet():
                cfg = tiny_config(model_type, vision_widths, extra)
                with torch.device("meta"):
                    size = sum(p.numel() for p in auto.from_config(cfg, attn_implementation="eager").parameters())
                if size > MAX_PARAMS:
                    why = f"the tiny config still has {size / 1e6:.0f}M parameters"
                    continue
                torch.manual_seed(0)
                model = auto.from_config(cfg, attn_implementation="eager").eval()
                with torch.no_grad():
                    model(**_inputs(cfg), use_cache=False)
                break
        except Exception as e:
            model, why = None, ("cannot build: " if model is None else "eager forward fails: ") + _short(e)
    if model is None or cfg is None:
        v.detail = why
        v.seconds = time.perf_counter() - t0
        return v
    try:
        _, layers = find_decoder_layers(model)
        v.layers = len(layers)
        _make_it_matter(model, layers)
    except ProbeError as e:
        v.verdict, v.detail = "refused", _short(e)
        v.seconds = time.perf_counter() - t0
        return v
    inputs = _inputs(cfg)
    try:
        with _quiet(), torch.no_grad():
            ref = model(**inputs, output_attentions=True, use_cache=False).attentions
    except Exception as e:
        v.detail = "eager forward fails: " + _short(e)
        v.seconds = time.perf_counter() - t0
        return v
    attn_layers = [i for i, layer in enumerate(layers) if attention_of(layer) is not None]
    if ref and len(ref) == len(attn_layers) and len(attn_layers) < len(layers):
        ref = tuple(ref[attn_layers.index(i)] if i in attn_layers else None for i in range(len(layers)))
    if not ref or len(ref) != len(layers) or any(not isinstance(ref[i], torch.Tensor) for i in attn_layers):
        v.detail = f"eager gives {0 if not ref else len(ref)} attention maps for {len(layers)} layers"
        v.seconds = time.perf_counter() - t0
        return v
    with _quiet():
        try:
            model.set_attn_implementation("sdpa")
        except Exception:
            model.set_attn_implementation("eager")
    try:
        with _quiet():
            probe = AttentionProbe(model, attn_layers[0])
            res = probe.run_layers(inputs, [], attn_layers)
    except ProbeError as e:
        v.verdict, v.detail = "refused", _short(e)
        v.seconds = time.perf_counter() - t0
        return v
    except Exception as e:
        v.verdict, v.detail = "wrong", "probe raised a non-ProbeError: " + _short(e)
        v.seconds = time.perf_counter() - t0
        return v
    err = 0.0
    for i, r in res.items():
        for b in range(BATCH):
            q = int(r.query_positions[b])
            want = ref[i][b, :, q, : r.row.shape[-1]].float()
            if want.shape != r.row[b].shape:
                err = float("inf")
                continue
            err = max(err, float(torch.nan_to_num((r.row[b].float() - want).abs(), nan=float("inf")).max()))
    v.max_error = err
    v.method = ",".join(sorted({r.method for r in res.values()}))
    v.verdict = "exact" if err <= ATOL else "wrong"
    v.seconds = time.perf_counter() - t0
    return v


def registries() -> list[tuple[str, str]]:
    """(model_type, registry) for every causal-LM and image-text-to-text model type."""
    from transformers.models.auto.modeling_auto import (
        MODEL_FOR_CAUSAL_LM_MAPPING_NAMES,
        MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES,
    )

    out = [(t, "causal-lm") for t in MODEL_FOR_CAUSAL_LM_MAPPING_NAMES]
    out += [(t, "image-text-to-text") for t in MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES if t not in dict(out)]
    return out


def table(verdicts: list[Verdict]) -> str:
    """The markdown table (with a summary line)."""
    import transformers

    counts = {k: sum(v.verdict == k for v in verdicts) for k in ("exact", "refused", "wrong", "skipped")}
    lines = [
        f"transformers {transformers.__version__}, torch {torch.__version__}: {len(verdicts)} model types; "
        + ", ".join(f"{k} {n}" for k, n in counts.items()),
        "",
        "| model type | registry | verdict | max error | layers | path | detail |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for v in sorted(verdicts, key=lambda v: (["wrong", "refused", "exact", "skipped"].index(v.verdict), v.model_type)):
        e = "" if v.max_error is None else f"{v.max_error:.1e}"
        lines.append(f"| {v.model_type} | {v.registry} | {v.verdict} | {e} | {v.layers} | {v.method} | {v.detail} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("types", nargs="*", help="model types (default: every one in both registries)")
    parser.add_argument("--out", default=None, help="write the markdown table here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    import transformers

    transformers.logging.set_verbosity_error()
    todo = [(t, r) for t, r in registries() if not args.types or t in args.types]
    verdicts = []
    for t, r in todo:
        v = walk_one(t, r)
        verdicts.append(v)
        err = "" if v.max_error is None else f"{v.max_error:.1e}"
        print(f"{v.verdict:8s} {t:32s} {err:<10} {v.seconds:5.2f}s {v.detail[:100]}", flush=True)
    text = table(verdicts)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(text)
    print(text.splitlines()[0])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
