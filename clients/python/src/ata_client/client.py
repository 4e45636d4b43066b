"""Controller client for the ata middleware (``ata.v1.AtaService``): numpy in, numpy out.

    from ata_client import AtaClient, CameraParams, EefPose, RobotState

    with AtaClient("127.0.0.1:50051") as client:
        info = client.describe()                                 # backend cameras, action shape, guidance
        with client.episode(attention_freq=100, layer=20, action_step=50) as ep:
            for t in range(220):
                actions, report = ep.act(
                    images={"agentview": rgb},                   # H x W x 3 uint8
                    instruction="put the bowl on the plate",
                    state=RobotState(eef=EefPose.from_quat_xyzw(pos, quat_xyzw), gripper=qpos),
                    cameras={"agentview": CameraParams.from_mujoco(xpos, xmat, fovy, W, H)},
                )                                                # actions: horizon x dim float32
        print(ep.summary)                                        # EpisodeSummary (EndEpisode)

Variants: :meth:`AtaClient.stream` runs an episode over one bidirectional ``Episode`` stream
(same ``act``/``summary`` API); :meth:`AtaClient.act` without an episode is the stateless mode
(the caller passes the step index, e.g. replicas behind a load balancer).  A controller on the
server's host passes ``"ipc:///path/to.sock"`` (``ata serve --ipc-listen``): the same calls on a
Unix socket without HTTP/2 (:mod:`ata_client.controller_ipc`; no ``Episode`` stream there).

``act`` is written straight to the wire (:mod:`ata_client.wire`: the request encoded as bytes with
one copy of a raw frame, the reply's actions read from its packed floats and the guidance report
decoded on first access); ``docs/python-client.md`` gives its cost next to openpi's transport and
``clients/python/benchmarks/bench_controller.py`` measures it.  :class:`EpisodeStream` is the
cheapest path per step for an episode; ``ata_client.aio.AsyncAtaClient`` is the asyncio client.

Every failed call raises an :class:`~ata_client.errors.AtaError` subclass carrying the gRPC code
and message (``InvalidArgumentError``, ``NotFoundError``, ``UnavailableError``,
``DeadlineExceededError``, ...).  Deadlines: ``timeout`` (seconds) on the client is the default
for every call; each call takes its own ``timeout=`` (``None`` = no deadline).
"""

from __future__ import annotations

import dataclasses
import queue
import threading
from collections.abc import Iterator, Mapping
from types import TracebackType
from typing import Any, Final

import grpc
import numpy.typing as npt

from .controller_ipc import IpcChannel, ipc_target_path
from .errors import (
    AtaError,
    DeadlineExceededError,
    FailedPreconditionError,
    InternalError,
    InvalidArgumentError,
    UnavailableError,
    UnimplementedError,
    error_for_code,
    from_rpc_error,
)
from .images import Encoding
from .proto import ATA_SERVICE, ata_pb2, ata_pb2_grpc
from .types import (
    ActResult,
    CameraParams,
    Description,
    EpisodeSummary,
    GuidanceConfig,
    GuidanceOverrides,
    RobotState,
)
from .wire import Part, act_request_parts, episode_act_bytes, episode_response_act, parse_act_response

__all__ = ["AtaClient", "Episode", "EpisodeStream"]


class _Default:
    def __repr__(self) -> str:
        return "<default>"


#: Marker for "use the client's default timeout".
DEFAULT: Final = _Default()
Timeout = float | None | _Default

_MiB = 1 << 20


def _overrides(overrides: GuidanceOverrides | None, kwargs: Mapping[str, Any]) -> GuidanceOverrides | None:
    if kwargs:
        known = {f.name for f in dataclasses.fields(GuidanceOverrides)}
        unknown = sorted(set(kwargs) - known)
        if unknown:
            raise TypeError(f"unknown guidance override(s) {unknown}; known: {sorted(known)}")
        return dataclasses.replace(overrides or GuidanceOverrides(), **kwargs)
    return overrides


class AtaClient:
    """A connection to an ``ata serve`` middleware.

    ``target`` is ``host:port``.  ``timeout`` (seconds) is the default deadline of each call
    (``None``: none).  ``encoding`` (``"raw"``, ``"jpeg"``, ``"png"``) is how frames travel by
    default, ``jpeg_quality`` the JPEG quality.  ``channel`` supplies a ready ``grpc.Channel``
    (TLS, interceptors, ...) instead of an insecure one to ``target``.  ``wait_for_ready``:
    calls wait for the server to come up (within their deadline) instead of failing fast with
    UNAVAILABLE.
    """

    def __init__(
        self,
        target: str = "127.0.0.1:50051",
        *,
        timeout: float | None = 30.0,
        encoding: Encoding = "raw",
        jpeg_quality: int = 90,
        channel: grpc.Channel | None = None,
        max_message_bytes: int = 64 * _MiB,
        wait_for_ready: bool = False,
        options: list[tuple[str, Any]] | None = None,
    ) -> None:
        self.target = target
        self.timeout = timeout
        self.encoding: Encoding = encoding
        self.jpeg_quality = jpeg_quality
        self.wait_for_ready = wait_for_ready
        self._ipc: IpcChannel | None = None
        ipc_path = ipc_target_path(target) if channel is None else None
        if ipc_path is not None:
            # A controller on the server's host: the same calls over ata's IPC framing.
            self._ipc = IpcChannel(ipc_path)
            self._owns_channel = False
            return
        if channel is None:
            opts: list[tuple[str, Any]] = [
                ("grpc.max_send_message_length", max_message_bytes),
                ("grpc.max_receive_message_length", max_message_bytes),
                ("grpc.keepalive_time_ms", 30_000),
                *(options or []),
            ]
            channel = grpc.insecure_channel(target, options=opts)
            self._owns_channel = True
        else:
            self._owns_channel = False
        self._channel: grpc.Channel = channel
        self.stub = ata_pb2_grpc.AtaServiceStub(channel)
        # The calls take and return bytes: the requests are encoded by ata_client.wire (Act) or
        # protobuf, the replies decoded here (Act's lazily), so interceptors on a supplied
        # channel see bytes too.
        self._unary_calls = {
            name: channel.unary_unary(f"/ata.v1.AtaService/{name}", _registered_method=True)
            for name in ("Describe", "StartEpisode", "Act", "EndEpisode")
        }
        self._episode = channel.stream_stream(
            "/ata.v1.AtaService/Episode", _registered_method=True
        )

    @property
    def channel(self) -> grpc.Channel:
        """The gRPC channel (not for ``ipc://`` targets, which have none)."""
        if self._ipc is not None:
            raise InvalidArgumentError(f"{self.target}: an IPC client has no gRPC channel")
        return self._channel

    # -- plumbing -------------------------------------------------------------------------------

    def _timeout(self, timeout: Timeout) -> float | None:
        return self.timeout if isinstance(timeout, _Default) else timeout

    def _call(self, method: Any, request: Any, timeout: Timeout) -> Any:
        try:
            return method(request, timeout=self._timeout(timeout), wait_for_ready=self.wait_for_ready)
        except grpc.RpcError as e:
            raise from_rpc_error(e) from e

    def _act_parts(
        self,
        images: Mapping[str, npt.ArrayLike],
        instruction: str,
        state: RobotState | None,
        cameras: Mapping[str, CameraParams] | None,
        *,
        episode_id: str,
        step: int | None,
        overrides: GuidanceOverrides | None,
        encoding: Encoding | Mapping[str, Encoding] | None,
    ) -> tuple[list[Any], int]:
        """The encoded ``ActRequest`` as buffers (see :func:`ata_client.wire.act_request_parts`)."""
        return act_request_parts(
            images,
            instruction,
            state,
            cameras,
            episode_id=episode_id,
            step=step,
            overrides=overrides,
            encoding=self.encoding if encoding is None else encoding,
            jpeg_quality=self.jpeg_quality,
        )

    def _unary(self, name: str, parts: list[Part], timeout: Timeout) -> bytes:
        """One unary call with the encoded request ``parts``: its encoded reply."""
        if self._ipc is not None:
            return self._ipc.call(name, parts, self._timeout(timeout))
        request = parts[0] if len(parts) == 1 else b"".join(parts)
        return bytes(self._call(self._unary_calls[name], request, timeout))

    def _act_raw(self, parts: list[Part], timeout: Timeout) -> ActResult:
        return parse_act_response(self._unary("Act", parts, timeout))

    # -- calls ----------------------------------------------------------------------------------

    def describe(self, *, timeout: Timeout = DEFAULT) -> Description:
        """What the backend expects, the default guidance, the server's limits."""
        reply = self._unary("Describe", [b""], timeout)
        return Description.from_proto(ata_pb2.DescribeResponse.FromString(reply))

    def episode(
        self, overrides: GuidanceOverrides | None = None, *, timeout: Timeout = DEFAULT, **override_fields: Any
    ) -> Episode:
        """Start an episode (``StartEpisode``) and return it; use it as a context manager to end it.

        Guidance overrides come as a :class:`GuidanceOverrides` or as its fields
        (``client.episode(attention_freq=3, layer=5, cameras=["agentview"])``).
        """
        ov = _overrides(overrides, override_fields)
        req = ata_pb2.StartEpisodeRequest()
        if ov is not None:
            req.overrides.CopyFrom(ov.to_proto())
        resp = ata_pb2.StartEpisodeResponse.FromString(
            self._unary("StartEpisode", [req.SerializeToString()], timeout)
        )
        return Episode(self, resp.episode_id, GuidanceConfig.from_proto(resp.guidance))

    #: Same as :meth:`episode`.
    start_episode = episode

    def act(
        self,
        images: Mapping[str, npt.ArrayLike],
        instruction: str = "",
        state: RobotState | None = None,
        cameras: Mapping[str, CameraParams] | None = None,
        *,
        step: int,
        overrides: GuidanceOverrides | None = None,
        encoding: Encoding | Mapping[str, Encoding] | None = None,
        timeout: Timeout = DEFAULT,
    ) -> ActResult:
        """Stateless mode: one step with no episode; ``step`` (from 0) drives the guidance schedule,
        which is the server's default plus ``overrides``."""
        parts, _ = self._act_parts(
            images, instruction, state, cameras, episode_id="", step=step, overrides=overrides, encoding=encoding
        )
        return self._act_raw(parts, timeout)

    def act_in(
        self,
        episode_id: str,
        images: Mapping[str, npt.ArrayLike],
        instruction: str = "",
        state: RobotState | None = None,
        cameras: Mapping[str, CameraParams] | None = None,
        *,
        step: int | None = None,
        encoding: Encoding | Mapping[str, Encoding] | None = None,
        timeout: Timeout = DEFAULT,
    ) -> ActResult:
        """One step of the episode ``episode_id`` (see :meth:`Episode.act`)."""
        if not episode_id:
            raise InvalidArgumentError("episode_id: is required (use act(..., step=) for the stateless mode)")
        parts, _ = self._act_parts(
            images, instruction, state, cameras, episode_id=episode_id, step=step, overrides=None, encoding=encoding
        )
        return self._act_raw(parts, timeout)

    def end_episode(self, episode_id: str, *, timeout: Timeout = DEFAULT) -> EpisodeSummary:
        """Close an episode by id and return its summary."""
        request = ata_pb2.EndEpisodeRequest(episode_id=episode_id).SerializeToString()
        resp = ata_pb2.EndEpisodeResponse.FromString(self._unary("EndEpisode", [request], timeout))
        return EpisodeSummary.from_proto(resp.summary)

    def stream(
        self,
        overrides: GuidanceOverrides | None = None,
        *,
        timeout: Timeout = DEFAULT,
        stream_timeout: float | None = None,
        **override_fields: Any,
    ) -> EpisodeStream:
        """An episode over one bidirectional ``Episode`` stream (opened here; a context manager).

        ``timeout`` is the default per-message wait (start, each ``act``, end); when it passes,
        the stream is cancelled (its answers would be out of step) and ``DeadlineExceededError``
        is raised.  ``stream_timeout`` is a gRPC deadline on the whole stream.
        """
        if self._ipc is not None:
            raise UnimplementedError(
                f"{self.target}: the Episode stream is gRPC only; over IPC use episode() (its act is "
                "as cheap per step)"
            )
        ov = _overrides(overrides, override_fields)
        s = EpisodeStream(self, ov, step_timeout=self._timeout(timeout), stream_timeout=stream_timeout)
        s.open()
        return s

    def health(self, service: str = "", *, timeout: Timeout = DEFAULT) -> bool:
        """``grpc.health.v1`` check: True when the server (``service=""``) or ``ata.v1.AtaService``
        reports SERVING (the middleware reports SERVING only while its backend answers ``Info``).
        Over IPC (no health service there): whether ``Describe`` answers."""
        if self._ipc is not None:
            try:
                self.describe(timeout=timeout)
            except (UnavailableError, DeadlineExceededError, FailedPreconditionError):
                return False
            return True
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        stub = health_pb2_grpc.HealthStub(self.channel)
        try:
            resp = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=self._timeout(timeout))
        except grpc.RpcError as e:
            if e.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED):
                return False
            raise from_rpc_error(e) from e
        return bool(resp.status == health_pb2.HealthCheckResponse.SERVING)

    def wait_until_ready(self, timeout: float = 10.0, *, service: str = ATA_SERVICE) -> None:
        """Block until :meth:`health` is SERVING, or raise ``UnavailableError`` after ``timeout`` seconds."""
        import time

        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise UnavailableError(f"{self.target}: not SERVING after {timeout:.1f} s")
            if self.health(service, timeout=min(left, 1.0)):
                return
            time.sleep(min(0.05, max(left, 0.0)))

    def close(self) -> None:
        if self._ipc is not None:
            self._ipc.close()
        elif self._owns_channel:
            self._channel.close()

    def __enter__(self) -> AtaClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Episode:
    """An episode opened with ``StartEpisode``; :meth:`end` (or leaving the ``with`` block) closes it.

    The server counts steps from 0 (a failed call does not consume a step); pass ``step=`` to
    :meth:`act` to set the index explicitly (the server continues counting from it).
    """

    def __init__(self, client: AtaClient, episode_id: str, guidance: GuidanceConfig) -> None:
        self.client = client
        self.id = episode_id
        #: The resolved guidance for this episode.
        self.guidance = guidance
        #: The summary, once ended.
        self.summary: EpisodeSummary | None = None

    @property
    def closed(self) -> bool:
        return self.summary is not None

    def act(
        self,
        images: Mapping[str, npt.ArrayLike],
        instruction: str = "",
        state: RobotState | None = None,
        cameras: Mapping[str, CameraParams] | None = None,
        *,
        step: int | None = None,
        encoding: Encoding | Mapping[str, Encoding] | None = None,
        timeout: Timeout = DEFAULT,
    ) -> ActResult:
        """One control step: frames ``{camera: H x W x 3 uint8}``, the instruction, the robot state and
        the cameras' :class:`CameraParams` in; the backend's action chunk (``horizon x dim``) and the
        :class:`GuidanceReport` out."""
        if self.summary is not None:
            raise InvalidArgumentError(f"episode {self.id}: already ended")
        return self.client.act_in(
            self.id, images, instruction, state, cameras, step=step, encoding=encoding, timeout=timeout
        )

    def end(self, *, timeout: Timeout = DEFAULT) -> EpisodeSummary:
        """``EndEpisode``; returns (and keeps in :attr:`summary`) the episode's totals. Idempotent."""
        if self.summary is None:
            self.summary = self.client.end_episode(self.id, timeout=timeout)
        return self.summary

    def __enter__(self) -> Episode:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self.summary is not None:
            return
        if exc_type is None:
            self.end()
            return
        try:  # don't hide the error that is propagating
            self.end()
        except AtaError:
            pass

    def __repr__(self) -> str:
        return f"Episode(id={self.id!r}, closed={self.closed})"


_EOF: Final = object()


class EpisodeStream:
    """An episode over one ``Episode`` bidirectional stream (see ``EpisodeRequest`` in ata.proto).

    ``act`` sends one observation and waits for its answer (answers come in order, one per
    observation); a step that fails raises the same :class:`AtaError` the unary ``Act`` would
    have and the stream stays open.  :meth:`end` (or leaving the ``with`` block) sends ``end``,
    reads ``ended`` and half-closes.  Not thread-safe: one step at a time.
    """

    def __init__(
        self,
        client: AtaClient,
        overrides: GuidanceOverrides | None,
        *,
        step_timeout: float | None,
        stream_timeout: float | None,
    ) -> None:
        self.client = client
        self.overrides = overrides
        self.step_timeout = step_timeout
        self.stream_timeout = stream_timeout
        self.id: str = ""
        self.guidance: GuidanceConfig | None = None
        self.summary: EpisodeSummary | None = None
        self._requests: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._responses: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._call: Any = None
        self._reader: threading.Thread | None = None
        self._done = False  # the server's side is over (ended, error, or cancelled)
        self._failure: AtaError | None = None
        self._pending = 0  # observations sent and not answered yet (after an interrupted act)

    # -- plumbing -------------------------------------------------------------------------------

    def _request_iter(self) -> Iterator[bytes]:
        while True:
            item = self._requests.get()
            if item is None:
                return
            yield item

    def _read(self) -> None:
        try:
            for resp in self._call:
                self._responses.put(resp)
        except grpc.RpcError as e:
            self._responses.put(e)
        except Exception as e:  # pragma: no cover - defensive
            self._responses.put(InternalError(f"episode stream reader: {e!r}"))
        finally:
            self._responses.put(_EOF)

    def _next(self, timeout: Timeout, what: str) -> bytes:
        """The next encoded ``EpisodeResponse``."""
        if self._failure is not None:
            raise self._failure
        wait = self.step_timeout if isinstance(timeout, _Default) else timeout
        try:
            item = self._responses.get(timeout=wait)
        except queue.Empty:
            self.cancel()
            self._failure = DeadlineExceededError(
                f"episode stream {self.id or '(opening)'}: no answer to {what} within {wait} s; "
                "the stream was cancelled"
            )
            raise self._failure from None
        if isinstance(item, bytes):
            return item
        self._done = True
        self._requests.put(None)
        if isinstance(item, grpc.RpcError):
            self._failure = from_rpc_error(item)
        elif isinstance(item, AtaError):
            self._failure = item
        else:
            self._failure = InternalError(
                f"episode stream {self.id}: the server closed the stream while waiting for {what}"
            )
        raise self._failure

    # -- API ------------------------------------------------------------------------------------

    def open(self) -> None:
        """Open the stream, send ``start`` and wait for ``started``."""
        if self._call is not None:
            return
        start = ata_pb2.StartEpisodeRequest()
        if self.overrides is not None:
            start.overrides.CopyFrom(self.overrides.to_proto())
        self._requests.put(ata_pb2.EpisodeRequest(start=start).SerializeToString())
        self._call = self.client._episode(
            self._request_iter(), timeout=self.stream_timeout, wait_for_ready=self.client.wait_for_ready
        )
        self._reader = threading.Thread(target=self._read, name="ata-episode-stream", daemon=True)
        self._reader.start()
        resp = ata_pb2.EpisodeResponse.FromString(self._next(DEFAULT, "start"))
        if resp.WhichOneof("kind") != "started":
            self.cancel()
            raise InternalError(f"episode stream: expected `started` first, got `{resp.WhichOneof('kind')}`")
        self.id = resp.started.episode_id
        self.guidance = GuidanceConfig.from_proto(resp.started.guidance)

    def act(
        self,
        images: Mapping[str, npt.ArrayLike],
        instruction: str = "",
        state: RobotState | None = None,
        cameras: Mapping[str, CameraParams] | None = None,
        *,
        step: int | None = None,
        encoding: Encoding | Mapping[str, Encoding] | None = None,
        timeout: Timeout = DEFAULT,
    ) -> ActResult:
        """One control step on the stream (same arguments and result as :meth:`Episode.act`)."""
        if self.summary is not None or self._done:
            raise self._failure or InvalidArgumentError(f"episode stream {self.id}: already ended")
        parts, n = self.client._act_parts(
            images, instruction, state, cameras, episode_id="", step=step, overrides=None, encoding=encoding
        )
        self._requests.put(episode_act_bytes(parts, n))
        self._pending += 1
        raw = self._next(timeout, "act")
        self._pending -= 1
        act = episode_response_act(raw)
        if act is not None:
            return act
        resp = ata_pb2.EpisodeResponse.FromString(raw)
        kind = resp.WhichOneof("kind")
        if kind == "error":
            raise error_for_code(resp.error.code, resp.error.message)
        self.cancel()
        self._failure = InternalError(f"episode stream {self.id}: expected `act` or `error`, got `{kind}`")
        raise self._failure

    def end(self, *, timeout: Timeout = DEFAULT) -> EpisodeSummary:
        """Send ``end``, read ``ended``, half-close; returns (and keeps) the summary.  Idempotent."""
        if self.summary is not None:
            return self.summary
        if self._done:
            raise self._failure or InvalidArgumentError(f"episode stream {self.id}: already closed")
        self._requests.put(
            ata_pb2.EpisodeRequest(end=ata_pb2.EndEpisodeRequest(episode_id=self.id)).SerializeToString()
        )
        while self._pending > 0:  # answers to acts whose wait was interrupted come first
            self._next(timeout, "an earlier act")
            self._pending -= 1
        resp = ata_pb2.EpisodeResponse.FromString(self._next(timeout, "end"))
        self._requests.put(None)  # half-close
        kind = resp.WhichOneof("kind")
        if kind != "ended":
            self.cancel()
            raise InternalError(f"episode stream {self.id}: expected `ended`, got `{kind}`")
        self.summary = EpisodeSummary.from_proto(resp.ended.summary)
        self._done = True
        self._join()
        return self.summary

    def cancel(self) -> None:
        """Abort the stream (the server ends the episode)."""
        self._done = True
        self._requests.put(None)
        if self._call is not None:
            self._call.cancel()
        self._join()

    def _join(self) -> None:
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=5.0)

    def __enter__(self) -> EpisodeStream:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self.summary is not None:
            return
        if self._done:
            self.cancel()
            return
        if exc_type is None:
            self.end()
            return
        try:
            self.end()
        except AtaError:
            self.cancel()

    def __repr__(self) -> str:
        return f"EpisodeStream(id={self.id!r}, closed={self.summary is not None or self._done})"
