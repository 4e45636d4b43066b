"""Time the attention probe (early exit at layer L) against a full forward pass.

A randomly initialised Llama-style decoder (GQA, RoPE) runs with SDPA on an
OpenVLA-like sequence: BOS, 256 image tokens (16x16 grid), then the prompt,
300 tokens in all.  Medians over repeats, after warm-up.

    python clients/python/benchmarks/bench_probe.py            # defaults: 12 layers, hidden 384
    python clients/python/benchmarks/bench_probe.py --layers 16 --hidden 512 --threads 2
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
import transformers

from ata_client.probe import AttentionProbe, ImageSpan


def interleaved_medians(fns: dict[str, Callable[[], Any]], repeats: int, warmup: int = 2) -> dict[str, float]:
    """Median wall time (ms) of each function, timed round-robin so that drifting load hits all alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t0) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--layers", type=int, default=12)
    ap.add_argument("--hidden", type=int, default=384)
    ap.add_argument("--heads", type=int, default=6)
    ap.add_argument("--kv-heads", type=int, default=2)
    ap.add_argument("--seq", type=int, default=300)
    ap.add_argument("--image-tokens", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--probe-layers", type=int, nargs="*", default=None, help="default: 0, n/4, n/2, 3n/4, n-1")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    dtype = getattr(torch, args.dtype)
    cfg = transformers.LlamaConfig(
        vocab_size=1000,
        hidden_size=args.hidden,
        intermediate_size=args.hidden * 8 // 3 // 64 * 64 or 64,
        num_hidden_layers=args.layers,
        num_attention_heads=args.heads,
        num_key_value_heads=args.kv_heads,
        max_position_embeddings=max(512, args.seq),
        pad_token_id=0,
    )
    model = transformers.LlamaForCausalLM._from_config(cfg, attn_implementation="sdpa", dtype=dtype)
    model = model.to(args.device).eval()
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)

    n_img = args.image_tokens
    grid = int(n_img**0.5)
    ids = torch.randint(2, 1000, (1, args.seq), device=args.device)
    ids[0, 0] = 1
    inputs = {"input_ids": ids, "attention_mask": torch.ones_like(ids)}
    spans = [ImageSpan(offset=1, count=n_img, grid=(grid, n_img // grid))]

    def full() -> None:
        with torch.no_grad():
            model(**inputs, use_cache=False)
        sync()

    n = args.layers
    layers = args.probe_layers if args.probe_layers else sorted({0, n // 4, n // 2, 3 * n // 4, n - 1})
    runs_of: dict[str, int] = {}
    fns: dict[str, Callable[[], Any]] = {"full forward": full}
    for layer in layers:
        probe = AttentionProbe(model, layer)

        def run(probe: AttentionProbe = probe, name: str = f"probe L={layer}") -> None:
            runs_of[name] = probe.run(inputs, spans).layers_run
            sync()

        fns[f"probe L={layer}"] = run
    med = interleaved_medians(fns, args.repeats)

    # for reference: output_attentions needs eager attention and the full pass
    model.set_attn_implementation("eager")

    def eager_full() -> None:
        with torch.no_grad():
            model(**inputs, use_cache=False, output_attentions=True)
        sync()

    eager_ms = interleaved_medians({"eager": eager_full}, max(3, args.repeats // 3))["eager"]
    model.set_attn_implementation("sdpa")

    # the torch backend's start-up self-check: every layer, one probe pass + one eager pass
    checker = AttentionProbe(model, 0)
    check_ms = []
    for _ in range(max(3, args.repeats // 3)):
        rep = checker.verify(inputs, spans, layers=list(range(n)))
        assert rep.ok, rep.message()
        check_ms.append(rep.seconds * 1e3)
    verify_ms = statistics.median(check_ms)

    print(
        f"torch {torch.__version__}, transformers {transformers.__version__}, device {args.device}, "
        f"threads {torch.get_num_threads()}, dtype {args.dtype}"
    )
    print(
        f"Llama-style decoder: {n} layers, hidden {args.hidden}, {args.heads} heads / {args.kv_heads} KV heads, "
        f"seq {args.seq} ({n_img} image tokens), batch 1, attn_implementation=sdpa; "
        f"median of {args.repeats}, interleaved"
    )
    full_ms = med["full forward"]
    print(f"{'':>28} {'ms':>9} {'vs full':>8} {'layers run':>11}")
    print(f"{'full forward (sdpa)':>28} {full_ms:9.2f} {1.0:8.2f} {n:>11}")
    for layer in layers:
        name = f"probe L={layer}"
        print(f"{name:>28} {med[name]:9.2f} {med[name] / full_ms:8.2f} {runs_of[name]:>11}")
    print(f"{'full eager + output_attns':>28} {eager_ms:9.2f} {eager_ms / full_ms:8.2f} {n:>11}")
    print(f"{'self-check, all layers':>28} {verify_ms:9.2f} {verify_ms / full_ms:8.2f} {2 * n:>11}")


if __name__ == "__main__":
    main()
