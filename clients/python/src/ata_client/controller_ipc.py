"""The controller side of ata's IPC framing: ``AtaClient("ipc:///path/to.sock")``.

For a controller on the same host as ``ata serve --ipc-listen ipc:///path/to.sock``: the unary
calls of ``ata.v1.AtaService`` (``Describe``, ``StartEpisode``, ``Act``, ``EndEpisode``) with
the same messages, errors and deadlines as over gRPC, on a Unix-domain socket with a 16-byte
frame header instead of HTTP/2 (``proto/ata/v1/IPC.md``, section "Controllers").  A request's
parts (the encoded ``ActRequest`` with the frame's pixels as a view) go to the kernel in one
``sendmsg``, with no copy into one buffer first.
"""

from __future__ import annotations

import itertools
import socket
import struct
import threading
from collections.abc import Sequence
from typing import Any, Final

from .errors import DeadlineExceededError, UnavailableError, error_for_code

__all__ = ["MAGIC", "METHODS", "IpcChannel", "ipc_target_path"]

#: What the controller and the server send first: ``ATACTL``, 0, version 1.
MAGIC: Final = b"ATACTL\x00\x01"
#: The method byte of each call.
METHODS: Final = {"Describe": 1, "StartEpisode": 2, "Act": 3, "EndEpisode": 4}
#: ``call: u32 | method: u8 | code: u8 | reserved: u16 | timeout_us: u32 | len: u32``.
_HEADER: Final = struct.Struct("<IBBHII")
_SOCKET_BUFFER: Final = 4 << 20
_MAX_TIMEOUT_US: Final = 0xFFFF_FFFF
#: Idle connections kept for reuse (one is used per call in flight).
_MAX_IDLE: Final = 8


def ipc_target_path(target: str) -> str | None:
    """The socket path of an ``ipc:///path`` target, else ``None``."""
    if not target.startswith("ipc://"):
        return None
    path = target[len("ipc://") :]
    if not path.startswith("/"):
        raise ValueError(f"target: an IPC target is ipc:///absolute/path, got {target!r}")
    return path


def _recv_exact(sock: socket.socket, buf: memoryview) -> None:
    while buf:
        n = sock.recv_into(buf)
        if n == 0:
            raise ConnectionResetError("the server closed the connection")
        buf = buf[n:]


def _send_all(sock: socket.socket, parts: Sequence[Any]) -> None:
    total = sum(memoryview(p).nbytes for p in parts)
    sent = sock.sendmsg(parts)
    if sent < total:  # the kernel took part of it: the rest in order
        rest = b"".join(bytes(memoryview(p).cast("B")) for p in parts)[sent:]
        sock.sendall(rest)


class IpcChannel:
    """Calls on one server's controller socket; thread-safe (a connection per call in flight,
    idle ones reused)."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._idle: list[socket.socket] = []
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._closed = False

    def _connect(self, timeout: float | None) -> socket.socket:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SOCKET_BUFFER)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _SOCKET_BUFFER)
            sock.settimeout(timeout)
            sock.connect(self.path)
            sock.sendall(MAGIC)
            hello = bytearray(len(MAGIC))
            _recv_exact(sock, memoryview(hello))
        except TimeoutError as e:
            sock.close()
            raise DeadlineExceededError(f"ipc://{self.path}: no handshake within {timeout} s") from e
        except OSError as e:
            sock.close()
            raise UnavailableError(f"ipc://{self.path}: cannot connect: {e}") from e
        if bytes(hello) != MAGIC:
            sock.close()
            raise UnavailableError(
                f"ipc://{self.path}: not an ata controller IPC socket (answered {bytes(hello)!r})"
            )
        return sock

    def _take(self, timeout: float | None) -> socket.socket:
        with self._lock:
            if self._closed:
                raise UnavailableError(f"ipc://{self.path}: the client is closed")
            sock = self._idle.pop() if self._idle else None
        if sock is None:
            return self._connect(timeout)
        sock.settimeout(timeout)
        return sock

    def _give_back(self, sock: socket.socket) -> None:
        with self._lock:
            if not self._closed and len(self._idle) < _MAX_IDLE:
                self._idle.append(sock)
                return
        sock.close()

    def call(self, method: str, parts: Sequence[Any], timeout: float | None) -> bytes:
        """The reply body of ``method`` with the request ``parts`` (buffers, sent in order).

        Raises the :class:`~ata_client.errors.AtaError` of the server's status;
        ``DeadlineExceededError`` when ``timeout`` (seconds) passes first (the connection is then
        closed: a late reply must not answer another call); ``UnavailableError`` when the
        connection breaks."""
        call_id = next(self._ids) & 0xFFFF_FFFF
        timeout_us = 0 if timeout is None else min(_MAX_TIMEOUT_US, max(1, int(timeout * 1e6)))
        length = sum(memoryview(p).nbytes for p in parts)
        header = _HEADER.pack(call_id, METHODS[method], 0, 0, timeout_us, length)
        sock = self._take(timeout)
        try:
            _send_all(sock, [header, *parts])
            head = bytearray(_HEADER.size)
            _recv_exact(sock, memoryview(head))
            got_id, got_method, code, _, _, n = _HEADER.unpack(head)
            if got_id != call_id or got_method != METHODS[method]:
                raise ConnectionResetError(f"reply out of step (call {got_id}, method {got_method})")
            body = bytearray(n)
            _recv_exact(sock, memoryview(body))
        except TimeoutError as e:
            sock.close()
            raise DeadlineExceededError(f"{method}: no answer within {timeout} s") from e
        except OSError as e:
            sock.close()
            raise UnavailableError(f"{method} at ipc://{self.path}: {e}") from e
        self._give_back(sock)
        if code != 0:
            raise error_for_code(code, body.decode("utf-8", "replace"))
        return bytes(body)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            idle, self._idle = self._idle, []
        for sock in idle:
            sock.close()
