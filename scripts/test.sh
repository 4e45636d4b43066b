#!/usr/bin/env bash
# The test command: set-up, then every Rust and Python test of the project.
set -euo pipefail
cd "$(dirname "$0")/.."

scripts/setup.sh --torch

echo "== cargo build"
cargo build --workspace --all-targets --locked
echo "== cargo test"
cargo test --workspace --locked

echo "== pytest"
export ATA_BIN="$PWD/target/debug/ata" HF_HUB_OFFLINE=1
.venv/bin/python -m pytest -q tests/golden clients/python/tests crates/ata-backend-onnx/tests_py
