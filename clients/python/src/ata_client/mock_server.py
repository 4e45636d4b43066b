"""A deterministic mock policy server in Python (no torch), for tests and demos.

It mirrors the Rust mock (``crates/ata-backend-mock``) bit for bit, so the same episode gives
the same actions through ``ata serve --backend mock`` and through this server:

- actions are a pure function of what the policy receives (:func:`mock_actions`): per-camera
  channel means and three 21-bit slices of a 64-bit hash of the pixels (:func:`hash_bytes`),
  a hash of the instruction, the end-effector position and the gripper sum, cycled over
  ``horizon x dim`` -- so a test can prove exactly which image reached the policy;
- attention is a known pattern (:meth:`MockPolicy.attention_values`): a normalised Gaussian
  blob centred on a configurable patch of each camera's grid (per-head grids are scaled copies
  whose mean is the blob).

Default shape: two 224x224 cameras ``agentview`` (peak at patch (5, 10)) and ``wrist``
(peak (8, 4)) with OpenVLA's 16x16 grid after one BOS token, 7-dim actions, horizon 8,
32 layers, 8 heads.

    python -m ata_client.mock_server --listen 127.0.0.1:0     # prints "listening on 127.0.0.1:PORT"

:class:`MockPolicy` records what it received (``received_predict``, ``received_attention``)
and can fail on demand (:meth:`MockPolicy.fail_next`).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from . import __version__
from .errors import AtaError, InvalidArgumentError, UnimplementedError
from .types import BackendInfo, CallContext, CameraSpec, Observation, TokenLayout

__all__ = [
    "MockCamera",
    "MockConfig",
    "MockPolicy",
    "ReceivedAttention",
    "ReceivedPredict",
    "frame_features",
    "hash_bytes",
    "main",
    "mock_actions",
]

_M64 = (1 << 64) - 1
_K = 0x9E37_79B9_7F4A_7C15


def _step(h: int, w: int) -> int:
    h = ((h ^ w) * _K) & _M64
    return ((h << 29) | (h >> 35)) & _M64


def hash_bytes(data: bytes) -> int:
    """The Rust mock's 64-bit hash: 8 little-endian bytes at a time, multiply-xorshift mixing."""
    h = 0x243F_6A88_85A3_08D3 ^ len(data)
    n8 = len(data) // 8
    for w in np.frombuffer(data, dtype="<u8", count=n8).tolist():
        h = ((h ^ w) * _K) & _M64
        h = ((h << 29) | (h >> 35)) & _M64
    for b in data[n8 * 8 :]:
        h = _step(h, b)
    h ^= h >> 31
    h = (h * 0xBF58_476D_1CE4_E5B9) & _M64
    return h ^ (h >> 29)


def _slice21(h: int, shift: int) -> np.float32:
    return np.float32(((h >> shift) & 0x1F_FFFF) / float(1 << 21))


def frame_features(data: bytes | npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
    """Mean R, G, B in [0, 1] and three 21-bit slices of :func:`hash_bytes` (exact in float32)."""
    raw = data.tobytes() if isinstance(data, np.ndarray) else bytes(data)
    px = np.frombuffer(raw, dtype=np.uint8)
    n_px = len(raw) // 3
    sums = px[: n_px * 3].reshape(-1, 3).sum(axis=0, dtype=np.uint64)
    n = max(n_px, 1) * 255.0
    h = hash_bytes(raw)
    return np.array(
        [
            np.float32(float(sums[0]) / n),
            np.float32(float(sums[1]) / n),
            np.float32(float(sums[2]) / n),
            _slice21(h, 0),
            _slice21(h, 21),
            _slice21(h, 42),
        ],
        dtype=np.float32,
    )


def mock_actions(obs: Observation, horizon: int, dim: int) -> npt.NDArray[np.float32]:
    """The mock policy: ``horizon x dim`` values cycling through the features of every camera (in
    observation order), a hash of the instruction, the end-effector position and the gripper sum."""
    feats: list[np.float32] = []
    for frame in obs.cameras.values():
        feats.extend(frame_features(frame.image))
    ih = hash_bytes(obs.instruction.encode("utf-8"))
    feats.append(_slice21(ih, 0))
    if obs.state.eef is not None:
        feats.extend(np.float32(v) for v in obs.state.eef.position)
    g = np.float32(0.0)
    for v in obs.state.gripper:  # sequential float32 sum, as Rust's iter().sum()
        g = np.float32(g + np.float32(v))
    feats.append(g)
    values = np.array([feats[i % len(feats)] for i in range(horizon * dim)], dtype=np.float32)
    return values.reshape(horizon, dim)


@dataclass(frozen=True)
class MockCamera:
    """One mock camera: input size (0 = any), token grid, where its attention peaks (patch row, col)."""

    name: str
    width: int = 224
    height: int = 224
    grid_rows: int = 16
    grid_cols: int = 16
    peak: tuple[float, float] = (5.0, 10.0)
    sigma: float = 2.0


def _default_cameras() -> tuple[MockCamera, ...]:
    return (MockCamera("agentview", peak=(5.0, 10.0)), MockCamera("wrist", peak=(8.0, 4.0)))


@dataclass(frozen=True)
class MockConfig:
    """The mock model's shape and behaviour (defaults = the Rust mock's)."""

    name: str = "ata-mock-py"
    cameras: tuple[MockCamera, ...] = field(default_factory=_default_cameras)
    action_dim: int = 7
    action_horizon: int = 8
    num_layers: int = 32
    heads: int = 8
    supports_attention: bool = True
    predict_latency_s: float = 0.0
    attention_latency_s: float = 0.0


@dataclass(frozen=True, eq=False)
class ReceivedPredict:
    context: CallContext
    observation: Observation
    actions: npt.NDArray[np.float32]


@dataclass(frozen=True, eq=False)
class ReceivedAttention:
    context: CallContext
    observation: Observation
    layer: int
    cameras: tuple[str, ...]
    per_head: bool


class MockPolicy:
    """The mock policy object (serve it with :class:`ata_client.backend.BackendServer`)."""

    def __init__(self, config: MockConfig | None = None, *, record: bool = True) -> None:
        self.config = config or MockConfig()
        offset = 1
        specs = []
        for c in self.config.cameras:
            specs.append(CameraSpec(c.name, TokenLayout(c.grid_rows, c.grid_cols, offset), c.width, c.height))
            offset += c.grid_rows * c.grid_cols
        self._info = BackendInfo(
            name=self.config.name,
            version=__version__,
            num_layers=self.config.num_layers,
            cameras=tuple(specs),
            action_dim=self.config.action_dim,
            action_horizon=self.config.action_horizon,
            supports_attention=self.config.supports_attention,
            supports_per_head=self.config.supports_attention,
        )
        self.record = record
        self._lock = threading.Lock()
        self.received_predict: list[ReceivedPredict] = []
        self.received_attention: list[ReceivedAttention] = []
        self._failures: dict[str, deque[AtaError]] = {"predict": deque(), "attention": deque(), "info": deque()}
        self.predict_latency_s = self.config.predict_latency_s
        self.attention_latency_s = self.config.attention_latency_s
        self._idle = threading.Condition(self._lock)
        self._in_flight = 0

    # -- control --------------------------------------------------------------------------------

    def fail_next(self, method: str, error: AtaError, times: int = 1) -> None:
        """Make the next ``times`` calls of ``method`` (``predict``, ``attention``, ``info``) raise ``error``."""
        with self._lock:
            self._failures[method].extend([error] * times)

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Wait until no predict/attention call is running (e.g. one its caller gave up on)."""
        with self._idle:
            return self._idle.wait_for(lambda: self._in_flight == 0, timeout)

    def _enter(self) -> None:
        with self._lock:
            self._in_flight += 1

    def _leave(self) -> None:
        with self._idle:
            self._in_flight -= 1
            self._idle.notify_all()

    def clear(self) -> None:
        """Forget what was received."""
        with self._lock:
            self.received_predict.clear()
            self.received_attention.clear()

    def _maybe_fail(self, method: str) -> None:
        with self._lock:
            q = self._failures[method]
            err = q.popleft() if q else None
        if err is not None:
            raise err

    # -- Policy ---------------------------------------------------------------------------------

    def info(self) -> BackendInfo:
        self._maybe_fail("info")
        return self._info

    def _check(self, obs: Observation) -> None:
        for i, (name, frame) in enumerate(obs.cameras.items()):
            spec = self._info.camera(name)
            if spec is None:
                raise InvalidArgumentError(f"observation.cameras[{i}].name: unknown camera {name!r}")
            h, w = frame.image.shape[:2]
            if (spec.width and spec.width != w) or (spec.height and spec.height != h):
                raise InvalidArgumentError(
                    f"observation.cameras[{i}].image: {w}x{h} but the model expects {spec.width}x{spec.height}"
                )

    def predict(self, obs: Observation) -> npt.NDArray[np.float32]:
        self._enter()
        try:
            return self._predict(obs)
        finally:
            self._leave()

    def _predict(self, obs: Observation) -> npt.NDArray[np.float32]:
        self._maybe_fail("predict")
        if self.predict_latency_s > 0:
            time.sleep(self.predict_latency_s)
        self._check(obs)
        actions = mock_actions(obs, self.config.action_horizon, self.config.action_dim)
        if self.record:
            with self._lock:
                self.received_predict.append(ReceivedPredict(obs.context, obs, actions))
        return actions

    def attention_values(self, name: str, heads: int = 1) -> npt.NDArray[np.float32]:
        """``heads x rows x cols``: the normalised blob ``exp(-d^2 / 2 sigma^2) / sum``; head ``h`` of
        ``H`` is scaled by ``1 + 0.1 (h - (H-1)/2)`` so the head mean is the blob."""
        cam = next((c for c in self.config.cameras if c.name == name), None)
        if cam is None:
            raise InvalidArgumentError(f"cameras: unknown camera {name!r}")
        rows, cols = cam.grid_rows, cam.grid_cols
        r, c = np.meshgrid(np.arange(rows, dtype=np.float64), np.arange(cols, dtype=np.float64), indexing="ij")
        two_s2 = 2.0 * max(cam.sigma, 1e-3) ** 2
        blob = np.exp(-((r - cam.peak[0]) ** 2 + (c - cam.peak[1]) ** 2) / two_s2)
        s = max(float(blob.sum()), np.finfo(np.float64).tiny)
        heads = max(int(heads), 1)
        mid = (heads - 1) / 2.0
        scale = 1.0 + 0.1 * (np.arange(heads, dtype=np.float64) - mid)
        return (blob[None] / s * scale[:, None, None]).astype(np.float32)

    def attention(
        self, obs: Observation, layer: int, *, cameras: Sequence[str] = (), per_head: bool = False
    ) -> dict[str, npt.NDArray[np.float32]]:
        self._enter()
        try:
            return self._attention(obs, layer, cameras, per_head)
        finally:
            self._leave()

    def _attention(
        self, obs: Observation, layer: int, cameras: Sequence[str], per_head: bool
    ) -> dict[str, npt.NDArray[np.float32]]:
        self._maybe_fail("attention")
        if self.attention_latency_s > 0:
            time.sleep(self.attention_latency_s)
        if not self.config.supports_attention:
            raise UnimplementedError("attention: the mock was started without attention")
        if layer >= self.config.num_layers:
            raise InvalidArgumentError(f"layer: {layer} out of range: the model has {self.config.num_layers} layers")
        self._check(obs)
        wanted = tuple(cameras) or tuple(obs.cameras)
        heads = self.config.heads if per_head else 1
        out = {name: self.attention_values(name, heads) for name in wanted}
        if self.record:
            with self._lock:
                self.received_attention.append(ReceivedAttention(obs.context, obs, layer, wanted, per_head))
        return out


def main(argv: list[str] | None = None) -> int:
    from .backend import LISTEN_HELP, default_listen

    parser = argparse.ArgumentParser(
        prog="python -m ata_client.mock_server",
        description="Serve the deterministic mock policy as ata.v1.PolicyBackend (mirrors `ata mock-backend`).",
    )
    parser.add_argument(
        "--listen",
        default=default_listen(),
        help=LISTEN_HELP,
    )
    parser.add_argument("--predict-latency-ms", type=float, default=0.0)
    parser.add_argument("--attention-latency-ms", type=float, default=0.0)
    parser.add_argument("--no-attention", action="store_true", help="answer Attention with UNIMPLEMENTED")
    parser.add_argument("--name", default=MockConfig.name)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from .backend import serve

    config = MockConfig(
        name=args.name,
        supports_attention=not args.no_attention,
        predict_latency_s=args.predict_latency_ms / 1000.0,
        attention_latency_s=args.attention_latency_ms / 1000.0,
    )
    serve(MockPolicy(config, record=False), args.listen, serialize=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
