"""The ``ata.v1.PolicyBackend`` servicer around a policy object: decodes the observations, checks
the answers against ``info()`` and maps errors to status codes (see :mod:`ata_client.backend`).

:class:`PolicyServicer` answers both transports: gRPC (:class:`ata_client.backend.BackendServer`)
and ata's IPC protocol (:class:`ata_client.ipc.IpcServer`); it lives here, apart from both, so
that neither imports the other to reach it.  :mod:`ata_client.backend` re-exports it.
"""

from __future__ import annotations

import inspect
import logging
import threading
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager, nullcontext
from typing import Any, TypeVar

import grpc
import numpy as np
import numpy.typing as npt

from .errors import AtaError, InternalError, InvalidArgumentError, UnimplementedError
from .proto import backend_pb2, backend_pb2_grpc
from .types import BackendInfo, CallContext, Observation, actions_to_proto, observation_from_proto

__all__ = ["PolicyServicer"]

# the SDK's logger (as before the servicer left ata_client.backend)
log = logging.getLogger("ata_client.backend")

T = TypeVar("T")


def _accepts(fn: Callable[..., Any], name: str) -> bool:
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


class PolicyServicer(backend_pb2_grpc.PolicyBackendServicer):
    """The gRPC servicer around a policy object (use :class:`BackendServer` to run it)."""

    def __init__(self, policy: Any, *, serialize: bool = True, max_pixels: int | None = None) -> None:
        for method in ("info", "predict"):
            if not callable(getattr(policy, method, None)):
                raise TypeError(f"{type(policy).__name__} has no {method}() method")
        self.policy = policy
        self.max_pixels = max_pixels
        self._lock: AbstractContextManager[Any] = threading.Lock() if serialize else nullcontext()
        attn = getattr(policy, "attention", None)
        self._attention: Callable[..., Any] | None = attn if callable(attn) else None
        self._attn_cameras = self._attention is not None and _accepts(self._attention, "cameras")
        self._attn_per_head = self._attention is not None and _accepts(self._attention, "per_head")
        self._info: BackendInfo | None = None
        self._info_lock = threading.Lock()

    # -- helpers --------------------------------------------------------------------------------

    def info(self) -> BackendInfo:
        """The policy's (cached) description; refreshed by every ``Info`` call."""
        with self._info_lock:
            if self._info is None:
                self._info = self._fetch_info()
            return self._info

    def _fetch_info(self) -> BackendInfo:
        info = self.policy.info()
        if not isinstance(info, BackendInfo):
            raise InternalError(f"info() returned {type(info).__name__}, expected ata_client.types.BackendInfo")
        return info

    def _guard(self, context: grpc.ServicerContext, what: str, fn: Callable[[], T]) -> T:
        try:
            return fn()
        except AtaError as e:
            context.abort(e.code, e.message)
        except NotImplementedError as e:
            context.abort(grpc.StatusCode.UNIMPLEMENTED, f"{what}: {e}" if str(e) else f"{what}: not implemented")
        except grpc.RpcError:
            raise
        except Exception as e:
            log.exception("%s failed", what)
            context.abort(grpc.StatusCode.INTERNAL, f"{what}: {type(e).__name__}: {e}")
        raise AssertionError("unreachable")  # context.abort raises

    def _observation(self, request: Any, ctx: CallContext) -> Observation:
        if not request.HasField("observation"):
            raise InvalidArgumentError("observation: is required")
        return observation_from_proto(request.observation, ctx, max_pixels=self.max_pixels)

    # -- rpcs -----------------------------------------------------------------------------------

    def Info(self, request: backend_pb2.InfoRequest, context: grpc.ServicerContext) -> backend_pb2.BackendInfo:
        def run() -> backend_pb2.BackendInfo:
            info = self._fetch_info()
            with self._info_lock:
                self._info = info
            msg = info.to_proto()
            if self._attention is None:
                msg.supports_attention = False
                msg.supports_per_head = False
            return msg

        return self._guard(context, "info", run)

    def Predict(
        self, request: backend_pb2.PredictRequest, context: grpc.ServicerContext
    ) -> backend_pb2.PredictResponse:
        def run() -> backend_pb2.PredictResponse:
            info = self.info()
            obs = self._observation(request, CallContext.from_proto(request.context))
            with self._lock:
                actions = self.policy.predict(obs)
            chunk = actions_to_proto(actions, info.action_horizon, info.action_dim)
            return backend_pb2.PredictResponse(actions=chunk)

        return self._guard(context, "predict", run)

    def Attention(
        self, request: backend_pb2.AttentionRequest, context: grpc.ServicerContext
    ) -> backend_pb2.AttentionResponse:
        def run() -> backend_pb2.AttentionResponse:
            info = self.info()
            if self._attention is None or not info.supports_attention:
                raise UnimplementedError(f"attention: {info.name} does not support the attention probe")
            if request.layer >= info.num_layers:
                raise InvalidArgumentError(
                    f"layer: {request.layer} out of range: the model has {info.num_layers} layers"
                )
            cameras = list(request.cameras)
            for i, name in enumerate(cameras):
                if info.camera(name) is None:
                    raise InvalidArgumentError(
                        f"cameras[{i}]: unknown camera {name!r} (model cameras: {info.camera_names})"
                    )
            obs = self._observation(request, CallContext.from_proto(request.context))
            kwargs: dict[str, Any] = {}
            if self._attn_cameras:
                kwargs["cameras"] = cameras
            if self._attn_per_head:
                kwargs["per_head"] = bool(request.per_head)
            with self._lock:
                grids = self._attention(obs, int(request.layer), **kwargs)
            if not isinstance(grids, Mapping):
                raise InternalError(
                    f"attention() returned {type(grids).__name__}, expected a {{camera: array}} mapping"
                )
            out = backend_pb2.AttentionResponse()
            for name in cameras:
                if name not in grids:
                    raise InternalError(f"attention() returned no grid for camera {name!r} (got {sorted(grids)})")
                out.cameras.append(_camera_attention(info, name, grids[name], per_head=bool(request.per_head)))
            return out

        return self._guard(context, "attention", run)


def _camera_attention(
    info: BackendInfo, name: str, grid: npt.ArrayLike, *, per_head: bool
) -> backend_pb2.CameraAttention:
    spec = info.camera(name)
    assert spec is not None
    rows, cols = spec.tokens.grid_rows, spec.tokens.grid_cols
    arr = np.asarray(_to_numpy(grid), dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    elif arr.ndim == 1 and arr.size == rows * cols:
        arr = arr.reshape(1, rows, cols)
    if arr.ndim != 3 or arr.shape[1:] != (rows, cols):
        raise InternalError(
            f"attention[{name!r}]: expected shape ({rows}, {cols}) or (heads, {rows}, {cols}), got {np.shape(grid)}"
        )
    if not np.all(np.isfinite(arr)):
        raise InternalError(f"attention[{name!r}]: values must be finite")
    if not per_head and arr.shape[0] > 1:
        arr = arr.mean(axis=0, keepdims=True)
    heads = int(arr.shape[0])
    return backend_pb2.CameraAttention(
        camera=name,
        heads=heads,
        grid_rows=rows,
        grid_cols=cols,
        values=arr.astype(np.float32).reshape(-1).tolist(),
    )


def _to_numpy(x: Any) -> Any:
    # torch tensors without importing torch
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        return x.detach().float().cpu().numpy()
    return x
