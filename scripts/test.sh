#!/usr/bin/env bash
# The test command: set-up, then every Rust and Python test of the project.
set -euo pipefail
cd "$(dirname "$0")/.."

scripts/setup.sh --torch
scripts/lint.sh

echo "== cargo build"
cargo build --workspace --all-targets --locked
echo "== cargo test"
cargo test --workspace --locked
echo "== fuzz smoke (10 s per target; the long run is scripts/fuzz.sh --long)"
scripts/fuzz.sh --smoke

echo "== pytest"
export ATA_BIN="$PWD/target/debug/ata" HF_HUB_OFFLINE=1
.venv/bin/python -m pytest -q tests/golden clients/python/tests crates/ata-backend-onnx/tests_py clients/sim/tests tests/live_view tests/deploy
echo "== pytest (LIBERO: camera check on real renders, a short episode through ata serve; in .venv-libero)"
MUJOCO_GL=egl .venv-libero/bin/python -m pytest -q clients/libero/tests
echo "== pytest (openpi-client, in .venv-openpi)"
.venv-openpi/bin/python -m pytest -q tests/openpi
