#!/usr/bin/env bash
# Guidance speed, side by side in one run: the Rust kernels (criterion, on the default kernel
# path; then the minimum over repeats on every kernel path this CPU runs: avx512, avx2,
# baseline), a plain frame copy, and the equivalent numpy/PIL pipeline; prints the ratios the
# guidance-core issue asks for, with the CPU and the path.
set -euo pipefail
cd "$(dirname "$0")/.."
# ATA_BENCH_SKIP_SETUP=1 skips the (idempotent) set-up when .venv is known to be current.
[ "${ATA_BENCH_SKIP_SETUP:-0}" = 1 ] || scripts/setup.sh >/dev/null
export ATA_TARGET_DIR="${CARGO_TARGET_DIR:-target}"
cargo bench --locked -p ata-guidance --bench guidance -- 'guidance/' 2>&1 | grep -E '^guidance/|time:' || true
# Noise-robust companion: minimum and median per call over many batches, once per kernel path
# this CPU can run (ATA_KERNEL_PATH picks it).
: > "$ATA_TARGET_DIR/guidance_min.txt"
paths="baseline"
grep -qw avx2 /proc/cpuinfo && grep -qw fma /proc/cpuinfo && paths="avx2 $paths"
grep -qw avx512bw /proc/cpuinfo && grep -qw avx512vl /proc/cpuinfo && paths="avx512 $paths"
for path in $paths; do
  ATA_KERNEL_PATH=$path cargo bench --locked -p ata-guidance --bench guidance_min 2>/dev/null \
    | tee -a "$ATA_TARGET_DIR/guidance_min.txt"
done
.venv/bin/python scripts/bench_numpy_pipeline.py --json > "$ATA_TARGET_DIR/numpy_pipeline.json"
.venv/bin/python - <<'PY'
import json
import os
from pathlib import Path

TARGET = Path(os.environ["ATA_TARGET_DIR"])

def rust_us(name: str) -> float:
    est = json.loads((TARGET / f"criterion/guidance/{name}/new/estimates.json").read_text())
    return est["median"]["point_estimate"] / 1000.0

numpy = {(r["pipeline"], r["size"]): r["median_us"]
         for r in json.loads((TARGET / "numpy_pipeline.json").read_text())["results"]}
best_attention = min(v for (p, s), v in numpy.items() if p.startswith("attention") and s.endswith("224x224"))
# Two forms of "frame in, guided frame out": into a reused output buffer (`*_into`, next to a
# copy into a reused buffer), and clone + guide in place (next to a clone).
rows = []
for size in ("224x224", "640x480"):
    np_attention = best_attention if size == "224x224" else None
    np_action = numpy.get(("action", size))
    rows += [
        (f"attention 16x16 -> {size}, into buffer", rust_us(f"attention_into_{size}"), rust_us(f"copy_into_{size}"), np_attention),
        (f"attention 16x16 -> {size}, clone + in place", rust_us(f"attention_{size}"), rust_us(f"copy_{size}"), np_attention),
        (f"action {size}, into buffer", rust_us(f"action_into_{size}"), rust_us(f"copy_into_{size}"), np_action),
        (f"action {size}, clone + in place", rust_us(f"action_{size}"), rust_us(f"copy_{size}"), np_action),
    ]
print()
print("| pipeline (mask + blended frame) | ata µs | frame copy µs | × copy | numpy/PIL µs | numpy ÷ ata |")
print("| --- | ---: | ---: | ---: | ---: | ---: |")
for name, ata, copy, np_us in rows:
    np_cell = f"{np_us:.1f} | {np_us / ata:.1f}×" if np_us else "– | –"
    print(f"| {name} | {ata:.1f} | {copy:.1f} | {ata / copy:.1f}× | {np_cell} |")
print("\nmedians, criterion, on the best kernel path this CPU runs; targets at 224x224: ≥ 30× faster than numpy/PIL, ≤ 5× a frame copy")

# The same from the minimum over repeats on both sides (guidance_min vs the numpy script's
# min): what each costs when nothing else runs on the core, the fair figure on a shared machine.
import re

least: dict[str, dict[str, float]] = {}
path = "default"
for line in (TARGET / "guidance_min.txt").read_text().splitlines():
    if line.startswith("kernel path "):
        path = line.split()[-1]
        least[path] = {}
    m = re.match(r"(\S+)\s+min\s+([\d.]+) us\s+median\s+([\d.]+) us", line)
    if m:
        least.setdefault(path, {})[m.group(1)] = float(m.group(2))
np_min = {(r["pipeline"], r["size"]): r["min_us"]
          for r in json.loads((TARGET / "numpy_pipeline.json").read_text())["results"]}
best_attention_min = min(v for (p, s), v in np_min.items() if p.startswith("attention") and s.endswith("224x224"))
cpu = next((l.split(":", 1)[1].strip() for l in Path("/proc/cpuinfo").read_text().splitlines()
            if l.startswith("model name")), "unknown CPU")
print()
print(f"CPU: {cpu}")
print("| path | pipeline, minimum over repeats | ata µs | frame copy µs | × copy | numpy/PIL µs | numpy ÷ ata |")
print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
for path, times in least.items():
    for size in ("224x224", "640x480"):
        for kind, np_us in (("attention", best_attention_min if size == "224x224" else None), ("action", np_min.get(("action", size)))):
            forms = (
                ("into buffer", f"{kind}_into_{size}", f"copy_into_{size}"),
                ("in place, owned frame", f"{kind}_in_place_{size}", f"copy_into_{size}"),
                ("clone + in place", f"{kind}_{size}", f"copy_{size}"),
            )
            for form, name, copy in forms:
                ata, cp = times[name], times[copy]
                np_cell = f"{np_us:.1f} | {np_us / ata:.1f}×" if np_us else "– | –"
                print(f"| {path} | {kind} {size}, {form} | {ata:.1f} | {cp:.1f} | {ata / cp:.1f}× | {np_cell} |")
print("\ntargets at 224x224, into a buffer, on every path the dispatcher picks (avx512, avx2): "
      "≥ 30× faster than numpy/PIL, ≤ 5× a frame copy")
PY
