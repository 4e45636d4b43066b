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


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "fuzz/seeds")
    root = Path(__file__).resolve().parent.parent
    scene_seeds(out / "scene", root)
    image_seeds(out / "image")
    observation_seeds(out / "observation")


if __name__ == "__main__":
    main()
