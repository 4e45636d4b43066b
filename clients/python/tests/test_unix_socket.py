"""The policy-backend SDK served on a Unix-domain socket (``unix:///path``), the address a
co-located middleware reaches with ``ata serve --backend unix:///path``."""

from __future__ import annotations

from pathlib import Path

import grpc

from ata_client.backend import BackendServer
from ata_client.mock_server import MockConfig, MockPolicy
from ata_client.proto import backend_pb2, backend_pb2_grpc


def test_backend_on_a_unix_socket(tmp_path: Path) -> None:
    address = f"unix://{tmp_path / 'policy.sock'}"
    with BackendServer(MockPolicy(MockConfig(), record=False), address) as server:
        assert server.target == address
        assert (tmp_path / "policy.sock").exists()
        with grpc.insecure_channel(server.target) as ch:
            info = backend_pb2_grpc.PolicyBackendStub(ch).Info(backend_pb2.InfoRequest(), timeout=5)
    assert info.name == MockConfig().name
