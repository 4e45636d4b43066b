#!/usr/bin/env bash
# The main job on the embedded default: builds `ata`, applies attention and action guidance to
# the shipped example frame (examples/ -> out/demo/), then serves the embedded ONNX policy
# (crates/ata-backend-onnx/testdata/tiny_vla.onnx) with `ata serve` and drives one guided
# episode through it with the Python controller client.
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

model=crates/ata-backend-onnx/testdata/tiny_vla.onnx
log="$out/serve.log"
"$ata" serve --backend "onnx:$model" --preset none --listen 127.0.0.1:0 --metrics-listen off \
  > "$out/serve.out" 2> "$log" &
server=$!
trap 'kill "$server" 2>/dev/null || true; wait "$server" 2>/dev/null || true' EXIT
for _ in $(seq 1 100); do
  grep -q '^listening on ' "$out/serve.out" 2>/dev/null && break
  kill -0 "$server" 2>/dev/null || { echo "ata serve exited:" >&2; cat "$log" >&2; exit 1; }
  sleep 0.1
done
address=$(sed -n 's/^listening on //p' "$out/serve.out")
[ -n "$address" ] || { echo "ata serve did not start:" >&2; cat "$log" >&2; exit 1; }
echo "ata serve (embedded ONNX policy $model) on $address"
.venv/bin/python examples/run_episode.py --address "$address" --steps 12
