"""Policy-backend SDK: serve a Python policy as the ``ata.v1.PolicyBackend`` gRPC service.

    from ata_client.backend import BackendServer, serve
    from ata_client.types import BackendInfo, CameraSpec, TokenLayout, Observation

    class MyPolicy:
        def info(self) -> BackendInfo:
            return BackendInfo(name="my-vla", num_layers=32, action_dim=7, action_horizon=1,
                               cameras=(CameraSpec("agentview", TokenLayout(16, 16, 1), 224, 224),))
        def predict(self, obs: Observation) -> np.ndarray:           # horizon x dim
            return run_my_model(obs.image("agentview"), obs.instruction)
        def attention(self, obs: Observation, layer: int) -> dict[str, np.ndarray]:
            return {"agentview": attention_grid}                      # (rows, cols) or (heads, rows, cols)

    serve(MyPolicy(), "127.0.0.1:50052")        # blocks; or: with BackendServer(MyPolicy()) as s: s.port

The SDK decodes every frame (raw RGB8, JPEG, PNG) to ``H x W x 3`` uint8 numpy, checks the
answers against ``info()`` (action shape, finite values, attention grid sizes) and maps errors
to status codes as ``backend.proto`` asks:

- an :class:`~ata_client.errors.AtaError` subclass raised by the policy answers with its code
  (``InvalidArgumentError`` -> INVALID_ARGUMENT, ``UnavailableError`` -> UNAVAILABLE, ...);
- ``NotImplementedError`` (or no ``attention`` method, or ``supports_attention=False``) from
  ``attention`` -> UNIMPLEMENTED ("attention not supported");
- anything else -> INTERNAL with the exception's type and message.

``attention`` may also take keyword arguments ``cameras`` (the cameras wanted) and
``per_head`` (whether per-head grids are wanted); they are passed when the method declares
them.  ``Observation.context`` carries the middleware's episode id and step.

Calls run one at a time by default (``serialize=True``: most models are not thread-safe);
``grpc.health.v1`` reports SERVING for ``""`` and ``ata.v1.PolicyBackend`` while the server runs.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from concurrent import futures
from typing import Any, Protocol, runtime_checkable

import grpc
import numpy.typing as npt

from .proto import POLICY_BACKEND_SERVICE, backend_pb2_grpc
from .servicer import PolicyServicer
from .types import BackendInfo, Observation

__all__ = ["LISTEN_HELP", "BackendServer", "Policy", "PolicyServicer", "default_listen", "serve"]

log = logging.getLogger("ata_client.backend")

_MiB = 1 << 20

#: ``--listen`` help of the policy servers' command lines.
LISTEN_HELP = (
    "host:port (0: a free port), unix:///path (gRPC on a Unix socket) or ipc:///path (ata IPC); "
    "default: $ATA_POLICY_LISTEN, else 127.0.0.1:50052"
)


def default_listen() -> str:
    """The policy servers' default ``--listen``: ``$ATA_POLICY_LISTEN``, else ``127.0.0.1:50052``."""
    return os.environ.get("ATA_POLICY_LISTEN") or "127.0.0.1:50052"


@runtime_checkable
class Policy(Protocol):
    """What :class:`BackendServer` serves.  ``attention`` is optional (see the module doc)."""

    def info(self) -> BackendInfo: ...

    def predict(self, obs: Observation) -> npt.ArrayLike: ...


class BackendServer:
    """A gRPC server that serves ``policy`` as ``ata.v1.PolicyBackend`` (plus ``grpc.health.v1``).

    ``address`` ``host:port`` (port 0 picks a free one; see :attr:`port` after :meth:`start`).
    ``max_workers`` threads take calls; with ``serialize=True`` the policy sees one call at a
    time.  ``max_pixels`` bounds decoded frames.  Use as a context manager, or ``start()`` /
    ``stop()``.
    """

    def __init__(
        self,
        policy: Any,
        address: str = "127.0.0.1:0",
        *,
        max_workers: int = 4,
        serialize: bool = True,
        max_message_bytes: int = 64 * _MiB,
        max_pixels: int | None = 4096 * 4096,
        health: bool = True,
    ) -> None:
        self.policy = policy
        self.address = address
        self.servicer = PolicyServicer(policy, serialize=serialize, max_pixels=max_pixels)
        self._server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="ata-backend"),
            options=[
                ("grpc.max_send_message_length", max_message_bytes),
                ("grpc.max_receive_message_length", max_message_bytes),
                ("grpc.so_reuseport", 0),
            ],
        )
        backend_pb2_grpc.add_PolicyBackendServicer_to_server(self.servicer, self._server)
        self._health: Any = None
        if health:
            from grpc_health.v1 import health as grpc_health
            from grpc_health.v1 import health_pb2, health_pb2_grpc

            self._health = grpc_health.HealthServicer()
            self._health_pb2 = health_pb2
            health_pb2_grpc.add_HealthServicer_to_server(self._health, self._server)
        self.port: int = 0
        self._started = False

    @property
    def target(self) -> str:
        """``host:port`` to pass to ``ata serve --backend grpc://...``, or the ``unix:`` address
        itself (``ata serve --backend unix:///path/to.sock``) when serving on a Unix socket."""
        if self.address.startswith("unix:"):
            return self.address
        host = self.address.rsplit(":", 1)[0]
        return f"{host}:{self.port}"

    def start(self) -> BackendServer:
        if self._started:
            return self
        self.port = self._server.add_insecure_port(self.address)
        if self.port == 0:
            raise OSError(f"cannot bind {self.address}")
        self._server.start()
        self._started = True
        self._set_health(True)
        return self

    def _set_health(self, serving: bool) -> None:
        if self._health is None:
            return
        status = (
            self._health_pb2.HealthCheckResponse.SERVING
            if serving
            else self._health_pb2.HealthCheckResponse.NOT_SERVING
        )
        for name in ("", POLICY_BACKEND_SERVICE):
            self._health.set(name, status)

    def stop(self, grace: float | None = 1.0) -> None:
        """Stop accepting calls; calls in flight get ``grace`` seconds to finish."""
        if not self._started:
            return
        self._set_health(False)
        self._server.stop(grace).wait()
        self._started = False

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the server stops (True) or ``timeout`` passes (False)."""
        return bool(self._server.wait_for_termination(timeout))

    def __enter__(self) -> BackendServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve(
    policy: Any,
    address: str = "127.0.0.1:50052",
    *,
    ready_message: bool = True,
    grace: float = 5.0,
    **server_kwargs: Any,
) -> None:
    """Serve ``policy`` until SIGINT/SIGTERM.  Prints ``listening on HOST:PORT`` once bound
    (the actual port when ``address`` ends in ``:0``), like ``ata mock-backend``.  An
    ``ipc:///path`` address serves ata's IPC protocol there instead of gRPC
    (:class:`ata_client.ipc.IpcServer`; no ``health`` service)."""
    from .ipc import IpcServer, ipc_path

    server: BackendServer | IpcServer
    path = ipc_path(address)
    if path is not None:
        server_kwargs.pop("health", None)
        server = IpcServer(policy, path, **server_kwargs).start()
    else:
        server = BackendServer(policy, address, **server_kwargs).start()
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        if ready_message:
            print(f"listening on {server.target}", flush=True)
        while not stop.is_set():
            stop.wait(0.5)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        t0 = time.monotonic()
        server.stop(grace)
        log.info("backend stopped in %.2f s", time.monotonic() - t0)
