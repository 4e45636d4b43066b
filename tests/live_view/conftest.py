"""Fixtures shared by tests/openpi and tests/live_view: `serve(*args)` starts `ata serve`."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "support"))

from ata_serve import Server, start_server, stop_server


@pytest.fixture()
def serve() -> Iterator[Callable[..., Server]]:
    """A factory: `serve(*args)` starts a server, stopped at the end of the test."""
    started: list[Server] = []

    def factory(*args: str, env: dict[str, str] | None = None) -> Server:
        s = start_server(*args, env=env)
        started.append(s)
        return s

    yield factory
    for s in started:
        stop_server(s)
