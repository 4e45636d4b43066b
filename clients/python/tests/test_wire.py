"""The hand-written Act encoder (`ata_client.wire`) against protobuf's own encoding, and the lazy reply."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest
import support

from ata_client.aio import AsyncAtaClient
from ata_client.client import AtaClient
from ata_client.errors import InternalError, InvalidArgumentError, NotFoundError
from ata_client.proto import ata_pb2
from ata_client.types import (
    ActResult,
    AxisAngle,
    CameraParams,
    EefPose,
    GuidanceOverrides,
    ImageTransform,
    Intrinsics,
    RobotState,
    RotationMatrix,
    observation_to_proto,
)
from ata_client.wire import act_request_bytes, episode_response_act, parse_act_response


def reference(
    images: Any,
    instruction: str = "",
    state: RobotState | None = None,
    cameras: Any = None,
    *,
    episode_id: str = "",
    step: int | None = None,
    overrides: GuidanceOverrides | None = None,
    encoding: Any = "raw",
) -> ata_pb2.ActRequest:
    """The request as ata_client 0.1 built it (protobuf messages)."""
    obs = observation_to_proto(images, instruction, state, cameras, encoding=encoding)
    req = ata_pb2.ActRequest(episode_id=episode_id, observation=obs)
    if step is not None:
        req.step = step
    if overrides is not None:
        req.overrides.CopyFrom(overrides.to_proto())
    return req


FRAMES = support.frames(3, {"agentview": (32, 24), "wrist": (16, 16)})
CAM = CameraParams.from_pose(Intrinsics(50.0, 51.0, 16.0, 12.0), np.eye(3), [0.1, -0.2, 1.0], ImageTransform.ROT180)
CASES: dict[str, dict[str, Any]] = {
    "minimal": {"images": {"agentview": FRAMES["agentview"]}, "step": 0},
    "everything": {
        "images": FRAMES,
        "instruction": "pick up the red block é",
        "state": support.robot_state(2),
        "cameras": {"agentview": CAM},
        "episode_id": "ep-1",
        "step": 300,
        "encoding": {"agentview": "png", "wrist": "raw"},
    },
    "quaternion and extras": {
        "images": {"a": FRAMES["wrist"][::-1, ::-1], "b": FRAMES["agentview"]},
        "state": RobotState(
            eef=EefPose.from_quat_xyzw([1, 2, 3], [0, 0, 0, 1]),
            extra={"velocity": [1.0, -2.5], "empty": []},
        ),
        "cameras": {"b": support.top_down_camera(32, 24)},
        "overrides": GuidanceOverrides(preset="none", attention_freq=3, cameras=["b"], fail_mode="closed"),
        "step": 7,
    },
    "rotation matrix, jpeg": {
        "images": {"agentview": FRAMES["agentview"]},
        "state": RobotState(eef=EefPose(np.zeros(3), RotationMatrix(np.eye(3)))),
        "encoding": "jpeg",
        "episode_id": "x",
    },
    "axis angle, empty state, empty overrides": {
        "images": {"agentview": np.asfortranarray(FRAMES["agentview"])},
        "state": RobotState(),
        "overrides": GuidanceOverrides(),
        "step": 1,
    },
    "large frames (3- and 4-byte lengths)": {
        "images": {"a": np.zeros((224, 224, 3), np.uint8), "b": np.full((840, 840, 3), 7, np.uint8)},
        "step": 2**40,
    },
    "axis angle only": {
        "images": {"agentview": FRAMES["agentview"]},
        "state": RobotState(eef=EefPose([0.0, 0.0, 0.0], AxisAngle(np.array([0.0, 0.0, 0.1])))),
        "episode_id": "y",
    },
}


@pytest.mark.parametrize("case", list(CASES))
def test_same_request_as_protobuf(case: str) -> None:
    kwargs = CASES[case]
    got = ata_pb2.ActRequest.FromString(act_request_bytes(**kwargs))
    assert got == reference(**kwargs)
    assert got.HasField("step") == ("step" in kwargs)
    assert got.HasField("overrides") == ("overrides" in kwargs)
    assert got.observation.HasField("state") == ("state" in kwargs)


def errors_of(build: Any) -> str:
    with pytest.raises(InvalidArgumentError) as e:
        build()
    return e.value.message


@pytest.mark.parametrize(
    "kwargs",
    [
        {"images": {}},
        {"images": {"a": FRAMES["wrist"]}, "cameras": {"b": CAM}},
        {"images": {"a": FRAMES["wrist"].astype(np.float32)}},
        {"images": {"a": FRAMES["wrist"][:, :, :2]}},
        {"images": {"a": np.zeros((0, 4, 3), np.uint8)}},
        {"images": {"a": FRAMES["wrist"]}, "encoding": "webp"},
        {"images": {"a": FRAMES["wrist"]}, "cameras": {"a": "not params"}},
        {"images": {"a": FRAMES["wrist"]}, "state": {"gripper": [1.0]}},
    ],
)
def test_same_errors_as_protobuf(kwargs: dict[str, Any]) -> None:
    assert errors_of(lambda: act_request_bytes(**kwargs)) == errors_of(lambda: reference(**kwargs))


def test_negative_step() -> None:
    assert "step: must be >= 0" in errors_of(lambda: act_request_bytes({"a": FRAMES["wrist"]}, step=-1))


def act_response(values: list[float], horizon: int, dim: int) -> ata_pb2.ActResponse:
    m = ata_pb2.ActResponse(episode_id="ep-9")
    m.actions.horizon, m.actions.dim = horizon, dim
    m.actions.values.extend(values)
    g = m.guidance
    g.step, g.attention_scheduled, g.layer = 4, True, 12
    s = g.strategies.add()
    s.strategy, s.camera, s.outcome, s.reason_code = 1, "agentview", 2, "constant_attention"
    g.timings.predict_us, g.timings.total_us = 70, 90
    return m


def test_lazy_reply_matches_the_message_path() -> None:
    m = act_response([float(i) / 3 for i in range(6)], 2, 3)
    lazy = parse_act_response(m.SerializeToString())
    eager = ActResult.from_proto(m)
    assert isinstance(lazy, ActResult)
    np.testing.assert_array_equal(lazy.actions, eager.actions)
    assert lazy.actions.dtype == np.float32 and lazy.actions.shape == (2, 3) and lazy.actions.flags.writeable
    assert lazy.episode_id == eager.episode_id == "ep-9"
    assert lazy.guidance == eager.guidance
    actions, report = lazy
    assert report is lazy.guidance and actions is lazy.actions
    assert "LazyActResult" in repr(lazy)
    wrapped = ata_pb2.EpisodeResponse(act=m).SerializeToString()
    via_stream = episode_response_act(wrapped)
    assert via_stream is not None and via_stream.guidance == eager.guidance
    assert episode_response_act(ata_pb2.EpisodeResponse(error=ata_pb2.StepError(code=3)).SerializeToString()) is None


def test_lazy_reply_without_guidance_or_values() -> None:
    m = ata_pb2.ActResponse()
    m.actions.horizon, m.actions.dim = 0, 7
    lazy = parse_act_response(m.SerializeToString())
    assert lazy.actions.shape == (0, 7)
    assert lazy.guidance == ActResult.from_proto(m).guidance
    assert lazy.episode_id == ""


def test_malformed_replies() -> None:
    with pytest.raises(InternalError, match="without actions"):
        parse_act_response(ata_pb2.ActResponse(episode_id="e").SerializeToString())
    with pytest.raises(InternalError, match="3 values for horizon 2 x dim 2"):
        parse_act_response(act_response([1.0, 2.0, 3.0], 2, 2).SerializeToString())
    with pytest.raises(InternalError):
        parse_act_response(act_response([1.0], 1, 1).SerializeToString()[:-2])


# -- against the middleware --------------------------------------------------------------------


def test_async_client(grpc_client: AtaClient, py_mock: Any) -> None:
    policy, _ = py_mock
    images = support.frames(5, {"agentview": (224, 224), "wrist": (224, 224)})
    state = support.robot_state(0)

    async def go() -> None:
        async with AsyncAtaClient(grpc_client.target, timeout=20.0) as c:
            desc = await c.describe()
            assert desc.backend.cameras
            res = await c.act(images, "lift", state, step=5, overrides=GuidanceOverrides(preset="none"))
            assert res.guidance.step == 5 and res.episode_id == ""
            assert support.same_frames(policy.received_predict[-1].observation, images)
            eid = await c.start_episode(preset="none")
            for t in range(2):
                r = await c.act_in(eid, images, "lift", state)
                assert r.guidance.step == t and r.episode_id == eid
            summary = await c.end_episode(eid)
            assert summary.steps == 2
            with pytest.raises(NotFoundError):
                await c.act_in(eid, images, "lift", state)
            with pytest.raises(InvalidArgumentError, match="episode_id: is required"):
                await c.act_in("", images)

    asyncio.run(go())


def test_supplied_channel_with_an_interceptor(grpc_client: AtaClient, py_mock: Any) -> None:
    import grpc

    seen: list[tuple[str, type]] = []

    class Record(grpc.UnaryUnaryClientInterceptor):  # type: ignore[misc]
        def intercept_unary_unary(self, continuation: Any, details: Any, request: Any) -> Any:
            seen.append((details.method, type(request)))
            return continuation(details, request)

    channel = grpc.intercept_channel(grpc.insecure_channel(grpc_client.target), Record())
    with AtaClient(channel=channel, timeout=20.0) as c:
        images = support.frames(6, {"agentview": (224, 224), "wrist": (224, 224)})
        res = c.act(images, "lift", step=0, overrides=GuidanceOverrides(preset="none"))
        assert res.actions.shape == (8, 7)
        assert c.describe().backend.cameras
    assert ("/ata.v1.AtaService/Act", bytes) in seen  # the encoded request, as documented
    channel.close()
