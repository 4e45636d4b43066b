"""LIBERO through ``ata serve``: ``python -m ata_libero.evaluate``.

    python -m ata_libero.evaluate --suites libero_spatial --tasks 0 --inits 0:2 --arms baseline,ata
    python -m ata_libero.evaluate --backend grpc://gpu-box:50052 --family openvla --suites libero_spatial,libero_object
    python -m ata_libero.evaluate --server 127.0.0.1:50051 --view 127.0.0.1:8080 ...   # a running ata serve
    python -m ata_libero.evaluate --openpi 127.0.0.1:8000 --family pi0fast ...          # ata's openpi port

Each episode is a LIBERO task from one of its official init states (``env.reset()``,
``set_init_state``, 10 wait steps), run for at most the paper's limit (Spatial 220, Object 280,
Goal 300, Long 520 steps). Every call sends what OpenVLA's and openpi's LIBERO evaluations send
-- ``agentview`` and wrist frames as ``img[::-1, ::-1]`` resized to the backend's input, the state
(eef position + axis-angle + gripper qpos, as ``EefPose.from_axis_angle`` + ``gripper`` and the
flat vector as ``extra["libero_state"]``), the task's language -- plus what ata needs: each
camera's intrinsics and extrinsics with ``image_transform = flip_h`` (``ata_libero.env``). The
first ``--exec`` actions of each chunk are executed (OpenVLA: 1; openpi's client: 5).

Arms (the paper's table) with the ``{--family}-libero-{suite}`` preset (``openvla-libero-spatial``,
``pi0fast-libero-object``, ...; LIBERO-PRO variants use their base suite's preset): ``baseline``
(no guidance), ``blur`` (9x9 Gaussian on step 0), ``randomblur`` (later steps with probability
``--random-blur-p``), ``attn_star`` (attention once, at L), ``attn`` (the preset's attention
alone), ``act`` (the preset's action cone alone), ``ata`` (the preset).

Without ``--server``/``--openpi`` the harness starts ``ata serve --backend BACKEND`` (default the
built-in mock) with the live view on, and the pictures are the guided frames the server produced
(its live view's frame | attention | action | guided PNGs, fetched right after each guided call).
Writes to ``--out``: ``results.md``/``results.csv`` (``ata_sim.report``: success [95 % Wilson],
S.I.C., I.C., the paper's layout), ``episodes.jsonl`` (suite, task id, init index, outcome, calls,
guided calls, wall time), ``pictures/``, ``run.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .env import (
    CAMERAS,
    CameraModel,
    LiberoTask,
    base_suite,
    camera_model,
    expand_suites,
    load_task,
    make_env,
    model_frame,
    parse_range,
    reset_to,
    resize,
    state_vector,
)

__all__ = ["ARMS", "Server", "arm_overrides", "main", "preset_for", "run_episode", "start_server"]

REPO = Path(__file__).resolve().parents[4]
ARMS = ("baseline", "blur", "randomblur", "attn_star", "attn", "act", "ata")
_PRESET_SUITE = {"libero_spatial": "spatial", "libero_object": "object", "libero_goal": "goal",
                 "libero_10": "10", "libero_90": "10"}


def preset_for(family: str, suite: str) -> str:
    """The paper's preset for ``family`` (``openvla`` / ``pi0fast``) on ``suite`` (or its base suite)."""
    if family not in ("openvla", "pi0fast"):
        raise ValueError(f"--family: openvla or pi0fast, got {family!r}")
    return f"{family}-libero-{_PRESET_SUITE[base_suite(suite)]}"


def arm_overrides(arm: str, preset: str, seed: int, random_blur_p: float = 0.1,
                  layer: int | None = None) -> dict[str, Any]:
    """``StartEpisode`` overrides of ``arm`` on top of ``preset`` (``layer`` replaces the preset's L)."""
    o: dict[str, Any] = {"preset": preset, "fail_mode": "open"}
    if layer is not None:
        o["layer"] = layer
    off = {"attention_freq": "never", "action_step": -1}
    table: dict[str, dict[str, Any]] = {
        "baseline": off, "blur": {**off, "blur": "first"},
        "randomblur": {**off, "blur": f"random:{random_blur_p}:{seed}"},
        "attn_star": {"attention_freq": "once", "action_step": -1}, "attn": {"action_step": -1},
        "act": {"attention_freq": "never"}, "ata": {},
    }
    if arm not in table:
        raise ValueError(f"--arms: unknown arm {arm!r}; known: {', '.join(ARMS)}")
    return {**o, **table[arm]}


# ---------------------------------------------------------------------------------------------
# The server


@dataclass
class Server:
    """A started ``ata serve`` (``proc`` None when it was given) and its addresses."""

    proc: subprocess.Popen[str] | None
    grpc: str
    view: str = ""
    openpi: str = ""

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after 15 s."""
        if self.proc is None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def start_server(ata_bin: Path, backend: str, log: Path, extra: list[str] | None = None,
                 openpi: bool = False, timeout_s: float = 60.0) -> Server:
    """``ata serve --backend BACKEND`` on free loopback ports, live view on; its printed addresses."""
    if not ata_bin.is_file():
        raise FileNotFoundError(f"--ata-bin: {ata_bin} not found (build it: cargo build -p ata)")
    cmd = [str(ata_bin), "serve", "--backend", backend, "--listen", "127.0.0.1:0", "--metrics-listen", "off",
           "--view-listen", "127.0.0.1:0", "--guide-cameras", "agentview", *(extra or [])]
    if "--preset" not in cmd:  # each gRPC episode's overrides name its preset
        cmd += ["--preset", "none"]
    if openpi:
        cmd += ["--openpi-listen", "127.0.0.1:0", "--openpi-preset", "libero"]
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, cwd=REPO)
    found: dict[str, str] = {}
    pats = {"grpc": r"^listening on (\S+)", "view": r"^live view on http://([^/]+)/",
            "openpi": r"^openpi websocket on ws://([^/\s]+)"}
    need = {"grpc", "view"} | ({"openpi"} if openpi else set())
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while not need <= found.keys():
        line = proc.stdout.readline()
        if not line or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"ata serve exited ({proc.wait()}): {log.read_text()[-2000:]}")
        for k, p in pats.items():
            m = re.match(p, line.strip())
            if m:
                found[k] = m.group(1)
    return Server(proc, found["grpc"], found["view"], found.get("openpi", ""))


def openpi_server_args(overrides: dict[str, Any], cam: CameraModel, config: Path) -> list[str]:
    """``ata serve`` arguments giving the openpi port ``overrides`` as its guidance and ``cam`` as the
    ``agentview`` calibration (openpi observations carry none): flags plus a TOML written to ``config``."""
    c2w = ", ".join(f"{v:.9g}" for v in cam.camera_to_world.reshape(-1))
    config.write_text(
        f'[guidance]\nblur = "{overrides.get("blur", "never")}"\nfail_mode = "open"\n\n'
        f"[openpi.camera_params.agentview]\nfx = {cam.fx!r}\nfy = {cam.fy!r}\ncx = {cam.cx!r}\ncy = {cam.cy!r}\n"
        f'camera_to_world = [{c2w}]\nimage_transform = "{cam.image_transform}"\n')
    args = ["--config", str(config), "--preset", str(overrides["preset"])]
    for key, flag in (("attention_freq", "--attention-freq"), ("layer", "--layer"), ("action_step", "--action-step")):
        if key in overrides:
            args.append(f"{flag}={overrides[key]}")
    return args


def _view_png(view: str, episode: str, camera: str, kind: str) -> npt.NDArray[np.uint8] | None:
    from io import BytesIO

    from PIL import Image

    try:
        with urllib.request.urlopen(f"http://{view}/api/episodes/{episode}/{camera}/{kind}.png", timeout=5) as r:
            return np.asarray(Image.open(BytesIO(r.read())).convert("RGB"))
    except OSError:
        return None


# ---------------------------------------------------------------------------------------------
# Episodes


def postprocess(action: npt.ArrayLike, gripper: str) -> list[float]:
    """The env action from the backend's: ``raw`` (openpi), ``openvla`` ([0, 1] gripper, binarised
    and inverted as OpenVLA's eval), ``sign``; clipped to [-1, 1]."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)[:7].copy()
    if a.size != 7:
        raise ValueError(f"backend action has {a.size} values; LIBERO's OSC_POSE needs 7")
    if gripper == "openvla":
        a[6] = -np.sign(2.0 * a[6] - 1.0)
    elif gripper == "sign":
        a[6] = np.sign(a[6])
    return [float(x) for x in np.clip(a, -1.0, 1.0)]


def observation(env: Any, obs: dict[str, Any], sizes: dict[str, tuple[int, int]]) -> dict[str, Any]:
    """The frames (``img[::-1, ::-1]``, resized), camera models (flip_h) and state of ``obs``."""
    images, cams = {}, {}
    for libero_name, ata_name in CAMERAS.items():
        if ata_name not in sizes:
            continue
        w, h = sizes[ata_name]
        images[ata_name] = resize(model_frame(obs[f"{libero_name}_image"]), (w, h))
        cams[ata_name] = camera_model(env, libero_name, w, h, "flip_h")
    return {"images": images, "cameras": cams, "state": state_vector(obs),
            "eef_pos": np.asarray(obs["robot0_eef_pos"], dtype=np.float64),
            "eef_quat_xyzw": np.asarray(obs["robot0_eef_quat"], dtype=np.float64),
            "gripper": np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64)}


class GrpcPolicy:
    """One ata episode over gRPC (``AtaClient.episode``)."""

    def __init__(self, client: Any, overrides: dict[str, Any]) -> None:
        self._cm = client.episode(**overrides)
        self.ep = self._cm.__enter__()
        self.id: str = self.ep.id
        g = self.ep.guidance
        self.guidance = {"attention_freq": g.attention_freq, "layer": g.layer, "action_step": g.action_step,
                         "blur": g.blur}

    def act(self, o: dict[str, Any], instruction: str) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        """The chunk and what guidance did on this call."""
        from ata_client import CameraParams, EefPose, ImageTransform, Intrinsics, RobotState

        cams = {n: CameraParams(Intrinsics(c.fx, c.fy, c.cx, c.cy), c.camera_to_world, ImageTransform.FLIP_H)
                for n, c in o["cameras"].items()}
        st = o["state"]
        state = RobotState(eef=EefPose.from_axis_angle(st[:3], st[3:6]), gripper=st[6:8],
                           extra={"libero_state": st})
        actions, rep = self.ep.act(images=o["images"], instruction=instruction, state=state, cameras=cams)
        applied = sorted({s.strategy_name for s in rep.strategies if s.outcome.name == "APPLIED"})
        return np.asarray(actions, dtype=np.float32), {"step": rep.step, "applied": applied,
                                                       "failed_open": len(rep.failed_open)}

    def close(self) -> None:
        """EndEpisode."""
        self._cm.__exit__(None, None, None)


class OpenpiPolicy:
    """One ata episode over ata's openpi websocket port, as openpi's LIBERO client sends it."""

    def __init__(self, address: str) -> None:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        host, _, port = address.rpartition(":")
        self.policy = WebsocketClientPolicy(host=host, port=int(port))
        self.id = str(self.policy.get_server_metadata().get("episode_id", ""))
        self.guidance: dict[str, Any] = {}

    def act(self, o: dict[str, Any], instruction: str) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        """The chunk and what guidance did on this call (the reply's ``ata`` dict)."""
        res = self.policy.infer({"observation/image": o["images"]["agentview"],
                                 "observation/wrist_image": o["images"]["wrist"],
                                 "observation/state": o["state"], "prompt": instruction})
        rep = res.get("ata", {})
        strategies = rep.get("strategies", [])
        applied = sorted({str(r.get("strategy")) for r in strategies if r.get("outcome") == "applied"})
        failed = sum(1 for r in strategies if r.get("outcome") == "failed_open")
        return np.asarray(res["actions"], dtype=np.float32), {"step": rep.get("step", -1), "applied": applied,
                                                              "failed_open": failed}

    def close(self) -> None:
        """Close the connection (the episode ends with it)."""
        ws = getattr(self.policy, "_ws", None)
        if ws is not None:
            ws.close()


def run_episode(env: Any, task: LiberoTask, init: int, policy: Any, sizes: dict[str, tuple[int, int]],
                exec_n: int, gripper: str, max_steps: int | None = None, view: str = "",
                keep_frames: int = 0) -> dict[str, Any]:
    """One episode; ``policy`` is a :class:`GrpcPolicy` or :class:`OpenpiPolicy` (closed here)."""
    t0 = time.monotonic()
    obs = reset_to(env, task, init)
    limit = task.max_steps if max_steps is None else max_steps
    steps, calls, att, act, blur, fail_open = 0, 0, 0, 0, 0, 0
    success, error = False, ""
    log: list[list[Any]] = []
    frames: list[dict[str, Any]] = []
    try:
        while steps < limit and not success:
            o = observation(env, obs, sizes)
            try:
                chunk, rep = policy.act(o, task.language)
            except Exception as e:  # an ata error ends the episode, reported
                error = f"{type(e).__name__}: {e}"
                break
            calls += 1
            ap = rep["applied"]
            att, act, blur = att + ("attention" in ap), act + ("action" in ap), blur + ("blur" in ap)
            fail_open += rep["failed_open"]
            log.append([rep["step"], ap])
            if ap and len(frames) < keep_frames and view:
                kinds = ("frame", "attention", "action", "guided")
                pics = {k: _view_png(view, policy.id, "agentview", k) for k in kinds}
                frames.append({"step": rep["step"], "applied": ap, **{k: v for k, v in pics.items() if v is not None}})
            for a in chunk[:exec_n]:
                obs, _, _, _ = env.step(postprocess(a, gripper))
                steps += 1
                if env.check_success():
                    success = True
                if success or steps >= limit:
                    break
    finally:
        policy.close()
    return {"suite": task.suite, "task_id": task.task_id, "task": task.name, "init": init, "success": success,
            "calls": calls, "env_steps": steps, "attention_applied": att, "action_applied": act,
            "blur_applied": blur, "fail_open": fail_open, "errors": int(bool(error)), "error": error,
            "wall_s": time.monotonic() - t0, "guidance": policy.guidance, "log": log, "frames": frames}


def picture(frames: list[dict[str, Any]], scale: int = 2) -> npt.NDArray[np.uint8] | None:
    """Rows of ``frame | attention mask | action mask | guided frame`` (the server's own PNGs)."""
    rows = []
    for fr in frames:
        base: npt.NDArray[np.uint8] | None = fr.get("frame")
        if base is None:
            continue
        h, w = base.shape[:2]
        shown = {"frame": True, "attention": "attention" in fr["applied"], "action": "action" in fr["applied"],
                 "guided": True}  # the live view keeps the latest of each: blank what did not fire now
        blank = np.full((h, w, 3), 255, np.uint8)
        cells = []
        for k, on in shown.items():
            c = fr.get(k) if on else None
            cells.append(c if c is not None and c.shape[:2] == (h, w) else blank)
        sep = np.full((h, 3, 3), 255, np.uint8)
        row = cells[0]
        for c in cells[1:]:
            row = np.concatenate([row, sep, c], axis=1)
        rows.append(np.concatenate([row, np.full((3, row.shape[1], 3), 255, np.uint8)]))
    if not rows:
        return None
    return np.kron(np.concatenate(rows), np.ones((scale, scale, 1), np.uint8)) if scale > 1 else np.concatenate(rows)


def main(argv: list[str] | None = None) -> int:
    """The controller's command line (see the module doc)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--server", help="address of a running ata serve (gRPC)")
    ap.add_argument("--view", default="", help="with --server: its live view address (for pictures)")
    ap.add_argument("--openpi", default="", help="HOST:PORT of ata's openpi port (openpi's client instead of gRPC)")
    ap.add_argument("--via", default="grpc", choices=("grpc", "openpi"),
                    help="openpi: start ata serve per episode with the arm as its guidance and drive its openpi port")
    ap.add_argument("--backend", default="mock", help="the started server's --backend (mock, grpc://..., onnx:...)")
    ap.add_argument("--serve-arg", action="append", default=[], help="extra argument of the started ata serve")
    ap.add_argument("--ata-bin", type=Path, default=Path(os.environ.get("ATA_BIN", REPO / "target" / "debug" / "ata")))
    ap.add_argument("--family", default="openvla", help="preset family: openvla or pi0fast")
    ap.add_argument("--layer", type=int, default=None, help="replace the preset's L (a backend with fewer layers)")
    ap.add_argument("--suites", default="libero_spatial",
                    help="comma list: names, patterns (libero_spatial_with_*) or pro:BASE (LIBERO-PRO variants)")
    ap.add_argument("--tasks", default="0:10", help="task ids, e.g. 0:10 or 0,3,5")
    ap.add_argument("--inits", default="0:5", help="init-state indices, e.g. 0:50")
    ap.add_argument("--arms", default="baseline,ata", help=f"comma list from {','.join(ARMS)}")
    ap.add_argument("--random-blur-p", type=float, default=0.1)
    ap.add_argument("--exec", type=int, default=None, help="actions executed per call (openvla 1, pi0fast 5)")
    ap.add_argument("--gripper", default=None, help="raw, openvla or sign (default: openvla for openvla, else raw)")
    ap.add_argument("--resolution", type=int, default=256, help="render size (the evaluations' 256)")
    ap.add_argument("--fast-render", action="store_true", help="no multisampling/reflections (CPU speed)")
    ap.add_argument("--max-steps", type=int, default=None, help="cap the paper's episode limit (smoke runs)")
    ap.add_argument("--pictures", type=int, default=3, help="guided frames kept per arm picture")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    from ata_sim.evaluate import Progress
    from ata_sim.report import ArmResult, write_tables
    from PIL import Image

    arms = [a.strip() for a in args.arms.split(",") if a.strip()]
    try:
        suites = expand_suites(args.suites)
    except ValueError as err:
        ap.error(str(err))
    exec_n = args.exec or (1 if args.family == "openvla" else 5)
    gripper = args.gripper or ("openvla" if args.family == "openvla" else "raw")
    for a in arms:
        arm_overrides(a, "x", 0)
    presets = {s: preset_for(args.family, s) for s in suites}
    out = args.out or REPO / "out" / "libero" / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    if args.openpi and len(arms) > 1:
        ap.error("--openpi: the guidance of ata's openpi port is the server's; run one arm (named for the table)")
    t_start = time.monotonic()
    server = None
    if args.server is None and not args.openpi and args.via == "grpc":
        extra = list(args.serve_arg)
        server = start_server(args.ata_bin, args.backend, out / "serve.log", extra)
        print(f"started ata serve --backend {args.backend} on {server.grpc} (live view {server.view})", file=sys.stderr)
    address = args.server or (server.grpc if server else "")
    view = args.view or (server.view if server else "")
    results: list[dict[str, Any]] = []
    try:
        client = None
        sizes = {"agentview": (224, 224), "wrist": (224, 224)}
        backend = "ata openpi port"
        if address:
            from ata_client import AtaClient

            client = AtaClient(address, timeout=60.0, wait_for_ready=True)
            info = client.describe().backend
            sizes = {c.name: (c.width, c.height) for c in info.cameras if c.name in CAMERAS.values()}
            backend = f"{info.name} ({info.num_layers} layers)"
            if "agentview" not in sizes:
                raise SystemExit(f"the backend has no camera 'agentview' (it has {info.camera_names})")
        tasks, inits = parse_range(args.tasks), parse_range(args.inits)
        jobs = [(s, t, i, a) for s in suites for t in tasks for i in inits for a in arms]
        print(f"{len(jobs)} episodes: suites {suites}, tasks {args.tasks}, inits {args.inits}, arms {arms}, "
              f"backend {backend}, exec {exec_n}", file=sys.stderr)
        bar = Progress(len(jobs))
        envs: dict[tuple[str, int], tuple[LiberoTask, Any]] = {}
        kept: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for suite, tid, init, arm in jobs:
            if (suite, tid) not in envs:
                for _, (_, e) in envs.items():
                    e.close()
                envs.clear()
                task = load_task(suite, tid)
                envs[(suite, tid)] = (task, make_env(task, args.resolution, fast_render=args.fast_render))
            task, env = envs[(suite, tid)]
            seed = tid * 1000 + init
            ov = arm_overrides(arm, presets[suite], seed, args.random_blur_p, args.layer)
            need = max(0, args.pictures - len(kept.get((suite, arm), [])))
            if args.via == "openpi":  # one server per episode: the arm is its guidance
                reset_to(env, task, init, wait_steps=0)
                cam = camera_model(env, "agentview", *sizes["agentview"], "flip_h")
                srv = start_server(args.ata_bin, args.backend, out / "serve.log",
                                   [*args.serve_arg, *openpi_server_args(ov, cam, out / "openpi.toml")], openpi=True)
                try:
                    res = run_episode(env, task, init, OpenpiPolicy(srv.openpi), sizes, exec_n, gripper,
                                      args.max_steps, srv.view, need)
                finally:
                    srv.stop()
            else:
                pol = OpenpiPolicy(args.openpi) if args.openpi else GrpcPolicy(client, ov)
                res = run_episode(env, task, init, pol, sizes, exec_n, gripper, args.max_steps, view, need)
            res["arm"], res["seed"] = arm, seed
            kept.setdefault((suite, arm), []).extend(res.pop("frames"))
            results.append(res)
            bar.update(res)
        for _, (_, e) in envs.items():
            e.close()
        if client is not None:
            client.close()
    finally:
        if server is not None:
            server.stop()
    wall = time.monotonic() - t_start
    with (out / "episodes.jsonl").open("w") as f:
        for r in results:
            f.write(json.dumps(r) + "\n")
    rows = []
    for suite in suites:
        for arm in arms:
            rs = [r for r in results if r["suite"] == suite and r["arm"] == arm]
            ov = arm_overrides(arm, presets[suite], 0)
            g = {**ov, **(rs[0]["guidance"] if rs else {})}  # the server's resolved guidance (gRPC)
            freq, i_act = g.get("attention_freq", "preset"), g.get("action_step", "preset")
            blur = str(g.get("blur", "never"))
            settings = {"attention_freq": "-" if freq == "never" else freq,
                        "layer": g.get("layer", "preset") if freq != "never" else "-",
                        "action_step": "-" if isinstance(i_act, int) and i_act < 0 else i_act,
                        "blur": "-" if blur == "never" else blur.rsplit(":", 1)[0] if blur.count(":") == 2 else blur}
            rows.append(ArmResult(suite, arm, settings, [r["seed"] for r in rs], [r["success"] for r in rs],
                                  [r["calls"] for r in rs], [r["attention_applied"] for r in rs],
                                  [r["action_applied"] for r in rs], sum(r["fail_open"] for r in rs),
                                  sum(r["errors"] for r in rs), sum(r["wall_s"] for r in rs)))
    given = argv if argv is not None else sys.argv[1:]
    command = "python -m ata_libero.evaluate " + " ".join(shlex.quote(a) for a in given)
    per_suite = "; ".join(f"{s}: {sum(r['wall_s'] for r in results if r['suite'] == s):.0f} s over "
                          f"{sum(1 for r in results if r['suite'] == s)} episodes" for s in suites)
    notes = [f"Backend {backend}; presets {presets}; {exec_n} action(s) executed per call; render "
             f"{args.resolution}²{' (fast)' if args.fast_render else ''}; seeds = task id x 1000 + init index.",
             f"Wall time {wall:.0f} s ({per_suite}); per episode {np.mean([r['wall_s'] for r in results]):.1f} s.",
             f"Command: `{command}`"]
    md = write_tables(rows, out, "LIBERO through `ata serve`", notes)
    pics = []
    (out / "pictures").mkdir(exist_ok=True)
    for (suite, arm), frames in kept.items():
        pic = picture(frames)
        if pic is not None:
            p = out / "pictures" / f"{suite}_{arm}.png"
            Image.fromarray(pic).save(p)
            pics.append(str(p))
    (out / "run.json").write_text(json.dumps({"command": command, "wall_s": round(wall, 1), "backend": backend,
                                              "presets": presets, "exec": exec_n, "gripper": gripper,
                                              "pictures": pics}, indent=1) + "\n")
    print(md)
    print(f"wrote {out}/results.md, results.csv, episodes.jsonl, {len(pics)} picture(s)")
    return 1 if any(r["errors"] for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
