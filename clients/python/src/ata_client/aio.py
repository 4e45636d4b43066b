"""Controller client on ``grpc.aio``, for controllers that run an asyncio loop.

    from ata_client.aio import AsyncAtaClient

    async with AsyncAtaClient("127.0.0.1:50051") as client:
        result = await client.act({"agentview": rgb}, "pick up the cube", state, step=0)
        eid = await client.start_episode(attention_freq=3)
        result = await client.act_in(eid, {"agentview": rgb}, "pick up the cube", state)
        summary = await client.end_episode(eid)

Same requests, replies (:class:`~ata_client.types.ActResult`) and errors
(:class:`~ata_client.errors.AtaError`) as :class:`ata_client.client.AtaClient`, with the same
encoder (:mod:`ata_client.wire`).  On a loaded host the blocking client is the faster one per
call (``clients/python/benchmarks/bench_controller.py`` measures both).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import grpc
import grpc.aio
import numpy.typing as npt

from .client import DEFAULT, Timeout, _Default, _overrides
from .errors import InvalidArgumentError, from_rpc_error
from .images import Encoding
from .proto import ata_pb2
from .types import (
    ActResult,
    CameraParams,
    Description,
    EpisodeSummary,
    GuidanceOverrides,
    RobotState,
)
from .wire import act_request_parts, parse_act_response

__all__ = ["AsyncAtaClient"]

_MiB = 1 << 20


class AsyncAtaClient:
    """An asyncio connection to an ``ata serve`` middleware (arguments as :class:`AtaClient`'s)."""

    def __init__(
        self,
        target: str = "127.0.0.1:50051",
        *,
        timeout: float | None = 30.0,
        encoding: Encoding = "raw",
        jpeg_quality: int = 90,
        channel: grpc.aio.Channel | None = None,
        max_message_bytes: int = 64 * _MiB,
        wait_for_ready: bool = False,
        options: list[tuple[str, Any]] | None = None,
    ) -> None:
        self.target = target
        self.timeout = timeout
        self.encoding: Encoding = encoding
        self.jpeg_quality = jpeg_quality
        self.wait_for_ready = wait_for_ready
        self._owns_channel = channel is None
        if channel is None:
            opts: list[tuple[str, Any]] = [
                ("grpc.max_send_message_length", max_message_bytes),
                ("grpc.max_receive_message_length", max_message_bytes),
                ("grpc.keepalive_time_ms", 30_000),
                *(options or []),
            ]
            channel = grpc.aio.insecure_channel(target, options=opts)
        self.channel: grpc.aio.Channel = channel
        self._act = channel.unary_unary("/ata.v1.AtaService/Act")
        self._describe = channel.unary_unary(
            "/ata.v1.AtaService/Describe",
            request_serializer=ata_pb2.DescribeRequest.SerializeToString,
            response_deserializer=ata_pb2.DescribeResponse.FromString,
        )
        self._start = channel.unary_unary(
            "/ata.v1.AtaService/StartEpisode",
            request_serializer=ata_pb2.StartEpisodeRequest.SerializeToString,
            response_deserializer=ata_pb2.StartEpisodeResponse.FromString,
        )
        self._end = channel.unary_unary(
            "/ata.v1.AtaService/EndEpisode",
            request_serializer=ata_pb2.EndEpisodeRequest.SerializeToString,
            response_deserializer=ata_pb2.EndEpisodeResponse.FromString,
        )

    def _timeout(self, timeout: Timeout) -> float | None:
        return self.timeout if isinstance(timeout, _Default) else timeout

    async def _call(self, method: Any, request: Any, timeout: Timeout) -> Any:
        try:
            return await method(request, timeout=self._timeout(timeout), wait_for_ready=self.wait_for_ready)
        except grpc.RpcError as e:
            raise from_rpc_error(e) from e

    async def describe(self, *, timeout: Timeout = DEFAULT) -> Description:
        """What the backend expects, the default guidance, the server's limits."""
        return Description.from_proto(await self._call(self._describe, ata_pb2.DescribeRequest(), timeout))

    async def start_episode(
        self, overrides: GuidanceOverrides | None = None, *, timeout: Timeout = DEFAULT, **override_fields: Any
    ) -> str:
        """``StartEpisode``; returns the episode id (pass it to :meth:`act_in` and :meth:`end_episode`)."""
        ov = _overrides(overrides, override_fields)
        req = ata_pb2.StartEpisodeRequest()
        if ov is not None:
            req.overrides.CopyFrom(ov.to_proto())
        return str((await self._call(self._start, req, timeout)).episode_id)

    async def end_episode(self, episode_id: str, *, timeout: Timeout = DEFAULT) -> EpisodeSummary:
        """Close an episode by id and return its summary."""
        resp = await self._call(self._end, ata_pb2.EndEpisodeRequest(episode_id=episode_id), timeout)
        return EpisodeSummary.from_proto(resp.summary)

    async def act(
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
        """Stateless mode (see :meth:`AtaClient.act`)."""
        parts, _ = act_request_parts(
            images,
            instruction,
            state,
            cameras,
            step=step,
            overrides=overrides,
            encoding=self.encoding if encoding is None else encoding,
            jpeg_quality=self.jpeg_quality,
        )
        return parse_act_response(await self._call(self._act, b"".join(parts), timeout))

    async def act_in(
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
        """One step of the episode ``episode_id`` (see :meth:`AtaClient.act_in`)."""
        if not episode_id:
            raise InvalidArgumentError("episode_id: is required (use act(..., step=) for the stateless mode)")
        parts, _ = act_request_parts(
            images,
            instruction,
            state,
            cameras,
            episode_id=episode_id,
            step=step,
            encoding=self.encoding if encoding is None else encoding,
            jpeg_quality=self.jpeg_quality,
        )
        return parse_act_response(await self._call(self._act, b"".join(parts), timeout))

    async def close(self) -> None:
        if self._owns_channel:
            await self.channel.close()

    async def __aenter__(self) -> AsyncAtaClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
