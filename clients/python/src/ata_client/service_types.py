"""Typed Python views of the ``ata.v1`` service messages: action chunks, what a backend and the
middleware describe (:class:`BackendInfo`, :class:`Description`), the guidance settings
(:class:`GuidanceOverrides`, :class:`GuidanceConfig`) and what each call reports
(:class:`ActResult`, :class:`GuidanceReport`, :class:`EpisodeSummary`). Re-exported by
:mod:`ata_client.types`, which holds the observation side.
"""

from __future__ import annotations

import enum
import operator
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from .errors import InternalError, InvalidArgumentError
from .proto import ata_pb2, backend_pb2, types_pb2

__all__ = [
    "ActResult",
    "BackendInfo",
    "CameraSpec",
    "Description",
    "EpisodeSummary",
    "FailMode",
    "GuidanceConfig",
    "GuidanceOverrides",
    "GuidanceReport",
    "Limits",
    "Outcome",
    "StageTimings",
    "Strategy",
    "StrategyReport",
    "TokenLayout",
    "actions_from_proto",
    "actions_to_proto",
]


# ---------------------------------------------------------------------------------------------
# Actions


def actions_from_proto(chunk: types_pb2.ActionChunk) -> npt.NDArray[np.float32]:
    """An ``ata.v1.ActionChunk`` as a ``horizon x dim`` float32 array."""
    horizon, dim = int(chunk.horizon), int(chunk.dim)
    values = np.asarray(chunk.values, dtype=np.float32)
    if values.size != horizon * dim:
        raise InternalError(f"actions: {values.size} values for horizon {horizon} x dim {dim}")
    return values.reshape(horizon, dim)


def actions_to_proto(
    actions: npt.ArrayLike, horizon: int | None = None, dim: int | None = None
) -> types_pb2.ActionChunk:
    """A ``horizon x dim`` array (or a flat one with ``horizon``/``dim`` given) as an ``ata.v1.ActionChunk``."""
    arr = np.asarray(actions, dtype=np.float32)
    if horizon is not None and dim is not None and arr.size == horizon * dim:
        arr = arr.reshape(int(horizon), int(dim))
    elif arr.ndim == 1:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2:
        raise InternalError(f"actions: expected a horizon x dim array, got shape {arr.shape}")
    if (horizon is not None and arr.shape[0] != horizon) or (dim is not None and arr.shape[1] != dim):
        raise InternalError(f"actions: expected shape ({horizon}, {dim}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise InternalError(f"actions[{bad[0]}][{bad[1]}]: must be finite, got {arr[tuple(bad)]}")
    return types_pb2.ActionChunk(horizon=arr.shape[0], dim=arr.shape[1], values=arr.reshape(-1).tolist())


# ---------------------------------------------------------------------------------------------
# Backend description


@dataclass(frozen=True)
class TokenLayout:
    """Where a camera's image tokens sit: ``grid_rows x grid_cols`` tokens from ``token_offset``, row-major."""

    grid_rows: int
    grid_cols: int
    token_offset: int = 0

    @property
    def count(self) -> int:
        return self.grid_rows * self.grid_cols


@dataclass(frozen=True)
class CameraSpec:
    """One camera the model consumes.  ``width``/``height`` 0 = any size."""

    name: str
    tokens: TokenLayout
    width: int = 0
    height: int = 0
    required: bool = False

    def to_proto(self) -> backend_pb2.CameraSpec:
        return backend_pb2.CameraSpec(
            name=self.name,
            width=self.width,
            height=self.height,
            tokens=backend_pb2.TokenLayout(
                grid_rows=self.tokens.grid_rows, grid_cols=self.tokens.grid_cols, token_offset=self.tokens.token_offset
            ),
            required=self.required,
        )

    @classmethod
    def from_proto(cls, m: backend_pb2.CameraSpec) -> CameraSpec:
        return cls(
            name=m.name,
            tokens=TokenLayout(m.tokens.grid_rows, m.tokens.grid_cols, m.tokens.token_offset),
            width=m.width,
            height=m.height,
            required=m.required,
        )


@dataclass(frozen=True)
class BackendInfo:
    """A description of the model behind a policy backend (``ata.v1.BackendInfo``)."""

    name: str
    num_layers: int
    cameras: tuple[CameraSpec, ...]
    action_dim: int
    action_horizon: int
    supports_attention: bool = True
    supports_per_head: bool = False
    version: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))

    def camera(self, name: str) -> CameraSpec | None:
        return next((c for c in self.cameras if c.name == name), None)

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def to_proto(self) -> backend_pb2.BackendInfo:
        return backend_pb2.BackendInfo(
            name=self.name,
            version=self.version,
            num_layers=self.num_layers,
            cameras=[c.to_proto() for c in self.cameras],
            action_dim=self.action_dim,
            action_horizon=self.action_horizon,
            supports_attention=self.supports_attention,
            supports_per_head=self.supports_per_head,
        )

    @classmethod
    def from_proto(cls, m: backend_pb2.BackendInfo) -> BackendInfo:
        return cls(
            name=m.name,
            version=m.version,
            num_layers=m.num_layers,
            cameras=tuple(CameraSpec.from_proto(c) for c in m.cameras),
            action_dim=m.action_dim,
            action_horizon=m.action_horizon,
            supports_attention=m.supports_attention,
            supports_per_head=m.supports_per_head,
        )


# ---------------------------------------------------------------------------------------------
# Guidance


class FailMode(enum.IntEnum):
    """What to do when the attention probe fails or runs past its budget."""

    UNSPECIFIED = ata_pb2.FAIL_MODE_UNSPECIFIED
    #: Forward the unguided frame and report FAILED_OPEN.
    OPEN = ata_pb2.FAIL_MODE_OPEN
    #: Fail the call.
    CLOSED = ata_pb2.FAIL_MODE_CLOSED


class Strategy(enum.IntEnum):
    """The ``ata.v1.Strategy`` values, typed.  A value not listed here (a strategy newer than this
    class) comes back as a plain int; the reports name strategies as text from the proto enum
    itself (:attr:`GuidanceReport.scheduled`, :attr:`StrategyReport.strategy_name`)."""

    UNSPECIFIED = ata_pb2.STRATEGY_UNSPECIFIED
    #: Attention-guided mask from the probed attention grid.
    ATTENTION = ata_pb2.STRATEGY_ATTENTION
    #: Action-guided cone mask from the end-effector pose.
    ACTION = ata_pb2.STRATEGY_ACTION
    #: The 9x9 Gaussian blur ablation.
    BLUR = ata_pb2.STRATEGY_BLUR


class Outcome(enum.IntEnum):
    UNSPECIFIED = ata_pb2.OUTCOME_UNSPECIFIED
    #: The frame was masked (or blurred).
    APPLIED = ata_pb2.OUTCOME_APPLIED
    #: The input does not admit the strategy; the frame passed unchanged (not an error).
    NOT_APPLICABLE = ata_pb2.OUTCOME_NOT_APPLICABLE
    #: The probe failed (fail-open): the frame passed unchanged.
    FAILED_OPEN = ata_pb2.OUTCOME_FAILED_OPEN


def _enum(cls: type[enum.IntEnum], v: int) -> Any:
    try:
        return cls(int(v))
    except ValueError:
        return int(v)


def _strategy_name(v: int) -> str:
    """A strategy's name as the package spells it: the ``ata.v1.Strategy`` value's name without
    ``STRATEGY_``, lowercased (``attention``, ``action``, ``blur``; the server's own names).  Read
    from the generated enum, so a strategy added to the proto needs no change here; a value these
    stubs do not know (a newer server) is its number as text."""
    try:
        name = ata_pb2.Strategy.Name(int(v))
    except ValueError:
        return str(int(v))
    return name.removeprefix("STRATEGY_").lower()


def _background(value: Any) -> tuple[int, int, int]:
    """``overrides.background`` checked: three integers [r, g, b], each 0-255."""
    what = "overrides.background"
    try:
        if isinstance(value, str | bytes):
            raise TypeError
        values = tuple(value)
    except TypeError:
        raise InvalidArgumentError(f"{what}: expected three integers [r, g, b], got {value!r}") from None
    if len(values) != 3:
        raise InvalidArgumentError(f"{what}: expected three values [r, g, b], got {len(values)}")
    out: list[int] = []
    for i, c in enumerate(values):
        try:
            if isinstance(c, bool):
                raise TypeError
            n = operator.index(c)
        except TypeError:
            raise InvalidArgumentError(f"{what}[{i}]: expected an integer 0-255, got {c!r}") from None
        if not 0 <= n <= 255:
            raise InvalidArgumentError(f"{what}[{i}]: {n} is not in 0-255")
        out.append(n)
    return out[0], out[1], out[2]


@dataclass(frozen=True)
class GuidanceOverrides:
    """Per-episode (or per-call in stateless mode) changes to the server's default guidance.

    ``None`` keeps the default.  ``preset`` is applied first, then the other fields.
    ``attention_freq``: ``"never"``, ``"once"`` or a positive int; ``action_step`` < 0 disables
    the action-guided strategy; ``blur``: ``"never"``, ``"first"`` or ``"random:P:SEED"``;
    ``background``: the blend colour ``(r, g, b)``, three integers 0-255 (checked here, kept as
    a tuple).
    """

    preset: str | None = None
    attention_freq: str | int | None = None
    layer: int | None = None
    action_step: int | None = None
    cameras: Sequence[str] | None = None
    fail_mode: FailMode | str | None = None
    probe_budget_ms: int | None = None
    alpha_deg: float | None = None
    z_depth: float | None = None
    blur: str | None = None
    background: Iterable[int] | None = None

    def __post_init__(self) -> None:
        if self.background is not None:
            object.__setattr__(self, "background", _background(self.background))

    def to_proto(self) -> ata_pb2.GuidanceOverrides:
        m = ata_pb2.GuidanceOverrides()
        if self.preset is not None:
            m.preset = self.preset
        if self.attention_freq is not None:
            m.attention_freq = str(self.attention_freq)
        if self.layer is not None:
            m.layer = int(self.layer)
        if self.action_step is not None:
            m.action_step = int(self.action_step)
        if self.cameras is not None:
            if isinstance(self.cameras, str):
                raise InvalidArgumentError("overrides.cameras: expected a list of camera names, got a string")
            m.cameras.names.extend(str(c) for c in self.cameras)
            m.cameras.SetInParent()
        if self.fail_mode is not None:
            fm = self.fail_mode
            if isinstance(fm, str):
                try:
                    fm = FailMode[fm.upper()]
                except KeyError:
                    raise InvalidArgumentError(f"overrides.fail_mode: {fm!r}: use 'open' or 'closed'") from None
            m.fail_mode = int(fm)  # type: ignore[assignment]
        if self.probe_budget_ms is not None:
            m.probe_budget_ms = int(self.probe_budget_ms)
        if self.alpha_deg is not None:
            m.alpha_deg = float(self.alpha_deg)
        if self.z_depth is not None:
            m.z_depth = float(self.z_depth)
        if self.blur is not None:
            m.blur = self.blur
        if self.background is not None:
            m.background.extend(self.background)
        return m


@dataclass(frozen=True)
class GuidanceConfig:
    """The guidance in force for an episode or a call (``action_step`` -1 = off).

    ``background`` is the blend colour ``(r, g, b)``; ``attention_map`` the map the attention
    mask is built from (``raw``, ``peak``, ``peak:K``, ``peaks:N``); ``tool_axis`` the unit axis
    in the end-effector frame the action cone points along (``(0, 0, 0)`` from a server that
    does not report it); ``per_head`` whether the probe asks for per-head grids.
    """

    preset: str
    attention_freq: str
    layer: int
    action_step: int
    cameras: tuple[str, ...]
    fail_mode: FailMode
    probe_budget_ms: int
    alpha_deg: float
    z_depth: float
    blur: str
    background: tuple[int, ...]
    attention_map: str = ""
    tool_axis: tuple[float, float, float] = (0.0, 0.0, 0.0)
    per_head: bool = False

    @classmethod
    def from_proto(cls, m: ata_pb2.GuidanceConfig) -> GuidanceConfig:
        axis = tuple(float(v) for v in m.tool_axis) or (0.0, 0.0, 0.0)
        if len(axis) != 3:
            raise InternalError(f"guidance.tool_axis: expected three values, got {len(axis)}")
        return cls(
            preset=m.preset,
            attention_freq=m.attention_freq,
            layer=m.layer,
            action_step=m.action_step,
            cameras=tuple(m.cameras),
            fail_mode=_enum(FailMode, m.fail_mode),
            probe_budget_ms=m.probe_budget_ms,
            alpha_deg=m.alpha_deg,
            z_depth=m.z_depth,
            blur=m.blur,
            background=tuple(m.background),
            attention_map=m.attention_map,
            tool_axis=(axis[0], axis[1], axis[2]),
            per_head=m.per_head,
        )

    def attention_at(self, step: int) -> bool:
        """Whether the schedule fires the attention strategy at ``step`` (``step % freq == 0``; ``once``: step 0)."""
        f = self.attention_freq
        if f == "never":
            return False
        if f == "once":
            return step == 0
        return step % int(f) == 0

    def action_at(self, step: int) -> bool:
        """Whether the action strategy fires at ``step`` (``step == action_step``)."""
        return self.action_step >= 0 and step == self.action_step


@dataclass(frozen=True)
class Limits:
    max_pixels: int
    max_episodes: int
    episode_idle_ttl_s: int
    max_message_bytes: int

    @classmethod
    def from_proto(cls, m: ata_pb2.Limits) -> Limits:
        return cls(m.max_pixels, m.max_episodes, m.episode_idle_ttl_s, m.max_message_bytes)


@dataclass(frozen=True)
class Description:
    """The answer of ``Describe``: the backend, the default guidance, the server's limits."""

    backend: BackendInfo
    default_guidance: GuidanceConfig
    limits: Limits
    server_version: str

    @classmethod
    def from_proto(cls, m: ata_pb2.DescribeResponse) -> Description:
        return cls(
            backend=BackendInfo.from_proto(m.backend),
            default_guidance=GuidanceConfig.from_proto(m.default_guidance),
            limits=Limits.from_proto(m.limits),
            server_version=m.server_version,
        )


@dataclass(frozen=True)
class StageTimings:
    """Per-stage wall time inside the server, microseconds (0 = the stage did not run)."""

    decode_us: int = 0
    probe_us: int = 0
    mask_us: int = 0
    predict_us: int = 0
    total_us: int = 0

    @classmethod
    def from_proto(cls, m: ata_pb2.StageTimings) -> StageTimings:
        return cls(m.decode_us, m.probe_us, m.mask_us, m.predict_us, m.total_us)


@dataclass(frozen=True)
class StrategyReport:
    """What became of one scheduled strategy on one guided camera."""

    strategy: Strategy
    camera: str
    outcome: Outcome
    #: Machine-readable reason when not APPLIED (``constant_attention``, ``no_camera_params``, ...).
    reason_code: str = ""
    reason: str = ""

    @classmethod
    def from_proto(cls, m: ata_pb2.StrategyReport) -> StrategyReport:
        return cls(_enum(Strategy, m.strategy), m.camera, _enum(Outcome, m.outcome), m.reason_code, m.reason)

    @property
    def strategy_name(self) -> str:
        """The strategy's name as in :attr:`GuidanceReport.scheduled` (``"attention"``, ...; also
        for a value :class:`Strategy` does not name)."""
        return _strategy_name(self.strategy)


@dataclass(frozen=True)
class GuidanceReport:
    """What guidance did on one call.

    ``scheduled`` names every strategy scheduled at this step in the order applied
    (``("attention", "action")``); the ``*_scheduled`` booleans say the same for the strategies
    they name.
    """

    step: int
    attention_scheduled: bool
    action_scheduled: bool
    blur_scheduled: bool
    layer: int
    strategies: tuple[StrategyReport, ...]
    timings: StageTimings
    scheduled: tuple[str, ...] = ()

    @classmethod
    def from_proto(cls, m: ata_pb2.GuidanceReport) -> GuidanceReport:
        return cls(
            step=int(m.step),
            attention_scheduled=m.attention_scheduled,
            action_scheduled=m.action_scheduled,
            blur_scheduled=m.blur_scheduled,
            layer=m.layer,
            strategies=tuple(StrategyReport.from_proto(s) for s in m.strategies),
            timings=StageTimings.from_proto(m.timings),
            scheduled=tuple(_strategy_name(v) for v in m.scheduled),
        )

    def outcome(self, strategy: Strategy, camera: str) -> Outcome | None:
        """The outcome of ``strategy`` on ``camera`` at this step, or None when it was not scheduled."""
        return next((s.outcome for s in self.strategies if s.strategy == strategy and s.camera == camera), None)

    def applied(self, strategy: Strategy | None = None, camera: str | None = None) -> bool:
        """Whether some strategy (or this one, on this camera) changed a frame."""
        return any(
            s.outcome == Outcome.APPLIED
            and (strategy is None or s.strategy == strategy)
            and (camera is None or s.camera == camera)
            for s in self.strategies
        )

    @property
    def guided_cameras(self) -> list[str]:
        """Cameras whose frame some strategy changed, in report order."""
        out: list[str] = []
        for s in self.strategies:
            if s.outcome == Outcome.APPLIED and s.camera not in out:
                out.append(s.camera)
        return out

    @property
    def failed_open(self) -> list[StrategyReport]:
        return [s for s in self.strategies if s.outcome == Outcome.FAILED_OPEN]


@dataclass(frozen=True, eq=False)
class ActResult:
    """One control step's answer: the backend's action chunk and the guidance report.

    Unpacks as ``actions, report = episode.act(...)``.
    """

    #: ``horizon x dim`` float32, the backend's values unchanged.
    actions: npt.NDArray[np.float32]
    guidance: GuidanceReport
    episode_id: str = ""

    def __iter__(self) -> Iterator[Any]:
        yield self.actions
        yield self.guidance

    @classmethod
    def from_proto(cls, m: ata_pb2.ActResponse) -> ActResult:
        if not m.HasField("actions"):
            raise InternalError("ActResponse without actions")
        return cls(actions_from_proto(m.actions), GuidanceReport.from_proto(m.guidance), m.episode_id)


@dataclass(frozen=True)
class EpisodeSummary:
    """Totals over an episode.

    ``strategy_steps`` maps each strategy applied at least once (named as in
    :attr:`GuidanceReport.scheduled`) to the steps it changed a frame on, in the order strategies
    apply; ``attention_steps`` / ``action_steps`` say the same for those two.
    """

    episode_id: str
    steps: int
    guided_steps: int
    attention_steps: int
    action_steps: int
    fail_open: int
    total_timings: StageTimings
    errors: int
    strategy_steps: dict[str, int] = field(default_factory=dict)

    @classmethod
    def from_proto(cls, m: ata_pb2.EpisodeSummary) -> EpisodeSummary:
        return cls(
            episode_id=m.episode_id,
            steps=int(m.steps),
            guided_steps=int(m.guided_steps),
            attention_steps=int(m.attention_steps),
            action_steps=int(m.action_steps),
            fail_open=int(m.fail_open),
            total_timings=StageTimings.from_proto(m.total_timings),
            errors=int(m.errors),
            strategy_steps={_strategy_name(e.strategy): int(e.steps) for e in m.strategy_steps},
        )
