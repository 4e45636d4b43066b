"""The policy-backend SDK over ata's IPC protocol (``ata_client.ipc``): a guided episode from the
Python controller client through ``ata serve --backend ipc:///path`` to the Python mock, and the
protocol's own errors spoken to a raw socket."""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
import support
from test_e2e_mock import OVERRIDES, run_checked_steps, step_inputs

from ata_client.client import AtaClient
from ata_client.errors import InvalidArgumentError, UnavailableError
from ata_client.ipc import HEADER, MAGIC, IpcServer, ipc_path
from ata_client.mock_server import MockConfig, MockPolicy, mock_actions
from ata_client.proto import backend_pb2
from ata_client.types import observation_from_proto, observation_to_proto


@pytest.fixture()
def ipc_mock(tmp_path: Path) -> Iterator[tuple[MockPolicy, IpcServer]]:
    policy = MockPolicy()
    with IpcServer(policy, tmp_path / "policy.sock", serialize=False, max_workers=4) as server:
        yield policy, server


def test_a_guided_episode_through_ata_serve_over_ipc(
    ata_binary: Path, ipc_mock: tuple[MockPolicy, IpcServer], tmp_path: Path
) -> None:
    policy, server = ipc_mock
    assert server.target == f"ipc://{(tmp_path / 'policy.sock').resolve()}"
    with support.ata_serve(server.target, tmp_path / "logs") as addr, AtaClient(addr, timeout=20.0) as client:
        client.wait_until_ready(10.0)
        with client.episode(**OVERRIDES) as ep:
            run_checked_steps(policy, ep, 6)
            images, state, _ = step_inputs(5)  # the last step's inputs
            # the policy's own INVALID_ARGUMENT crosses the IPC hop with its field
            policy.fail_next("predict", InvalidArgumentError("observation.instruction: too long"))
            with pytest.raises(InvalidArgumentError) as bad:
                ep.act(images, "pick", state)
            assert bad.value.message.startswith("backend: ") and "observation.instruction" in bad.value.message
        # the policy server goes away: UNAVAILABLE, naming the socket
        server.stop()
        with pytest.raises(UnavailableError) as down:
            client.act(images, step=0)
        assert str(server.path) in down.value.message


def _raw(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(10.0)
    s.connect(str(path))
    s.sendall(MAGIC)
    assert s.recv(len(MAGIC), socket.MSG_WAITALL) == MAGIC
    return s


def _ask(s: socket.socket, method: int, body: bytes, call: int = 5) -> tuple[int, int, bytes]:
    s.sendall(HEADER.pack(call, method, 0, 0, 0, len(body)) + body)
    head = s.recv(HEADER.size, socket.MSG_WAITALL)
    got_call, got_method, code, _, _, length = HEADER.unpack(head)
    assert (got_call, got_method) == (call, method)
    return code, length, s.recv(length, socket.MSG_WAITALL) if length else b""


def test_protocol_errors_name_what_is_wrong(tmp_path: Path) -> None:
    policy = MockPolicy(MockConfig(), record=False)
    with IpcServer(policy, tmp_path / "p.sock", max_message_bytes=1 << 20) as server:
        s = _raw(server.path)
        code, _, msg = _ask(s, 42, b"")
        assert code == grpc.StatusCode.UNIMPLEMENTED.value[0] and b"42" in msg
        code, _, msg = _ask(s, 2, b"\xff\xff\xff")
        assert code == grpc.StatusCode.INVALID_ARGUMENT.value[0] and b"malformed protobuf" in msg
        code, _, msg = _ask(s, 2, b"")
        assert code == grpc.StatusCode.INVALID_ARGUMENT.value[0] and msg.startswith(b"observation: ")
        code, _, msg = _ask(s, 2, bytes((1 << 20) + 1))
        assert code == grpc.StatusCode.RESOURCE_EXHAUSTED.value[0] and b"message limit" in msg
        code, _, body = _ask(s, 1, b"")  # still in step after the errors
        assert code == 0 and backend_pb2.BackendInfo.FromString(body).name == MockConfig().name
        s.close()
        junk = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        junk.settimeout(10.0)
        junk.connect(str(server.path))
        junk.sendall(b"PRI * HTTP/2.0\r\n")
        try:
            assert junk.recv(8) == b""  # closed: not an ata IPC client
        except ConnectionResetError:
            pass
        junk.close()
    assert not server.path.exists(), "the socket file is removed on stop"


def test_stop_finishes_calls_in_flight(tmp_path: Path) -> None:
    policy = MockPolicy(MockConfig(), record=False)
    policy.predict_latency_s = 0.3
    server = IpcServer(policy, tmp_path / "p.sock").start()
    s = _raw(server.path)
    images, _, _ = step_inputs(0)
    request = backend_pb2.PredictRequest(observation=observation_to_proto(images, "go"))
    answer: list[tuple[int, int, bytes]] = []
    t = threading.Thread(target=lambda: answer.append(_ask(s, 2, request.SerializeToString())))
    t.start()
    threading.Event().wait(0.1)
    server.stop(grace=5.0)
    t.join(10.0)
    code, _, body = answer[0]
    assert code == 0
    actions = backend_pb2.PredictResponse.FromString(body).actions
    assert (actions.horizon, actions.dim) == (8, 7) and np.isfinite(list(actions.values)).all()


def test_ipc_addresses() -> None:
    assert ipc_path("ipc:///run/p.sock") == Path("/run/p.sock")
    assert ipc_path("ipc:rel.sock") == Path("rel.sock")
    assert ipc_path("unix:///run/p.sock") is None


def test_a_regular_file_is_never_replaced(tmp_path: Path) -> None:
    f = tmp_path / "not-a-socket"
    f.write_text("data")
    with pytest.raises(FileExistsError, match="not a socket"):
        IpcServer(MockPolicy(record=False), f).start()
    assert f.read_text() == "data"


def test_the_python_mock_server_process_serves_ipc(ata_binary: Path, tmp_path: Path) -> None:
    address = f"ipc://{tmp_path / 'mock.sock'}"
    with (
        support.python_backend_process(
            "ata_client.mock_server", tmp_path, "--listen", address, name="py-mock-ipc"
        ) as printed,
        support.ata_serve(printed, tmp_path, "--preset", "none") as addr,
        AtaClient(addr, timeout=20) as client,
    ):
        assert printed == address
        client.wait_until_ready(10)
        assert client.describe().backend.name == "ata-mock-py"
        images, state, _ = step_inputs(0)
        res = client.act(images, "pick", state, step=0)
        sent = observation_from_proto(observation_to_proto(images, "pick", state))
        np.testing.assert_array_equal(res.actions, mock_actions(sent, 8, 7))
