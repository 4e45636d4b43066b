"""Starts `ata serve` for the Python integration tests (tests/openpi, tests/live_view); stdlib only."""

from __future__ import annotations

import os
import re
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def ata_bin() -> str:
    path = os.environ.get("ATA_BIN", str(ROOT / "target" / "debug" / "ata"))
    if not Path(path).exists():
        pytest.fail(f"{path} not found: build it with `cargo build -p ata` (or set ATA_BIN)")
    return path


@dataclass
class Server:
    """A running `ata serve` and the addresses it printed."""

    proc: subprocess.Popen[str]
    log: Path
    grpc: str
    metrics: str
    openpi: str
    view: str

    def metric(self, name: str, **labels: str) -> float:
        """The value of one Prometheus sample (0 when absent)."""
        import urllib.request

        text = urllib.request.urlopen(f"http://{self.metrics}/metrics", timeout=5).read().decode()
        want = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
        for line in text.splitlines():
            m = re.match(r"^(\w+)(?:\{(.*)\})? (\S+)$", line)
            if not m or m.group(1) != name:
                continue
            got = ",".join(sorted((m.group(2) or "").split(","))) if m.group(2) else ""
            if got == want:
                return float(m.group(3))
        return 0.0


def start_server(*args: str, env: dict[str, str] | None = None) -> Server:
    """`ata serve` on free loopback ports with the openpi websocket and the live view on."""
    cmd = [ata_bin(), "serve", "--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0",
           "--openpi-listen", "127.0.0.1:0", "--view-listen", "127.0.0.1:0", *args]
    # stderr (the log) goes to a file so a chatty server can never block on a full pipe.
    log = Path(tempfile.mkstemp(prefix="ata-serve-", suffix=".log")[1])
    with log.open("w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True,
                                env={**os.environ, **(env or {})}, cwd=ROOT)
    found: dict[str, str] = {}
    needed = {"listening", "metrics", "openpi", "view"}
    patterns = [("listening", r"^listening on (\S+)"), ("metrics", r"^metrics on http://([^/]+)/"),
                ("openpi", r"^openpi websocket on ws://(\S+)"), ("view", r"^live view on http://([^/]+)/")]
    assert proc.stdout is not None
    # ata serve prints these lines right after binding (or exits with an error).
    while not needed <= found.keys():
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"ata serve exited ({proc.wait()}): {log.read_text()[-2000:]}")
        for key, pattern in patterns:
            m = re.match(pattern, line.strip())
            if m:
                found[key] = m.group(1)
    return Server(proc, log, found["listening"], found["metrics"], found["openpi"], found["view"])


def stop_server(server: Server) -> None:
    """SIGTERM (graceful drain), then SIGKILL after 15 s."""
    server.proc.terminate()
    try:
        server.proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        server.proc.kill()
        server.proc.wait()
    server.log.unlink(missing_ok=True)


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
