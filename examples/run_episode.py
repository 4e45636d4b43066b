"""Drives one guided episode through a running `ata serve` with the Python controller client.

Each camera the backend declares gets the example frame (examples/frame.png) resized to its
size; the guided camera also gets the example scene's camera parameters (intrinsics scaled to
that size) and the robot state carries the scene's end-effector pose, so both strategies can
fire. Prints what guidance did on every step and the episode summary.

    .venv/bin/python examples/run_episode.py --address 127.0.0.1:50051 [--steps 12]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image

from ata_client import (
    AtaClient, CameraParams, EefPose, ImageTransform, Intrinsics, RobotState, Strategy,
)

HERE = Path(__file__).resolve().parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--address", default="127.0.0.1:50051")
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--attention-freq", default="4")
    parser.add_argument("--layer", type=int, default=2)
    parser.add_argument("--action-step", type=int, default=5)
    args = parser.parse_args()

    frame = Image.open(HERE / "frame.png").convert("RGB")
    scene = json.loads((HERE / "scene.json").read_text())
    cam = scene["camera"]
    state = RobotState(
        eef=EefPose.from_axis_angle(scene["eef"]["position"], scene["eef"]["axis_angle"]),
        gripper=[0.04, 0.04],
    )

    with AtaClient(args.address, timeout=10.0) as client:
        info = client.describe().backend
        guided = info.cameras[0]
        print(f"backend {info.name}: {info.num_layers} layers, actions {info.action_horizon}x"
              f"{info.action_dim}, cameras {[f'{c.name} {c.width}x{c.height}' for c in info.cameras]}")
        images = {}
        for spec in info.cameras:
            size = (spec.width or frame.width, spec.height or frame.height)
            images[spec.name] = np.asarray(frame.resize(size, Image.BILINEAR))
        sx, sy = images[guided.name].shape[1] / frame.width, images[guided.name].shape[0] / frame.height
        cameras = {guided.name: CameraParams(
            Intrinsics(cam["fx"] * sx, cam["fy"] * sy, cam["cx"] * sx, cam["cy"] * sy),
            np.asarray(cam["camera_to_world"]), ImageTransform[cam["image_transform"].upper()])}

        with client.episode(attention_freq=args.attention_freq, layer=args.layer,
                            action_step=args.action_step, cameras=[guided.name]) as ep:
            print("step  attention  action  first action (3 of dim)        total µs")
            for _ in range(args.steps):
                actions, report = ep.act(images=images, instruction="pick up the red cube",
                                         state=state, cameras=cameras)
                att = "applied" if report.applied(Strategy.ATTENTION) else (
                    "scheduled" if report.attention_scheduled else "-")
                act = "applied" if report.applied(Strategy.ACTION) else (
                    "scheduled" if report.action_scheduled else "-")
                head = np.array2string(actions[0][:3], precision=3, suppress_small=True)
                print(f"{report.step:4d}  {att:9s}  {act:7s} {head:30s} {report.timings.total_us:8d}")
        s = ep.summary
        print(f"summary: {s.steps} steps, {s.guided_steps} guided "
              f"({s.attention_steps} attention, {s.action_steps} action), {s.errors} errors")


if __name__ == "__main__":
    main()
