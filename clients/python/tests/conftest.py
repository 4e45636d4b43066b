from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from collections.abc import Iterator
from pathlib import Path

import pytest
import support

from ata_client.backend import BackendServer
from ata_client.client import AtaClient
from ata_client.mock_server import MockPolicy


@pytest.fixture(scope="session")
def ata_binary() -> Path:
    """The Rust `ata` binary (`ATA_BIN`, default `<repo>/target/debug/ata`); the end-to-end tests skip without it."""
    path = support.ata_bin()
    if not (path.is_file() and os.access(path, os.X_OK)):
        pytest.skip(
            f"the ata binary is missing at {path} (build it with `cargo build -p ata` or set ATA_BIN); "
            "end-to-end tests need the Rust middleware"
        )
    return path


@pytest.fixture(scope="module")
def py_mock() -> Iterator[tuple[MockPolicy, BackendServer]]:
    """The Python mock policy served on a free loopback port (in this process, so tests can inspect it)."""
    policy = MockPolicy()
    with BackendServer(policy, "127.0.0.1:0", serialize=False, max_workers=8) as server:
        yield policy, server


@pytest.fixture(scope="module")
def ata_over_py_mock(
    ata_binary: Path, py_mock: tuple[MockPolicy, BackendServer], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[dict[str, str]]:
    """`ata serve` (default guidance: openvla-libero-spatial) in front of the Python mock, on gRPC and
    on a controller IPC socket; yields the target of each (`grpc`, `ipc`)."""
    _, server = py_mock
    logs = tmp_path_factory.mktemp("ata-serve-py-mock")
    sock = logs / "ata.sock"
    with support.ata_serve(f"grpc://{server.target}", logs, "--ipc-listen", f"ipc://{sock}") as addr:
        yield {"grpc": addr, "ipc": f"ipc://{sock}"}


@pytest.fixture(params=["grpc", "ipc"])
def client(
    request: pytest.FixtureRequest, ata_over_py_mock: dict[str, str], py_mock: tuple[MockPolicy, BackendServer]
) -> Iterator[AtaClient]:
    """An `AtaClient` to the middleware over each transport: every test using it runs over gRPC and over
    the controller IPC socket (tests of the gRPC-only `Episode` stream use `grpc_client`)."""
    policy, _ = py_mock
    assert policy.wait_idle(10.0)  # nothing left running from an earlier test
    policy.clear()
    with AtaClient(ata_over_py_mock[request.param], timeout=20.0) as c:
        c.wait_until_ready(10.0)
        yield c


@pytest.fixture()
def grpc_client(ata_over_py_mock: dict[str, str], py_mock: tuple[MockPolicy, BackendServer]) -> Iterator[AtaClient]:
    """An `AtaClient` to the middleware over gRPC."""
    policy, _ = py_mock
    assert policy.wait_idle(10.0)
    policy.clear()
    with AtaClient(ata_over_py_mock["grpc"], timeout=20.0) as c:
        c.wait_until_ready(10.0)
        yield c
