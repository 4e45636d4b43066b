#!/usr/bin/env bash
# Lints, as CI runs them (scripts/test.sh calls this after set-up): rustfmt, clippy with
# warnings as errors, ruff on the Python packages and their tests, mypy on the packages.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy"
cargo clippy --workspace --all-targets --locked -- -D warnings
echo "== ruff"
.venv/bin/python -m ruff check clients/python/src clients/python/tests clients/sim clients/libero
echo "== mypy"
(cd clients/python && ../../.venv/bin/python -m mypy src)
(cd clients/sim && ../../.venv/bin/python -m mypy src)
(cd clients/libero && ../../.venv/bin/python -m mypy src)  # LIBERO itself lives in .venv-libero: its imports are untyped here
echo "== module graph of ata-server (no import circle)"
python3 scripts/module_graph.py crates/ata-server/src > /dev/null || python3 scripts/module_graph.py crates/ata-server/src
