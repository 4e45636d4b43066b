#!/usr/bin/env bash
# The main job on the embedded default: builds `ata`, applies attention and action guidance to
# the shipped example frame (examples/ -> out/demo/), then runs the quick closed-loop
# evaluation (scripts/eval-quick.sh): `ata serve` with the shipped ONNX policy, baseline vs ATA
# on MuJoCo episodes, the table and the pictures under out/eval/quick/.
set -euo pipefail
cd "$(dirname "$0")/.."

scripts/setup.sh
cargo build --release --locked -p ata
ata=target/release/ata
out=out/demo
mkdir -p "$out"

"$ata" mask attention --image examples/frame.png --attention examples/attention.npy \
  --out "$out/attention.png" --mask-out "$out/attention_mask.npy"
"$ata" mask action --image examples/frame.png --scene examples/scene.json \
  --out "$out/action.png" --mask-out "$out/action_mask.npy"

.venv/bin/python - "$out" <<'PY'
import sys
import numpy as np
from PIL import Image

out = sys.argv[1]
for name in ("attention", "action"):
    mask = np.load(f"{out}/{name}_mask.npy")
    kept = float((mask > 0.5).mean())
    print(f"{name:9s} guidance: mask {mask.shape[1]}x{mask.shape[0]}, "
          f"min {mask.min():.3f} max {mask.max():.3f}, {kept:.0%} of pixels kept above 0.5")
frames = [Image.open(p).convert("RGB") for p in
          ("examples/frame.png", f"{out}/attention.png", f"{out}/action.png")]
strip = Image.new("RGB", (sum(f.width for f in frames), max(f.height for f in frames)))
x = 0
for f in frames:
    strip.paste(f, (x, 0))
    x += f.width
strip.save(f"{out}/strip.png")
print(f"wrote {out}/strip.png (frame | attention-guided | action-guided)")
PY

# The closed loop: `ata serve` with the shipped MuJoCo policy (clients/sim/models/vla.onnx,
# embedded ONNX Runtime), baseline vs ATA on a few episodes; prints the table and where the
# pictures are.
scripts/eval-quick.sh
