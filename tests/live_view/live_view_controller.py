"""A gRPC controller for the live view tests: the example frame and scene, so attention and
action guidance both fire (the pattern of examples/run_episode.py)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from ata_client import (
    AtaClient,
    CameraParams,
    EefPose,
    ImageTransform,
    Intrinsics,
    RobotState,
)
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class Inputs:
    """One observation's inputs for `Episode.act`."""

    images: dict[str, np.ndarray]
    state: RobotState
    cameras: dict[str, CameraParams]

    def kwargs(self) -> dict[str, Any]:
        return {"images": self.images, "instruction": "pick up the red cube", "state": self.state,
                "cameras": self.cameras}


def inputs(client: AtaClient) -> Inputs:
    """Frames for every backend camera; calibration for the first (guided) one."""
    frame = Image.open(ROOT / "examples" / "frame.png").convert("RGB")
    scene = json.loads((ROOT / "examples" / "scene.json").read_text())
    cam = scene["camera"]
    info = client.describe().backend
    images = {c.name: np.asarray(frame.resize((c.width or frame.width, c.height or frame.height)))
              for c in info.cameras}
    guided = info.cameras[0].name
    cameras = {guided: CameraParams(Intrinsics(cam["fx"], cam["fy"], cam["cx"], cam["cy"]),
                                    np.asarray(cam["camera_to_world"]),
                                    ImageTransform[cam["image_transform"].upper()])}
    state = RobotState(eef=EefPose.from_axis_angle(scene["eef"]["position"], scene["eef"]["axis_angle"]),
                       gripper=[0.04, 0.04])
    return Inputs(images, state, cameras)
