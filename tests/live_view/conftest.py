"""Fixtures shared by tests/openpi and tests/live_view: `serve(*args)` starts `ata serve`."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "support"))

from ata_serve import serve  # noqa: E402,F401  (the fixture, defined once in tests/support)
