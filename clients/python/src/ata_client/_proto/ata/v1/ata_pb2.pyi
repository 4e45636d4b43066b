from ata_client._proto.ata.v1 import backend_pb2 as _backend_pb2
from ata_client._proto.ata.v1 import types_pb2 as _types_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class FailMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FAIL_MODE_UNSPECIFIED: _ClassVar[FailMode]
    FAIL_MODE_OPEN: _ClassVar[FailMode]
    FAIL_MODE_CLOSED: _ClassVar[FailMode]

class Strategy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    STRATEGY_UNSPECIFIED: _ClassVar[Strategy]
    STRATEGY_ATTENTION: _ClassVar[Strategy]
    STRATEGY_ACTION: _ClassVar[Strategy]
    STRATEGY_BLUR: _ClassVar[Strategy]

class Outcome(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    OUTCOME_UNSPECIFIED: _ClassVar[Outcome]
    OUTCOME_APPLIED: _ClassVar[Outcome]
    OUTCOME_NOT_APPLICABLE: _ClassVar[Outcome]
    OUTCOME_FAILED_OPEN: _ClassVar[Outcome]
FAIL_MODE_UNSPECIFIED: FailMode
FAIL_MODE_OPEN: FailMode
FAIL_MODE_CLOSED: FailMode
STRATEGY_UNSPECIFIED: Strategy
STRATEGY_ATTENTION: Strategy
STRATEGY_ACTION: Strategy
STRATEGY_BLUR: Strategy
OUTCOME_UNSPECIFIED: Outcome
OUTCOME_APPLIED: Outcome
OUTCOME_NOT_APPLICABLE: Outcome
OUTCOME_FAILED_OPEN: Outcome

class CameraList(_message.Message):
    __slots__ = ("names",)
    NAMES_FIELD_NUMBER: _ClassVar[int]
    names: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, names: _Optional[_Iterable[str]] = ...) -> None: ...

class GuidanceOverrides(_message.Message):
    __slots__ = ("preset", "attention_freq", "layer", "action_step", "cameras", "fail_mode", "probe_budget_ms", "alpha_deg", "z_depth", "blur", "background")
    PRESET_FIELD_NUMBER: _ClassVar[int]
    ATTENTION_FREQ_FIELD_NUMBER: _ClassVar[int]
    LAYER_FIELD_NUMBER: _ClassVar[int]
    ACTION_STEP_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    FAIL_MODE_FIELD_NUMBER: _ClassVar[int]
    PROBE_BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    ALPHA_DEG_FIELD_NUMBER: _ClassVar[int]
    Z_DEPTH_FIELD_NUMBER: _ClassVar[int]
    BLUR_FIELD_NUMBER: _ClassVar[int]
    BACKGROUND_FIELD_NUMBER: _ClassVar[int]
    preset: str
    attention_freq: str
    layer: int
    action_step: int
    cameras: CameraList
    fail_mode: FailMode
    probe_budget_ms: int
    alpha_deg: float
    z_depth: float
    blur: str
    background: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, preset: _Optional[str] = ..., attention_freq: _Optional[str] = ..., layer: _Optional[int] = ..., action_step: _Optional[int] = ..., cameras: _Optional[_Union[CameraList, _Mapping]] = ..., fail_mode: _Optional[_Union[FailMode, str]] = ..., probe_budget_ms: _Optional[int] = ..., alpha_deg: _Optional[float] = ..., z_depth: _Optional[float] = ..., blur: _Optional[str] = ..., background: _Optional[_Iterable[int]] = ...) -> None: ...

class GuidanceConfig(_message.Message):
    __slots__ = ("preset", "attention_freq", "layer", "action_step", "cameras", "fail_mode", "probe_budget_ms", "alpha_deg", "z_depth", "blur", "background", "attention_map", "tool_axis", "per_head")
    PRESET_FIELD_NUMBER: _ClassVar[int]
    ATTENTION_FREQ_FIELD_NUMBER: _ClassVar[int]
    LAYER_FIELD_NUMBER: _ClassVar[int]
    ACTION_STEP_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    FAIL_MODE_FIELD_NUMBER: _ClassVar[int]
    PROBE_BUDGET_MS_FIELD_NUMBER: _ClassVar[int]
    ALPHA_DEG_FIELD_NUMBER: _ClassVar[int]
    Z_DEPTH_FIELD_NUMBER: _ClassVar[int]
    BLUR_FIELD_NUMBER: _ClassVar[int]
    BACKGROUND_FIELD_NUMBER: _ClassVar[int]
    ATTENTION_MAP_FIELD_NUMBER: _ClassVar[int]
    TOOL_AXIS_FIELD_NUMBER: _ClassVar[int]
    PER_HEAD_FIELD_NUMBER: _ClassVar[int]
    preset: str
    attention_freq: str
    layer: int
    action_step: int
    cameras: _containers.RepeatedScalarFieldContainer[str]
    fail_mode: FailMode
    probe_budget_ms: int
    alpha_deg: float
    z_depth: float
    blur: str
    background: _containers.RepeatedScalarFieldContainer[int]
    attention_map: str
    tool_axis: _containers.RepeatedScalarFieldContainer[float]
    per_head: bool
    def __init__(self, preset: _Optional[str] = ..., attention_freq: _Optional[str] = ..., layer: _Optional[int] = ..., action_step: _Optional[int] = ..., cameras: _Optional[_Iterable[str]] = ..., fail_mode: _Optional[_Union[FailMode, str]] = ..., probe_budget_ms: _Optional[int] = ..., alpha_deg: _Optional[float] = ..., z_depth: _Optional[float] = ..., blur: _Optional[str] = ..., background: _Optional[_Iterable[int]] = ..., attention_map: _Optional[str] = ..., tool_axis: _Optional[_Iterable[float]] = ..., per_head: _Optional[bool] = ...) -> None: ...

class Limits(_message.Message):
    __slots__ = ("max_pixels", "max_episodes", "episode_idle_ttl_s", "max_message_bytes")
    MAX_PIXELS_FIELD_NUMBER: _ClassVar[int]
    MAX_EPISODES_FIELD_NUMBER: _ClassVar[int]
    EPISODE_IDLE_TTL_S_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    max_pixels: int
    max_episodes: int
    episode_idle_ttl_s: int
    max_message_bytes: int
    def __init__(self, max_pixels: _Optional[int] = ..., max_episodes: _Optional[int] = ..., episode_idle_ttl_s: _Optional[int] = ..., max_message_bytes: _Optional[int] = ...) -> None: ...

class DescribeRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class DescribeResponse(_message.Message):
    __slots__ = ("backend", "default_guidance", "limits", "server_version")
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_GUIDANCE_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    SERVER_VERSION_FIELD_NUMBER: _ClassVar[int]
    backend: _backend_pb2.BackendInfo
    default_guidance: GuidanceConfig
    limits: Limits
    server_version: str
    def __init__(self, backend: _Optional[_Union[_backend_pb2.BackendInfo, _Mapping]] = ..., default_guidance: _Optional[_Union[GuidanceConfig, _Mapping]] = ..., limits: _Optional[_Union[Limits, _Mapping]] = ..., server_version: _Optional[str] = ...) -> None: ...

class StartEpisodeRequest(_message.Message):
    __slots__ = ("overrides",)
    OVERRIDES_FIELD_NUMBER: _ClassVar[int]
    overrides: GuidanceOverrides
    def __init__(self, overrides: _Optional[_Union[GuidanceOverrides, _Mapping]] = ...) -> None: ...

class StartEpisodeResponse(_message.Message):
    __slots__ = ("episode_id", "guidance")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    GUIDANCE_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    guidance: GuidanceConfig
    def __init__(self, episode_id: _Optional[str] = ..., guidance: _Optional[_Union[GuidanceConfig, _Mapping]] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("episode_id", "observation", "step", "overrides")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    OVERRIDES_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    observation: _types_pb2.Observation
    step: int
    overrides: GuidanceOverrides
    def __init__(self, episode_id: _Optional[str] = ..., observation: _Optional[_Union[_types_pb2.Observation, _Mapping]] = ..., step: _Optional[int] = ..., overrides: _Optional[_Union[GuidanceOverrides, _Mapping]] = ...) -> None: ...

class StageTimings(_message.Message):
    __slots__ = ("decode_us", "probe_us", "mask_us", "predict_us", "total_us")
    DECODE_US_FIELD_NUMBER: _ClassVar[int]
    PROBE_US_FIELD_NUMBER: _ClassVar[int]
    MASK_US_FIELD_NUMBER: _ClassVar[int]
    PREDICT_US_FIELD_NUMBER: _ClassVar[int]
    TOTAL_US_FIELD_NUMBER: _ClassVar[int]
    decode_us: int
    probe_us: int
    mask_us: int
    predict_us: int
    total_us: int
    def __init__(self, decode_us: _Optional[int] = ..., probe_us: _Optional[int] = ..., mask_us: _Optional[int] = ..., predict_us: _Optional[int] = ..., total_us: _Optional[int] = ...) -> None: ...

class StrategyReport(_message.Message):
    __slots__ = ("strategy", "camera", "outcome", "reason_code", "reason")
    STRATEGY_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    OUTCOME_FIELD_NUMBER: _ClassVar[int]
    REASON_CODE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    strategy: Strategy
    camera: str
    outcome: Outcome
    reason_code: str
    reason: str
    def __init__(self, strategy: _Optional[_Union[Strategy, str]] = ..., camera: _Optional[str] = ..., outcome: _Optional[_Union[Outcome, str]] = ..., reason_code: _Optional[str] = ..., reason: _Optional[str] = ...) -> None: ...

class GuidanceReport(_message.Message):
    __slots__ = ("step", "attention_scheduled", "action_scheduled", "blur_scheduled", "scheduled", "layer", "strategies", "timings")
    STEP_FIELD_NUMBER: _ClassVar[int]
    ATTENTION_SCHEDULED_FIELD_NUMBER: _ClassVar[int]
    ACTION_SCHEDULED_FIELD_NUMBER: _ClassVar[int]
    BLUR_SCHEDULED_FIELD_NUMBER: _ClassVar[int]
    SCHEDULED_FIELD_NUMBER: _ClassVar[int]
    LAYER_FIELD_NUMBER: _ClassVar[int]
    STRATEGIES_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    step: int
    attention_scheduled: bool
    action_scheduled: bool
    blur_scheduled: bool
    scheduled: _containers.RepeatedScalarFieldContainer[Strategy]
    layer: int
    strategies: _containers.RepeatedCompositeFieldContainer[StrategyReport]
    timings: StageTimings
    def __init__(self, step: _Optional[int] = ..., attention_scheduled: _Optional[bool] = ..., action_scheduled: _Optional[bool] = ..., blur_scheduled: _Optional[bool] = ..., scheduled: _Optional[_Iterable[_Union[Strategy, str]]] = ..., layer: _Optional[int] = ..., strategies: _Optional[_Iterable[_Union[StrategyReport, _Mapping]]] = ..., timings: _Optional[_Union[StageTimings, _Mapping]] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("actions", "guidance", "episode_id")
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    GUIDANCE_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    actions: _types_pb2.ActionChunk
    guidance: GuidanceReport
    episode_id: str
    def __init__(self, actions: _Optional[_Union[_types_pb2.ActionChunk, _Mapping]] = ..., guidance: _Optional[_Union[GuidanceReport, _Mapping]] = ..., episode_id: _Optional[str] = ...) -> None: ...

class EndEpisodeRequest(_message.Message):
    __slots__ = ("episode_id",)
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    def __init__(self, episode_id: _Optional[str] = ...) -> None: ...

class EpisodeSummary(_message.Message):
    __slots__ = ("episode_id", "steps", "guided_steps", "attention_steps", "action_steps", "strategy_steps", "fail_open", "total_timings", "errors")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    GUIDED_STEPS_FIELD_NUMBER: _ClassVar[int]
    ATTENTION_STEPS_FIELD_NUMBER: _ClassVar[int]
    ACTION_STEPS_FIELD_NUMBER: _ClassVar[int]
    STRATEGY_STEPS_FIELD_NUMBER: _ClassVar[int]
    FAIL_OPEN_FIELD_NUMBER: _ClassVar[int]
    TOTAL_TIMINGS_FIELD_NUMBER: _ClassVar[int]
    ERRORS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    steps: int
    guided_steps: int
    attention_steps: int
    action_steps: int
    strategy_steps: _containers.RepeatedCompositeFieldContainer[StrategySteps]
    fail_open: int
    total_timings: StageTimings
    errors: int
    def __init__(self, episode_id: _Optional[str] = ..., steps: _Optional[int] = ..., guided_steps: _Optional[int] = ..., attention_steps: _Optional[int] = ..., action_steps: _Optional[int] = ..., strategy_steps: _Optional[_Iterable[_Union[StrategySteps, _Mapping]]] = ..., fail_open: _Optional[int] = ..., total_timings: _Optional[_Union[StageTimings, _Mapping]] = ..., errors: _Optional[int] = ...) -> None: ...

class StrategySteps(_message.Message):
    __slots__ = ("strategy", "steps")
    STRATEGY_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    strategy: Strategy
    steps: int
    def __init__(self, strategy: _Optional[_Union[Strategy, str]] = ..., steps: _Optional[int] = ...) -> None: ...

class EndEpisodeResponse(_message.Message):
    __slots__ = ("summary",)
    SUMMARY_FIELD_NUMBER: _ClassVar[int]
    summary: EpisodeSummary
    def __init__(self, summary: _Optional[_Union[EpisodeSummary, _Mapping]] = ...) -> None: ...

class StepError(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ...) -> None: ...

class EpisodeRequest(_message.Message):
    __slots__ = ("start", "act", "end")
    START_FIELD_NUMBER: _ClassVar[int]
    ACT_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    start: StartEpisodeRequest
    act: ActRequest
    end: EndEpisodeRequest
    def __init__(self, start: _Optional[_Union[StartEpisodeRequest, _Mapping]] = ..., act: _Optional[_Union[ActRequest, _Mapping]] = ..., end: _Optional[_Union[EndEpisodeRequest, _Mapping]] = ...) -> None: ...

class EpisodeResponse(_message.Message):
    __slots__ = ("started", "act", "error", "ended")
    STARTED_FIELD_NUMBER: _ClassVar[int]
    ACT_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    ENDED_FIELD_NUMBER: _ClassVar[int]
    started: StartEpisodeResponse
    act: ActResponse
    error: StepError
    ended: EndEpisodeResponse
    def __init__(self, started: _Optional[_Union[StartEpisodeResponse, _Mapping]] = ..., act: _Optional[_Union[ActResponse, _Mapping]] = ..., error: _Optional[_Union[StepError, _Mapping]] = ..., ended: _Optional[_Union[EndEpisodeResponse, _Mapping]] = ...) -> None: ...
