"""Demo collector: the scripted expert's successful LIBERO episodes as npz, ``python -m ata_libero.collect``.

    python -m ata_libero.collect --suite libero_spatial --tasks 0:10 --inits 0:50 --out out/libero/demos

One file per episode, ``<suite>_t<task>_i<init>.npz`` (``np.savez_compressed``, no pickle), with
what a VLA trained for LIBERO is given: ``agentview`` and ``wrist`` (T, H, W, 3) uint8 as the
model sees them (``img[::-1, ::-1]``), ``state`` (T, 8) float32 (eef pos + axis-angle + gripper
qpos), ``action`` (T, 7) float32 (OSC_POSE, gripper -1 open / +1 closed), ``eef_pos``,
``eef_quat_xyzw`` (T, 3/4), ``instruction`` (str), ``suite``, ``task_id``, ``init``, and the
agentview camera at that resolution (``agentview_intrinsics`` fx, fy, cx, cy;
``agentview_camera_to_world`` 4x4, OpenCV axes; ``image_transform`` ``flip_h``). Failed
episodes are not written (``index.json`` lists every attempt).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from .env import camera_model, load_task, make_env, model_frame, parse_range, state_vector
from .expert import run_expert_episode

__all__ = ["main", "save_episode"]


def save_episode(path: Path, frames: list[dict[str, Any]], meta: dict[str, Any], camera: Any) -> None:
    """Write one recorded episode (see the module doc)."""
    obs = [f["obs"] for f in frames]
    np.savez_compressed(
        path,
        agentview=np.stack([model_frame(o["agentview_image"]) for o in obs]),
        wrist=np.stack([model_frame(o["robot0_eye_in_hand_image"]) for o in obs]),
        state=np.stack([state_vector(o) for o in obs]),
        action=np.asarray([f["action"] for f in frames], dtype=np.float32),
        eef_pos=np.stack([o["robot0_eef_pos"] for o in obs]).astype(np.float32),
        eef_quat_xyzw=np.stack([o["robot0_eef_quat"] for o in obs]).astype(np.float32),
        instruction=np.asarray(meta["instruction"]), suite=np.asarray(meta["suite"]),
        task_id=np.asarray(meta["task_id"]), init=np.asarray(meta["init"]),
        agentview_intrinsics=np.asarray([camera.fx, camera.fy, camera.cx, camera.cy]),
        agentview_camera_to_world=camera.camera_to_world, image_transform=np.asarray(camera.image_transform),
    )


def main(argv: list[str] | None = None) -> int:
    """Collect demos (see the module doc)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--tasks", default="0:10")
    ap.add_argument("--inits", default="0:10")
    ap.add_argument("--resolution", type=int, default=128, help="render size (OpenVLA/openpi evaluate at 256)")
    ap.add_argument("--fast-render", action="store_true")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    index = []
    t0 = time.monotonic()
    for tid in parse_range(args.tasks):
        task = load_task(args.suite, tid)
        env = make_env(task, args.resolution, fast_render=args.fast_render)
        for init in parse_range(args.inits):
            r = run_expert_episode(env, task, init, record=True)
            name = f"{args.suite}_t{tid}_i{init}.npz"
            if r["success"]:
                cam = camera_model(env, "agentview", args.resolution, args.resolution, "flip_h")
                meta = {"instruction": task.language, "suite": args.suite, "task_id": tid, "init": init}
                save_episode(args.out / name, r["frames"], meta, cam)
            index.append({"file": name if r["success"] else None, "task_id": tid, "init": init,
                          "success": r["success"], "steps": r["steps"]})
            print(f"{args.suite} task {tid} init {init}: {'saved' if r['success'] else 'failed'} "
                  f"({r['steps']} steps, {r['wall_s']:.1f} s)", file=sys.stderr, flush=True)
        env.close()
    (args.out / "index.json").write_text(json.dumps({"suite": args.suite, "episodes": index,
                                                     "wall_s": round(time.monotonic() - t0, 1)}, indent=1))
    ok = sum(e["success"] for e in index)
    print(f"{ok}/{len(index)} episodes saved to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
