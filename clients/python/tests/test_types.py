"""Unit tests: image encoding/decoding, observations, camera params, poses, guidance types, actions, errors."""

from __future__ import annotations

import io
import math

import grpc
import numpy as np
import pytest
import support
from PIL import Image as PILImage

from ata_client import errors
from ata_client.errors import (
    AtaError,
    DeadlineExceededError,
    InternalError,
    InvalidArgumentError,
    NotFoundError,
    UnavailableError,
    UnimplementedError,
    UnknownError,
    error_for_code,
    from_rpc_error,
)
from ata_client.images import decode_image, encode_image
from ata_client.proto import ata_pb2, types_pb2
from ata_client.types import (
    ActResult,
    AxisAngle,
    CameraParams,
    EefPose,
    FailMode,
    GuidanceConfig,
    GuidanceOverrides,
    GuidanceReport,
    ImageTransform,
    Intrinsics,
    Outcome,
    Quaternion,
    RobotState,
    RotationMatrix,
    Strategy,
    actions_from_proto,
    actions_to_proto,
    observation_from_proto,
    observation_to_proto,
)

# ---------------------------------------------------------------------------------------------
# images


def _img(w: int = 32, h: int = 24, seed: int = 0) -> np.ndarray:
    return support.frames(seed, {"x": (w, h)})["x"]


def test_raw_roundtrip_is_exact_and_row_major() -> None:
    img = _img()
    msg = encode_image(img, "raw")
    assert msg.encoding == types_pb2.IMAGE_ENCODING_RAW_RGB8
    assert (msg.width, msg.height) == (32, 24)
    assert msg.data[:3] == bytes(img[0, 0])  # top-left pixel first, RGB
    assert msg.data[3:6] == bytes(img[0, 1])  # then along the row
    out = decode_image(msg)
    assert out.dtype == np.uint8 and out.shape == (24, 32, 3) and out.flags.writeable
    np.testing.assert_array_equal(out, img)


def test_non_contiguous_views_are_encoded_as_seen() -> None:
    img = _img()
    view = img[::-1, ::-1]  # LIBERO's 180-degree rotation
    np.testing.assert_array_equal(decode_image(encode_image(view)), view)


def test_png_is_lossless_and_jpeg_is_close() -> None:
    img = _img(64, 48)
    png = encode_image(img, "png")
    assert png.encoding == types_pb2.IMAGE_ENCODING_PNG and png.data[:4] == b"\x89PNG"
    np.testing.assert_array_equal(decode_image(png), img)
    smooth = np.repeat(np.repeat(img[::8, ::8], 8, 0), 8, 1)
    jpg = encode_image(smooth, "jpeg", quality=95)
    assert jpg.encoding == types_pb2.IMAGE_ENCODING_JPEG and jpg.data[:2] == b"\xff\xd8"
    assert len(jpg.data) < smooth.nbytes
    out = decode_image(jpg)
    assert out.shape == smooth.shape
    assert np.abs(out.astype(int) - smooth.astype(int)).mean() < 6


def test_decoding_follows_the_proto_rules() -> None:
    # gray PNG -> RGB; RGBA -> alpha dropped
    gray = np.arange(12, dtype=np.uint8).reshape(3, 4)
    buf = io.BytesIO()
    PILImage.fromarray(gray).save(buf, format="PNG")
    out = decode_image(types_pb2.Image(encoding=types_pb2.IMAGE_ENCODING_PNG, data=buf.getvalue()))
    assert out.shape == (3, 4, 3) and np.array_equal(out[..., 0], gray) and np.array_equal(out[..., 2], gray)
    rgba = np.zeros((2, 2, 4), dtype=np.uint8)
    rgba[..., 1] = 200
    buf = io.BytesIO()
    PILImage.fromarray(rgba).save(buf, format="PNG")
    out = decode_image(types_pb2.Image(encoding=types_pb2.IMAGE_ENCODING_PNG, data=buf.getvalue()))
    assert out.shape == (2, 2, 3) and int(out[0, 0, 1]) == 200
    # 16-bit PNG rejected
    buf = io.BytesIO()
    PILImage.fromarray(np.full((2, 2), 40000, dtype=np.uint16)).save(buf, format="PNG")
    with pytest.raises(InvalidArgumentError, match="8-bit only"):
        decode_image(types_pb2.Image(encoding=types_pb2.IMAGE_ENCODING_PNG, data=buf.getvalue()), field="f")


@pytest.mark.parametrize(
    ("msg", "match"),
    [
        (types_pb2.Image(width=1, height=1, data=b"abc"), r"^INVALID_ARGUMENT: cam\.encoding: must be"),
        (
            types_pb2.Image(encoding=types_pb2.IMAGE_ENCODING_RAW_RGB8, width=0, height=2, data=b""),
            r"^INVALID_ARGUMENT: cam\.width: must be > 0",
        ),
        (
            types_pb2.Image(encoding=types_pb2.IMAGE_ENCODING_RAW_RGB8, width=2, height=2, data=b"\0" * 11),
            r"^INVALID_ARGUMENT: cam\.data: expected 12 bytes for 2x2 RAW_RGB8, got 11",
        ),
        (
            types_pb2.Image(encoding=types_pb2.IMAGE_ENCODING_JPEG, data=b"not a jpeg"),
            r"^INVALID_ARGUMENT: cam\.data: not a valid JPEG",
        ),
        (
            types_pb2.Image(encoding=types_pb2.IMAGE_ENCODING_PNG, data=b"\x89PNG junk"),
            r"^INVALID_ARGUMENT: cam\.data: not a valid PNG",
        ),
    ],
)
def test_decoding_errors_name_the_field(msg: types_pb2.Image, match: str) -> None:
    with pytest.raises(InvalidArgumentError, match=match) as info:
        decode_image(msg, field="cam")
    assert info.value.code == grpc.StatusCode.INVALID_ARGUMENT


def test_declared_size_must_match_the_file_and_pixel_limit() -> None:
    png = encode_image(_img(8, 6), "png")
    png.width = 9
    with pytest.raises(InvalidArgumentError, match=r"declared 9x6 but the file is 8x6"):
        decode_image(png)
    with pytest.raises(InvalidArgumentError, match=r"exceeds the limit of 40 pixels"):
        decode_image(encode_image(_img(8, 6)), max_pixels=40)


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.zeros((4, 4, 3), dtype=np.float32), "dtype uint8"),
        (np.zeros((4, 4), dtype=np.uint8), r"H x W x 3"),
        (np.zeros((4, 4, 4), dtype=np.uint8), r"H x W x 3"),
        (np.zeros((0, 4, 3), dtype=np.uint8), "empty"),
    ],
)
def test_encoding_rejects_non_rgb8(bad: np.ndarray, match: str) -> None:
    with pytest.raises(InvalidArgumentError, match=match):
        encode_image(bad)
    with pytest.raises(InvalidArgumentError, match="unknown encoding"):
        encode_image(_img(), "webp")  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# cameras, poses, state


def test_intrinsics_from_fovy_is_robosuites() -> None:
    k = Intrinsics.from_fovy(45.0, 256, 128)
    assert k.fx == pytest.approx(0.5 * 128 / math.tan(math.radians(22.5)))
    assert (k.fy, k.cx, k.cy) == (k.fx, 127.5, 63.5)
    assert Intrinsics.from_matrix(k.matrix()) == k


def test_camera_params_conventions() -> None:
    k = Intrinsics(100.0, 100.0, 32.0, 32.0)
    # MuJoCo camera looking down the world -z axis with y up: cam_xmat = identity
    cam = CameraParams.from_mujoco([0.0, 0.0, 2.0], np.eye(3).reshape(-1), 90.0, 64, 64)
    rot = cam.camera_to_world[:3, :3]
    np.testing.assert_allclose(rot @ [0, 0, 1], [0, 0, -1])  # OpenCV z (forward) = world -z
    np.testing.assert_allclose(rot @ [0, 1, 0], [0, -1, 0])  # OpenCV y (down) = world -y
    np.testing.assert_allclose(cam.camera_to_world[:3, 3], [0, 0, 2])
    np.testing.assert_allclose(cam.camera_to_world[3], [0, 0, 0, 1])
    assert cam.intrinsics.fx == pytest.approx(32.0)
    # OpenGL pose = same thing
    gl = np.eye(4)
    gl[:3, 3] = [0, 0, 2]
    np.testing.assert_allclose(CameraParams.from_opengl(k, gl).camera_to_world, cam.camera_to_world)
    # world->camera extrinsics invert to the same camera-to-world
    r_wc = rot.T
    t_wc = -r_wc @ np.array([0, 0, 2.0])
    np.testing.assert_allclose(CameraParams.from_world_to_camera(k, r_wc, t_wc).camera_to_world, cam.camera_to_world)
    # a world point below the camera projects to the principal point
    x_w = np.array([0.0, 0.0, 0.0, 1.0])
    x_c = np.linalg.inv(cam.camera_to_world) @ x_w
    assert x_c[2] == pytest.approx(2.0)
    # proto round trip, row-major 16 values
    cam2 = CameraParams(k, cam.camera_to_world, ImageTransform.ROT180)
    msg = cam2.to_proto()
    assert len(msg.camera_to_world) == 16 and msg.camera_to_world[3] == pytest.approx(0.0)
    assert msg.camera_to_world[11] == pytest.approx(2.0)  # m[2][3]: row-major
    assert msg.image_transform == types_pb2.IMAGE_TRANSFORM_ROT180
    back = CameraParams.from_proto(msg)
    np.testing.assert_allclose(back.camera_to_world, cam2.camera_to_world)
    assert back.image_transform is ImageTransform.ROT180 and back.intrinsics == k
    with pytest.raises(InvalidArgumentError, match="4x4"):
        CameraParams(k, np.eye(3))
    with pytest.raises(InvalidArgumentError, match="finite"):
        CameraParams(k, np.full((4, 4), np.nan))


def test_quaternion_orders_are_explicit() -> None:
    q = Quaternion.from_xyzw([0.1, 0.2, 0.3, 0.9])
    assert (q.x, q.y, q.z, q.w) == (0.1, 0.2, 0.3, 0.9)
    assert Quaternion.from_wxyz([0.9, 0.1, 0.2, 0.3]) == q
    np.testing.assert_allclose(q.as_wxyz(), [0.9, 0.1, 0.2, 0.3])
    with pytest.raises(InvalidArgumentError, match="expected 4 values"):
        Quaternion.from_xyzw([1, 0, 0])


def test_eef_pose_encodings_roundtrip() -> None:
    pos = [0.1, -0.2, 0.3]
    for pose, which in [
        (EefPose.from_quat_xyzw(pos, [0, 0, 0.7071, 0.7071]), "quaternion"),
        (EefPose.from_quat_wxyz(pos, [0.7071, 0, 0, 0.7071]), "quaternion"),
        (EefPose.from_axis_angle(pos, [0, 0, math.pi / 2]), "axis_angle"),
        (EefPose.from_matrix(pos, np.eye(3)), "rotation"),
        (EefPose.from_transform(np.eye(4)), "rotation"),
    ]:
        msg = pose.to_proto()
        assert msg.WhichOneof("orientation") == which
        back = EefPose.from_proto(msg)
        np.testing.assert_allclose(back.position, pose.position)
        assert type(back.orientation) is type(pose.orientation)
    wxyz = EefPose.from_quat_wxyz(pos, [0.5, 0.1, 0.2, 0.3]).to_proto().quaternion
    assert (wxyz.w, wxyz.x, wxyz.y, wxyz.z) == (0.5, 0.1, 0.2, 0.3)
    aa = AxisAngle.from_axis([0, 0, 2.0], 0.5)
    np.testing.assert_allclose(aa.vector, [0, 0, 0.5])
    with pytest.raises(InvalidArgumentError, match="orientation"):
        EefPose(np.zeros(3), [0, 0, 0, 1])  # type: ignore[arg-type]
    with pytest.raises(InvalidArgumentError, match="3x3"):
        RotationMatrix(np.eye(4))
    with pytest.raises(InvalidArgumentError, match="one of quaternion"):
        EefPose.from_proto(types_pb2.EefPose(position=types_pb2.Vec3(x=1)))


def test_robot_state_roundtrip() -> None:
    s = support.robot_state(3)
    s = RobotState(eef=s.eef, gripper=s.gripper, joint_positions=s.joint_positions, extra={"state": [1, 2, 3]})
    back = RobotState.from_proto(s.to_proto())
    np.testing.assert_array_equal(back.gripper, s.gripper)
    np.testing.assert_array_equal(back.joint_positions, s.joint_positions)
    np.testing.assert_array_equal(back.extra["state"], [1, 2, 3])
    assert back.eef is not None and isinstance(back.eef.orientation, AxisAngle)
    assert not RobotState().to_proto().HasField("eef")


def test_observation_roundtrip_keeps_order_params_and_encodings() -> None:
    imgs = support.frames(1, {"wrist": (16, 8), "agentview": (32, 24)})
    cam = support.top_down_camera(32, 24)
    msg = observation_to_proto(imgs, "pick", support.robot_state(0), {"agentview": cam}, encoding={"wrist": "png"})
    assert [c.name for c in msg.cameras] == ["wrist", "agentview"]
    assert msg.cameras[0].image.encoding == types_pb2.IMAGE_ENCODING_PNG
    assert msg.cameras[1].image.encoding == types_pb2.IMAGE_ENCODING_RAW_RGB8
    assert not msg.cameras[0].HasField("params") and msg.cameras[1].HasField("params")
    obs = observation_from_proto(msg)
    assert list(obs.cameras) == ["wrist", "agentview"] and obs.instruction == "pick"
    for n in imgs:
        np.testing.assert_array_equal(obs.image(n), imgs[n])
    params = obs.cameras["agentview"].params
    assert params is not None
    np.testing.assert_allclose(params.camera_to_world, cam.camera_to_world)
    with pytest.raises(InvalidArgumentError, match="no frame from camera 'nope'"):
        obs.image("nope")
    with pytest.raises(InvalidArgumentError, match=r"camera params for \['x'\] but no frame"):
        observation_to_proto(imgs, cameras={"x": cam})
    with pytest.raises(InvalidArgumentError, match="at least one camera"):
        observation_to_proto({})
    msg.cameras[1].name = "wrist"
    with pytest.raises(
        InvalidArgumentError, match=r"^INVALID_ARGUMENT: observation\.cameras\[1\]\.name: camera 'wrist' appears more"
    ):
        observation_from_proto(msg)
    msg.cameras[1].image.data = b"short"
    msg.cameras[1].name = "agentview"
    with pytest.raises(
        InvalidArgumentError, match=r"^INVALID_ARGUMENT: observation\.cameras\[1\]\.image\.data: expected 2304 bytes"
    ):
        observation_from_proto(msg)


# ---------------------------------------------------------------------------------------------
# guidance


def test_overrides_set_only_what_is_given() -> None:
    assert GuidanceOverrides().to_proto() == ata_pb2.GuidanceOverrides()
    m = GuidanceOverrides(attention_freq=3, layer=0, action_step=-1, cameras=[], fail_mode="closed").to_proto()
    assert m.attention_freq == "3" and m.HasField("layer") and m.layer == 0
    assert m.HasField("action_step") and m.action_step == -1
    assert m.HasField("cameras") and list(m.cameras.names) == []  # an empty list is "set"
    assert m.fail_mode == ata_pb2.FAIL_MODE_CLOSED
    assert not m.HasField("preset") and not m.HasField("alpha_deg")
    m = GuidanceOverrides(preset="none", attention_freq="once", alpha_deg=120, z_depth=0.2, blur="first").to_proto()
    assert (m.preset, m.attention_freq, m.alpha_deg, m.z_depth, m.blur) == ("none", "once", 120.0, 0.2, "first")
    with pytest.raises(InvalidArgumentError, match="fail_mode"):
        GuidanceOverrides(fail_mode="sometimes").to_proto()
    with pytest.raises(InvalidArgumentError, match="list of camera names"):
        GuidanceOverrides(cameras="agentview").to_proto()


def test_guidance_config_schedule() -> None:
    g = GuidanceConfig.from_proto(
        ata_pb2.GuidanceConfig(
            preset="p", attention_freq="3", layer=5, action_step=4, cameras=["a"], fail_mode=ata_pb2.FAIL_MODE_OPEN
        )
    )
    assert g.fail_mode is FailMode.OPEN and g.cameras == ("a",)
    assert [g.attention_at(i) for i in range(7)] == [True, False, False, True, False, False, True]
    assert [g.action_at(i) for i in range(6)] == [False, False, False, False, True, False]
    once = GuidanceConfig.from_proto(ata_pb2.GuidanceConfig(attention_freq="once", action_step=-1))
    assert [once.attention_at(i) for i in range(3)] == [True, False, False] and not once.action_at(0)


def test_guidance_report_and_act_result() -> None:
    msg = ata_pb2.ActResponse(
        actions=types_pb2.ActionChunk(horizon=2, dim=3, values=[0, 1, 2, 3, 4, 5]),
        guidance=ata_pb2.GuidanceReport(
            step=7,
            attention_scheduled=True,
            layer=5,
            strategies=[
                ata_pb2.StrategyReport(
                    strategy=ata_pb2.STRATEGY_ATTENTION, camera="a", outcome=ata_pb2.OUTCOME_APPLIED
                ),
                ata_pb2.StrategyReport(
                    strategy=ata_pb2.STRATEGY_ATTENTION,
                    camera="b",
                    outcome=ata_pb2.OUTCOME_FAILED_OPEN,
                    reason_code="probe_timeout",
                    reason="slow",
                ),
            ],
            timings=ata_pb2.StageTimings(probe_us=10, total_us=20),
        ),
        episode_id="ep",
    )
    res = ActResult.from_proto(msg)
    actions, report = res
    assert actions.shape == (2, 3) and actions.dtype == np.float32 and actions[1, 0] == 3
    assert isinstance(report, GuidanceReport) and report.step == 7 and report.layer == 5
    assert report.applied() and report.applied(Strategy.ATTENTION, "a") and not report.applied(Strategy.ATTENTION, "b")
    assert not report.applied(Strategy.ACTION)
    assert report.outcome(Strategy.ATTENTION, "b") is Outcome.FAILED_OPEN
    assert report.outcome(Strategy.ACTION, "a") is None
    assert report.guided_cameras == ["a"]
    assert [s.reason_code for s in report.failed_open] == ["probe_timeout"]
    assert report.timings.total_us == 20 and res.episode_id == "ep"


def test_actions_roundtrip_and_validation() -> None:
    a = np.arange(12, dtype=np.float32).reshape(4, 3) / 7
    chunk = actions_to_proto(a)
    assert (chunk.horizon, chunk.dim) == (4, 3)
    np.testing.assert_array_equal(actions_from_proto(chunk), a)  # float32 exact
    np.testing.assert_array_equal(actions_from_proto(actions_to_proto(a.reshape(-1), 4, 3)), a)
    with pytest.raises(InternalError, match=r"expected shape \(2, 3\)"):
        actions_to_proto(a, 2, 3)
    bad = a.copy()
    bad[1, 2] = np.inf
    with pytest.raises(InternalError, match=r"actions\[1\]\[2\]: must be finite"):
        actions_to_proto(bad)
    with pytest.raises(InternalError, match="5 values for horizon 2 x dim 3"):
        actions_from_proto(types_pb2.ActionChunk(horizon=2, dim=3, values=[0] * 5))


# ---------------------------------------------------------------------------------------------
# errors


class _FakeRpcError(grpc.RpcError):
    def __init__(self, code: grpc.StatusCode, details: str) -> None:
        self._code, self._details = code, details

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details


def test_every_status_code_has_its_class() -> None:
    for code in grpc.StatusCode:
        if code == grpc.StatusCode.OK:
            continue
        e = error_for_code(code, "m")
        assert isinstance(e, AtaError) and e.code == code and e.message == "m"
        assert type(e).CODE == code
        assert error_for_code(int(code.value[0]), "m").code == code  # by number, as StepError.code
        assert str(e) == f"{code.name}: m"


def test_error_classes_are_also_builtin_exceptions() -> None:
    assert isinstance(InvalidArgumentError("x"), ValueError)
    assert isinstance(NotFoundError("x"), LookupError)
    assert isinstance(DeadlineExceededError("x"), TimeoutError)
    assert isinstance(UnavailableError("x"), ConnectionError)
    assert isinstance(UnimplementedError("x"), NotImplementedError)
    assert UnavailableError("x").retryable and not InvalidArgumentError("x").retryable
    assert InvalidArgumentError("x").code_value == 3 and UnavailableError("x").code_value == 14
    assert isinstance(error_for_code(99, "weird"), UnknownError)
    assert error_for_code(0, "ok").code == grpc.StatusCode.UNKNOWN


def test_from_rpc_error() -> None:
    e = from_rpc_error(_FakeRpcError(grpc.StatusCode.INVALID_ARGUMENT, "observation.cameras[0].name: is required"))
    assert isinstance(e, InvalidArgumentError)
    assert e.message == "observation.cameras[0].name: is required"
    assert isinstance(from_rpc_error(_FakeRpcError(grpc.StatusCode.NOT_FOUND, "gone")), NotFoundError)
    assert isinstance(from_rpc_error(grpc.RpcError()), UnknownError)


def test_errors_module_exports() -> None:
    for name in errors.__all__:
        assert hasattr(errors, name)


def test_client_checks_arguments_before_calling() -> None:
    from ata_client.client import AtaClient

    with AtaClient("127.0.0.1:9", timeout=0.5) as c:  # nothing is called: all fail before the network
        with pytest.raises(TypeError, match=r"unknown guidance override\(s\) \['atention_freq'\]"):
            c.episode(atention_freq=3)
        with pytest.raises(TypeError, match="unknown guidance override"):
            c.stream(layr=3)
        with pytest.raises(InvalidArgumentError, match="dtype uint8"):
            c.act({"agentview": np.zeros((4, 4, 3), np.float32)}, step=0)
        with pytest.raises(InvalidArgumentError, match="step: must be >= 0"):
            c.act({"agentview": np.zeros((4, 4, 3), np.uint8)}, step=-1)
        with pytest.raises(InvalidArgumentError, match="episode_id: is required"):
            c.act_in("", {"agentview": np.zeros((4, 4, 3), np.uint8)})
        with pytest.raises(UnavailableError):  # and a call to a closed port maps to UNAVAILABLE
            c.describe()


def test_types_re_exports_the_service_types() -> None:
    from ata_client import service_types, types

    assert set(service_types.__all__) <= set(types.__all__)
    for name in service_types.__all__:
        assert getattr(types, name) is getattr(service_types, name), name
    assert all(hasattr(types, name) for name in types.__all__)
