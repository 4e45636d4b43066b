#!/usr/bin/env bash
# Guidance speed, side by side in one run: the Rust kernels (criterion), a plain frame copy, and
# the equivalent numpy/PIL pipeline; prints the ratios the guidance-core issue asks for.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh >/dev/null
cargo bench --locked -p ata-guidance --bench guidance -- 'guidance/' 2>&1 | grep -E '^guidance/|time:' || true
.venv/bin/python scripts/bench_numpy_pipeline.py --json > target/numpy_pipeline.json
.venv/bin/python - <<'PY'
import json
from pathlib import Path

def rust_us(name: str) -> float:
    est = json.loads(Path(f"target/criterion/guidance/{name}/new/estimates.json").read_text())
    return est["median"]["point_estimate"] / 1000.0

numpy = {(r["pipeline"], r["size"]): r["median_us"]
         for r in json.loads(Path("target/numpy_pipeline.json").read_text())["results"]}
best_attention = min(v for (p, s), v in numpy.items() if p.startswith("attention") and s.endswith("224x224"))
rows = [
    ("attention 16x16 -> 224x224", rust_us("attention_224x224"), rust_us("copy_224x224"), best_attention),
    ("action 224x224", rust_us("action_224x224"), rust_us("copy_224x224"), numpy[("action", "224x224")]),
    ("attention 16x16 -> 640x480", rust_us("attention_640x480"), rust_us("copy_640x480"), None),
    ("action 640x480", rust_us("action_640x480"), rust_us("copy_640x480"), numpy[("action", "640x480")]),
]
print()
print("| pipeline (mask + blended frame) | ata µs | frame copy µs | × copy | numpy/PIL µs | numpy ÷ ata |")
print("| --- | ---: | ---: | ---: | ---: | ---: |")
for name, ata, copy, np_us in rows:
    np_cell = f"{np_us:.1f} | {np_us / ata:.1f}×" if np_us else "– | –"
    print(f"| {name} | {ata:.1f} | {copy:.1f} | {ata / copy:.1f}× | {np_cell} |")
print("\nmedians; targets at 224x224: ≥ 30× faster than numpy/PIL, ≤ 5× a frame copy")
PY
