"""Helpers of the end-to-end tests: start `ata serve` and Python backends on free ports, always clean up."""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from ata_client.types import CameraParams, EefPose, Intrinsics, Observation, RobotState

REPO_ROOT = Path(__file__).resolve().parents[3]
PACKAGE_ROOT = Path(__file__).resolve().parents[1]


def ata_bin() -> Path:
    """`ATA_BIN`, default `<repo>/target/debug/ata`."""
    return Path(os.environ.get("ATA_BIN", str(REPO_ROOT / "target" / "debug" / "ata")))


# ---------------------------------------------------------------------------------------------
# processes

_LIVE: set[subprocess.Popen[bytes]] = set()
_LIVE_LOCK = threading.Lock()


def _stop(proc: subprocess.Popen[bytes], timeout: float = 5.0) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            proc.wait(timeout)
    with _LIVE_LOCK:
        _LIVE.discard(proc)


@atexit.register
def _stop_all() -> None:  # last resort if a test process dies without running its finalizers
    with _LIVE_LOCK:
        procs = list(_LIVE)
    for p in procs:
        _stop(p, 2.0)


@dataclass
class Proc:
    """A child process whose stdout and stderr go to files (readable while it runs)."""

    args: list[str]
    log_dir: Path
    name: str
    env: dict[str, str] | None = None
    proc: subprocess.Popen[bytes] = field(init=False)
    stdout_path: Path = field(init=False)
    stderr_path: Path = field(init=False)
    _files: list[IO[bytes]] = field(init=False, default_factory=list)

    def start(self) -> Proc:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.stdout_path = self.log_dir / f"{self.name}.stdout"
        self.stderr_path = self.log_dir / f"{self.name}.stderr"
        out = open(self.stdout_path, "wb")
        err = open(self.stderr_path, "wb")
        self._files = [out, err]
        self.proc = subprocess.Popen(
            self.args, stdout=out, stderr=err, stdin=subprocess.DEVNULL, env=self.env, start_new_session=True
        )
        with _LIVE_LOCK:
            _LIVE.add(self.proc)
        return self

    def logs(self) -> str:
        parts = []
        for p in (self.stdout_path, self.stderr_path):
            with contextlib.suppress(OSError):
                parts.append(p.read_text(errors="replace")[-4000:])
        return "\n".join(parts)

    def wait_for(self, find: Any, timeout: float, what: str) -> Any:
        """Poll the logs until ``find(stdout, stderr)`` returns non-None."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            out = self.stdout_path.read_text(errors="replace")
            err = self.stderr_path.read_text(errors="replace")
            got = find(out, err)
            if got is not None:
                return got
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited with {self.proc.returncode} before {what}:\n{self.logs()}")
            time.sleep(0.02)
        raise TimeoutError(f"{self.name}: no {what} within {timeout} s:\n{self.logs()}")

    def stop(self) -> None:
        _stop(self.proc)
        for f in self._files:
            f.close()


def _listening_addr(_out: str, err: str) -> str | None:
    for line in err.splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        fields = rec.get("fields", {})
        if fields.get("message") == "ata middleware listening":
            return str(fields["addr"])
    return None


@contextlib.contextmanager
def ata_serve(
    backend: str, log_dir: Path, *extra: str, name: str = "ata-serve", timeout: float = 20.0
) -> Iterator[str]:
    """Run `ata serve --backend BACKEND` on a free port; yields `host:port`.

    The port is the one the server bound (`--listen 127.0.0.1:0`), read from its JSON log line
    "ata middleware listening" -- no port is guessed.
    """
    args = [
        str(ata_bin()),
        "serve",
        "--listen",
        "127.0.0.1:0",
        "--metrics-listen",
        "off",
        "--log-format",
        "json",
        "--log",
        "info",
        "--backend",
        backend,
        *extra,
    ]
    env = {k: v for k, v in os.environ.items() if k != "RUST_LOG" and not k.startswith("ATA_")}
    p = Proc(args, log_dir, name, env=env).start()
    try:
        yield p.wait_for(_listening_addr, timeout, "'ata middleware listening' log line")
    finally:
        p.stop()


@contextlib.contextmanager
def python_backend_process(module: str, log_dir: Path, *extra: str, name: str, timeout: float = 120.0) -> Iterator[str]:
    """Run `python -m MODULE --listen 127.0.0.1:0 ...`; yields the `host:port` it printed."""
    env = dict(os.environ)
    env.setdefault("HF_HUB_OFFLINE", "1")
    env.setdefault("TRANSFORMERS_OFFLINE", "1")
    env["PYTHONUNBUFFERED"] = "1"
    args = [sys.executable, "-m", module, "--listen", "127.0.0.1:0", *extra]
    p = Proc(args, log_dir, name, env=env).start()

    def find(out: str, _err: str) -> str | None:
        for line in out.splitlines():
            if line.startswith("listening on "):
                return line.split("listening on ", 1)[1].strip()
        return None

    try:
        yield p.wait_for(find, timeout, "'listening on' line")
    finally:
        p.stop()


# ---------------------------------------------------------------------------------------------
# scene


def frames(seed: int, sizes: dict[str, tuple[int, int]]) -> dict[str, npt.NDArray[np.uint8]]:
    """Deterministic textured frames `{name: H x W x 3}` (sizes are (width, height))."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, (w, h) in sizes.items():
        yy, xx = np.mgrid[0:h, 0:w]
        base = np.stack(
            [xx * 255 // max(w - 1, 1), yy * 255 // max(h - 1, 1), (xx + yy) * 127 // max(w + h - 2, 1)], -1
        )
        noise = rng.integers(0, 60, size=(h, w, 3))
        out[name] = np.clip(base + noise, 0, 255).astype(np.uint8)
    return out


def top_down_camera(width: int, height: int) -> CameraParams:
    """A camera 1 m above the origin looking straight down (OpenCV axes: x = world x, y = world -y, z = world -z)."""
    rot = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    return CameraParams.from_pose(Intrinsics.from_fovy(60.0, width, height), rot, [0.0, 0.0, 1.0])


def robot_state(t: int) -> RobotState:
    """A gripper below the camera whose tool +z points along world -y (rotation about x by 90 deg)."""
    return RobotState(
        eef=EefPose.from_axis_angle([0.05 + 0.01 * t, 0.02, 0.5], [np.pi / 2, 0.0, 0.0]),
        gripper=[0.04 - 0.001 * t, -0.04 + 0.001 * t],
        joint_positions=[0.1 * t, 0.2, 0.3],
    )


def patch_diff(
    sent: npt.NDArray[np.uint8], got: npt.NDArray[np.uint8], grid: tuple[int, int]
) -> npt.NDArray[np.float64]:
    """Mean absolute difference per patch of a `grid` (rows, cols)."""
    h, w = sent.shape[:2]
    gh, gw = grid
    d = np.abs(sent.astype(np.float64) - got.astype(np.float64)).mean(axis=2)
    return d.reshape(gh, h // gh, gw, w // gw).mean(axis=(1, 3))


def same_frames(obs: Observation, images: dict[str, npt.NDArray[np.uint8]], names: Sequence[str] | None = None) -> bool:
    names = list(images) if names is None else list(names)
    return all(np.array_equal(obs.image(n), images[n]) for n in names)
