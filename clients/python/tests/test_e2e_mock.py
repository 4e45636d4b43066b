"""End to end over real sockets: Python controller client -> Rust `ata serve` -> Python mock backend.

Every check recomputes the actions from what the backend received (`mock_actions`) and compares
them with what the client got back, and reads the guidance schedule from the reports.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import support

from ata_client.backend import BackendServer
from ata_client.client import AtaClient
from ata_client.errors import (
    DeadlineExceededError,
    InternalError,
    InvalidArgumentError,
    NotFoundError,
    ResourceExhaustedError,
    UnavailableError,
    UnimplementedError,
)
from ata_client.mock_server import MockPolicy, mock_actions
from ata_client.types import ActResult, FailMode, GuidanceOverrides, Outcome, Strategy

SIZES = {"agentview": (224, 224), "wrist": (224, 224)}
AGENT_PEAK = (5, 10)  # the mock's attention peak on agentview (patch row, col)


def step_inputs(t: int) -> tuple[dict[str, np.ndarray], Any, dict[str, Any]]:
    return support.frames(100 + t, SIZES), support.robot_state(t), {"agentview": support.top_down_camera(224, 224)}


def check_step(
    policy: MockPolicy,
    t: int,
    res: ActResult,
    images: dict[str, np.ndarray],
    episode_id: str,
    *,
    attention: bool,
    action: bool,
    layer: int,
    n_predict: int,
    n_attention: int,
) -> None:
    """One step: schedule from the report, what the backend received, the actions recomputed."""
    rep = res.guidance
    assert rep.step == t
    assert rep.attention_scheduled == attention, f"step {t}"
    assert rep.action_scheduled == action, f"step {t}"
    assert rep.scheduled == tuple(n for n, on in (("attention", attention), ("action", action)) if on), f"step {t}"
    expected = []
    if attention:
        expected.append((Strategy.ATTENTION, "agentview", Outcome.APPLIED))
    if action:
        expected.append((Strategy.ACTION, "agentview", Outcome.APPLIED))
    assert [(s.strategy, s.camera, s.outcome) for s in rep.strategies] == expected, rep.strategies
    if attention:
        assert rep.layer == layer
    # predict: exactly one call for this step, with the step's context
    assert len(policy.received_predict) == n_predict
    got = policy.received_predict[-1]
    assert got.context.step == t and got.context.episode_id == episode_id
    # guided frames only on guided cameras; everything else reaches the backend unchanged
    assert np.array_equal(got.observation.image("wrist"), images["wrist"])
    guided = attention or action
    assert np.array_equal(got.observation.image("agentview"), images["agentview"]) == (not guided), f"step {t}"
    assert got.observation.instruction == "pick up the red block"
    assert got.observation.state.eef is not None
    np.testing.assert_array_equal(got.observation.state.eef.position, support.robot_state(t).eef.position)  # type: ignore[union-attr]
    # attention: only on scheduled steps, on the *unguided* frames, at the layer asked
    assert len(policy.received_attention) == n_attention
    if attention:
        att = policy.received_attention[-1]
        assert att.layer == layer and att.cameras == ("agentview",)
        assert att.context.step == t and att.context.episode_id == episode_id
        assert support.same_frames(att.observation, images)
        # the mask follows the known attention blob: the peak patch is kept, far patches are greyed
        d = support.patch_diff(images["agentview"], got.observation.image("agentview"), (16, 16))
        if not action:
            assert d[AGENT_PEAK] < 0.2 * d[15, 0], (d[AGENT_PEAK], d[15, 0])
    # the actions returned are the backend's, recomputed from what it received
    np.testing.assert_array_equal(res.actions, got.actions)
    np.testing.assert_array_equal(res.actions, mock_actions(got.observation, 8, 7))
    assert res.actions.shape == (8, 7) and res.actions.dtype == np.float32


def test_describe(client: AtaClient, py_mock: Any) -> None:
    d = client.describe()
    assert d.backend == py_mock[0].info()
    assert d.backend.camera_names == ["agentview", "wrist"]
    assert d.default_guidance.preset == "openvla-libero-spatial"
    assert (d.default_guidance.attention_freq, d.default_guidance.layer, d.default_guidance.action_step) == (
        "100",
        20,
        50,
    )
    assert d.default_guidance.cameras == ("agentview",) and d.default_guidance.fail_mode is FailMode.OPEN
    g = d.default_guidance  # the server-side settings, at their defaults
    assert (g.attention_map, g.tool_axis, g.per_head) == ("raw", (0.0, 0.0, 1.0), False)
    assert d.limits.max_pixels > 0 and d.limits.max_episodes > 0 and d.server_version
    assert client.health() and client.health("ata.v1.AtaService")


OVERRIDES: dict[str, Any] = dict(attention_freq=3, layer=5, action_step=4, cameras=["agentview"])


def run_checked_steps(policy: MockPolicy, ep: Any, steps: int) -> None:
    """``steps`` unary steps of an episode opened with ``OVERRIDES``, each checked by :func:`check_step`."""
    g = ep.guidance
    n_att = 0
    for t in range(steps):
        images, state, cams = step_inputs(t)
        res = ep.act(images, "pick up the red block", state, cams)
        n_att += int(g.attention_at(t))
        check_step(
            policy,
            t,
            res,
            images,
            ep.id,
            attention=g.attention_at(t),
            action=g.action_at(t),
            layer=5,
            n_predict=t + 1,
            n_attention=n_att,
        )
        assert res.episode_id == ep.id


def test_unary_episode(client: AtaClient, py_mock: Any) -> None:
    policy = py_mock[0]
    with client.episode(**OVERRIDES) as ep:
        g = ep.guidance
        assert (g.attention_freq, g.layer, g.action_step, g.cameras) == ("3", 5, 4, ("agentview",))
        run_checked_steps(policy, ep, 8)
    s = ep.summary
    assert s is not None and s.episode_id == ep.id
    assert (s.steps, s.attention_steps, s.action_steps, s.guided_steps, s.errors, s.fail_open) == (8, 3, 1, 4, 0, 0)
    assert s.strategy_steps == {"attention": 3, "action": 1} and list(s.strategy_steps) == ["attention", "action"]
    assert s.total_timings.total_us > 0 and s.total_timings.predict_us > 0 and s.total_timings.probe_us > 0
    with pytest.raises(NotFoundError, match="unknown episode"):
        client.end_episode(ep.id)  # closed on leaving the block


def test_stream_episode(grpc_client: AtaClient, py_mock: Any) -> None:
    policy = py_mock[0]
    with grpc_client.stream(GuidanceOverrides(**OVERRIDES)) as st:  # type: ignore[arg-type]
        assert st.id and st.guidance is not None and st.guidance.attention_freq == "3"
        g = st.guidance
        n_att = n_pred = 0
        for t in range(6):
            images, state, cams = step_inputs(t)
            if t == 2:  # a bad frame fails the step (StepError), the stream stays open, no step is consumed
                with pytest.raises(InvalidArgumentError, match=r"observation\.cameras\[0\]\.image") as err:
                    st.act({"agentview": images["agentview"][:100]}, "pick up the red block", state)
                assert err.value.code_value == 3
            res = st.act(images, "pick up the red block", state, cams)
            n_att += int(g.attention_at(t))
            n_pred += 1
            check_step(
                policy,
                t,
                res,
                images,
                st.id,
                attention=g.attention_at(t),
                action=g.action_at(t),
                layer=5,
                n_predict=n_pred,
                n_attention=n_att,
            )
    s = st.summary
    assert s is not None and s.episode_id == st.id
    assert (s.steps, s.attention_steps, s.action_steps, s.errors) == (6, 2, 1, 1)
    assert s.strategy_steps == {"attention": 2, "action": 1}
    with pytest.raises(NotFoundError):
        grpc_client.end_episode(st.id)


def test_background_override(grpc_client: AtaClient, py_mock: Any) -> None:
    """``background=(r, g, b)`` reaches the server: echoed in the guidance, and the masked-out
    patches of the guided frame are pulled towards it."""
    policy = py_mock[0]
    with grpc_client.episode(**OVERRIDES, background=(0, 10, 255)) as ep:
        assert ep.guidance.background == (0, 10, 255)
        images, state, cams = step_inputs(0)
        res = ep.act(images, "pick up the red block", state, cams)
        assert res.guidance.scheduled == ("attention",) and res.guidance.applied(Strategy.ATTENTION, "agentview")
        seen = policy.received_predict[-1].observation.image("agentview").astype(np.float64)
        # patch (15, 0), far from the attention peak: mask ~0.38 there, so green (~250 in the frame)
        # drops to ~100 towards 10 and blue rises to ~190 towards 255 (~175 and ~115 with grey 128)
        far = seen[15 * 14 : 16 * 14, 0:14]
        assert far[..., 1].mean() < 140 and far[..., 2].mean() > 150, far.mean(axis=(0, 1))
    assert ep.summary is not None and ep.summary.strategy_steps == {"attention": 1}
    with grpc_client.stream(background=[1, 2, 3]) as st:
        assert st.guidance is not None and st.guidance.background == (1, 2, 3)


def test_stream_with_default_guidance_and_explicit_end(grpc_client: AtaClient, py_mock: Any) -> None:
    st = grpc_client.stream()
    images, state, cams = step_inputs(0)
    res = st.act(images, "pick up the red block", state, cams, encoding="png")
    assert res.guidance.attention_scheduled and res.guidance.layer == 20  # openvla-libero-spatial: Freq 100, L 20
    assert st.act(images, "x", state).guidance.step == 1
    summary = st.end()
    assert summary.steps == 2 and st.end() is summary
    with pytest.raises(InvalidArgumentError, match="already ended"):
        st.act(images, "x")


def test_explicit_steps_and_stateless_mode(client: AtaClient, py_mock: Any) -> None:
    policy = py_mock[0]
    images, state, cams = step_inputs(0)
    with client.episode(attention_freq=5, layer=2) as ep:
        assert ep.act(images, "a", state, step=10).guidance.attention_scheduled
        r = ep.act(images, "a", state)
        assert r.guidance.step == 11 and not r.guidance.attention_scheduled
        assert policy.received_predict[-1].context.step == 11
    for k in (0, 3, 5, 7, 10):
        res = client.act(
            images,
            "pick up the red block",
            state,
            cams,
            step=k,
            overrides=GuidanceOverrides(attention_freq=5, layer=2, action_step=-1),
        )
        assert res.episode_id == "" and res.guidance.step == k
        assert res.guidance.attention_scheduled == (k % 5 == 0)
        assert res.guidance.applied(Strategy.ATTENTION, "agentview") == (k % 5 == 0)
        got = policy.received_predict[-1]
        assert got.context.episode_id == "" and got.context.step == k
        np.testing.assert_array_equal(res.actions, mock_actions(got.observation, 8, 7))
    # the server's own check (the client API makes `step` a required argument of stateless act)
    parts, _ = client._act_parts(images, "", None, None, episode_id="", step=None, overrides=None, encoding=None)
    with pytest.raises(InvalidArgumentError, match="step: is required in stateless mode"):
        client._unary("Act", parts, 5.0)


@pytest.mark.parametrize("encoding", ["png", "jpeg"])
def test_compressed_frames(client: AtaClient, py_mock: Any, encoding: str) -> None:
    policy = py_mock[0]
    images = support.frames(7, SIZES)
    res = client.act(images, "pick", step=1, encoding=encoding)  # type: ignore[arg-type]
    assert not res.guidance.strategies  # step 1 of the default schedule: nothing scheduled
    got = policy.received_predict[-1].observation
    for name in SIZES:
        if encoding == "png":
            np.testing.assert_array_equal(got.image(name), images[name])
        else:
            assert np.abs(got.image(name).astype(int) - images[name].astype(int)).mean() < 12
    np.testing.assert_array_equal(res.actions, mock_actions(got, 8, 7))


def test_call_errors(client: AtaClient, py_mock: Any) -> None:
    policy = py_mock[0]
    images, state, _ = step_inputs(0)
    with pytest.raises(NotFoundError) as nf:
        client.act_in("no-such-episode", images)
    assert nf.value.message.startswith("episode_id")
    with pytest.raises(InvalidArgumentError, match=r"overrides\.layer"):
        client.episode(layer=99)
    with pytest.raises(InvalidArgumentError, match="preset"):
        client.episode(preset="no-such-preset")
    with client.episode(attention_freq="never", action_step=-1) as ep:
        with pytest.raises(InvalidArgumentError, match=r"^INVALID_ARGUMENT: observation\.cameras\[0\]\.image"):
            ep.act({"agentview": np.zeros((100, 100, 3), np.uint8)})
        with pytest.raises(InvalidArgumentError, match=r"observation\.cameras\[0\]\.name"):
            ep.act({"top": np.zeros((224, 224, 3), np.uint8)})
        # the backend's own INVALID_ARGUMENT is forwarded, prefixed with `backend: `
        policy.fail_next("predict", InvalidArgumentError("observation.instruction: too long"))
        with pytest.raises(InvalidArgumentError) as be:
            ep.act(images, "pick", state)
        assert be.value.message.startswith("backend: ") and "observation.instruction: too long" in be.value.message
        # failed calls did not consume steps
        assert ep.act(images, "pick", state).guidance.step == 0
        # a client-side deadline
        policy.predict_latency_s = 1.0
        try:
            with pytest.raises(DeadlineExceededError):
                ep.act(images, "pick", state, timeout=0.2)
        finally:
            policy.predict_latency_s = 0.0
            assert policy.wait_idle(10.0)  # the abandoned call has finished before the next check
    # 3 rejected calls and the abandoned one
    assert ep.summary is not None and ep.summary.steps == 1 and ep.summary.errors == 4


def test_abandoned_call_does_not_consume_a_step(client: AtaClient, py_mock: Any) -> None:
    policy = py_mock[0]
    images, state, _ = step_inputs(0)
    with client.episode(attention_freq="never", action_step=-1) as ep:
        policy.predict_latency_s = 0.5
        try:
            with pytest.raises(DeadlineExceededError):
                ep.act(images, "pick", state, timeout=0.1)
        finally:
            policy.predict_latency_s = 0.0
            assert policy.wait_idle(10.0)  # the abandoned call has finished before the next check
        assert ep.act(images, "pick", state).guidance.step == 0
    assert ep.summary is not None and ep.summary.errors == 1


def test_attention_failure_fail_open_and_closed(client: AtaClient, py_mock: Any) -> None:
    policy = py_mock[0]
    images, state, cams = step_inputs(0)
    with client.episode(attention_freq=1, layer=3, action_step=-1, fail_mode="open") as ep:
        policy.fail_next("attention", InternalError("probe crashed"))
        res = ep.act(images, "pick", state, cams)
        [rep] = res.guidance.strategies
        assert (rep.strategy, rep.outcome, rep.reason_code) == (Strategy.ATTENTION, Outcome.FAILED_OPEN, "probe_error")
        assert support.same_frames(policy.received_predict[-1].observation, images)  # the unguided frame went on
        np.testing.assert_array_equal(res.actions, policy.received_predict[-1].actions)
        assert ep.act(images, "pick", state, cams).guidance.applied(Strategy.ATTENTION)
    assert ep.summary is not None and ep.summary.fail_open == 1 and ep.summary.attention_steps == 1
    with client.episode(attention_freq=1, layer=3, fail_mode="closed") as ep:
        policy.fail_next("attention", InternalError("probe crashed"))
        with pytest.raises(InternalError):
            ep.act(images, "pick", state, cams)


def test_same_actions_as_the_rust_mock(ata_binary: Path, client: AtaClient, tmp_path: Path) -> None:
    """The Python mock mirrors the Rust mock: one episode through both gives identical actions and reports."""
    with support.ata_serve("mock", tmp_path, name="ata-serve-rust-mock") as addr, AtaClient(addr, timeout=20) as rust:
        rust.wait_until_ready(10)
        assert rust.describe().backend.name == "ata-mock"
        with client.episode(**OVERRIDES) as ep_py, rust.episode(**OVERRIDES) as ep_rs:
            for t in range(6):
                images, state, cams = step_inputs(t)
                a = ep_py.act(images, "pick up the red block", state, cams)
                b = ep_rs.act(images, "pick up the red block", state, cams)
                np.testing.assert_array_equal(a.actions, b.actions, err_msg=f"step {t}")
                assert a.guidance.strategies == b.guidance.strategies
                assert a.guidance.strategies or t % 3  # guided steps compared too


def test_backend_deadline_is_deadline_exceeded(ata_binary: Path, py_mock: Any, tmp_path: Path) -> None:
    """A backend that runs past --backend-timeout-ms gives the controller DEADLINE_EXCEEDED (backend.proto)."""
    policy, server = py_mock
    extra = ("--backend-timeout-ms", "300", "--backend-retries", "0")
    with support.ata_serve(f"grpc://{server.target}", tmp_path, *extra) as addr, AtaClient(addr, timeout=20) as c:
        c.wait_until_ready(10)
        images, state, _ = step_inputs(0)
        policy.predict_latency_s = 0.6
        try:
            with pytest.raises(DeadlineExceededError):
                c.act(images, "pick", state, step=1)
        finally:
            policy.predict_latency_s = 0.0
            assert policy.wait_idle(10.0)  # the abandoned call has finished before the next check


def test_backend_outage(ata_binary: Path, py_mock: Any, tmp_path: Path) -> None:
    policy, server = py_mock
    extra = ("--backend-timeout-ms", "2000", "--backend-retries", "1")
    with support.ata_serve(f"grpc://{server.target}", tmp_path, *extra) as addr, AtaClient(addr, timeout=20) as c:
        c.wait_until_ready(10)
        images, state, _ = step_inputs(0)
        policy.fail_next("predict", UnavailableError("backend restarting"), times=2)
        with pytest.raises(UnavailableError) as un:
            c.act(images, "pick", state, step=1)
        assert un.value.retryable
        policy.fail_next("predict", UnavailableError("one blip"), times=1)
        assert c.act(images, "pick", state, step=1).actions.shape == (8, 7)  # retried by the middleware


def test_backend_down(ata_binary: Path, tmp_path: Path) -> None:
    """No backend at all: UNAVAILABLE (describe) and NOT_SERVING health."""
    policy = MockPolicy()
    server = BackendServer(policy).start()
    target = server.target
    server.stop(0)  # a port that nothing listens on any more
    with (
        support.ata_serve(f"grpc://{target}", tmp_path, "--backend-retries", "0") as addr,
        AtaClient(addr, timeout=5) as c,
    ):
        assert not c.health("ata.v1.AtaService")
        with pytest.raises(UnavailableError):
            c.describe()
        with pytest.raises(UnavailableError):
            c.wait_until_ready(0.3)


def test_stream_step_deadline_cancels_the_stream(grpc_client: AtaClient, py_mock: Any) -> None:
    policy = py_mock[0]
    images, state, _ = step_inputs(0)
    with grpc_client.stream(attention_freq="never", action_step=-1, timeout=5.0) as st:
        assert st.act(images, "pick", state).guidance.step == 0
        policy.predict_latency_s = 1.0
        try:
            with pytest.raises(DeadlineExceededError, match="the stream was cancelled"):
                st.act(images, "pick", state, timeout=0.2)
        finally:
            policy.predict_latency_s = 0.0
            assert policy.wait_idle(10.0)  # the abandoned call has finished before the next check
        with pytest.raises(DeadlineExceededError):  # the stream is gone: its answers would be out of step
            st.act(images, "pick", state)
    assert st.summary is None


def test_episode_cap(ata_binary: Path, py_mock: Any, tmp_path: Path) -> None:
    """RESOURCE_EXHAUSTED when the episode cap is reached, for StartEpisode and for a new stream."""
    _, server = py_mock
    with support.ata_serve(f"grpc://{server.target}", tmp_path, "--max-episodes", "1") as addr, AtaClient(addr) as c:
        c.wait_until_ready(10)
        assert c.describe().limits.max_episodes == 1
        with c.episode() as ep:
            with pytest.raises(ResourceExhaustedError):
                c.episode()
            with pytest.raises(ResourceExhaustedError):
                c.stream()
        assert ep.summary is not None
        with c.stream() as st:  # the slot is free again
            assert st.id


def test_mock_server_process(ata_binary: Path, tmp_path: Path) -> None:
    """`python -m ata_client.mock_server` behind `ata serve`: unguided steps give mock_actions of the frames sent."""
    from ata_client.types import observation_from_proto, observation_to_proto

    with (
        support.python_backend_process("ata_client.mock_server", tmp_path, name="py-mock") as backend,
        support.ata_serve(f"grpc://{backend}", tmp_path) as addr,
        AtaClient(addr, timeout=20) as c,
    ):
        c.wait_until_ready(10)
        assert c.describe().backend.name == "ata-mock-py"
        with c.stream(attention_freq="once", layer=7) as st:
            for t in range(3):
                images, state, cams = step_inputs(t)
                res = st.act(images, "pick up the red block", state, cams)
                assert res.guidance.applied(Strategy.ATTENTION, "agentview") == (t == 0)
                if t > 0:
                    sent = observation_from_proto(observation_to_proto(images, "pick up the red block", state, cams))
                    np.testing.assert_array_equal(res.actions, mock_actions(sent, 8, 7))


def test_ipc_client_without_the_stream(ata_over_py_mock: dict[str, str], tmp_path: Path) -> None:
    """Over the controller IPC socket: health is whether Describe answers, the gRPC-only stream and
    channel are refused by name, a missing socket is UNAVAILABLE naming it."""
    with AtaClient(ata_over_py_mock["ipc"], timeout=10.0) as c:
        assert c.health()
        with pytest.raises(UnimplementedError, match="Episode stream is gRPC only"):
            c.stream()
        with pytest.raises(InvalidArgumentError, match="no gRPC channel"):
            _ = c.channel
    missing = tmp_path / "none.sock"
    with AtaClient(f"ipc://{missing}", timeout=2.0) as c:
        with pytest.raises(UnavailableError, match=str(missing)):
            c.describe()
        assert not c.health()
    with pytest.raises(ValueError, match="ipc:///absolute/path"):
        AtaClient("ipc://relative.sock")
