"""Closed-loop evaluation through the real middleware: ``python -m ata_sim.evaluate``.

    python -m ata_sim.evaluate --quick                           # CI: baseline vs ATA, a few episodes
    python -m ata_sim.evaluate --suites clean,clutter,unseen --episodes 50 --seeds tune
    python -m ata_sim.evaluate --server 127.0.0.1:50051 ...      # a running `ata serve`
    python -m ata_sim.evaluate --sweep --suites clutter --episodes 30 --seeds tune

Without ``--server`` the harness starts ``ata serve --backend onnx:MODEL`` itself (binary from
``--ata-bin`` or ``$ATA_BIN``, default ``target/debug/ata``) and stops it at the end. Every
episode is a MuJoCo episode of :class:`ata_sim.env.TabletopEnv` on one suite and seed; each
control step sends the front camera frame, the instruction, the end-effector pose
(``eef_pos`` + ``eef_quat_xyzw``, tool axis +z), the gripper opening and the camera's exact
intrinsics/extrinsics to ``Act``; the first ``--exec`` actions of the returned chunk are
executed. One ``Act`` call is one inference call (the paper's I.C.). Guidance is set per episode
with ``StartEpisode`` overrides (arms below); every arm runs the same seeds.

Arms: ``baseline`` (no guidance), ``blur`` (9x9 Gaussian on step 0), ``randomblur`` (steps > 0,
probability ``--random-blur-p``), ``attn_star`` (attention at step 0 only, Freq = inf),
``attn`` (attention every ``--freq`` calls), ``act`` (action cone at call ``--action-step``),
``ata`` (attention every ``--freq`` calls + action at ``--action-step``). Outside the paper's
table, ``oracle`` (every ``--freq`` calls) greys the frame on the client with the attention-mask
formula applied to an ideal map (a Gaussian on the target's patch, from the simulator's
privileged state): what attention guidance could do if the attention were right. ``selfmask``
(every ``--freq`` calls) does ATTN's masking on the client with the policy's own map at
``--layer`` (onnxruntime in the worker) and the z-score scaled by ``--contrast`` before the
sigmoid (at 1 it reproduces the server's ATTN exactly). ``--sweep`` adds
ATTN over every layer x ``--sweep-freqs`` and ACT over ``--sweep-action-steps``; ``--sweep-ata``
adds ATA at ``--layer`` over ``--sweep-freqs`` x ``--sweep-action-steps``.

Seed ranges (never tune on the evaluation seeds): training demos use seeds below
``TUNE_SEEDS`` (the shipped policy's demos: 100000..102999); ``--seeds tune`` draws from
``TUNE_SEEDS`` = 1000000.., ``--seeds eval`` from ``EVAL_SEEDS`` = 2000000..; ``--seeds A:B``
is an explicit half-open range.

Writes to ``--out``: ``results.md`` / ``results.csv`` (see ``ata_sim.report``), ``sweep.md``
with ``--sweep``, ``episodes.jsonl`` (one line per episode: outcome, calls, what guidance did on
each call), ``pictures/<suite>_<arm>.png`` (frame | mask | guided frame for the first guided
calls of the first seed; recomputed with the numpy reference, the server does not return
masks), ``run.json`` (command, settings, wall time).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from .report import ArmResult, guided_strip, load_reference, write_tables

__all__ = ["ARMS", "EVAL_SEEDS", "TUNE_SEEDS", "Arm", "main", "run_episode", "start_server"]

REPO = Path(__file__).resolve().parents[4]
DEFAULT_MODEL = REPO / "clients" / "sim" / "models" / "vla.onnx"
#: First seed of the tuning range (choosing layer, Freq, i_act); training seeds lie below it.
TUNE_SEEDS = 1_000_000
#: First seed of the evaluation range (the reported tables).
EVAL_SEEDS = 2_000_000
ARMS = ("baseline", "blur", "randomblur", "attn_star", "attn", "act", "ata")
#: Arms outside the paper's table (a diagnostic upper bound; not in the default run).
EXTRA_ARMS = ("oracle", "selfmask", "selfpeak")
CAMERA = "front"


@dataclass(frozen=True)
class Arm:
    """One evaluation arm: a name and its ``StartEpisode`` guidance overrides."""

    name: str
    attention_freq: str = "never"
    layer: int = 0
    action_step: int = -1
    blur: str = "never"
    #: Client-side "oracle attention" (``once`` or every N calls): the frame is greyed with the
    #: server's attention-mask formula applied to an ideal map (a Gaussian on the target's
    #: patch, from the simulator's privileged state) before it is sent; the server does not guide.
    oracle_freq: str = "never"
    #: Client-side attention guidance with the policy's own map (``--model`` run in the worker by
    #: onnxruntime) and the z-score multiplied by ``contrast`` before the sigmoid: a probe of
    #: the mask-contrast lever the server does not have. Uses ``layer``.
    selfmask_freq: str = "never"
    contrast: float = 1.0
    #: With ``selfmask_freq``: the ideal-map mask of ``oracle`` centred on the policy's own
    #: attention peak instead of the sigmoid of its z-score (the peak-mask probe).
    peak: bool = False

    def overrides(self, seed: int) -> dict[str, Any]:
        """``GuidanceOverrides`` fields for the episode of ``seed`` (random blur is seeded by it)."""
        blur = self.blur.replace("{seed}", str(seed))
        return {"preset": "none", "attention_freq": self.attention_freq, "layer": self.layer,
                "action_step": self.action_step, "blur": blur, "fail_mode": "open"}

    def settings(self) -> dict[str, Any]:
        uses_attn = self.attention_freq != "never"
        return {"attention_freq": self.attention_freq if uses_attn else "-",
                "layer": self.layer if uses_attn else "-",
                "action_step": self.action_step if self.action_step >= 0 else "-",
                "blur": self.blur.replace(":{seed}", "") if self.blur != "never" else "-"}


def make_arm(name: str, layer: int, freq: str, action_step: int, random_blur_p: float, contrast: float = 1.0) -> Arm:
    """The arm called ``name`` with the given settings (see the module doc)."""
    table = {
        "baseline": Arm("baseline"),
        "blur": Arm("blur", blur="first"),
        "randomblur": Arm("randomblur", blur=f"random:{random_blur_p}:{{seed}}"),
        "attn_star": Arm("attn_star", attention_freq="once", layer=layer),
        "attn": Arm("attn", attention_freq=str(freq), layer=layer),
        "act": Arm("act", action_step=action_step),
        "ata": Arm("ata", attention_freq=str(freq), layer=layer, action_step=action_step),
        "oracle": Arm("oracle", oracle_freq=str(freq)),
        "selfmask": Arm("selfmask", selfmask_freq=str(freq), layer=layer, contrast=contrast),
        "selfpeak": Arm("selfpeak", selfmask_freq=str(freq), layer=layer, peak=True),
    }
    if name not in table:
        raise ValueError(f"--arms: unknown arm {name!r}; known: {', '.join(ARMS + EXTRA_ARMS)}")
    return table[name]


# ---------------------------------------------------------------------------------------------
# Worker side (one process per worker: MuJoCo rendering and the gRPC client).

_W: dict[str, Any] = {}


def _init_worker(address: str, image_size: int, model: str = "") -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from ata_client import AtaClient

    _W["client"] = AtaClient(address, timeout=30.0)
    _W["envs"] = {}
    _W["image_size"] = image_size
    _W["model"] = model


def _env(suite: str) -> Any:
    envs = _W["envs"]
    if suite not in envs:
        from .env import TabletopEnv
        from .spec import load_suite

        envs[suite] = TabletopEnv(load_suite(suite), image_size=_W["image_size"])
    return envs[suite]


def _scene(obs: Any, z_depth: float, alpha_deg: float) -> dict[str, Any]:
    cam = obs.camera
    return {
        "camera": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
                   "camera_to_world": np.asarray(cam.cam_to_world).tolist()},
        "eef": {"position": np.asarray(obs.eef_pos).tolist(),
                "quaternion_xyzw": np.asarray(obs.eef_quat_xyzw).tolist()},
        "tool_axis": [0.0, 0.0, 1.0], "z_depth": z_depth, "alpha_deg": alpha_deg,
    }


def _scheduled(freq: str, call: int) -> bool:
    if freq == "never":
        return False
    if freq == "once":
        return call == 0
    return call % int(freq) == 0


def _reference() -> Any:
    """The numpy reference of the masks (``tests/golden/ata_reference.py``), loaded once per worker."""
    if "reference" not in _W:
        from .report import load_reference

        _W["reference"] = load_reference(REPO)
    return _W["reference"]


def oracle_guided(env: Any, obs: Any, grid: int = 8, sigma_patches: float = 1.0) -> Any:
    """``obs.image`` greyed with the attention-mask formula on an ideal map of the target."""
    ref = _reference()
    h, w = obs.image.shape[:2]
    u, v = obs.camera.project(env.object_pos(env.scene.target.name))
    centres_x = (np.arange(grid) + 0.5) * (w / grid) - 0.5
    centres_y = (np.arange(grid) + 0.5) * (h / grid) - 0.5
    if not (np.isfinite(u) and np.isfinite(v)):
        return obs.image
    ideal = np.exp(-0.5 * (((centres_y[:, None] - v) / (sigma_patches * h / grid)) ** 2
                           + ((centres_x[None, :] - u) / (sigma_patches * w / grid)) ** 2))
    try:
        return ref.blend(obs.image, ref.attention_mask(ideal, h, w))
    except ref.NotApplicable:  # the target is far outside the frame: the map is flat, as the server would not guide
        return obs.image
    except Exception as e:  # the reference's own exception types do not unpickle in the parent
        raise RuntimeError(f"oracle mask: {type(e).__name__}: {e}") from None


def peak_cells(psi: np.ndarray, count: int = 1) -> list[tuple[int, int]]:
    """Up to ``count`` cells of ``psi``, highest first, none next to (8-neighbourhood) an earlier one;
    ties go to the first in row-major order (as ``ata serve``'s ``peaks:K``)."""
    free = np.ones(psi.shape, dtype=bool)
    cells: list[tuple[int, int]] = []
    while len(cells) < count and free.any():
        r, c = np.unravel_index(int(np.argmax(np.where(free, psi, -np.inf))), psi.shape)
        cells.append((int(r), int(c)))
        free[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2] = False
    return cells


def peak_map(psi: np.ndarray, sigma: float = 1.0, count: int = 1, min_ratio: float = 0.0) -> np.ndarray:
    """``ata serve``'s ``attention_map = "peaks:COUNT:SIGMA:MIN_RATIO"``: Gaussians of ``sigma``
    patches on ``psi``'s ``count`` highest peaks (:func:`peak_cells`) whose value is at least
    ``min_ratio`` of the first's, combined by their maximum."""
    rr, cc = np.indices(psi.shape)
    out = np.zeros(psi.shape)
    cells = peak_cells(psi, count)
    floor = min_ratio * psi[cells[0]] if cells else 0.0
    for r0, c0 in cells:
        if psi[r0, c0] >= floor:
            out = np.maximum(out, np.exp(-0.5 * ((rr - r0) ** 2 + (cc - c0) ** 2) / sigma**2))
    return out


def parse_attention_map(text: str) -> tuple[int, float, float] | None:
    """``raw`` -> None; ``peak`` -> (1, 1.0, 0.0), ``peak:SIGMA`` -> (1, SIGMA, 0.0), ``peaks:K`` ->
    (K, 1.0, 0.0), ``peaks:K:SIGMA[:MIN_RATIO]`` -> (K, SIGMA, MIN_RATIO) (as ``ata serve
    --attention-map``)."""
    t = text.strip()
    if t in ("raw", ""):
        return None
    head, colon, rest = t.partition(":")
    count, sigma, ratio = "1", "1", "0"
    if head == "peaks" and colon:
        count, colon, sigma = rest.partition(":")
        sigma, colon, ratio = sigma.partition(":") if colon else ("1", "", "")
        ratio = ratio if colon else "0"
    elif head == "peak":
        sigma = rest if colon else "1"
    else:
        count = ""
    try:
        k, s, m = int(count), float(sigma), float(ratio)
    except ValueError:
        k, s, m = 0, float("nan"), float("nan")
    if 1 <= k <= 16 and np.isfinite(s) and s > 0 and 0.0 <= m <= 1.0:
        return k, s, m
    raise ValueError(
        "--attention-map: must be raw, peak, peak:SIGMA, peaks:K, peaks:K:SIGMA or peaks:K:SIGMA:MIN_RATIO with "
        f"SIGMA > 0, K in 1..16 and MIN_RATIO in [0, 1], got {text!r}"
    )


def self_guided(obs: Any, layer: int, contrast: float, peak: bool = False) -> Any:
    """``obs.image`` greyed with the policy's own attention at ``layer``, z-score x ``contrast``."""
    from .encoding import PolicyConfig, preprocess_image, state_vector, tokenize

    if "session" not in _W:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        _W["session"] = ort.InferenceSession(_W["model"], opts, providers=["CPUExecutionProvider"])
    cfg, ref = PolicyConfig(), _reference()
    feed = {"image_front": preprocess_image(obs.image, cfg)[None],
            "instruction": tokenize(obs.instruction, cfg.instruction_tokens)[None],
            "state": state_vector(obs.eef_pos, obs.gripper)[None]}
    attention = _W["session"].run(["attention"], feed)[0]  # [1, layers, heads, seq]
    psi = attention[0, layer].mean(axis=0)[: cfg.image_tokens].astype(np.float64).reshape(cfg.grid, cfg.grid)
    if not psi.std() >= ref.STD_EPS:
        return obs.image
    h, w = obs.image.shape[:2]
    if peak:
        return ref.blend(obs.image, ref.attention_mask(peak_map(psi), h, w))
    z = (psi - psi.mean()) / psi.std()
    return ref.blend(obs.image, ref.bilinear_upsample(ref.sigmoid(contrast * z), h, w))


def run_episode(task: dict[str, Any]) -> dict[str, Any]:
    """One episode through ``ata serve``; ``task``: suite, arm (Arm fields), seed, exec, keep_frames."""
    from ata_client import AtaError, CameraParams, EefPose, Intrinsics, RobotState

    arm = Arm(**task["arm"])
    env = _env(task["suite"])
    t0 = time.monotonic()
    obs = env.reset(int(task["seed"]))
    calls, att, act, fail_open, errors = 0, 0, 0, 0, 0
    log: list[list[Any]] = []
    frames: list[dict[str, Any]] = []
    success, error = False, ""
    config: dict[str, Any] = {}
    try:
        with _W["client"].episode(**arm.overrides(int(task["seed"]))) as ep:
            g = ep.guidance
            config = {"z_depth": g.z_depth, "alpha_deg": g.alpha_deg}
            done = False
            while not done:
                cam = obs.camera
                params = CameraParams(Intrinsics(cam.fx, cam.fy, cam.cx, cam.cy), np.asarray(cam.cam_to_world))
                state = RobotState(eef=EefPose.from_quat_xyzw(obs.eef_pos, obs.eef_quat_xyzw), gripper=obs.gripper)
                image = oracle_guided(env, obs) if _scheduled(arm.oracle_freq, calls) else obs.image
                if _scheduled(arm.selfmask_freq, calls):
                    image = self_guided(obs, arm.layer, arm.contrast, arm.peak)
                try:
                    actions, rep = ep.act(images={CAMERA: image}, instruction=obs.instruction, state=state,
                                          cameras={CAMERA: params})
                except AtaError as e:
                    errors += 1
                    error = f"{type(e).__name__}: {e}"
                    break
                calls += 1
                applied = [s.strategy_name for s in rep.strategies if s.outcome.name == "APPLIED"]
                fail_open += len(rep.failed_open)
                att += int("attention" in applied)
                act += int("action" in applied)
                log.append([rep.step, int(rep.attention_scheduled), int(rep.action_scheduled),
                            int(rep.blur_scheduled), applied])
                if applied and len(frames) < task.get("keep_frames", 0):
                    frames.append({"image": obs.image.tolist(), "step": rep.step, "applied": applied,
                                   "layer": rep.layer, "instruction": obs.instruction,
                                   "state": [*map(float, obs.eef_pos), float(obs.gripper[0])],
                                   "scene": _scene(obs, config["z_depth"], config["alpha_deg"])})
                for a in actions[: task["exec"]]:
                    obs, done, info = env.step(np.asarray(a, dtype=np.float32))
                    if done:
                        success = bool(info["success"])
                        break
    except AtaError as e:
        errors += 1
        error = f"{type(e).__name__}: {e}"
    return {
        "suite": task["suite"], "arm": arm.name, "seed": int(task["seed"]), "success": success, "calls": calls,
        "env_steps": int(env.step_count), "attention_applied": att, "action_applied": act,
        "fail_open": fail_open, "errors": errors, "error": error, "lifted": env.lifted(),
        "target": str(obs.target), "wall_s": time.monotonic() - t0, "log": log, "frames": frames,
    }


# ---------------------------------------------------------------------------------------------
# Controller side.


def start_server(
    ata_bin: Path, model: Path, log_dir: Path, timeout_s: float = 30.0, attention_map: str = "raw"
) -> tuple[subprocess.Popen[bytes], str]:
    """Start ``ata serve --backend onnx:MODEL`` on a free port; returns the process and its address.

    ``attention_map``: the server's ``--attention-map`` (``raw``, the paper's mask, ``peak[:SIGMA]`` or
    ``peaks:K[:SIGMA]``).
    """
    if not ata_bin.is_file():
        raise FileNotFoundError(f"--ata-bin: {ata_bin} not found (build it: cargo build -p ata)")
    if not model.is_file():
        raise FileNotFoundError(f"--model: {model} not found")
    log_dir.mkdir(parents=True, exist_ok=True)
    cfg = log_dir / "serve.toml"
    cfg.write_text("[onnx]\nintra_threads = 1\n")
    out = open(log_dir / "serve.out", "wb")
    err = open(log_dir / "serve.log", "wb")
    cmd = [str(ata_bin), "serve", "--config", str(cfg), "--backend", f"onnx:{model}", "--preset", "none",
           "--listen", "127.0.0.1:0", "--metrics-listen", "off", "--log-format", "json"]
    if attention_map.strip() not in ("", "raw"):  # the default needs no flag (older builds lack it)
        cmd += ["--attention-map", attention_map]
    proc = subprocess.Popen(cmd, stdout=out, stderr=err)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        text = (log_dir / "serve.out").read_text(errors="replace")
        for line in text.splitlines():
            if line.startswith("listening on "):
                return proc, line.split("listening on ", 1)[1].strip()
        if proc.poll() is not None:
            tail = (log_dir / "serve.log").read_text()[-2000:]
            raise RuntimeError(f"ata serve exited with {proc.returncode}: {tail}")
        time.sleep(0.05)
    proc.terminate()
    raise RuntimeError(f"ata serve did not print its address within {timeout_s} s (log: {log_dir / 'serve.log'})")


class Progress:
    """A plain-text progress bar on stderr (no extra dependencies)."""

    def __init__(self, total: int, width: int = 30) -> None:
        self.total, self.width, self.done, self.t0 = total, width, 0, time.monotonic()
        self.ok: dict[str, list[int]] = {}
        self.tty = sys.stderr.isatty()
        self.last = 0.0

    def update(self, res: dict[str, Any]) -> None:
        self.done += 1
        s = self.ok.setdefault(res["arm"], [0, 0])
        s[0] += int(res["success"])
        s[1] += 1
        now = time.monotonic()
        if not self.tty and now - self.last < 5 and self.done < self.total:
            return
        self.last = now
        el = now - self.t0
        eta = el / self.done * (self.total - self.done)
        fill = int(self.width * self.done / self.total)
        rates = " ".join(f"{a} {100 * k / n:.0f}%" for a, (k, n) in list(self.ok.items())[:8])
        line = f"[{'#' * fill}{'.' * (self.width - fill)}] {self.done}/{self.total} {el:.0f}s eta {eta:.0f}s | {rates}"
        sys.stderr.write(("\r" + line + " " * 4) if self.tty else line + "\n")
        if self.done == self.total and self.tty:
            sys.stderr.write("\n")
        sys.stderr.flush()


def seed_list(spec: str, count: int) -> list[int]:
    """``tune`` / ``eval`` / ``A:B`` -> the first ``count`` seeds of that range."""
    if spec == "tune":
        start, end = TUNE_SEEDS, EVAL_SEEDS
    elif spec == "eval":
        start, end = EVAL_SEEDS, EVAL_SEEDS + 1_000_000
    else:
        try:
            a, b = (int(x) for x in spec.split(":"))
        except ValueError:
            raise ValueError(f"--seeds: expected tune, eval or A:B, got {spec!r}") from None
        start, end = a, b
    if count < 1 or start + count > end:
        raise ValueError(f"--episodes: {count} does not fit the seed range {start}..{end}")
    return list(range(start, start + count))


def build_arms(args: argparse.Namespace, num_layers: int) -> list[Arm]:
    """The arms of this run (``--arms`` then the sweep)."""
    arms = [make_arm(a, args.layer, args.freq, args.action_step, args.random_blur_p, args.contrast)
            for a in args.arms]
    if args.sweep:
        for layer in range(num_layers):
            for f in args.sweep_freqs:
                arms.append(Arm(f"attn_L{layer}_F{f}", attention_freq=f, layer=layer))
        for i in args.sweep_action_steps:
            arms.append(Arm(f"act_i{i}", action_step=i))
    if args.sweep_ata:
        for f in args.sweep_freqs:
            for i in args.sweep_action_steps:
                arms.append(Arm(f"ata_L{args.layer}_F{f}_i{i}", attention_freq=f, layer=args.layer, action_step=i))
    names = [a.name for a in arms]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"--arms: duplicate arm(s) {dup}")
    for a in arms:
        if a.attention_freq != "never" and not 0 <= a.layer < num_layers:
            raise ValueError(f"--layer: {a.layer} out of range: the model has {num_layers} layers")
    return arms


def _sweep_table(results: list[ArmResult], base: dict[str, ArmResult]) -> str:
    from .report import paired_diff, wilson

    lines = ["# Sweep (ATTN over layer x Freq, ACT over i_act, ATA over Freq x i_act)", "",
             "| Suite | Arm | Freq | L | i_act | S.R. % [95 %] | Δ vs baseline pp [95 %] | I.C. |", "|" + "---|" * 8]
    for r in results:
        if not (r.arm.startswith(("attn_L", "act_i", "ata_L")) or r.arm == "baseline"):
            continue
        lo, hi = wilson(r.successes, r.n)
        b = base.get(r.suite)
        d = paired_diff(r.success, b.success) if b is not None and b is not r and b.seeds == r.seeds else None
        ds = "-" if d is None else f"{100 * d[0]:+.1f} [{100 * d[1]:+.1f}, {100 * d[2]:+.1f}]"
        s = r.settings
        lines.append(f"| {r.suite} | {r.arm} | {s['attention_freq']} | {s['layer']} | {s['action_step']} | "
                     f"{100 * r.rate:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | {ds} | {r.ic:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--server", help="address of a running `ata serve` (default: start one)")
    ap.add_argument("--ata-bin", type=Path, default=Path(os.environ.get("ATA_BIN", REPO / "target" / "debug" / "ata")))
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="ONNX policy (served, and used for pictures)")
    ap.add_argument("--suites", default="clean", help="comma list of suite names or spec files")
    ap.add_argument("--arms", default=None,
                    help=f"comma list from {','.join(ARMS)} (default all; --quick baseline,ata)")
    ap.add_argument("--episodes", type=int, default=None, help="episodes (seeds) per arm and suite (50; --quick 10)")
    ap.add_argument("--seeds", default="tune", help="tune, eval or A:B")
    ap.add_argument("--layer", type=int, default=2, help="probed layer L (default: chosen on tuning seeds)")
    ap.add_argument("--freq", default="5", help="attention frequency of attn/ata, in calls (or once)")
    ap.add_argument("--action-step", type=int, default=0, help="call i_act of the action cone (act/ata)")
    ap.add_argument("--random-blur-p", type=float, default=0.1)
    ap.add_argument("--contrast", type=float, default=1.0, help="z-score factor of the selfmask arm")
    ap.add_argument("--attention-map", default="raw",
                    help="the started server's --attention-map: raw (the paper's mask), peak[:SIGMA], "
                    "peaks:K[:SIGMA[:MIN_RATIO]]")
    ap.add_argument("--exec", type=int, default=2, help="actions executed from each chunk")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--pictures", type=int, default=3, help="guided frames per arm picture (0: none)")
    ap.add_argument("--sweep", action="store_true")
    ap.add_argument("--sweep-freqs", default="once,1,2,5")
    ap.add_argument("--sweep-ata", action="store_true",
                    help="also ATA at --layer over --sweep-freqs x --sweep-action-steps")
    ap.add_argument("--sweep-action-steps", default="0,2,4,6")
    ap.add_argument("--quick", action="store_true", help="CI: baseline vs ata, 10 episodes, 2 pictures")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default out/eval/<time>)")
    ap.add_argument("--image-size", type=int, default=64)
    args = ap.parse_args(argv)
    if args.arms is None:
        args.arms = "baseline,ata" if args.quick else ",".join(ARMS)
    if args.episodes is None:
        args.episodes = 10 if args.quick else 50
    args.arms = [a.strip() for a in args.arms.split(",") if a.strip()]
    args.sweep_freqs = [f.strip() for f in args.sweep_freqs.split(",") if f.strip()]
    args.sweep_action_steps = [int(i) for i in args.sweep_action_steps.split(",") if i.strip()]
    suites = [s.strip() for s in args.suites.split(",") if s.strip()]
    if args.exec < 1:
        ap.error(f"--exec: must be >= 1, got {args.exec}")
    if args.workers < 1:
        ap.error(f"--workers: must be >= 1, got {args.workers}")
    try:
        peaks = parse_attention_map(args.attention_map)
    except ValueError as e:
        ap.error(str(e))
    if args.server is not None and peaks is not None:
        ap.error("--attention-map: sets the started server's option; with --server, set it on that server")
    try:
        seeds = seed_list(args.seeds, args.episodes)
    except ValueError as e:
        ap.error(str(e))
    out = args.out or REPO / "out" / "eval" / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()

    proc = None
    address = args.server
    if address is None:
        proc, address = start_server(args.ata_bin, args.model, out, attention_map=args.attention_map)
        print(f"started ata serve (onnx:{args.model}) on {address}", file=sys.stderr)
    try:
        from ata_client import AtaClient

        with AtaClient(address, timeout=30.0, wait_for_ready=True) as client:
            desc = client.describe()
        info = desc.backend
        if info.camera(CAMERA) is None:
            raise SystemExit(f"the served model has no camera {CAMERA!r} (it has {info.camera_names})")
        try:
            arms = build_arms(args, info.num_layers)
        except ValueError as e:
            ap.error(str(e))
        tasks = []
        for suite in suites:
            for i, seed in enumerate(seeds):
                for arm in arms:
                    tasks.append({"suite": suite, "arm": arm.__dict__, "seed": seed, "exec": args.exec,
                                  "keep_frames": args.pictures if i == 0 else 0})
        print(f"{len(tasks)} episodes: {len(suites)} suite(s) x {len(arms)} arm(s) x {len(seeds)} seeds "
              f"({seeds[0]}..{seeds[-1]}), {args.workers} workers, model {info.name} ({info.num_layers} layers)",
              file=sys.stderr)
        bar = Progress(len(tasks))
        results: list[dict[str, Any]] = []
        ctx = get_context("spawn")
        with ProcessPoolExecutor(args.workers, mp_context=ctx, initializer=_init_worker,
                                 initargs=(address, args.image_size, str(args.model))) as pool:
            pending: set[Future[dict[str, Any]]] = {pool.submit(run_episode, t) for t in tasks}
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    res = f.result()
                    results.append(res)
                    bar.update(res)
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
    wall = time.monotonic() - t_start

    with (out / "episodes.jsonl").open("w") as jsonl:
        for r in sorted(results, key=lambda r: (r["suite"], r["arm"], r["seed"])):
            jsonl.write(json.dumps({k: v for k, v in r.items() if k != "frames"}) + "\n")
    arm_results: list[ArmResult] = []
    for suite in suites:
        for arm in arms:
            rs = sorted((r for r in results if r["suite"] == suite and r["arm"] == arm.name), key=lambda r: r["seed"])
            arm_results.append(ArmResult(
                suite=suite, arm=arm.name, settings=arm.settings(), seeds=[r["seed"] for r in rs],
                success=[r["success"] for r in rs], calls=[r["calls"] for r in rs],
                attention_applied=[r["attention_applied"] for r in rs],
                action_applied=[r["action_applied"] for r in rs],
                fail_open=sum(r["fail_open"] for r in rs), errors=sum(r["errors"] for r in rs),
                wall_s=sum(r["wall_s"] for r in rs),
            ))
    given = argv if argv is not None else sys.argv[1:]
    command = "python -m ata_sim.evaluate " + " ".join(shlex.quote(a) for a in given)
    notes = [f"Model `{info.name}` ({info.num_layers} layers), seeds {args.seeds} {seeds[0]}..{seeds[-1]}, "
             f"{args.exec} action(s) executed per call, {args.workers} workers; total wall time {wall:.1f} s "
             f"(wall s per arm = sum of its episodes' times).", f"Command: `{command}`"]
    md = write_tables(arm_results, out, "Closed-loop evaluation through `ata serve`", notes)
    if args.sweep or args.sweep_ata:
        bases = {r.suite: r for r in arm_results if r.arm == "baseline"}
        (out / "sweep.md").write_text(_sweep_table(arm_results, bases))
    pics = write_pictures(results, args.model, out / "pictures", peaks) if args.pictures else []
    (out / "run.json").write_text(json.dumps({
        "command": command, "wall_s": round(wall, 1), "seeds": [seeds[0], seeds[-1]], "suites": suites,
        "arms": [a.__dict__ for a in arms], "exec": args.exec, "workers": args.workers, "model": str(args.model),
        "server": args.server or "started", "attention_map": args.attention_map, "backend": info.name,
        "pictures": [str(p) for p in pics],
    }, indent=1) + "\n")
    print(md)
    where = f"; pictures in {out / 'pictures'}" if pics else ""
    print(f"wrote {out}/results.md, results.csv, episodes.jsonl{where}")
    return 1 if any(r["errors"] for r in results) else 0


def write_pictures(
    results: list[dict[str, Any]], model: Path, out: Path, peaks: tuple[int, float, float] | None = None
) -> list[Path]:
    """One picture per suite and arm from the frames the workers kept (see the module doc).

    ``peaks``: (K, SIGMA, MIN_RATIO) when the server ran with ``--attention-map
    peaks:K:SIGMA:MIN_RATIO``; masks use that map.
    """
    kept = [r for r in results if r["frames"]]
    if not kept:
        return []
    if not model.is_file():
        print(f"pictures: skipped (no model file {model} to recompute attention)", file=sys.stderr)
        return []
    import onnxruntime as ort
    from PIL import Image

    from .encoding import tokenize

    ref = load_reference(REPO)
    sess = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    mean = np.asarray([float(v) for v in meta.get("ata.image_mean", "0,0,0").split(",")], dtype=np.float32)
    std = np.asarray([float(v) for v in meta.get("ata.image_std", "1,1,1").split(",")], dtype=np.float32)
    rows = int(meta[f"ata.camera.{CAMERA}.grid_rows"])
    cols = int(meta[f"ata.camera.{CAMERA}.grid_cols"])
    off = int(meta[f"ata.camera.{CAMERA}.token_offset"])
    tokens = int(meta.get("ata.instruction_tokens", "64"))

    def attention_fn(fr: dict[str, Any], layer: int) -> np.ndarray:
        x = ((fr["image"].astype(np.float32) / 255.0 - mean) / std).transpose(2, 0, 1)[None]
        feeds = {f"image_{CAMERA}": np.ascontiguousarray(x, dtype=np.float32),
                 "instruction": tokenize(fr["instruction"], tokens)[None],
                 "state": np.asarray(fr["state"], dtype=np.float32)[None]}
        att = sess.run(["attention"], feeds)[0]
        heads = att[0, layer, :, off : off + rows * cols].reshape(-1, rows, cols)
        return heads if peaks is None else peak_map(heads.mean(axis=0), peaks[1], peaks[0], peaks[2])[None]

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for r in kept:
        frames = [dict(fr, image=np.asarray(fr["image"], dtype=np.uint8)) for fr in r["frames"]]
        pic = guided_strip(frames, ref, attention_fn)
        if pic is None:
            continue
        p = out / f"{Path(r['suite']).stem}_{r['arm']}.png"
        Image.fromarray(pic).save(p)
        written.append(p)
    return written


if __name__ == "__main__":
    sys.exit(main())
