"""The policy-backend SDK and the Python mock, over real loopback gRPC (no Rust needed)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import grpc
import numpy as np
import pytest
import support

from ata_client.backend import BackendServer
from ata_client.errors import InvalidArgumentError, ResourceExhaustedError, UnavailableError
from ata_client.images import encode_image
from ata_client.mock_server import MockConfig, MockPolicy, frame_features, hash_bytes, mock_actions
from ata_client.proto import POLICY_BACKEND_SERVICE, backend_pb2, backend_pb2_grpc, types_pb2
from ata_client.types import (
    BackendInfo,
    CameraSpec,
    Observation,
    TokenLayout,
    actions_from_proto,
    observation_from_proto,
    observation_to_proto,
)

INFO = BackendInfo(
    name="sdk-test",
    version="1",
    num_layers=4,
    cameras=(CameraSpec("front", TokenLayout(2, 3, 1), 12, 8), CameraSpec("side", TokenLayout(2, 2, 7))),
    action_dim=2,
    action_horizon=3,
    supports_attention=True,
    supports_per_head=True,
)


class RecordingPolicy:
    """Actions = mean pixel of each camera + step; attention = a per-head ramp; failures on demand."""

    def __init__(self) -> None:
        self.seen: list[Observation] = []
        self.attention_calls: list[tuple[int, list[str], bool]] = []
        self.raise_in_predict: BaseException | None = None
        self.bad_actions: Any = None
        self.attention_result: Any = None

    def info(self) -> BackendInfo:
        return INFO

    def predict(self, obs: Observation) -> np.ndarray:
        self.seen.append(obs)
        if self.raise_in_predict is not None:
            raise self.raise_in_predict
        if self.bad_actions is not None:
            return self.bad_actions
        m = [float(f.image.mean()) for f in obs.cameras.values()]
        return np.array([[m[0], obs.context.step], [len(obs.instruction), 0], [1, 2]], dtype=np.float32)

    def attention(self, obs: Observation, layer: int, *, cameras: Sequence[str], per_head: bool) -> dict[str, Any]:
        self.attention_calls.append((layer, list(cameras), per_head))
        if self.attention_result is not None:
            return self.attention_result
        out = {}
        for name in cameras:
            spec = INFO.camera(name)
            assert spec is not None
            g = np.arange(spec.tokens.count, dtype=np.float32).reshape(spec.tokens.grid_rows, spec.tokens.grid_cols)
            out[name] = np.stack([g, 3 * g])  # two heads: mean = 2 g
        return out


@pytest.fixture()
def policy_server() -> Iterator[tuple[RecordingPolicy, backend_pb2_grpc.PolicyBackendStub, grpc.Channel]]:
    policy = RecordingPolicy()
    with BackendServer(policy) as server, grpc.insecure_channel(server.target) as ch:
        yield policy, backend_pb2_grpc.PolicyBackendStub(ch), ch


def _obs(encoding: str = "raw") -> types_pb2.Observation:
    imgs = support.frames(3, {"front": (12, 8), "side": (5, 4)})
    return observation_to_proto(imgs, "lift", support.robot_state(1), encoding=encoding)  # type: ignore[arg-type]


def test_info_and_health(policy_server: Any) -> None:
    _, stub, ch = policy_server
    info = BackendInfo.from_proto(stub.Info(backend_pb2.InfoRequest(), timeout=5))
    assert info == INFO
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    h = health_pb2_grpc.HealthStub(ch)
    for service in ("", POLICY_BACKEND_SERVICE):
        assert (
            h.Check(health_pb2.HealthCheckRequest(service=service), timeout=5).status
            == health_pb2.HealthCheckResponse.SERVING
        )


@pytest.mark.parametrize("encoding", ["raw", "png", "jpeg"])
def test_predict_gets_decoded_numpy(policy_server: Any, encoding: str) -> None:
    policy, stub, _ = policy_server
    msg = _obs(encoding)
    req = backend_pb2.PredictRequest(observation=msg, context=backend_pb2.CallContext(episode_id="ep", step=5))
    resp = stub.Predict(req, timeout=5)
    obs = policy.seen[-1]
    assert isinstance(obs, Observation) and list(obs.cameras) == ["front", "side"]
    assert obs.image("front").shape == (8, 12, 3) and obs.image("front").dtype == np.uint8
    assert obs.context.episode_id == "ep" and obs.context.step == 5 and obs.instruction == "lift"
    assert obs.state.eef is not None and obs.state.gripper.shape == (2,)
    if encoding != "jpeg":
        np.testing.assert_array_equal(obs.image("front"), support.frames(3, {"front": (12, 8)})["front"])
    a = actions_from_proto(resp.actions)
    assert a.shape == (3, 2) and a[0, 1] == 5 and a[1, 0] == 4
    assert a[0, 0] == pytest.approx(float(obs.image("front").mean()), rel=1e-6)


def _code(call: Any) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as info:
        call()
    return info.value.code(), info.value.details()


def test_error_mapping(policy_server: Any) -> None:
    policy, stub, _ = policy_server
    req = backend_pb2.PredictRequest(observation=_obs())
    predict = lambda: stub.Predict(req, timeout=5)  # noqa: E731

    policy.raise_in_predict = InvalidArgumentError("observation.instruction: too long")
    assert _code(predict) == (grpc.StatusCode.INVALID_ARGUMENT, "observation.instruction: too long")
    policy.raise_in_predict = UnavailableError("warming up")
    assert _code(predict)[0] == grpc.StatusCode.UNAVAILABLE
    policy.raise_in_predict = ResourceExhaustedError("GPU memory")
    assert _code(predict)[0] == grpc.StatusCode.RESOURCE_EXHAUSTED
    policy.raise_in_predict = ValueError("a bug")
    code, msg = _code(predict)
    assert code == grpc.StatusCode.INTERNAL and "ValueError: a bug" in msg
    policy.raise_in_predict = None

    policy.bad_actions = np.zeros((2, 2))
    code, msg = _code(predict)
    assert code == grpc.StatusCode.INTERNAL and "expected shape (3, 2)" in msg
    policy.bad_actions = np.full((3, 2), np.nan)
    code, msg = _code(predict)
    assert code == grpc.StatusCode.INTERNAL and "must be finite" in msg
    policy.bad_actions = None

    bad = backend_pb2.PredictRequest(observation=_obs())
    bad.observation.cameras[0].image.data = b"xx"
    code, msg = _code(lambda: stub.Predict(bad, timeout=5))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert msg.startswith("observation.cameras[0].image.data: expected 288 bytes")
    code, msg = _code(lambda: stub.Predict(backend_pb2.PredictRequest(), timeout=5))
    assert (code, msg) == (grpc.StatusCode.INVALID_ARGUMENT, "observation: is required")


def test_attention_grids_heads_and_checks(policy_server: Any) -> None:
    policy, stub, _ = policy_server
    req = backend_pb2.AttentionRequest(observation=_obs(), layer=2, cameras=["side", "front"], per_head=True)
    resp = stub.Attention(req, timeout=5)
    assert [c.camera for c in resp.cameras] == ["side", "front"]
    front = resp.cameras[1]
    assert (front.heads, front.grid_rows, front.grid_cols) == (2, 2, 3)
    np.testing.assert_array_equal(np.array(front.values).reshape(2, 2, 3)[1], 3 * np.arange(6).reshape(2, 3))
    assert policy.attention_calls[-1] == (2, ["side", "front"], True)
    # head mean when per-head grids are not asked for
    req.per_head = False
    front = stub.Attention(req, timeout=5).cameras[1]
    assert front.heads == 1
    np.testing.assert_allclose(front.values, 2 * np.arange(6))
    # layer out of range, unknown camera
    code, msg = _code(
        lambda: stub.Attention(backend_pb2.AttentionRequest(observation=_obs(), layer=4, cameras=["front"]), timeout=5)
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "out of range" in msg
    code, msg = _code(
        lambda: stub.Attention(backend_pb2.AttentionRequest(observation=_obs(), layer=0, cameras=["top"]), timeout=5)
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "unknown camera 'top'" in msg
    # malformed answers are INTERNAL with a reason
    policy.attention_result = {"front": np.zeros((3, 3))}
    code, msg = _code(
        lambda: stub.Attention(backend_pb2.AttentionRequest(observation=_obs(), cameras=["front"]), timeout=5)
    )
    assert code == grpc.StatusCode.INTERNAL and "expected shape (2, 3)" in msg
    code, msg = _code(
        lambda: stub.Attention(backend_pb2.AttentionRequest(observation=_obs(), cameras=["side"]), timeout=5)
    )
    assert code == grpc.StatusCode.INTERNAL and "no grid for camera 'side'" in msg
    policy.attention_result = None


class PredictOnly:
    def info(self) -> BackendInfo:
        return INFO

    def predict(self, obs: Observation) -> np.ndarray:
        return np.zeros((3, 2))


class RaisesNotImplemented(PredictOnly):
    def attention(self, obs: Observation, layer: int) -> dict[str, np.ndarray]:
        raise NotImplementedError("no probe for this model")


@pytest.mark.parametrize("policy", [PredictOnly(), RaisesNotImplemented()])
def test_no_attention_is_unimplemented(policy: Any) -> None:
    with BackendServer(policy) as server, grpc.insecure_channel(server.target) as ch:
        stub = backend_pb2_grpc.PolicyBackendStub(ch)
        info = stub.Info(backend_pb2.InfoRequest(), timeout=5)
        # without an attention() method the SDK reports no attention support
        assert info.supports_attention == isinstance(policy, RaisesNotImplemented)
        code, _ = _code(
            lambda: stub.Attention(backend_pb2.AttentionRequest(observation=_obs(), cameras=["front"]), timeout=5)
        )
        assert code == grpc.StatusCode.UNIMPLEMENTED


def test_server_rejects_objects_without_predict() -> None:
    with pytest.raises(TypeError, match=r"has no info\(\) method"):
        BackendServer(object())

    class NoPredict:
        def info(self) -> BackendInfo:
            return INFO

    with pytest.raises(TypeError, match=r"NoPredict has no predict\(\) method"):
        BackendServer(NoPredict())


# ---------------------------------------------------------------------------------------------
# the Python mock


def _mock_obs(fill: int, instruction: str = "pick") -> Observation:
    msg = observation_to_proto({"agentview": np.full((224, 224, 3), fill, np.uint8)}, instruction)
    return observation_from_proto(msg)


def test_mock_actions_depend_on_pixels_like_the_rust_mock() -> None:
    a = mock_actions(_mock_obs(10), 8, 7)
    assert a.shape == (8, 7) and a.dtype == np.float32
    np.testing.assert_array_equal(a, mock_actions(_mock_obs(10), 8, 7))
    assert not np.array_equal(a, mock_actions(_mock_obs(11), 8, 7))
    assert not np.array_equal(a, mock_actions(_mock_obs(10, "place"), 8, 7))
    assert abs(float(a[0, 0]) - 10 / 255) < 1e-6  # the Rust mock's own unit-test value
    # feature layout: 6 per camera, then instruction hash, eef xyz (absent), gripper sum
    feats = frame_features(np.full((224, 224, 3), 10, np.uint8))
    assert feats.shape == (6,) and np.all((feats[3:] >= 0) & (feats[3:] < 1))
    assert a.reshape(-1)[6] == np.float32((hash_bytes(b"pick") & 0x1FFFFF) / (1 << 21))
    assert a.reshape(-1)[8] == a.reshape(-1)[0]  # cycles over 8 features
    # hash: any single changed byte changes it; tail bytes (len % 8) count
    data = bytearray(range(256)) * 3 + b"xyz"
    h = hash_bytes(bytes(data))
    data[-1] ^= 1
    assert hash_bytes(bytes(data)) != h


def test_mock_attention_is_a_blob_at_the_peak() -> None:
    m = MockPolicy()
    obs = _mock_obs(0)
    grids = m.attention(obs, 3, cameras=["agentview", "wrist"], per_head=True)
    g = grids["agentview"]
    assert g.shape == (8, 16, 16)
    mean = g.mean(axis=0)
    assert np.unravel_index(int(mean.argmax()), mean.shape) == (5, 10)
    np.testing.assert_allclose(mean.sum(), 1.0, rtol=1e-5)
    np.testing.assert_allclose(mean, m.attention_values("agentview", 1)[0], rtol=1e-5)
    assert np.unravel_index(int(grids["wrist"].mean(0).argmax()), (16, 16)) == (8, 4)
    with pytest.raises(InvalidArgumentError, match="out of range"):
        m.attention(obs, 32, cameras=["agentview"])
    assert len(m.received_attention) == 1 and m.received_attention[0].layer == 3


def test_mock_serves_and_records(py_mock: Any) -> None:
    policy, server = py_mock
    policy.clear()
    with grpc.insecure_channel(server.target) as ch:
        stub = backend_pb2_grpc.PolicyBackendStub(ch)
        info = BackendInfo.from_proto(stub.Info(backend_pb2.InfoRequest(), timeout=5))
        assert info.camera_names == ["agentview", "wrist"] and info.num_layers == 32
        assert [c.tokens.token_offset for c in info.cameras] == [1, 257]
        img = encode_image(np.full((224, 224, 3), 7, np.uint8))
        obs = types_pb2.Observation(cameras=[types_pb2.CameraFrame(name="agentview", image=img)], instruction="i")
        resp = stub.Predict(backend_pb2.PredictRequest(observation=obs), timeout=5)
        rec = policy.received_predict[-1]
        np.testing.assert_array_equal(actions_from_proto(resp.actions), rec.actions)
        np.testing.assert_array_equal(rec.actions, mock_actions(rec.observation, 8, 7))
        policy.fail_next("predict", UnavailableError("injected"))
        code, msg = _code(lambda: stub.Predict(backend_pb2.PredictRequest(observation=obs), timeout=5))
        assert (code, msg) == (grpc.StatusCode.UNAVAILABLE, "injected")
        bad = types_pb2.Observation(
            cameras=[types_pb2.CameraFrame(name="agentview", image=encode_image(np.zeros((10, 10, 3), np.uint8)))]
        )
        code, msg = _code(lambda: stub.Predict(backend_pb2.PredictRequest(observation=bad), timeout=5))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and "expects 224x224" in msg


def test_mock_without_attention() -> None:
    with (
        BackendServer(MockPolicy(MockConfig(supports_attention=False))) as server,
        grpc.insecure_channel(server.target) as ch,
    ):
        stub = backend_pb2_grpc.PolicyBackendStub(ch)
        assert not stub.Info(backend_pb2.InfoRequest(), timeout=5).supports_attention
        obs = types_pb2.Observation(
            cameras=[types_pb2.CameraFrame(name="agentview", image=encode_image(np.zeros((224, 224, 3), np.uint8)))]
        )
        code, _ = _code(
            lambda: stub.Attention(backend_pb2.AttentionRequest(observation=obs, cameras=["agentview"]), timeout=5)
        )
        assert code == grpc.StatusCode.UNIMPLEMENTED
