"""Unit checks of the LIBERO conventions (no rendering)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ata_libero.env import MAX_STEPS, CameraModel, base_suite, quat2axisangle
from ata_libero.evaluate import arm_overrides, postprocess, preset_for


def test_quat2axisangle_matches_robosuite_convention() -> None:
    # 90 degrees about z, xyzw
    q = [0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)]
    np.testing.assert_allclose(quat2axisangle(q), [0.0, 0.0, math.pi / 2], atol=1e-12)
    np.testing.assert_array_equal(quat2axisangle([0, 0, 0, 1]), np.zeros(3))


def test_suites_presets_and_limits() -> None:
    assert base_suite("libero_spatial_with_mug") == "libero_spatial"
    assert base_suite("libero_10_swap") == "libero_10"
    assert MAX_STEPS["libero_object"] == 280 and MAX_STEPS["libero_10"] == 520
    assert preset_for("openvla", "libero_object_lan") == "openvla-libero-object"
    assert preset_for("pi0fast", "libero_10") == "pi0fast-libero-10"
    with pytest.raises(ValueError):
        base_suite("rlbench")


def test_arms_are_the_papers_table() -> None:
    p = "openvla-libero-spatial"
    assert arm_overrides("ata", p, 0) == {"preset": p, "fail_mode": "open"}
    assert arm_overrides("baseline", p, 0)["attention_freq"] == "never"
    assert arm_overrides("attn", p, 0)["action_step"] == -1
    assert arm_overrides("act", p, 0)["attention_freq"] == "never"
    assert arm_overrides("attn_star", p, 0)["attention_freq"] == "once"
    assert arm_overrides("randomblur", p, 7, 0.2)["blur"] == "random:0.2:7"


def test_openvla_gripper_is_binarised_and_inverted() -> None:
    assert postprocess([0, 0, 0, 0, 0, 0, 0.9], "openvla")[6] == -1.0  # OpenVLA 1 = open -> env -1
    assert postprocess([0, 0, 0, 0, 0, 0, 0.1], "openvla")[6] == 1.0
    assert postprocess([2, 0, 0, 0, 0, 0, 0.5], "raw")[:1] == [1.0]


def test_flip_h_is_a_left_right_mirror() -> None:
    cam = CameraModel(100.0, 100.0, 63.5, 63.5, 128, 128, np.eye(4), "flip_h")
    u, v, z = cam.project([0.1, 0.2, 1.0])
    assert (u, v, z) == pytest.approx((127 - (10 + 63.5), 20 + 63.5, 1.0))


def test_libero_pro_suites_expand() -> None:
    from ata_libero.env import expand_suites

    pro = expand_suites("pro:libero_spatial")
    assert pro[:4] == ["libero_spatial_swap", "libero_spatial_object", "libero_spatial_lan", "libero_spatial_task"]
    assert "libero_spatial_with_mug" in pro and "libero_spatial_with_red_box" in pro
    assert expand_suites("libero_object,libero_object_with_*_stick") == [
        "libero_object", "libero_object_with_blue_stick", "libero_object_with_diffpos_stick",
        "libero_object_with_red_stick"]
    with pytest.raises(ValueError):
        expand_suites("libero_nothing")
