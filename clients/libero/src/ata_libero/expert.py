"""Scripted expert on privileged state for LIBERO-Spatial and LIBERO-Object: ``python -m ata_libero.expert``.

    python -m ata_libero.expert --suites libero_spatial,libero_object --tasks 0:10 --inits 0:5

It reads what a policy cannot: object poses and shapes (every geom of the target and of the place
object, meshes included, as a point cloud in the world frame), and drives the OSC_POSE arm the
way a VLA would, through ``env.step`` with 7-dim actions (``a[:3] = clip(12 (goal - eef), -1, 1)``,
1.0 = 5 cm per step; the orientation held at its start; gripper -1 open, +1 closed). The grasp:
LIBERO-Spatial's bowls by the rim on the side along the fingers' closing axis (world y) with more
clearance; LIBERO-Object's objects at their centre, a little below their top. The place: the
target's centre over the place object's (plate, basket), released just above it. Episodes run
from the official init states, with the wait steps and the paper's limits; success is LIBERO's
own check. Prints the per-task success table (Markdown) and writes it with ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .env import LiberoTask, expand_suites, load_task, make_env, parse_range, reset_to

__all__ = ["ScriptedExpert", "main", "object_points", "run_expert_episode", "targets"]

FloatArray = npt.NDArray[np.float64]
_MESH, _BOX, _CYL, _SPHERE, _CAPSULE, _ELLIPSOID = 7, 6, 5, 2, 3, 4  # mujoco.mjtGeom


def _subtree_geoms(model: Any, root: int) -> list[int]:
    parent = np.asarray(model.body_parentid)
    inside = {root}
    for b in range(root + 1, len(parent)):
        if int(parent[b]) in inside:
            inside.add(b)
    body = np.asarray(model.geom_bodyid)
    return [g for g in range(model.ngeom) if int(body[g]) in inside]


def object_points(env: Any, name: str) -> FloatArray:
    """World-frame points on every geom of object ``name`` (mesh vertices, primitive corners)."""
    sim = env.sim
    model, data = sim.model._model, sim.data._data
    objs = {**getattr(env.env, "fixtures_dict", {}), **env.env.objects_dict}
    root = sim.model.body_name2id(objs[name].root_body)
    pts = []
    for g in _subtree_geoms(model, root):
        t, size = int(model.geom_type[g]), np.asarray(model.geom_size[g])
        if t == _MESH:
            m = int(model.geom_dataid[g])
            a, n = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
            local = np.asarray(model.mesh_vert[a : a + n], dtype=np.float64)
        elif t == _BOX:
            local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size
        elif t in (_CYL, _CAPSULE):
            ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
            hz = size[1] + (size[0] if t == _CAPSULE else 0.0)
            ring = np.stack([size[0] * np.cos(ang), size[0] * np.sin(ang)], axis=1)
            local = np.concatenate([np.c_[ring, np.full(16, z)] for z in (-hz, hz)])
        elif t in (_SPHERE, _ELLIPSOID):
            r = size if t == _ELLIPSOID else np.full(3, size[0])
            local = np.concatenate([np.diag(r), -np.diag(r)])
        else:
            continue
        pts.append(np.asarray(data.geom_xpos[g]) + local @ np.asarray(data.geom_xmat[g]).reshape(3, 3).T)
    if not pts:
        raise ValueError(f"object {name!r} has no geoms")
    return np.concatenate(pts)


def targets(env: Any) -> tuple[str, str]:
    """(object to pick, object to place it on/in): ``env.obj_of_interest``, or for LIBERO-PRO suites
    (which leave it empty) the BDDL goal ``(on|in TARGET PLACE[_contain_region])``."""
    ooi = list(getattr(env, "obj_of_interest", []) or [])
    if len(ooi) >= 2:
        return str(ooi[0]), str(ooi[1])
    objects = {**getattr(env.env, "fixtures_dict", {}), **env.env.objects_dict}
    for pred in env.env.parsed_problem.get("goal_state", []):
        if len(pred) == 3 and str(pred[0]).lower() in ("on", "in"):
            place = str(pred[2])
            for suffix in ("_contain_region", "_top_region", "_region"):
                if place.endswith(suffix) and place[: -len(suffix)] in objects:
                    place = place[: -len(suffix)]
            if str(pred[1]) in objects and place in objects:
                return str(pred[1]), place
    raise ValueError(f"no pick-and-place goal in {env.env.parsed_problem.get('goal_state')}")


def _quat_to_mat(q: npt.ArrayLike) -> FloatArray:
    x, y, z, w = np.asarray(q, dtype=np.float64)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _rot_z(yaw: float) -> FloatArray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotvec(r: FloatArray) -> FloatArray:
    angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2)))
    if angle < 1e-9:
        return np.zeros(3)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return v * angle / (2 * math.sin(angle))  # type: ignore[no-any-return]


class ScriptedExpert:
    """Pick the task's target (``env.obj_of_interest[0]``) and place it on/in the other."""

    GAIN = 12.0

    def __init__(self, env: Any, obs: dict[str, Any], suite: str) -> None:
        self.env, self.suite = env, suite
        self.r0 = _quat_to_mat(obs["robot0_eef_quat"])
        target, place = targets(env)
        tp, pp = object_points(env, target), object_points(env, place)
        self.t_centre = (tp[:, :2].min(0) + tp[:, :2].max(0)) / 2
        self.t_top, self.t_bottom = float(tp[:, 2].max()), float(tp[:, 2].min())
        self.p_centre = (pp[:, :2].min(0) + pp[:, :2].max(0)) / 2
        self.p_top = float(pp[:, 2].max())
        names = [n for n in env.env.objects_dict if n != target]
        names += list(getattr(env.env, "fixtures_dict", {}))
        obstacles = np.concatenate([self._points(n) for n in names]) if names else np.zeros((0, 3))
        h = self.t_top - self.t_bottom
        cands: list[tuple[FloatArray, int]] = []  # (offset from the centre, axis the fingers close along)
        if "spatial" in suite:  # a bowl: pinch its wall, at a rim point along the closing axis
            self.grasp_z = self.t_top - 0.02
            for axis in (1, 0):
                r = float(np.max(np.abs(tp[:, axis] - self.t_centre[axis]))) - 0.012
                for sgn in (1.0, -1.0):
                    off = np.zeros(2)
                    off[axis] = sgn * r
                    cands.append((off, axis))
        else:  # LIBERO-Object: below the top (tall ones at 60 % of their height), anywhere along the free axis
            self.grasp_z = self.t_bottom + 0.6 * h if h > 0.08 else max(self.t_top - 0.035, self.t_bottom + 0.012)
            ext = tp[:, :2].max(0) - tp[:, :2].min(0)
            for axis in (1, 0):
                if ext[axis] > self.OPENING:
                    continue
                reach = max(0.0, ext[1 - axis] / 2 - 0.015)
                for shift in (0.0, -reach / 2, reach / 2, -reach, reach):
                    off = np.zeros(2)
                    off[1 - axis] = shift
                    cands.append((off, axis))
        if not cands:
            cands = [(np.zeros(2), 1)]
        scored = [(self._clearance(self.t_centre + off, axis, obstacles) - 0.1 * float(np.abs(off).sum())
                   * ("spatial" not in suite) - 0.001 * (axis == 0), i) for i, (off, axis) in enumerate(cands)]
        best = cands[max(scored)[1]]
        self.offset = best[0]
        self.r0 = _rot_z(0.0 if best[1] == 1 else math.pi / 2) @ self.r0
        near = obstacles[np.linalg.norm(obstacles[:, :2] - (self.t_centre + self.offset), axis=1) < 0.15]
        self.safe_z = max(self.grasp_z + 0.10, float(near[:, 2].max()) + 0.07 if len(near) else 0.0)
        self.below = self.grasp_z - self.t_bottom  # how far the object hangs below the grasp point

    #: The hand's footprint around the grasp point: half-length along the fingers' closing axis, half-width.
    HAND = (0.105, 0.035)
    #: Widest the open fingers take with a margin (m).
    OPENING = 0.07

    def _points(self, name: str) -> FloatArray:
        return object_points(self.env, name)

    def _clearance(self, c: FloatArray, close_axis: int, obstacles: FloatArray) -> float:
        """Smallest xy distance (negative: overlap) from obstacle points to the hand's footprint (points
        above the fingers) and the fingers' (points at grasp height) around grasp point ``c``; capped at 3 cm."""
        worst = 0.03
        for (along, across), z_min in ((self.HAND, self.grasp_z + 0.03), ((0.05, 0.012), self.grasp_z - 0.015)):
            pts = obstacles[obstacles[:, 2] > z_min, :2]
            if not len(pts):
                continue
            half = np.array([across, across])
            half[close_axis] = along
            d = np.abs(pts - c)
            gap = np.maximum(d - half, 0.0)
            inside = np.all(d < half, axis=1)
            dist = np.where(inside, -np.min(half - d, axis=1), np.hypot(gap[:, 0], gap[:, 1]))
            worst = min(worst, float(dist.min()))
        return worst

    def _action(self, obs: dict[str, Any], goal: FloatArray, grip: float) -> list[float]:
        a = np.zeros(7)
        a[:3] = np.clip(self.GAIN * (goal - obs["robot0_eef_pos"]), -1.0, 1.0)
        err = _rotvec(self.r0 @ _quat_to_mat(obs["robot0_eef_quat"]).T)
        a[3:6] = np.clip(1.6 * err, -1.0, 1.0)
        a[6] = grip
        return [float(x) for x in a]

    def plan(self) -> list[tuple[Callable[[dict[str, Any]], FloatArray], float, float, int]]:
        """Phases: (goal from obs, gripper, tolerance m (0: run the step count), max steps)."""
        gxy = self.t_centre + self.offset
        g = np.array([*gxy, self.grasp_z])
        lift = max(self.p_top, self.t_top) + self.below + 0.10
        pxy = self.p_centre + self.offset
        drop = self.p_top + self.below + (0.015 if "spatial" in self.suite else 0.03)
        return [
            (lambda o: np.array([*o["robot0_eef_pos"][:2], self.safe_z]), -1.0, 0.02, 30),
            (lambda o: np.array([*gxy, self.safe_z]), -1.0, 0.015, 60),
            (lambda o: np.array([*gxy, self.grasp_z + 0.05]), -1.0, 0.012, 40),
            (lambda o: g, -1.0, 0.006, 40),
            (lambda o: g, 1.0, 0.0, 12),
            (lambda o: np.array([*gxy, lift]), 1.0, 0.02, 50),
            (lambda o: np.array([*pxy, lift]), 1.0, 0.015, 60),
            (lambda o: np.array([*pxy, drop]), 1.0, 0.008, 40),
            (lambda o: np.array([*pxy, drop]), -1.0, 0.0, 10),
            (lambda o: np.array([*pxy, drop + 0.10]), -1.0, 0.0, 40),
        ]

    def actions(self, obs_fn: Callable[[], dict[str, Any]]) -> Any:
        """Yield actions until the plan ends; ``obs_fn`` returns the latest observation."""
        for goal_fn, grip, tol, limit in self.plan():
            for _ in range(limit):
                o = obs_fn()
                goal = goal_fn(o)
                err = goal - o["robot0_eef_pos"]
                if abs(goal[2] - self.safe_z) < 1e-9:  # the approach at the safe height: the arm may not reach its z
                    err[2] = max(0.0, err[2] - 0.03) if err[2] > 0 else err[2]
                if tol > 0 and float(np.linalg.norm(err)) < tol:
                    break
                yield self._action(o, goal, grip)


def run_expert_episode(env: Any, task: LiberoTask, init: int, record: bool = False) -> dict[str, Any]:
    """One expert episode; with ``record``, the observations and actions (for the demo collector)."""
    t0 = time.monotonic()
    obs = reset_to(env, task, init)
    latest = {"obs": obs}
    expert = ScriptedExpert(env, obs, task.suite)
    steps, success = 0, False
    frames: list[dict[str, Any]] = []
    for a in expert.actions(lambda: latest["obs"]):
        if record:
            frames.append({"obs": latest["obs"], "action": a})
        latest["obs"], _, _, _ = env.step(a)
        steps += 1
        if env.check_success():
            success = True
            break
        if steps >= task.max_steps:
            break
    return {"suite": task.suite, "task_id": task.task_id, "init": init, "success": success, "steps": steps,
            "wall_s": time.monotonic() - t0, "frames": frames}


def main(argv: list[str] | None = None) -> int:
    """Expert success per task (see the module doc)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suites", default="libero_spatial,libero_object")
    ap.add_argument("--tasks", default="0:10")
    ap.add_argument("--inits", default="0:5")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    from ata_sim.report import wilson

    rows: list[dict[str, Any]] = []
    skipped: list[str] = []
    t_all = time.monotonic()
    for suite in expand_suites(args.suites):
        for tid in parse_range(args.tasks):
            task = load_task(suite, tid)
            try:
                env = make_env(task, render=False)
            except (OSError, ValueError) as err:  # e.g. a LIBERO-PRO asset the package lacks
                print(f"{suite} task {tid}: not runnable: {type(err).__name__}: {err}", file=sys.stderr)
                skipped.append(f"{suite} task {tid}: {type(err).__name__}: {err}")
                continue
            for init in parse_range(args.inits):
                r = run_expert_episode(env, task, init)
                r.pop("frames")
                rows.append({**r, "language": task.language})
                print(f"{suite} task {tid} init {init}: {'ok' if r['success'] else 'FAIL'} "
                      f"({r['steps']} steps, {r['wall_s']:.1f} s)", file=sys.stderr, flush=True)
            env.close()
    lines = ["| suite | task | language | success | [95 %] | mean steps (ok) |", "|" + "---|" * 6]
    for suite in dict.fromkeys(r["suite"] for r in rows):
        tot = [r for r in rows if r["suite"] == suite]
        for tid in dict.fromkeys(r["task_id"] for r in tot):
            rs = [r for r in tot if r["task_id"] == tid]
            k = sum(r["success"] for r in rs)
            lo, hi = wilson(k, len(rs))
            st = [r["steps"] for r in rs if r["success"]]
            lines.append(f"| {suite} | {tid} | {rs[0]['language']} | {k}/{len(rs)} | "
                         f"[{100 * lo:.0f}, {100 * hi:.0f}] | {np.mean(st) if st else float('nan'):.0f} |")
        k = sum(r["success"] for r in tot)
        lo, hi = wilson(k, len(tot))
        lines.append(f"| **{suite}** | all | | **{k}/{len(tot)} ({100 * k / len(tot):.0f} %)** | "
                     f"[{100 * lo:.0f}, {100 * hi:.0f}] | |")
    table = "\n".join(lines) + f"\n\nInits {args.inits}; wall time {time.monotonic() - t_all:.0f} s.\n"
    if skipped:
        table += "\nNot runnable:\n" + "".join(f"- {k}\n" for k in skipped)
    print(table)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "expert.md").write_text(table)
        (args.out / "expert.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
