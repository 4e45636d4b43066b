from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ImageEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    IMAGE_ENCODING_UNSPECIFIED: _ClassVar[ImageEncoding]
    IMAGE_ENCODING_RAW_RGB8: _ClassVar[ImageEncoding]
    IMAGE_ENCODING_JPEG: _ClassVar[ImageEncoding]
    IMAGE_ENCODING_PNG: _ClassVar[ImageEncoding]

class ImageTransform(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    IMAGE_TRANSFORM_NONE: _ClassVar[ImageTransform]
    IMAGE_TRANSFORM_FLIP_H: _ClassVar[ImageTransform]
    IMAGE_TRANSFORM_FLIP_V: _ClassVar[ImageTransform]
    IMAGE_TRANSFORM_ROT180: _ClassVar[ImageTransform]
IMAGE_ENCODING_UNSPECIFIED: ImageEncoding
IMAGE_ENCODING_RAW_RGB8: ImageEncoding
IMAGE_ENCODING_JPEG: ImageEncoding
IMAGE_ENCODING_PNG: ImageEncoding
IMAGE_TRANSFORM_NONE: ImageTransform
IMAGE_TRANSFORM_FLIP_H: ImageTransform
IMAGE_TRANSFORM_FLIP_V: ImageTransform
IMAGE_TRANSFORM_ROT180: ImageTransform

class Image(_message.Message):
    __slots__ = ("encoding", "width", "height", "data")
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    encoding: ImageEncoding
    width: int
    height: int
    data: bytes
    def __init__(self, encoding: _Optional[_Union[ImageEncoding, str]] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., data: _Optional[bytes] = ...) -> None: ...

class Intrinsics(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ...) -> None: ...

class CameraParams(_message.Message):
    __slots__ = ("intrinsics", "camera_to_world", "image_transform")
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    CAMERA_TO_WORLD_FIELD_NUMBER: _ClassVar[int]
    IMAGE_TRANSFORM_FIELD_NUMBER: _ClassVar[int]
    intrinsics: Intrinsics
    camera_to_world: _containers.RepeatedScalarFieldContainer[float]
    image_transform: ImageTransform
    def __init__(self, intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., camera_to_world: _Optional[_Iterable[float]] = ..., image_transform: _Optional[_Union[ImageTransform, str]] = ...) -> None: ...

class CameraFrame(_message.Message):
    __slots__ = ("name", "image", "params")
    NAME_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    PARAMS_FIELD_NUMBER: _ClassVar[int]
    name: str
    image: Image
    params: CameraParams
    def __init__(self, name: _Optional[str] = ..., image: _Optional[_Union[Image, _Mapping]] = ..., params: _Optional[_Union[CameraParams, _Mapping]] = ...) -> None: ...

class Vec3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Quaternion(_message.Message):
    __slots__ = ("x", "y", "z", "w")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    W_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    w: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ..., w: _Optional[float] = ...) -> None: ...

class RotationMatrix(_message.Message):
    __slots__ = ("row_major",)
    ROW_MAJOR_FIELD_NUMBER: _ClassVar[int]
    row_major: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, row_major: _Optional[_Iterable[float]] = ...) -> None: ...

class EefPose(_message.Message):
    __slots__ = ("position", "quaternion", "axis_angle", "rotation")
    POSITION_FIELD_NUMBER: _ClassVar[int]
    QUATERNION_FIELD_NUMBER: _ClassVar[int]
    AXIS_ANGLE_FIELD_NUMBER: _ClassVar[int]
    ROTATION_FIELD_NUMBER: _ClassVar[int]
    position: Vec3
    quaternion: Quaternion
    axis_angle: Vec3
    rotation: RotationMatrix
    def __init__(self, position: _Optional[_Union[Vec3, _Mapping]] = ..., quaternion: _Optional[_Union[Quaternion, _Mapping]] = ..., axis_angle: _Optional[_Union[Vec3, _Mapping]] = ..., rotation: _Optional[_Union[RotationMatrix, _Mapping]] = ...) -> None: ...

class FloatVector(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, values: _Optional[_Iterable[float]] = ...) -> None: ...

class RobotState(_message.Message):
    __slots__ = ("eef", "gripper", "joint_positions", "extra")
    class ExtraEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: FloatVector
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[FloatVector, _Mapping]] = ...) -> None: ...
    EEF_FIELD_NUMBER: _ClassVar[int]
    GRIPPER_FIELD_NUMBER: _ClassVar[int]
    JOINT_POSITIONS_FIELD_NUMBER: _ClassVar[int]
    EXTRA_FIELD_NUMBER: _ClassVar[int]
    eef: EefPose
    gripper: _containers.RepeatedScalarFieldContainer[float]
    joint_positions: _containers.RepeatedScalarFieldContainer[float]
    extra: _containers.MessageMap[str, FloatVector]
    def __init__(self, eef: _Optional[_Union[EefPose, _Mapping]] = ..., gripper: _Optional[_Iterable[float]] = ..., joint_positions: _Optional[_Iterable[float]] = ..., extra: _Optional[_Mapping[str, FloatVector]] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("cameras", "instruction", "state")
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    cameras: _containers.RepeatedCompositeFieldContainer[CameraFrame]
    instruction: str
    state: RobotState
    def __init__(self, cameras: _Optional[_Iterable[_Union[CameraFrame, _Mapping]]] = ..., instruction: _Optional[str] = ..., state: _Optional[_Union[RobotState, _Mapping]] = ...) -> None: ...

class ActionChunk(_message.Message):
    __slots__ = ("horizon", "dim", "values")
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    DIM_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    horizon: int
    dim: int
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, horizon: _Optional[int] = ..., dim: _Optional[int] = ..., values: _Optional[_Iterable[float]] = ...) -> None: ...
