"""Writes the fuzz seed inputs (fuzz/seeds/TARGET/*): valid and near-valid inputs that start
libFuzzer inside the interesting code instead of at the first length check.

    python fuzz/make_seeds.py fuzz/seeds

Needs Pillow and the ata-client package (both installed by scripts/setup.sh); without them the
observation/image seeds that need them are skipped and the fuzzer starts from the rest.
"""

from __future__ import annotations

import io
import json
import struct
import sys
from pathlib import Path


def image_seed(encoding: int, width: int, height: int, payload: bytes) -> bytes:
    """The image target's input: encoding selector, u16 LE width and height, payload."""
    return bytes([encoding]) + struct.pack("<HH", width, height) + payload


def encoded(fmt: str, width: int, height: int, mode: str = "RGB") -> bytes:
    from PIL import Image

    img = Image.new(mode, (width, height))
    px = img.load()
    for y in range(height):
        for x in range(width):
            v = (x * 37 + y * 11) % 256
            px[x, y] = v if mode == "L" else (v, 255 - v, (v * 3) % 256)[: len(mode)]
    out = io.BytesIO()
    img.save(out, format=fmt)
    return out.getvalue()


def write(d: Path, name: str, data: bytes) -> None:
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def scene_seeds(d: Path, root: Path) -> None:
    example = root / "examples" / "scene.json"
    if example.exists():
        write(d, "example.json", example.read_bytes())
    base = {
        "camera": {
            "fx": 100.0, "fy": 100.0, "cx": 12, "cy": 8,
            "camera_to_world": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
            "image_transform": "flip_h",
        },
        "eef": {"position": [0, 0, 1], "axis_angle": [0, 0, 0]},
        "z_depth": 0.1,
    }
    write(d, "flat.json", json.dumps(base).encode())
    for key, value in [
        ("quaternion_wxyz", [1, 0, 0, 0]),
        ("rotation", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
        ("quaternion_xyzw", [0, 1, 0, 0]),
    ]:
        s = json.loads(json.dumps(base))
        del s["eef"]["axis_angle"]
        s["eef"][key] = value
        s["tool_axis"] = [0, 0, -1]
        s["alpha_deg"] = 90
        write(d, f"{key}.json", json.dumps(s).encode())


def image_seeds(d: Path) -> None:
    write(d, "raw", image_seed(0, 2, 2, bytes(range(12))))
    try:
        write(d, "jpeg", image_seed(1, 8, 8, encoded("JPEG", 8, 8)))
        write(d, "jpeg_gray", image_seed(1, 0, 0, encoded("JPEG", 9, 5, "L")))
        write(d, "png", image_seed(2, 4, 3, encoded("PNG", 4, 3)))
        write(d, "png_rgba", image_seed(2, 0, 0, encoded("PNG", 3, 3, "RGBA")))
        write(d, "png_gray", image_seed(2, 0, 0, encoded("PNG", 5, 2, "L")))
    except ImportError:
        print("make_seeds: Pillow missing, no JPEG/PNG image seeds", file=sys.stderr)


def observation_seeds(d: Path) -> None:
    try:
        from ata_client.proto import types_pb2 as t
    except ImportError:
        print("make_seeds: ata_client missing, no observation seeds", file=sys.stderr)
        return
    obs = t.Observation(instruction="pick up the bowl")
    frame = obs.cameras.add(name="agentview")
    frame.image.encoding = t.IMAGE_ENCODING_RAW_RGB8
    frame.image.width, frame.image.height = 4, 2
    frame.image.data = bytes(range(24))
    frame.params.intrinsics.fx = frame.params.intrinsics.fy = 50.0
    frame.params.intrinsics.cx, frame.params.intrinsics.cy = 2.0, 1.0
    frame.params.camera_to_world.extend([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1])
    frame.params.image_transform = t.IMAGE_TRANSFORM_ROT180
    obs.state.eef.position.x, obs.state.eef.position.y, obs.state.eef.position.z = 0.1, 0, 1
    obs.state.eef.quaternion.w = 1.0
    obs.state.gripper.extend([0.5, 0.5])
    obs.state.joint_positions.extend([0.0] * 7)
    obs.state.extra["force"].values.extend([1.0, 2.0])
    write(d, "full", obs.SerializeToString())
    wrist = obs.cameras.add(name="wrist")
    wrist.image.encoding = t.IMAGE_ENCODING_PNG
    try:
        wrist.image.data = encoded("PNG", 8, 8)
    except ImportError:
        wrist.image.encoding = t.IMAGE_ENCODING_RAW_RGB8
        wrist.image.width = wrist.image.height = 8
        wrist.image.data = bytes(8 * 8 * 3)
    obs.state.eef.ClearField("quaternion")
    obs.state.eef.rotation.row_major.extend([1, 0, 0, 0, 1, 0, 0, 0, 1])
    write(d, "two_cameras", obs.SerializeToString())


def msgpack(v) -> bytes:
    """A minimal msgpack encoder (dict, list, str, bytes, bool, None, int >= 0, float)."""
    if v is None:
        return b"\xc0"
    if v is True or v is False:
        return b"\xc3" if v else b"\xc2"
    if isinstance(v, int):
        return bytes([v]) if v < 128 else b"\xcf" + struct.pack(">Q", v)
    if isinstance(v, float):
        return b"\xcb" + struct.pack(">d", v)
    if isinstance(v, str):
        b = v.encode()
        return (bytes([0xA0 | len(b)]) if len(b) < 32 else b"\xd9" + bytes([len(b)])) + b
    if isinstance(v, bytes):
        return b"\xc6" + struct.pack(">I", len(v)) + v
    if isinstance(v, list):
        return b"\xdc" + struct.pack(">H", len(v)) + b"".join(msgpack(x) for x in v)
    if isinstance(v, dict):
        items = b"".join(msgpack(k) + msgpack(x) for k, x in v.items())
        return b"\xde" + struct.pack(">H", len(v)) + items
    raise TypeError(type(v))


def ndarray(dtype: str, shape: list, data: bytes) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def openpi_seeds(d: Path) -> None:
    image = ndarray("|u1", [4, 4, 3], bytes(range(48)))
    state = ndarray("<f4", [8], struct.pack("<8f", 0.1, 0.0, 1.0, 0.0, 0.0, 0.0, 0.5, 0.5))
    obs = {"observation/image": image, "observation/state": state, "prompt": "pick up the bowl"}
    write(d, "libero", msgpack(obs))
    obs["observation/wrist_image"] = ndarray("|u1", [2, 2, 3], bytes(12))
    obs["observation/state"] = [0.1, 0.0, 1.0, 0.0, 0.0, 0.0, 0.5, 0.5]
    write(d, "libero_wrist_list_state", msgpack(obs))
    write(d, "not_a_dict", msgpack([None, None, None]))


def replies_seeds(d: Path) -> None:
    try:
        from ata_client.proto import backend_pb2 as b
    except ImportError:
        print("make_seeds: ata_client missing, no backend reply seeds", file=sys.stderr)
        return
    info = b.BackendInfo(name="m", version="1", num_layers=4, action_dim=7, action_horizon=2)
    cam = info.cameras.add(name="agentview", width=224, height=224, required=True)
    cam.tokens.grid_rows, cam.tokens.grid_cols, cam.tokens.token_offset = 16, 16, 1
    write(d, "info", b"\x00" + info.SerializeToString())
    att = b.AttentionResponse()
    a = att.cameras.add(camera="agentview", heads=2, grid_rows=4, grid_cols=4)
    a.values.extend([float(i % 5) for i in range(32)])
    write(d, "attention", b"\x01" + att.SerializeToString())
    pred = b.PredictResponse()
    pred.actions.horizon, pred.actions.dim = 2, 7
    pred.actions.values.extend([0.0] * 14)
    write(d, "predict", b"\x02" + pred.SerializeToString())


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "fuzz/seeds")
    root = Path(__file__).resolve().parent.parent
    scene_seeds(out / "scene", root)
    image_seeds(out / "image")
    observation_seeds(out / "observation")
    openpi_seeds(out / "openpi")
    replies_seeds(out / "replies")


if __name__ == "__main__":
    main()
