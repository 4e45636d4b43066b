from ata_client._proto.ata.v1 import types_pb2 as _types_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class InfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class TokenLayout(_message.Message):
    __slots__ = ("grid_rows", "grid_cols", "token_offset")
    GRID_ROWS_FIELD_NUMBER: _ClassVar[int]
    GRID_COLS_FIELD_NUMBER: _ClassVar[int]
    TOKEN_OFFSET_FIELD_NUMBER: _ClassVar[int]
    grid_rows: int
    grid_cols: int
    token_offset: int
    def __init__(self, grid_rows: _Optional[int] = ..., grid_cols: _Optional[int] = ..., token_offset: _Optional[int] = ...) -> None: ...

class CameraSpec(_message.Message):
    __slots__ = ("name", "width", "height", "tokens", "required")
    NAME_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    TOKENS_FIELD_NUMBER: _ClassVar[int]
    REQUIRED_FIELD_NUMBER: _ClassVar[int]
    name: str
    width: int
    height: int
    tokens: TokenLayout
    required: bool
    def __init__(self, name: _Optional[str] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., tokens: _Optional[_Union[TokenLayout, _Mapping]] = ..., required: _Optional[bool] = ...) -> None: ...

class BackendInfo(_message.Message):
    __slots__ = ("name", "version", "num_layers", "cameras", "action_dim", "action_horizon", "supports_attention", "supports_per_head")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    NUM_LAYERS_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_HORIZON_FIELD_NUMBER: _ClassVar[int]
    SUPPORTS_ATTENTION_FIELD_NUMBER: _ClassVar[int]
    SUPPORTS_PER_HEAD_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    num_layers: int
    cameras: _containers.RepeatedCompositeFieldContainer[CameraSpec]
    action_dim: int
    action_horizon: int
    supports_attention: bool
    supports_per_head: bool
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ..., num_layers: _Optional[int] = ..., cameras: _Optional[_Iterable[_Union[CameraSpec, _Mapping]]] = ..., action_dim: _Optional[int] = ..., action_horizon: _Optional[int] = ..., supports_attention: _Optional[bool] = ..., supports_per_head: _Optional[bool] = ...) -> None: ...

class CallContext(_message.Message):
    __slots__ = ("episode_id", "step")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    step: int
    def __init__(self, episode_id: _Optional[str] = ..., step: _Optional[int] = ...) -> None: ...

class PredictRequest(_message.Message):
    __slots__ = ("observation", "context")
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    CONTEXT_FIELD_NUMBER: _ClassVar[int]
    observation: _types_pb2.Observation
    context: CallContext
    def __init__(self, observation: _Optional[_Union[_types_pb2.Observation, _Mapping]] = ..., context: _Optional[_Union[CallContext, _Mapping]] = ...) -> None: ...

class PredictResponse(_message.Message):
    __slots__ = ("actions",)
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    actions: _types_pb2.ActionChunk
    def __init__(self, actions: _Optional[_Union[_types_pb2.ActionChunk, _Mapping]] = ...) -> None: ...

class AttentionRequest(_message.Message):
    __slots__ = ("observation", "layer", "cameras", "per_head", "context")
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    LAYER_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    PER_HEAD_FIELD_NUMBER: _ClassVar[int]
    CONTEXT_FIELD_NUMBER: _ClassVar[int]
    observation: _types_pb2.Observation
    layer: int
    cameras: _containers.RepeatedScalarFieldContainer[str]
    per_head: bool
    context: CallContext
    def __init__(self, observation: _Optional[_Union[_types_pb2.Observation, _Mapping]] = ..., layer: _Optional[int] = ..., cameras: _Optional[_Iterable[str]] = ..., per_head: _Optional[bool] = ..., context: _Optional[_Union[CallContext, _Mapping]] = ...) -> None: ...

class CameraAttention(_message.Message):
    __slots__ = ("camera", "heads", "grid_rows", "grid_cols", "values")
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    HEADS_FIELD_NUMBER: _ClassVar[int]
    GRID_ROWS_FIELD_NUMBER: _ClassVar[int]
    GRID_COLS_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    camera: str
    heads: int
    grid_rows: int
    grid_cols: int
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, camera: _Optional[str] = ..., heads: _Optional[int] = ..., grid_rows: _Optional[int] = ..., grid_cols: _Optional[int] = ..., values: _Optional[_Iterable[float]] = ...) -> None: ...

class AttentionResponse(_message.Message):
    __slots__ = ("cameras",)
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    cameras: _containers.RepeatedCompositeFieldContainer[CameraAttention]
    def __init__(self, cameras: _Optional[_Iterable[_Union[CameraAttention, _Mapping]]] = ...) -> None: ...
