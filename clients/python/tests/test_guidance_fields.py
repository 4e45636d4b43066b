"""The guidance fields that name strategies as data and the newer settings: ``GuidanceOverrides.background``,
``GuidanceConfig.attention_map`` / ``tool_axis`` / ``per_head``, ``GuidanceReport.scheduled`` and
``EpisodeSummary.strategy_steps`` -- conversion from the proto messages, validation, and the wire encoder.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
import support

from ata_client.client import AtaClient, _overrides
from ata_client.errors import InternalError, InvalidArgumentError
from ata_client.proto import ata_pb2, types_pb2
from ata_client.service_types import _strategy_name
from ata_client.types import (
    ActResult,
    Description,
    EpisodeSummary,
    GuidanceConfig,
    GuidanceOverrides,
    GuidanceReport,
    Strategy,
    StrategyReport,
)
from ata_client.wire import act_request_bytes, parse_act_response

# ---------------------------------------------------------------------------------------------
# strategy names come from the proto enum


def test_strategy_names_are_the_proto_enum_lowercased() -> None:
    names = {v: n.removeprefix("STRATEGY_").lower() for n, v in ata_pb2.Strategy.items()}
    assert {v: _strategy_name(v) for v in names} == names
    assert names[ata_pb2.STRATEGY_ATTENTION] == "attention" and names[ata_pb2.STRATEGY_BLUR] == "blur"
    assert _strategy_name(99) == "99"  # a value these stubs do not know (a newer server)
    # the typed enum agrees with the proto where it names a value (a new proto value falls back to int)
    for member in Strategy:
        assert ata_pb2.Strategy.Value(f"STRATEGY_{member.name}") == member.value
        assert _strategy_name(member) == member.name.lower()


# ---------------------------------------------------------------------------------------------
# overrides.background


def test_overrides_background_is_sent_as_three_values() -> None:
    assert len(GuidanceOverrides().to_proto().background) == 0  # unset: the server's default
    o = GuidanceOverrides(background=[0, 10, 255])
    assert o.background == (0, 10, 255) and hash(o) == hash(GuidanceOverrides(background=(0, 10, 255)))
    assert list(o.to_proto().background) == [0, 10, 255]
    a = GuidanceOverrides(background=np.array([1, 2, 3], dtype=np.uint8))
    assert a.background == (1, 2, 3) and all(type(c) is int for c in a.background)
    assert list(GuidanceOverrides(background=(np.int64(7), 8, 9)).to_proto().background) == [7, 8, 9]
    # with the other fields, and as a keyword argument of episode()/stream()/start_episode()
    ov = _overrides(GuidanceOverrides(preset="none"), {"background": (4, 5, 6)})
    assert ov is not None and ov.preset == "none" and ov.background == (4, 5, 6)
    m = ov.to_proto()
    assert m.preset == "none" and list(m.background) == [4, 5, 6]
    assert ata_pb2.GuidanceOverrides.FromString(m.SerializeToString()) == m


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        ((1, 2), r"overrides\.background: expected three values \[r, g, b\], got 2"),
        ([1, 2, 3, 4], r"overrides\.background: expected three values \[r, g, b\], got 4"),
        ((), r"overrides\.background: expected three values"),
        ((0, 256, 0), r"overrides\.background\[1\]: 256 is not in 0-255"),
        ((0, 0, -1), r"overrides\.background\[2\]: -1 is not in 0-255"),
        ((0.5, 0, 0), r"overrides\.background\[0\]: expected an integer 0-255, got 0\.5"),
        ((0, True, 0), r"overrides\.background\[1\]: expected an integer 0-255, got True"),
        ("rgb", r"overrides\.background: expected three integers \[r, g, b\], got 'rgb'"),
        (128, r"overrides\.background: expected three integers \[r, g, b\], got 128"),
        (np.zeros((3, 1), np.uint8), r"overrides\.background\[0\]: expected an integer 0-255"),
    ],
)
def test_overrides_background_is_checked(bad: Any, match: str) -> None:
    with pytest.raises(InvalidArgumentError, match=match) as e:
        GuidanceOverrides(background=bad)
    assert isinstance(e.value, ValueError) and "background" in str(e.value)
    with pytest.raises(ValueError, match=match):  # the keyword path of the clients
        _overrides(None, {"background": bad})
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(GuidanceOverrides(background=(1, 2, 3)), background=bad)


def test_clients_check_background_before_calling() -> None:
    with AtaClient("127.0.0.1:9", timeout=0.5) as c:  # nothing is called: all fail before the network
        with pytest.raises(ValueError, match=r"overrides\.background\[0\]: 300 is not in 0-255"):
            c.episode(background=(300, 0, 0))
        with pytest.raises(ValueError, match=r"overrides\.background: expected three values"):
            c.stream(background=(1, 2))


# ---------------------------------------------------------------------------------------------
# wire.py: overrides with a background, byte for byte


FRAME = support.frames(11, {"agentview": (8, 6)})["agentview"]


@pytest.mark.parametrize(
    "overrides",
    [
        GuidanceOverrides(background=(0, 10, 255)),
        GuidanceOverrides(preset="none", attention_freq=2, blur="first", background=(200, 201, 202)),
        GuidanceOverrides(background=(0, 0, 0)),
    ],
)
def test_wire_encodes_background_overrides_as_protobuf_does(overrides: GuidanceOverrides) -> None:
    got = act_request_bytes({"agentview": FRAME}, "pick", step=3, overrides=overrides)
    want = ata_pb2.ActRequest(
        observation=types_pb2.Observation(
            cameras=[
                types_pb2.CameraFrame(
                    name="agentview",
                    image=types_pb2.Image(
                        encoding=types_pb2.IMAGE_ENCODING_RAW_RGB8, width=8, height=6, data=FRAME.tobytes()
                    ),
                )
            ],
            instruction="pick",
        ),
        step=3,
        overrides=overrides.to_proto(),
    )
    assert got == want.SerializeToString()
    back = ata_pb2.ActRequest.FromString(got)
    assert back.HasField("overrides") and tuple(back.overrides.background) == overrides.background


# ---------------------------------------------------------------------------------------------
# GuidanceConfig: attention_map, tool_axis, per_head


def test_guidance_config_reports_the_server_settings() -> None:
    g = GuidanceConfig.from_proto(
        ata_pb2.GuidanceConfig(
            preset="p",
            attention_freq="3",
            background=[128, 128, 128],
            attention_map="peaks:2",
            tool_axis=[0.0, -1.0, 0.0],
            per_head=True,
        )
    )
    assert g.attention_map == "peaks:2" and g.per_head is True and g.background == (128, 128, 128)
    assert g.tool_axis == (0.0, -1.0, 0.0) and isinstance(g.tool_axis, tuple)
    assert all(type(v) is float for v in g.tool_axis)
    d = ata_pb2.DescribeResponse(default_guidance=ata_pb2.GuidanceConfig(attention_map="raw", tool_axis=[0, 0, 1]))
    dg = Description.from_proto(d).default_guidance
    assert (dg.attention_map, dg.tool_axis, dg.per_head) == ("raw", (0.0, 0.0, 1.0), False)
    # a server that does not report them
    old = GuidanceConfig.from_proto(ata_pb2.GuidanceConfig(attention_freq="once"))
    assert (old.attention_map, old.tool_axis, old.per_head) == ("", (0.0, 0.0, 0.0), False)
    with pytest.raises(InternalError, match=r"guidance\.tool_axis: expected three values, got 2"):
        GuidanceConfig.from_proto(ata_pb2.GuidanceConfig(tool_axis=[0.0, 1.0]))


# ---------------------------------------------------------------------------------------------
# GuidanceReport.scheduled


def test_report_scheduled_names_the_strategies_in_order() -> None:
    msg = ata_pb2.GuidanceReport(
        step=0,
        attention_scheduled=True,
        action_scheduled=True,
        blur_scheduled=True,
        scheduled=[ata_pb2.STRATEGY_ATTENTION, ata_pb2.STRATEGY_ACTION, ata_pb2.STRATEGY_BLUR],
    )
    r = GuidanceReport.from_proto(msg)
    assert r.scheduled == ("attention", "action", "blur")
    assert r.attention_scheduled and r.action_scheduled and r.blur_scheduled  # the booleans stay
    only_blur = GuidanceReport.from_proto(
        ata_pb2.GuidanceReport(blur_scheduled=True, scheduled=[ata_pb2.STRATEGY_BLUR])
    )
    assert only_blur.scheduled == ("blur",) and not only_blur.attention_scheduled
    assert GuidanceReport.from_proto(ata_pb2.GuidanceReport()).scheduled == ()
    # a strategy the stubs do not know survives as its number (proto3 enums are open)
    unknown: Any = 7
    wire = ata_pb2.GuidanceReport(scheduled=[ata_pb2.STRATEGY_ATTENTION, unknown]).SerializeToString()
    newer = ata_pb2.GuidanceReport.FromString(wire)
    assert GuidanceReport.from_proto(newer).scheduled == ("attention", "7")


def test_strategy_report_names_its_strategy() -> None:
    msg = ata_pb2.GuidanceReport(
        scheduled=[ata_pb2.STRATEGY_ATTENTION, ata_pb2.STRATEGY_BLUR],
        strategies=[
            ata_pb2.StrategyReport(strategy=ata_pb2.STRATEGY_ATTENTION, camera="a", outcome=ata_pb2.OUTCOME_APPLIED),
            ata_pb2.StrategyReport(strategy=ata_pb2.STRATEGY_BLUR, camera="a", outcome=ata_pb2.OUTCOME_APPLIED),
        ],
    )
    r = GuidanceReport.from_proto(msg)
    assert [s.strategy_name for s in r.strategies] == list(r.scheduled) == ["attention", "blur"]
    unknown: Any = 9
    odd = StrategyReport.from_proto(ata_pb2.StrategyReport(strategy=unknown))
    assert odd.strategy == 9 and odd.strategy_name == "9"


def test_report_scheduled_through_the_lazy_reply() -> None:
    m = ata_pb2.ActResponse(
        actions=types_pb2.ActionChunk(horizon=1, dim=2, values=[0.5, 1.5]),
        guidance=ata_pb2.GuidanceReport(step=4, action_scheduled=True, scheduled=[ata_pb2.STRATEGY_ACTION]),
    )
    lazy = parse_act_response(m.SerializeToString())
    assert lazy.guidance.scheduled == ("action",) and lazy.guidance == ActResult.from_proto(m).guidance


# ---------------------------------------------------------------------------------------------
# EpisodeSummary.strategy_steps


def test_summary_strategy_steps_by_name() -> None:
    msg = ata_pb2.EpisodeSummary(
        episode_id="e",
        steps=10,
        attention_steps=4,
        action_steps=1,
        strategy_steps=[
            ata_pb2.StrategySteps(strategy=ata_pb2.STRATEGY_ATTENTION, steps=4),
            ata_pb2.StrategySteps(strategy=ata_pb2.STRATEGY_ACTION, steps=1),
            ata_pb2.StrategySteps(strategy=ata_pb2.STRATEGY_BLUR, steps=2),
        ],
    )
    s = EpisodeSummary.from_proto(msg)
    assert s.strategy_steps == {"attention": 4, "action": 1, "blur": 2}
    assert list(s.strategy_steps) == ["attention", "action", "blur"]  # the order strategies apply
    assert all(type(v) is int for v in s.strategy_steps.values())
    assert (s.attention_steps, s.action_steps) == (4, 1)  # kept
    assert EpisodeSummary.from_proto(ata_pb2.EpisodeSummary(steps=3)).strategy_steps == {}
    end = ata_pb2.EndEpisodeResponse(summary=msg)
    assert EpisodeSummary.from_proto(ata_pb2.EndEpisodeResponse.FromString(end.SerializeToString()).summary) == s
