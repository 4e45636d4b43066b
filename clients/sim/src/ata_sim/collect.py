"""Collect scripted-expert demonstrations as .npz files (no pickle).

    python -m ata_sim.collect --suite clean --episodes 500 --seed-start 0 --out out/sim/demos/clean

One file per episode, ``episode_<seed:06d>.npz``, with

- ``images``  (T, H, W, 3) uint8, the front camera, top row first (the frame before each action)
- ``states``  (T, 8) float32: eef_pos 3, eef_quat_xyzw 4, gripper opening 1
- ``actions`` (T, 4) float32: dx, dy, dz, gripper (the expert's action after that frame)
- ``instruction`` str, ``target`` str, ``suite`` str, ``seed`` int64, ``success`` bool
- ``camera_K`` (3, 3) and ``cam_to_world`` (4, 4) float64 of the front camera (OpenCV axes)
- ``wrist_images`` (T, H, W, 3) uint8 when ``--wrist`` is given

plus ``manifest.json`` listing every episode tried (seed, steps, success, file or null).
Failed expert episodes are skipped (recorded in the manifest only) unless ``--keep-failed``.
Load with ``np.load(path)`` (``allow_pickle`` stays False: strings are stored as numpy unicode).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .env import TabletopEnv
from .expert import ScriptedExpert
from .spec import SpecError, load_suite


def run_episode(env: TabletopEnv, expert: ScriptedExpert, seed: int) -> dict[str, np.ndarray]:
    """Roll out the expert on ``seed``; returns the arrays of one episode file."""
    obs = env.reset(seed)
    images, wrist, states, actions = [], [], [], []
    done = False
    info: dict[str, object] = {"success": False}
    while not done:
        act = expert.act(obs)
        images.append(obs.image)
        if obs.wrist_image is not None:
            wrist.append(obs.wrist_image)
        states.append(obs.state())
        actions.append(act)
        obs, done, info = env.step(act)
    cam = obs.camera
    out = {
        "images": np.stack(images),
        "states": np.stack(states).astype(np.float32),
        "actions": np.stack(actions).astype(np.float32),
        "instruction": np.array(obs.instruction),
        "target": np.array(obs.target),
        "suite": np.array(env.spec.name),
        "seed": np.array(seed, dtype=np.int64),
        "success": np.array(bool(info["success"])),
        "camera_K": cam.intrinsics(),
        "cam_to_world": cam.cam_to_world.copy(),
    }
    if wrist:
        out["wrist_images"] = np.stack(wrist)
    return out


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    ap = argparse.ArgumentParser(
        prog="python -m ata_sim.collect",
        description="Collect scripted-expert demonstrations as .npz files (no pickle).",
    )
    ap.add_argument("--suite", default="clean", help="suite name (clean, clutter, unseen) or spec file")
    ap.add_argument("--episodes", type=int, required=True, help="number of seeds to try")
    ap.add_argument("--seed-start", type=int, default=0, help="first seed; seeds are consecutive")
    ap.add_argument("--out", type=Path, required=True, help="output directory (created)")
    ap.add_argument("--image-size", type=int, default=None, help="square image size (default: the suite's)")
    ap.add_argument("--noise", type=float, default=0.3, help="expert approach noise in [0, 1] (default 0.3)")
    ap.add_argument("--wrist", action="store_true", help="also record the wrist camera")
    ap.add_argument("--keep-failed", action="store_true", help="also save episodes the expert failed")
    ap.add_argument("--quiet", action="store_true", help="only the final line")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes: must be >= 1, got {args.episodes}")
    if args.seed_start < 0:
        ap.error(f"--seed-start: must be >= 0, got {args.seed_start}")
    try:
        spec = load_suite(args.suite)
        env = TabletopEnv(spec, image_size=args.image_size, wrist_camera=args.wrist)
        expert = ScriptedExpert(env, noise=args.noise, seed=args.seed_start)
    except (SpecError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    episodes = []
    ok = saved = 0
    t0 = time.monotonic()
    for i in range(args.episodes):
        seed = args.seed_start + i
        ep = run_episode(env, expert, seed)
        success = bool(ep["success"])
        ok += success
        fname = None
        if success or args.keep_failed:
            fname = f"episode_{seed:06d}.npz"
            np.savez_compressed(args.out / fname, **ep)  # type: ignore[arg-type]
            saved += 1
        episodes.append(
            {
                "seed": seed,
                "steps": len(ep["actions"]),
                "success": success,
                "file": fname,
                "instruction": str(ep["instruction"]),
            }
        )
        if not args.quiet and ((i + 1) % 25 == 0 or i + 1 == args.episodes):
            el = time.monotonic() - t0
            print(
                f"collect {spec.name}: {i + 1}/{args.episodes} episodes, {ok} ok, {i + 1 - ok} failed, {el:.1f} s",
                file=sys.stderr,
                flush=True,
            )
    wall = time.monotonic() - t0
    manifest = {
        "suite": spec.name,
        "spec": spec.source,
        "image_size": env.image_size,
        "noise": args.noise,
        "seed_start": args.seed_start,
        "episodes_tried": args.episodes,
        "successes": ok,
        "saved": saved,
        "wall_s": round(wall, 2),
        "episodes": episodes,
    }
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    env.close()
    print(
        f"collect {spec.name}: {ok}/{args.episodes} expert successes ({100.0 * ok / args.episodes:.1f} %), "
        f"saved {saved} episodes to {args.out} in {wall:.1f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
