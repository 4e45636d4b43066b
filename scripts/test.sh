#!/usr/bin/env bash
# The test command: set-up, then every Rust and Python test of the project.
set -euo pipefail
trap 'rc=$?; m="== test.sh: failed (exit $rc) at line $LINENO: $BASH_COMMAND"; echo "$m"; echo "$m" >&2' ERR
cd "$(dirname "$0")/.."

scripts/setup.sh --torch
scripts/lint.sh

echo "== cargo build"
cargo build --workspace --all-targets --locked
echo "== cargo test"
cargo test --workspace --locked
echo "== ata-guidance unit tests on emulated CPUs"
scripts/test-kernels-emulated.sh
echo "== fuzz smoke (10 s per target; the long run is scripts/fuzz.sh --long)"
scripts/fuzz.sh --smoke

echo "== pytest"
export ATA_BIN="$PWD/target/debug/ata" HF_HUB_OFFLINE=1
.venv/bin/python -m pytest -q tests/golden clients/python/tests crates/ata-backend-onnx/tests_py clients/sim/tests tests/live_view tests/deploy
echo "== pytest (LIBERO: camera check on real renders, a short episode through ata serve; in .venv-libero)"
MUJOCO_GL=egl .venv-libero/bin/python -m pytest -q clients/libero/tests
echo "== pytest (openpi-client, in .venv-openpi)"
.venv-openpi/bin/python -m pytest -q tests/openpi
# LeRobot adapters (and the probe on transformers 4.57), where ATA_LEROBOT=1 scripts/setup.sh made the venvs
if [ -x .venv-lerobot/bin/python ]; then
  echo "== pytest (LeRobot 0.4.4: SmolVLA; the probe on transformers 4.57; in .venv-lerobot)"
  .venv-lerobot/bin/python -m pytest -q -p no:cacheprovider clients/python/tests/test_adapter_lerobot.py \
    clients/python/tests/test_probe.py clients/python/tests/test_probe_families.py clients/python/tests/test_adapter_openvla.py
fi
if [ -x .venv-lerobot312/bin/python ]; then
  echo "== pytest (LeRobot 0.6.1: SmolVLA, pi0, pi0.5, pi0-FAST; in .venv-lerobot312)"
  .venv-lerobot312/bin/python -m pytest -q -p no:cacheprovider clients/python/tests/test_adapter_lerobot.py
fi
