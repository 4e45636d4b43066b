#!/usr/bin/env bash
# Quick closed-loop evaluation through the real middleware: builds `ata`, starts
# `ata serve --backend onnx:clients/sim/models/vla.onnx` (the shipped policy, embedded ONNX
# Runtime), runs baseline vs ATA on a few MuJoCo episodes of the `clean` suite (tuning seeds),
# prints the table and says where the pictures are.
#
#   scripts/eval-quick.sh                 # out/eval/quick
#   scripts/eval-quick.sh --suites clutter --episodes 8     # any ata_sim.evaluate flags
#
# Needs scripts/setup.sh --torch (or at least: numpy, onnxruntime, mujoco, the ata-client and
# ata-sim packages in .venv) and offscreen rendering (Debian libegl1 libegl-mesa0 libgl1, or
# MUJOCO_GL=osmesa with libosmesa6).
set -euo pipefail
cd "$(dirname "$0")/.."

cargo build --release --locked -p ata
export MUJOCO_GL="${MUJOCO_GL:-egl}"
.venv/bin/python -m ata_sim.evaluate --quick --ata-bin target/release/ata \
  --model clients/sim/models/vla.onnx --out out/eval/quick "$@"
echo "pictures (frame | mask | guided frame): out/eval/quick/pictures/"
