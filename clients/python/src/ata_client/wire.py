"""The controller's hot path on the wire: ``ActRequest`` built as bytes, ``ActResponse`` read lazily.

:func:`act_request_parts` writes the protobuf encoding of an ``ata.v1.ActRequest`` directly
(no message objects, no ``SerializeToString``): the fixed fields are packed with :mod:`struct`,
float vectors with numpy, and a raw frame goes in as a buffer view, so the only copy of its
pixels is the one ``b"".join`` makes into the request (a C-contiguous ``H x W x 3`` uint8
array; a strided view such as ``img[::-1, ::-1]`` is made contiguous first).  The bytes parse
to the same message :func:`ata_client.types.observation_to_proto` builds (tests check it), and
the validation and error messages are the same.

:class:`LazyActResult` is an :class:`~ata_client.types.ActResult` over the reply's bytes: the
actions are read from the packed floats (one numpy copy), the guidance report is parsed on first
access.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from .errors import InternalError, InvalidArgumentError
from .images import Encoding, check_rgb, encoded_data, encoding_number
from .proto import ata_pb2
from .service_types import ActResult, GuidanceOverrides, GuidanceReport
from .types import AxisAngle, CameraParams, EefPose, Quaternion, RobotState

__all__ = [
    "LazyActResult",
    "act_request_bytes",
    "act_request_parts",
    "episode_act_bytes",
    "episode_response_act",
    "parse_act_response",
]

Part = bytes | memoryview

_pack_d3 = struct.Struct("<BdBdBd").pack
_pack_d4 = struct.Struct("<BdBdBdBd").pack


_SMALL = tuple(bytes((n,)) for n in range(128))


def _varint(n: int) -> bytes:
    if n < 0x80:
        return _SMALL[n]
    if n < 0x4000:
        return bytes((n & 0x7F | 0x80, n >> 7))
    if n < 0x20_0000:
        return bytes((n & 0x7F | 0x80, (n >> 7) & 0x7F | 0x80, n >> 14))
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _ld(tag: int, payload: bytes) -> bytes:
    """A length-delimited field (``tag`` is the key byte) around ``payload``."""
    return bytes((tag,)) + _varint(len(payload)) + payload


def _packed_f32(tag: int, values: npt.NDArray[np.float32]) -> bytes:
    if values.size == 0:
        return b""
    return _ld(tag, values.astype("<f4", copy=False).tobytes())


def _vec3(tag: int, v: Any) -> bytes:
    return _ld(tag, _pack_d3(0x09, float(v[0]), 0x11, float(v[1]), 0x19, float(v[2])))


def _eef(e: EefPose) -> bytes:
    body = _vec3(0x0A, e.position)
    o = e.orientation
    if isinstance(o, Quaternion):
        body += _ld(0x12, _pack_d4(0x09, float(o.x), 0x11, float(o.y), 0x19, float(o.z), 0x21, float(o.w)))
    elif isinstance(o, AxisAngle):
        body += _vec3(0x1A, o.vector)
    else:
        body += _ld(0x22, _ld(0x0A, o.matrix.astype("<f8").tobytes()))
    return body


def state_bytes(state: RobotState) -> bytes:
    """The encoding of ``state.to_proto()`` (an ``ata.v1.RobotState``)."""
    body = b""
    if state.eef is not None:
        body += _ld(0x0A, _eef(state.eef))
    body += _packed_f32(0x12, state.gripper) + _packed_f32(0x1A, state.joint_positions)
    for k, v in state.extra.items():
        entry = _ld(0x0A, k.encode()) + _ld(0x12, _packed_f32(0x0A, v))
        body += _ld(0x22, entry)
    return body


def camera_params_bytes(p: CameraParams) -> bytes:
    """The encoding of ``p.to_proto()`` (an ``ata.v1.CameraParams``)."""
    k = p.intrinsics
    body = _ld(0x0A, _pack_d4(0x09, float(k.fx), 0x11, float(k.fy), 0x19, float(k.cx), 0x21, float(k.cy)))
    body += _ld(0x12, p.camera_to_world.astype("<f8").tobytes())
    t = int(p.image_transform)
    if t:
        body += b"\x18" + _varint(t)
    return body


def act_request_parts(
    images: Mapping[str, npt.ArrayLike],
    instruction: str = "",
    state: RobotState | None = None,
    cameras: Mapping[str, CameraParams] | None = None,
    *,
    episode_id: str = "",
    step: int | None = None,
    overrides: GuidanceOverrides | None = None,
    encoding: Encoding | Mapping[str, Encoding] = "raw",
    jpeg_quality: int = 90,
) -> tuple[list[Part], int]:
    """The encoding of an ``ata.v1.ActRequest`` as buffers to concatenate, and their total length.

    Same arguments, checks and error messages as :func:`ata_client.types.observation_to_proto`
    plus the request's own fields.
    """
    if not images:
        raise InvalidArgumentError("observation.cameras: at least one camera frame is required")
    if cameras:
        unknown = sorted(set(cameras) - set(images))
        if unknown:
            raise InvalidArgumentError(
                f"cameras: camera params for {unknown} but no frame from them (frames: {list(images)})"
            )
    obs: list[Part] = []
    obs_len = 0
    for i, (name, image) in enumerate(images.items()):
        enc = encoding if isinstance(encoding, str) else encoding.get(name, "raw")
        at = f"observation.cameras[{i}].image ({name!r})"
        arr = check_rgb(image, at)
        number = encoding_number(enc, at)
        data: Part = memoryview(arr).cast("B") if enc == "raw" else encoded_data(arr, enc, jpeg_quality, at)  # type: ignore[arg-type]
        n = len(data)
        h, w = arr.shape[0], arr.shape[1]
        image_head = b"\x08" + _varint(number) + b"\x10" + _varint(w) + b"\x18" + _varint(h) + b"\x22" + _varint(n)
        image_len = len(image_head) + n
        name_b = str(name).encode()
        frame_head = b"\x0a" + _varint(len(name_b)) + name_b + b"\x12" + _varint(image_len)
        frame_tail = b""
        p = cameras.get(name) if cameras else None
        if p is not None:
            if not isinstance(p, CameraParams):
                raise InvalidArgumentError(f"cameras[{name!r}]: expected CameraParams, got {type(p).__name__}")
            frame_tail = _ld(0x1A, camera_params_bytes(p))
        frame_len = len(frame_head) + image_len + len(frame_tail)
        head = b"\x0a" + _varint(frame_len) + frame_head + image_head
        obs += (head, data, frame_tail) if frame_tail else (head, data)
        obs_len += len(head) + n + len(frame_tail)
    tail = b""
    if instruction:
        tail = _ld(0x12, instruction.encode())
    if state is not None:
        if not isinstance(state, RobotState):
            raise InvalidArgumentError(f"state: expected RobotState, got {type(state).__name__}")
        tail += _ld(0x1A, state_bytes(state))
    obs_len += len(tail)
    head = b""
    if episode_id:
        head = _ld(0x0A, episode_id.encode())
    head += b"\x12" + _varint(obs_len)
    req_tail = tail
    if step is not None:
        if int(step) < 0:
            raise InvalidArgumentError(f"step: must be >= 0, got {step}")
        req_tail += b"\x18" + _varint(int(step))
    if overrides is not None:
        req_tail += _ld(0x22, overrides.to_proto().SerializeToString())
    parts: list[Part] = [head, *obs]
    if req_tail:
        parts.append(req_tail)
    return parts, len(head) + obs_len - len(tail) + len(req_tail)


def act_request_bytes(images: Mapping[str, npt.ArrayLike], *args: Any, **kwargs: Any) -> bytes:
    """The encoded ``ata.v1.ActRequest`` (see :func:`act_request_parts`)."""
    parts, _ = act_request_parts(images, *args, **kwargs)
    return b"".join(parts)


def episode_act_bytes(parts: list[Part], length: int) -> bytes:
    """An ``ata.v1.EpisodeRequest`` whose ``act`` is the request in ``parts`` (one join)."""
    return b"".join([b"\x12" + _varint(length), *parts])


# ---------------------------------------------------------------------------------------------
# replies


def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, i
        shift += 7


def _fields(buf: bytes, start: int, end: int) -> dict[int, tuple[int, int] | int]:
    """The last occurrence of each field in ``buf[start:end]``: (offset, length) for
    length-delimited fields, the value for varints (other wire types are skipped)."""
    out: dict[int, tuple[int, int] | int] = {}
    i = start
    while i < end:
        key, i = _read_varint(buf, i)
        field, wt = key >> 3, key & 7
        if wt == 0:
            out[field], i = _read_varint(buf, i)
        elif wt == 2:
            n, i = _read_varint(buf, i)
            out[field] = (i, n)
            i += n
        elif wt == 1:
            i += 8
        elif wt == 5:
            i += 4
        else:
            raise InternalError(f"ActResponse: unexpected wire type {wt} for field {field}")
    if i != end:
        raise InternalError("ActResponse: truncated message")
    return out


class LazyActResult(ActResult):
    """An :class:`ActResult` read from the encoded ``ActResponse``: the guidance report (and the
    episode id) are decoded on first access."""

    def __init__(
        self,
        actions: npt.NDArray[np.float32],
        reply: bytes,
        guidance_at: tuple[int, int] | None,
        episode_id: str = "",
    ) -> None:
        object.__setattr__(self, "actions", actions)
        object.__setattr__(self, "episode_id", episode_id)
        object.__setattr__(self, "_reply", reply)
        object.__setattr__(self, "_guidance_at", guidance_at)

    def __getattr__(self, name: str) -> Any:  # only called for attributes not set yet
        if name != "guidance":
            raise AttributeError(name)
        at = self.__dict__["_guidance_at"]
        msg = ata_pb2.GuidanceReport()
        if at is not None:
            msg.ParseFromString(self.__dict__["_reply"][at[0] : at[0] + at[1]])
        value = GuidanceReport.from_proto(msg)
        object.__setattr__(self, "guidance", value)
        return value

    def __repr__(self) -> str:
        return f"LazyActResult(actions={self.actions!r}, guidance={self.guidance!r}, episode_id={self.episode_id!r})"


def parse_act_response(reply: bytes) -> LazyActResult:
    """An encoded ``ata.v1.ActResponse`` as a :class:`LazyActResult`."""
    top = _fields(reply, 0, len(reply))
    chunk = top.get(1)
    if not isinstance(chunk, tuple):
        raise InternalError("ActResponse without actions")
    f = _fields(reply, chunk[0], chunk[0] + chunk[1])
    horizon, dim, values = f.get(1, 0), f.get(2, 0), f.get(3)
    if not isinstance(horizon, int) or not isinstance(dim, int):
        raise InternalError("ActResponse: malformed action chunk")
    if isinstance(values, tuple):
        off, n = values
        if n % 4:
            raise InternalError(f"actions: {n} bytes of packed floats")
        actions = np.frombuffer(reply, dtype="<f4", count=n // 4, offset=off).astype(np.float32)
    else:  # empty, or (never from ata) unpacked: let protobuf read it
        chunk_msg = ata_pb2.ActResponse.FromString(reply).actions
        actions = np.asarray(chunk_msg.values, dtype=np.float32)
    if actions.size != horizon * dim:
        raise InternalError(f"actions: {actions.size} values for horizon {horizon} x dim {dim}")
    guidance, eid = top.get(2), top.get(3)
    episode_id = reply[eid[0] : eid[0] + eid[1]].decode() if isinstance(eid, tuple) else ""
    return LazyActResult(
        actions.reshape(horizon, dim), reply, guidance if isinstance(guidance, tuple) else None, episode_id
    )


def episode_response_act(reply: bytes) -> LazyActResult | None:
    """The ``act`` of an encoded ``ata.v1.EpisodeResponse``, or None when it is another kind."""
    act = _fields(reply, 0, len(reply)).get(2)
    if not isinstance(act, tuple):
        return None
    return parse_act_response(reply[act[0] : act[0] + act[1]])
