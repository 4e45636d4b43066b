"""Fixtures of the golden tests."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest


@pytest.fixture()
def workdir() -> Iterator[Path]:
    """A fresh temporary directory whose path contains no field names.

    pytest's ``tmp_path`` embeds the test id (e.g. ``..._fx_zero0``), which would make
    "stderr names the field" checks pass vacuously whenever the CLI echoes a path.
    """
    path = Path(tempfile.mkdtemp(prefix="ata-golden-"))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)
