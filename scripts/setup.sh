#!/usr/bin/env bash
# One-time (idempotent) set-up on a fresh machine: checks the Rust toolchain and creates the
# Python virtual environment in .venv with what the tests and tools need.
#
#   scripts/setup.sh            numpy/Pillow/pytest + the ata-client package (no torch)
#   scripts/setup.sh --torch    also torch + transformers (CPU use; ~5 GB from PyPI)
set -euo pipefail
cd "$(dirname "$0")/.."

with_torch=0
for arg in "$@"; do
  case "$arg" in
    --torch) with_torch=1 ;;
    *) echo "usage: scripts/setup.sh [--torch]" >&2; exit 2 ;;
  esac
done

command -v cargo >/dev/null || { echo "error: cargo not found; install Rust (rustup) first" >&2; exit 1; }
command -v python3 >/dev/null || { echo "error: python3 not found" >&2; exit 1; }

if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
pip=(.venv/bin/python -m pip install --quiet --disable-pip-version-check)
"${pip[@]}" -r tests/requirements.txt
if [ "$with_torch" = 1 ]; then
  "${pip[@]}" -e 'clients/python[torch,test]'
else
  "${pip[@]}" -e 'clients/python[test]'
fi
echo "setup: ok (.venv ready$([ "$with_torch" = 1 ] && echo ', with torch'))"
