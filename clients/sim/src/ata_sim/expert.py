"""A scripted expert with privileged state: hover over the target, descend, close, lift.

It reads the target's true position and geometry from the env (not from the image) and
outputs the same 4-number actions a policy does. With ``noise > 0`` it perturbs the approach
(hover height, a small xy offset that it corrects before descending, and Gaussian noise on the
moving axes) so demonstrations are more diverse; grasping itself stays exact. When a grasp
fails (the target does not rise with the gripper) it opens and tries again.
"""

from __future__ import annotations

import numpy as np

from .env import Observation, TabletopEnv
from .scene import TCP_MIN_Z

OPEN, CLOSE = -1.0, 1.0


class ScriptedExpert:
    """``expert.act(obs)`` -> float32 (4,) action for the env's current episode."""

    def __init__(self, env: TabletopEnv, noise: float = 0.0, seed: int = 0) -> None:
        if not 0.0 <= noise <= 1.0:
            raise ValueError(f"noise: must be in [0, 1], got {noise}")
        self.env = env
        self.noise = noise
        self._seed = seed
        self._episode_key: tuple[int, str] | None = None
        self._rng = np.random.default_rng(seed)
        self.phase = "approach"

    def _start_episode(self, obs: Observation) -> None:
        scene = self.env.scene
        self._episode_key = (id(scene), obs.target)
        self._rng = np.random.default_rng([self._seed & 0xFFFFFFFF, self.env.seed & 0xFFFFFFFF])
        self.phase = "approach"
        self._close_steps = 0
        self._lift_start_z = 0.0
        self._hover_extra = float(self._rng.uniform(0.0, 0.04)) * (self.noise > 0)
        self._xy_bias = self._rng.normal(0.0, 0.01, 2) * self.noise
        self.retries = 0

    def act(self, obs: Observation) -> np.ndarray:
        """The next action."""
        scene = self.env.scene  # raises before the first reset
        if self._episode_key != (id(scene), obs.target) or obs.step == 0:
            self._start_episode(obs)
        tgt = scene.target
        p = self.env.object_pos(tgt.name)
        cmd = self.env.commanded_pos
        eef = obs.eef_pos
        grasp_z = max(p[2] - 0.002, TCP_MIN_Z + 0.004)
        hover_z = max(p[2] + tgt.geometry.rest_height + 0.05 + self._hover_extra, grasp_z + 0.04)
        step = self.env.max_delta
        grip = OPEN
        goal = cmd.copy()

        if self.phase == "approach":
            xy_err = np.linalg.norm(p[:2] - eef[:2])
            bias = self._xy_bias if xy_err > 0.03 else np.zeros(2)
            goal = np.array([p[0] + bias[0], p[1] + bias[1], hover_z])
            if eef[2] < hover_z - 0.02 and xy_err > 0.02:  # rise before moving sideways
                goal = np.array([eef[0], eef[1], hover_z])
            if xy_err < 0.004 and abs(eef[2] - hover_z) < 0.015:
                self.phase = "descend"
        if self.phase == "descend":
            goal = np.array([p[0], p[1], grasp_z])
            if abs(eef[2] - grasp_z) < 0.006 and np.linalg.norm(p[:2] - eef[:2]) < 0.006:
                self.phase = "close"
        if self.phase == "close":
            goal = np.array([p[0], p[1], grasp_z])
            grip = CLOSE
            self._close_steps += 1
            if self._close_steps >= 4:
                self.phase = "lift"
                self._lift_start_z = float(eef[2])
        if self.phase == "lift":
            grip = CLOSE
            goal = np.array([eef[0], eef[1], eef[2] + step])
            rose = self.env.rise(tgt.name)
            if eef[2] - self._lift_start_z > 0.03 and rose < 0.01:
                self.phase = "approach"  # the grasp slipped: open and try again
                self._close_steps = 0
                self.retries += 1
                grip = OPEN

        delta = np.clip(goal - cmd, -step, step)
        if self.noise > 0 and self.phase == "approach":
            delta = delta + self._rng.normal(0.0, 0.25 * self.noise * step, 3)
        return np.array([*np.clip(delta, -step, step), grip], dtype=np.float32)


def evaluate(env: TabletopEnv, expert: ScriptedExpert, seeds: range) -> dict[str, float]:
    """Success rate, wrong-object lifts and mean steps of the expert over ``seeds``."""
    ok = wrong = steps = 0
    for seed in seeds:
        obs = env.reset(seed)
        done = False
        info: dict[str, object] = {}
        while not done:
            obs, done, info = env.step(expert.act(obs))
        ok += bool(info["success"])
        wrong += info["lifted"] not in (None, obs.target)
        steps += int(info["step"])  # type: ignore[call-overload]
    n = max(1, len(seeds))
    return {
        "episodes": len(seeds),
        "successes": ok,
        "success_rate": ok / n,
        "wrong_lifts": wrong,
        "mean_steps": steps / n,
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m ata_sim.expert --suite clean --episodes 100``: measure the expert."""
    import argparse
    import time

    from .spec import SpecError, load_suite

    ap = argparse.ArgumentParser(prog="python -m ata_sim.expert", description="Measure the scripted expert.")
    ap.add_argument("--suite", default="clean", help="suite name or spec file")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed-start", type=int, default=0)
    ap.add_argument("--noise", type=float, default=0.0)
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes: must be >= 1, got {args.episodes}")
    try:
        env = TabletopEnv(load_suite(args.suite))
        expert = ScriptedExpert(env, noise=args.noise)
    except (SpecError, ValueError) as exc:
        print(f"error: {exc}")
        return 2
    t0 = time.monotonic()
    r = evaluate(env, expert, range(args.seed_start, args.seed_start + args.episodes))
    print(
        f"expert on {env.spec.name} (noise {args.noise}, "
        f"seeds {args.seed_start}..{args.seed_start + args.episodes - 1}): "
        f"{r['successes']}/{r['episodes']} = {100 * r['success_rate']:.1f} % success, "
        f"{r['wrong_lifts']} wrong-object lifts, {r['mean_steps']:.1f} steps/episode, {time.monotonic() - t0:.1f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
