"""Serve a Python policy over ata's IPC protocol: the lowest-latency way for a co-located
``ata serve --backend ipc:///path/to.sock`` to reach it.

    from ata_client.ipc import IpcServer
    with IpcServer(MyPolicy(), "/run/ata/policy.sock") as server:   # or serve(policy, "ipc:///run/...")
        server.wait()

The protocol (``proto/ata/v1/IPC.md``) carries the ``ata.v1.PolicyBackend`` messages as
length-prefixed frames on a Unix-domain socket, without HTTP/2.  The policy object, the
decoding and checks, and the status codes are those of :class:`ata_client.backend.BackendServer`
(the same :class:`~ata_client.servicer.PolicyServicer` answers both).
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import stat
import struct
import threading
import time
from concurrent import futures
from pathlib import Path
from typing import Any, NoReturn

import grpc

from .proto import backend_pb2
from .servicer import PolicyServicer

__all__ = ["HEADER", "MAGIC", "METHODS", "IpcServer", "ipc_path"]

log = logging.getLogger("ata_client.ipc")

#: What the client sends first and the server answers: protocol ``ATAIPC``, version 1.
MAGIC = b"ATAIPC\x00\x01"
#: The frame header: call id, method, status code, reserved (0), timeout in µs, body length.
HEADER = struct.Struct("<IBBHII")
#: Method byte -> (gRPC method name, request message class).
METHODS: dict[int, tuple[str, Any]] = {
    1: ("Info", backend_pb2.InfoRequest),
    2: ("Predict", backend_pb2.PredictRequest),
    3: ("Attention", backend_pb2.AttentionRequest),
}

_MiB = 1 << 20


def ipc_path(address: str) -> Path | None:
    """The socket path of ``ipc:///abs/path``, ``ipc://rel/path`` or ``ipc:path``; else None."""
    if not address.startswith("ipc:"):
        return None
    rest = address[len("ipc:") :]
    return Path(rest[2:] if rest.startswith("//") else rest)


class _Abort(Exception):
    def __init__(self, code: grpc.StatusCode, details: str) -> None:
        super().__init__(details)
        self.code = code
        self.details = details


class _Context:
    """The part of ``grpc.ServicerContext`` that :class:`PolicyServicer` uses: ``abort``."""

    def abort(self, code: grpc.StatusCode, details: str) -> NoReturn:
        raise _Abort(code, details)


def _recv_exact(conn: socket.socket, n: int) -> bytes | None:
    """``n`` bytes, or None when the peer closed before the first one; raises inside a frame."""
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = conn.recv_into(view[got:], n - got)
        if k == 0:
            if got == 0:
                return None
            raise ConnectionError("stream ended inside a frame")
        got += k
    return bytes(buf)


class IpcServer:
    """Serves ``policy`` over ata's IPC protocol on the Unix socket ``path`` (a stale socket file
    there is replaced; anything else is an error).  ``max_workers`` threads run calls; with
    ``serialize=True`` the policy sees one call at a time.  Use as a context manager, or
    ``start()`` / ``stop()``."""

    def __init__(
        self,
        policy: Any,
        path: str | os.PathLike[str],
        *,
        max_workers: int = 4,
        serialize: bool = True,
        max_message_bytes: int = 64 * _MiB,
        max_pixels: int | None = 4096 * 4096,
    ) -> None:
        self.path = Path(path)
        self.servicer = PolicyServicer(policy, serialize=serialize, max_pixels=max_pixels)
        self.max_message_bytes = max_message_bytes
        self._max_workers = max_workers
        self._pool: futures.ThreadPoolExecutor | None = None
        self._listener: socket.socket | None = None
        self._conns: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._in_flight = 0
        self._idle = threading.Condition(self._lock)
        self._stopped = threading.Event()

    @property
    def target(self) -> str:
        """The address for ``ata serve --backend``: ``ipc:///path``."""
        return f"ipc://{self.path.resolve()}"

    def start(self) -> IpcServer:
        if self._listener is not None:
            return self
        with contextlib.suppress(FileNotFoundError):
            if not stat.S_ISSOCK(os.lstat(self.path).st_mode):
                raise FileExistsError(f"{self.path}: exists and is not a socket; not replacing it")
            self.path.unlink()
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        listener.bind(str(self.path))
        listener.listen(64)
        self._listener = listener
        self._stopped.clear()
        self._pool = futures.ThreadPoolExecutor(max_workers=self._max_workers, thread_name_prefix="ata-ipc")
        threading.Thread(target=self._accept, name="ata-ipc-accept", daemon=True).start()
        return self

    def _accept(self) -> None:
        assert self._listener is not None
        while not self._stopped.is_set():
            try:
                conn, _ = self._listener.accept()
            except OSError:
                return  # the listener was closed by stop()
            with self._lock:
                self._conns.add(conn)
            threading.Thread(target=self._serve_connection, args=(conn,), name="ata-ipc-conn", daemon=True).start()

    def _serve_connection(self, conn: socket.socket) -> None:
        write_lock = threading.Lock()
        try:
            conn.settimeout(5.0)
            if _recv_exact(conn, len(MAGIC)) != MAGIC:
                log.warning("ipc: a client that does not speak ata IPC v1; closing")
                return
            conn.sendall(MAGIC)
            conn.settimeout(None)
            while not self._stopped.is_set():
                head = _recv_exact(conn, HEADER.size)
                if head is None:
                    return
                call, method, _code, reserved, timeout_us, length = HEADER.unpack(head)
                if reserved != 0:
                    log.warning("ipc: bad frame header (reserved bytes %#x); closing", reserved)
                    return
                if length > self.max_message_bytes:
                    self._skip(conn, length)
                    reason = f"request: {length} bytes, over the server's {self.max_message_bytes}-byte message limit"
                    self._reply(conn, write_lock, call, method, grpc.StatusCode.RESOURCE_EXHAUSTED, reason.encode())
                    continue
                body = _recv_exact(conn, length) if length else b""
                if body is None:
                    return
                deadline = time.monotonic() + timeout_us / 1e6 if timeout_us else None
                with self._lock:
                    pool = self._pool
                    if pool is not None:
                        self._in_flight += 1
                if pool is None:
                    self._reply(conn, write_lock, call, method, grpc.StatusCode.UNAVAILABLE, b"the server is stopping")
                    return
                pool.submit(self._run, conn, write_lock, call, method, body, deadline)
        except OSError:
            return
        finally:
            with self._lock:
                self._conns.discard(conn)
            with contextlib.suppress(OSError):
                conn.close()

    @staticmethod
    def _skip(conn: socket.socket, length: int) -> None:
        left = length
        while left:
            chunk = conn.recv(min(left, 1 << 20))
            if not chunk:
                raise ConnectionError("stream ended inside a frame")
            left -= len(chunk)

    def _run(
        self,
        conn: socket.socket,
        write_lock: threading.Lock,
        call: int,
        method: int,
        body: bytes,
        deadline: float | None,
    ) -> None:
        try:
            code, payload = self._answer(method, body, deadline)
            self._reply(conn, write_lock, call, method, code, payload)
        finally:
            with self._idle:
                self._in_flight -= 1
                self._idle.notify_all()

    def _answer(self, method: int, body: bytes, deadline: float | None) -> tuple[grpc.StatusCode, bytes]:
        if method not in METHODS:
            return grpc.StatusCode.UNIMPLEMENTED, f"method: unknown method byte {method}".encode()
        name, request_type = METHODS[method]
        if deadline is not None and time.monotonic() >= deadline:
            return grpc.StatusCode.DEADLINE_EXCEEDED, f"{name}: the deadline passed before the call ran".encode()
        request = request_type()
        try:
            request.ParseFromString(body)
        except Exception as e:  # protobuf's DecodeError
            return grpc.StatusCode.INVALID_ARGUMENT, f"request: malformed protobuf: {e}".encode()
        try:
            response = getattr(self.servicer, name)(request, _Context())
        except _Abort as a:
            return a.code, a.details.encode()
        except Exception as e:
            log.exception("ipc %s failed", name)
            return grpc.StatusCode.INTERNAL, f"{name}: {type(e).__name__}: {e}".encode()
        return grpc.StatusCode.OK, response.SerializeToString()

    @staticmethod
    def _reply(
        conn: socket.socket, write_lock: threading.Lock, call: int, method: int, code: grpc.StatusCode, payload: bytes
    ) -> None:
        head = HEADER.pack(call, method, code.value[0], 0, 0, len(payload))
        with write_lock, contextlib.suppress(OSError):  # the client may be gone
            conn.sendall(head + payload)

    def stop(self, grace: float | None = 1.0) -> None:
        """Stop accepting connections and reading calls; calls already read get ``grace`` seconds
        to finish and answer.  Removes the socket file."""
        if self._listener is None:
            return
        self._stopped.set()
        with contextlib.suppress(OSError):
            self._listener.shutdown(socket.SHUT_RDWR)
        self._listener.close()
        self._listener = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        with self._idle:
            self._idle.wait_for(lambda: self._in_flight == 0, timeout=grace)
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the server stops (True) or ``timeout`` passes (False)."""
        return self._stopped.wait(timeout)

    def __enter__(self) -> IpcServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
