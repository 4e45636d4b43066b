"""Shared fixtures: the ata binary and a LIBERO env (EGL rendering on the CPU)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="session")
def ata_bin() -> Path:
    """``$ATA_BIN`` or target/debug/ata (built by scripts/test.sh before pytest)."""
    path = Path(os.environ.get("ATA_BIN", REPO / "target" / "debug" / "ata"))
    if not path.is_file():
        pytest.fail(f"{path} not found: build it with `cargo build -p ata` (or set ATA_BIN)")
    return path
