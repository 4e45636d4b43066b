"""Camera check on real LIBERO renders: ``python -m ata_libero.camera_check``.

    python -m ata_libero.camera_check --suite libero_spatial --tasks 0,1,2 --resolution 128
    python -m ata_libero.camera_check --suite libero_object --tasks 0 --ata-bin target/debug/ata

For each camera (``agentview``, ``robot0_eye_in_hand``) and each frame a controller could send
(``raw``: robosuite's bottom-up frame; ``upright``: ``img[::-1]``; ``model``: ``img[::-1, ::-1]``,
what OpenVLA and openpi send), the end effector and every object's centre are projected with
ata's camera model (:class:`ata_libero.env.CameraModel`, the math of
``crates/ata-guidance/src/camera.rs``, cross-checked against the numpy reference
``tests/golden/ata_reference.py``) under each ``image_transform`` and compared with robosuite's
segmentation render of the same frame: the error is the distance in px from the projected point to
the centroid of the point's visible mask (the object's geoms; for the eef, the finger geoms,
whose centroid is the grip site's image). Points whose mask is small (< ``--min-pixels``) or
touches the border are left out (cut off, the centroid would be biased). With ``--ata-bin``, the
action cone ``ata mask action`` computes on the model frame is compared with the reference's.

Prints one Markdown table (median / max px per camera, frame and transform) and, with
``--out``, writes it with a JSON of every point.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .env import CameraModel, LiberoTask, camera_model, load_task, make_env, reset_to

__all__ = ["FRAMES", "TRANSFORMS", "PointError", "check_task", "cone_vs_ata", "main", "summarise"]

REPO = Path(__file__).resolve().parents[4]
TRANSFORMS = ("none", "flip_h", "flip_v", "rot180")
#: The frames a controller may send, from robosuite's raw (bottom-up) render.
FRAMES = {"raw": (False, False), "upright": (True, False), "model": (True, True)}
#: The transform that is right for each frame (the check measures it).
EXPECTED = {"raw": "flip_v", "upright": "none", "model": "flip_h"}
#: Label of the right transform with robosuite's principal point (W/2, H/2) instead of ata's.
ROBOSUITE_CENTRE = "right, cx=W/2"
_GEOM = 5  # mujoco.mjtObj.mjOBJ_GEOM


@dataclass
class PointError:
    """One projected point against its segmentation centroid."""

    suite: str
    task_id: int
    init: int
    camera: str
    frame: str
    transform: str
    point: str
    pixels: int
    u: float
    v: float
    centroid_u: float
    centroid_v: float
    error_px: float


def _subtree(model: Any, roots: list[int]) -> set[int]:
    parent = np.asarray(model.body_parentid)
    inside = set(roots)
    for b in range(len(parent)):  # bodies are ordered parents first
        if int(parent[b]) in inside and b != 0:
            inside.add(b)
    return inside


def point_geoms(env: Any) -> dict[str, tuple[npt.NDArray[np.float64], set[int]]]:
    """``{name: (world position, geom ids)}`` for the eef and every object of the scene."""
    sim, inner = env.sim, env.env
    model = sim.model._model
    geom_body = np.asarray(model.geom_bodyid)
    out: dict[str, tuple[npt.NDArray[np.float64], set[int]]] = {}
    for name, obj in inner.objects_dict.items():
        bodies = _subtree(model, [sim.model.body_name2id(obj.root_body)])
        geoms = {g for g in range(model.ngeom) if int(geom_body[g]) in bodies}
        out[name] = (np.asarray(sim.data.body_xpos[sim.model.body_name2id(obj.root_body)]).copy(), geoms)
    gripper = inner.robots[0].gripper
    root = sim.model.body_name2id(gripper.root_body)
    fingers = [b for b in _subtree(model, [root]) if "finger" in (sim.model.body_id2name(b) or "")]
    finger_geoms = {g for g in range(model.ngeom) if int(geom_body[g]) in _subtree(model, fingers)}
    out["eef"] = (np.asarray(sim.data.site_xpos[inner.robots[0].eef_site_id]).copy(), finger_geoms)
    return out


def segmentation(env: Any, camera: str, size: int) -> npt.NDArray[np.int32]:
    """Geom id per pixel of robosuite's raw (bottom-up) render, -1 where no geom."""
    seg = env.sim.render(width=size, height=size, camera_name=camera, segmentation=True)
    ids = np.where(seg[..., 0] == _GEOM, seg[..., 1], -1)
    return np.asarray(ids, dtype=np.int32)


def _orient(img: npt.NDArray[Any], frame: str) -> npt.NDArray[Any]:
    v, h = FRAMES[frame]
    out = img[::-1] if v else img
    return out[:, ::-1] if h else out


def check_task(task: LiberoTask, init: int, resolution: int, min_pixels: int = 12, env: Any = None) -> list[PointError]:
    """Every point x camera x frame x transform of one init state (see the module doc)."""
    env = env if env is not None else make_env(task, resolution)
    reset_to(env, task, init)
    points = point_geoms(env)
    rows: list[PointError] = []
    for camera in ("agentview", "robot0_eye_in_hand"):
        raw_seg = segmentation(env, camera, resolution)
        for frame in FRAMES:
            seg = _orient(raw_seg, frame)
            for name, (pos, geoms) in points.items():
                mask = np.isin(seg, list(geoms))
                n = int(mask.sum())
                if n < min_pixels or mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any():
                    continue
                rr, cc = np.nonzero(mask)
                cu, cv = float(cc.mean()), float(rr.mean())
                for tr in (*TRANSFORMS, ROBOSUITE_CENTRE):
                    if tr == ROBOSUITE_CENTRE:  # the right transform, with robosuite's W/2 centre
                        cam = camera_model(env, camera, resolution, resolution, EXPECTED[frame], centre="robosuite")
                    else:
                        cam = camera_model(env, camera, resolution, resolution, tr)
                    u, v, z = cam.project(pos)
                    err = float(np.hypot(u - cu, v - cv)) if z > 0 else float("inf")
                    rows.append(PointError(task.suite, task.task_id, init, camera, frame, tr, name, n,
                                           u, v, cu, cv, err))
    return rows


def reference_agrees(env: Any, resolution: int, points: list[npt.NDArray[np.float64]]) -> float:
    """Largest |(u, v)| difference between :class:`CameraModel` and the numpy reference's ``Camera``."""
    from ata_sim.report import load_reference

    ref = load_reference(REPO)
    worst = 0.0
    for camera in ("agentview", "robot0_eye_in_hand"):
        for tr in TRANSFORMS:
            cam = camera_model(env, camera, resolution, resolution, tr)
            rc = ref.Camera(cam.fx, cam.fy, cam.cx, cam.cy, cam.camera_to_world, tr)
            for p in points:
                a, b = cam.project(p), rc.project(p, resolution, resolution)
                if a[2] > 0:
                    worst = max(worst, abs(a[0] - b[0]), abs(a[1] - b[1]))
    return worst


def eef_scene(cam: CameraModel, obs: dict[str, Any], z_depth: float = 0.15, alpha_deg: float = 150.0) -> dict[str, Any]:
    """The ``ata mask action`` scene of the eef in ``obs`` seen by ``cam`` (tool axis +z)."""
    return {"camera": cam.scene_camera(),
            "eef": {"position": np.asarray(obs["robot0_eef_pos"], dtype=float).tolist(),
                    "quaternion_xyzw": np.asarray(obs["robot0_eef_quat"], dtype=float).tolist()},
            "tool_axis": [0.0, 0.0, 1.0], "z_depth": z_depth, "alpha_deg": alpha_deg}


def cone_vs_ata(ata_bin: Path, image: npt.NDArray[np.uint8], scene: dict[str, Any]) -> float:
    """Max |mask difference| between ``ata mask action`` and the numpy reference on ``image``."""
    from ata_sim.report import load_reference
    from PIL import Image

    ref = load_reference(REPO)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d)
        Image.fromarray(image).save(p / "in.png")
        (p / "scene.json").write_text(json.dumps(scene))
        r = subprocess.run([str(ata_bin), "mask", "action", "--image", str(p / "in.png"), "--scene",
                            str(p / "scene.json"), "--out", str(p / "out.png"), "--mask-out", str(p / "m.npy")],
                           capture_output=True, text=True, timeout=60)
        if r.returncode not in (0, 3):
            raise RuntimeError(f"ata mask action: exit {r.returncode}: {r.stderr.strip()}")
        got = np.load(p / "m.npy")
    want = ref.guide_with_action(image, scene).mask
    return float(np.max(np.abs(got.astype(np.float64) - np.asarray(want, dtype=np.float64))))


def picture(env: Any, rows: list[PointError], resolution: int, scale: int = 4) -> npt.NDArray[np.uint8]:
    """The agentview model frame (``img[::-1, ::-1]``) with each point's segmentation centroid (white),
    its projection with ``flip_h`` (green) and with ``rot180`` (red); the action cone (ata's numpy
    reference) of the eef under each, beside it."""
    from ata_sim.report import load_reference
    from PIL import Image, ImageDraw

    obs = env.env._get_observations()
    img = np.ascontiguousarray(obs["agentview_image"][::-1, ::-1])
    big = Image.fromarray(img).resize((resolution * scale,) * 2, Image.Resampling.NEAREST)
    d = ImageDraw.Draw(big)
    pts = [r for r in rows if r.camera == "agentview" and r.frame == "model"]
    for r in pts:
        x, y = (r.centroid_u + 0.5) * scale, (r.centroid_v + 0.5) * scale
        if r.transform == "flip_h":
            d.ellipse([x - 6, y - 6, x + 6, y + 6], outline=(255, 255, 255), width=2)
        colour = {"flip_h": (0, 220, 0), "rot180": (230, 0, 0)}.get(r.transform)
        if colour is not None:
            u, v = (r.u + 0.5) * scale, (r.v + 0.5) * scale
            d.line([u - 7, v, u + 7, v], fill=colour, width=3)
            d.line([u, v - 7, u, v + 7], fill=colour, width=3)
    ref = load_reference(REPO)
    cones = []
    for tr in ("flip_h", "rot180"):
        m = ref.guide_with_action(img, eef_scene(camera_model(env, "agentview", resolution, resolution, tr), obs))
        cones.append(np.kron(np.asarray(m.image), np.ones((scale, scale, 1), np.uint8)))
    sep = np.full((resolution * scale, 8, 3), 255, np.uint8)
    return np.concatenate([np.asarray(big), sep, cones[0], sep, cones[1]], axis=1)


def summarise(rows: list[PointError]) -> str:
    """Markdown: median / max error (px) and points per camera, frame and transform."""
    lines = ["| camera | frame sent | image_transform | points | median px | max px | |", "|" + "---|" * 7]
    keys = list(dict.fromkeys((r.camera, r.frame, r.transform) for r in rows))
    for cam, frame, tr in keys:
        e = np.array([r.error_px for r in rows if (r.camera, r.frame, r.transform) == (cam, frame, tr)])
        mark = "right" if EXPECTED[frame] == tr else ""
        tr = f"{EXPECTED[frame]}, cx=W/2" if tr == ROBOSUITE_CENTRE else tr
        lines.append(f"| {cam} | {frame} | {tr} | {len(e)} | {np.median(e):.1f} | {e.max():.1f} | {mark} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Run the check on some tasks and init states; print the table (see the module doc)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--tasks", default="0", help="comma list of task ids")
    ap.add_argument("--inits", default="0", help="comma list of init-state indices")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--min-pixels", type=int, default=12)
    ap.add_argument("--ata-bin", type=Path, default=None, help="also compare ata mask action's cone")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    rows: list[PointError] = []
    extra: list[str] = []
    pic: npt.NDArray[np.uint8] | None = None
    for t in (int(x) for x in args.tasks.split(",")):
        task = load_task(args.suite, t)
        env = make_env(task, args.resolution)
        for i in (int(x) for x in args.inits.split(",")):
            new = check_task(task, i, args.resolution, args.min_pixels, env)
            rows += new
            if pic is None and args.out is not None:
                pic = picture(env, new, args.resolution)
            pts = [p for p, _ in point_geoms(env).values()]
            extra.append(f"{args.suite} task {t} init {i}: CameraModel vs numpy reference, max "
                         f"{reference_agrees(env, args.resolution, pts):.2e} px")
            if args.ata_bin is not None:
                obs = env.env._get_observations()
                img = np.ascontiguousarray(obs["agentview_image"][::-1, ::-1])
                for tr in ("flip_h", "rot180"):
                    cam = camera_model(env, "agentview", args.resolution, args.resolution, tr)
                    d = cone_vs_ata(args.ata_bin, img, eef_scene(cam, obs))
                    extra.append(f"{args.suite} task {t} init {i}: agentview {tr}: ata mask action vs reference "
                                 f"cone, max |diff| {d:.2e}")
        env.close()
    table = summarise(rows)
    print(table)
    print("\n".join(extra))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "camera_check.md").write_text(table + "\n" + "\n".join(extra) + "\n")
        (args.out / "camera_check.json").write_text(json.dumps([asdict(r) for r in rows], indent=0))
        if pic is not None:
            from PIL import Image

            Image.fromarray(pic).save(args.out / "camera_check.png")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
