"""A Python controller's round trip: ata's client paths against openpi's websocket transport.

Runs side by side in one run, taking turns in blocks of ``--block`` calls (the order rotates
each round), every path sending the same step: one 224x224 raw RGB frame, an 8-float state
(eef position, axis-angle, two gripper joints) and a prompt, guidance off:

- the anchor: the unmodified ``openpi-client`` (``WebsocketClientPolicy``, in .venv-openpi:
  it pins numpy<2) against an openpi-style websocket server, written here after openpi's
  ``websocket_policy_server`` (asyncio ``websockets``, msgpack + numpy via
  ``openpi_client.msgpack_numpy``), whose policy reads every pixel like ata's mock does;
- ``openpi-client`` against ``ata serve --openpi-listen`` (the whole middleware and the mock);
- ``AtaClient`` against ``ata serve`` over gRPC: stateless ``act``, ``Episode.act``,
  ``EpisodeStream.act`` (the bidirectional stream), ``AsyncAtaClient.act`` (grpc.aio) and,
  for reference, the 0.1 client's message path (``observation_to_proto`` + the generated stub
  + ``ActResult.from_proto``);
- ``AtaClient("ipc:///...")`` against the same server's controller IPC socket
  (``--ipc-listen``; a controller on the server's host): stateless ``act`` and ``Episode.act``.

``ata serve --backend mock --preset none`` runs the mock policy in-process (its ``predict_us``
is printed next to the anchor policy's own time, so the policy work can be compared).

    python clients/python/benchmarks/bench_controller.py --ata target/release/ata [--calls 2000]

Prints p50 / p99 per path (microseconds), the ratio of the anchor's p50 to each path's, and
the machine's CPU model.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

REPO = Path(__file__).resolve().parents[3]
HERE = Path(__file__).resolve()
PROMPT = "put the bowl on the plate"
ANCHOR = "openpi-client -> openpi-style websocket server (anchor)"


def step_inputs() -> tuple[np.ndarray, np.ndarray]:
    """The frame and the 8-float state every path sends."""
    frame = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    state = np.array([0.05, 0.02, 0.5, 1.5707963, 0.0, 0.0, 0.04, -0.04], dtype=np.float32)
    return frame, state


# ---------------------------------------------------------------------------------------------
# the anchor server and the openpi-client driver (both run in .venv-openpi)


def anchor_policy(horizon: int, dim: int) -> Callable[[dict[str, Any]], dict[str, Any]]:
    """Reads every pixel, as the mock does (its per-channel sums and byte hash): one pass summing
    the bytes and one folding them as 64-bit words; then fills the chunk."""

    def infer(obs: dict[str, Any]) -> dict[str, Any]:
        img = obs["observation/image"]
        flat = img.reshape(-1)
        total = flat.sum(dtype=np.uint32)  # at most 255 * 224 * 224 * 3 < 2**32
        fold = np.bitwise_xor.reduce(flat[: flat.size // 8 * 8].view(np.uint64))
        feats = np.concatenate(
            [[total / (255.0 * flat.size), float(int(fold) & 0x1FFFFF) / (1 << 21)], obs["observation/state"],
             [len(obs["prompt"])]]
        )
        return {"actions": np.resize(feats.astype(np.float32), (horizon, dim))}

    return infer


def run_anchor(horizon: int, dim: int) -> None:
    """An openpi-style ``WebsocketPolicyServer`` (openpi's handler loop, minus its logging)."""
    import websockets
    import websockets.asyncio.server as ws_server
    from openpi_client import msgpack_numpy

    policy = anchor_policy(horizon, dim)

    async def handler(ws: Any) -> None:
        packer = msgpack_numpy.Packer()
        await ws.send(packer.pack({"server": "openpi-style anchor"}))
        prev_total: float | None = None
        while True:
            try:
                start = time.monotonic()
                obs = msgpack_numpy.unpackb(await ws.recv())
                t = time.monotonic()
                action = policy(obs)
                action["server_timing"] = {"infer_ms": (time.monotonic() - t) * 1000}
                if prev_total is not None:
                    action["server_timing"]["prev_total_ms"] = prev_total * 1000
                await ws.send(packer.pack(action))
                prev_total = time.monotonic() - start
            except websockets.ConnectionClosed:
                break

    async def main() -> None:
        async with ws_server.serve(handler, "127.0.0.1", 0, compression=None, max_size=None) as server:
            port = next(iter(server.sockets)).getsockname()[1]
            print(f"listening on 127.0.0.1:{port}", flush=True)
            await server.serve_forever()

    asyncio.run(main())


def run_openpi_worker(targets: list[str]) -> None:
    """Reads ``{"target": i, "n": N}`` lines; answers each with the N round trips (µs) and the
    server's policy times (ms) as one JSON line."""
    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    frame, state = step_inputs()
    obs = {"observation/image": frame, "observation/state": state, "prompt": PROMPT}
    clients = []
    for t in targets:
        host, port = t.rsplit(":", 1)
        clients.append(WebsocketClientPolicy(host=host, port=int(port)))
    print("ready", flush=True)
    for line in sys.stdin:
        cmd = json.loads(line)
        c = clients[cmd["target"]]
        us: list[float] = []
        infer: list[float] = []
        for _ in range(cmd["n"]):
            t0 = time.perf_counter()
            r = c.infer(obs)
            us.append((time.perf_counter() - t0) * 1e6)
            infer.append(float(r.get("server_timing", {}).get("infer_ms", float("nan"))))
        print(json.dumps({"us": us, "infer_ms": infer}), flush=True)


# ---------------------------------------------------------------------------------------------
# the driver (main .venv)


def spawn(args: list[str], log: IO[bytes], pipe_stdin: bool = False) -> subprocess.Popen[str]:
    return subprocess.Popen(
        args,
        stdout=subprocess.PIPE,
        stderr=log,
        stdin=subprocess.PIPE if pipe_stdin else subprocess.DEVNULL,
        text=True,
        cwd=REPO,
    )


def read_until(proc: subprocess.Popen[str], prefixes: dict[str, str]) -> dict[str, str]:
    """Stdout lines until one starting with each prefix has been seen; ``{key: rest of line}``."""
    found: dict[str, str] = {}
    assert proc.stdout is not None
    while len(found) < len(prefixes):
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"{proc.args[:3]} exited ({proc.wait()}) before printing {sorted(prefixes)}")
        for key, prefix in prefixes.items():
            if line.startswith(prefix):
                found[key] = line[len(prefix) :].strip()
    return found


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} ({os.cpu_count()} CPUs)"
    except OSError:
        pass
    return f"{platform.processor() or platform.machine()} ({os.cpu_count()} CPUs)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ata", type=Path, default=REPO / "target" / "release" / "ata", help="the ata binary")
    ap.add_argument("--openpi-python", type=Path, default=REPO / ".venv-openpi" / "bin" / "python",
                    help="a Python with openpi-client (the anchor server and the openpi-client driver)")
    ap.add_argument("--calls", type=int, default=2000, help="calls per path")
    ap.add_argument("--block", type=int, default=100, help="calls in a row before the next path")
    ap.add_argument("--warmup", type=int, default=100, help="calls per path before timing")
    ap.add_argument("--serve-arg", action="append", default=[], metavar="ARG",
                    help="an extra `ata serve` argument (repeat), e.g. --serve-arg=--worker-threads=1")
    ap.add_argument("--role", choices=["anchor", "openpi-worker"], help=argparse.SUPPRESS)
    ap.add_argument("--shape", type=int, nargs=2, default=[8, 7], help=argparse.SUPPRESS)
    ap.add_argument("--targets", nargs="*", default=[], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "anchor":
        return run_anchor(*args.shape)
    if args.role == "openpi-worker":
        return run_openpi_worker(args.targets)
    drive(args)


def drive(args: argparse.Namespace) -> None:
    import grpc

    from ata_client import AsyncAtaClient, AtaClient
    from ata_client.proto import ata_pb2
    from ata_client.types import ActResult, EefPose, RobotState, observation_to_proto
    from ata_client.wire import act_request_parts, parse_act_response

    frame, state8 = step_inputs()
    images = {"agentview": frame}
    state = RobotState(eef=EefPose.from_axis_angle(state8[:3], state8[3:6]), gripper=state8[6:])
    with tempfile.TemporaryDirectory(prefix="ata-bc-") as tmp:
        log = open(Path(tmp) / "children.log", "wb")
        procs: list[subprocess.Popen[str]] = []
        try:
            sock = Path(tmp) / "ata.sock"
            ata = spawn([str(args.ata), "serve", "--backend", "mock", "--preset", "none",
                         "--listen", "127.0.0.1:0", "--metrics-listen", "off", "--view-listen", "off",
                         "--openpi-listen", "127.0.0.1:0", "--openpi-preset", "libero",
                         "--ipc-listen", f"ipc://{sock}", "--log", "warn", *args.serve_arg], log)
            procs.append(ata)
            at = read_until(ata, {"grpc": "listening on ", "openpi": "openpi websocket on ws://",
                                  "ipc": "controller ipc on "})
            client = AtaClient(at["grpc"], timeout=20)
            ipc = AtaClient(at["ipc"], timeout=20)
            client.wait_until_ready(20)
            info = client.describe().backend
            anchor = spawn([str(args.openpi_python), str(HERE), "--role", "anchor", "--shape",
                            str(info.action_horizon), str(info.action_dim)], log)
            procs.append(anchor)
            anchor_at = read_until(anchor, {"a": "listening on "})["a"]
            worker = spawn([str(args.openpi_python), str(HERE), "--role", "openpi-worker", "--targets",
                            anchor_at, at["openpi"]], log, pipe_stdin=True)
            procs.append(worker)
            read_until(worker, {"r": "ready"})
            assert worker.stdin is not None and worker.stdout is not None

            def openpi(target: int) -> Callable[[int], tuple[list[float], list[float]]]:
                def run(n: int) -> tuple[list[float], list[float]]:
                    assert worker.stdin is not None and worker.stdout is not None
                    worker.stdin.write(json.dumps({"target": target, "n": n}) + "\n")
                    worker.stdin.flush()
                    r = json.loads(worker.stdout.readline())
                    return r["us"], [v * 1000 for v in r["infer_ms"]]

                return run

            def timed(call: Callable[[int], ActResult]) -> Callable[[int], tuple[list[float], list[float]]]:
                step = [0]

                def run(n: int) -> tuple[list[float], list[float]]:
                    us: list[float] = []
                    results = []
                    for _ in range(n):
                        t0 = time.perf_counter()
                        r = call(step[0])
                        us.append((time.perf_counter() - t0) * 1e6)
                        results.append(r)
                        step[0] += 1
                    return us, [float(r.guidance.timings.predict_us) for r in results]

                return run

            stub_act = client.stub.Act

            def message_path(step: int) -> ActResult:  # ata_client 0.1's Act
                obs = observation_to_proto(images, PROMPT, state)
                req = ata_pb2.ActRequest(episode_id="", observation=obs, step=step)
                try:
                    return ActResult.from_proto(stub_act(req, timeout=20, wait_for_ready=False))
                except grpc.RpcError as e:  # pragma: no cover
                    raise RuntimeError(e) from e

            pre_encoded = b"".join(act_request_parts(images, PROMPT, state, step=0)[0])
            grpc_act = client._unary_calls["Act"]

            def floor(n: int) -> tuple[list[float], list[float]]:  # grpc alone: no encoding, reply unread
                us: list[float] = []
                replies = []
                for _ in range(n):
                    t0 = time.perf_counter()
                    replies.append(grpc_act(pre_encoded, timeout=20))
                    us.append((time.perf_counter() - t0) * 1e6)
                return us, [float(parse_act_response(r).guidance.timings.predict_us) for r in replies]

            episode = client.episode()
            ipc_episode = ipc.episode()
            stream = client.stream()
            loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)

            async def make_aio() -> AsyncAtaClient:  # the channel binds to the running loop
                return AsyncAtaClient(at["grpc"], timeout=20)

            aio = loop.run_until_complete(make_aio())

            def aio_block(n: int) -> tuple[list[float], list[float]]:
                async def go() -> tuple[list[float], list[float]]:
                    us: list[float] = []
                    results = []
                    for i in range(n):
                        t0 = time.perf_counter()
                        r = await aio.act(images, PROMPT, state, step=i)
                        us.append((time.perf_counter() - t0) * 1e6)
                        results.append(r)
                    return us, [float(r.guidance.timings.predict_us) for r in results]

                return loop.run_until_complete(go())

            paths: dict[str, Callable[[int], tuple[list[float], list[float]]]] = {
                ANCHOR: openpi(0),
                "openpi-client -> ata serve --openpi-listen": openpi(1),
                "AtaClient.act (stateless) -> ata serve gRPC": timed(
                    lambda i: client.act(images, PROMPT, state, step=i)),
                "Episode.act (unary, in an episode)": timed(lambda i: episode.act(images, PROMPT, state)),
                "EpisodeStream.act (bidirectional stream)": timed(lambda i: stream.act(images, PROMPT, state)),
                "AsyncAtaClient.act (grpc.aio, stateless)": aio_block,
                "AtaClient.act (stateless) -> ata serve IPC socket": timed(
                    lambda i: ipc.act(images, PROMPT, state, step=i)),
                "Episode.act over the IPC socket": timed(lambda i: ipc_episode.act(images, PROMPT, state)),
                "ata_client 0.1 message path (stateless)": timed(message_path),
                "floor: grpcio with a pre-encoded request, reply unread": floor,
            }
            for run in paths.values():
                run(args.warmup)
            total: dict[str, list[float]] = {k: [] for k in paths}
            policy: dict[str, list[float]] = {k: [] for k in paths}
            names = list(paths)
            for r, start in enumerate(range(0, args.calls, args.block)):
                n = min(args.block, args.calls - start)
                for name in names[r % len(names) :] + names[: r % len(names)]:
                    us, pol = paths[name](n)
                    total[name] += us
                    policy[name] += pol
            stream.end()
            episode.end()
            ipc_episode.end()
            ipc.close()
            loop.run_until_complete(aio.close())
            loop.close()
            client.close()
        finally:
            for p in procs:
                if p.stdin is not None:
                    p.stdin.close()
                p.terminate()
            for p in procs:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
            log.close()
    report(args, total, policy)


def report(args: argparse.Namespace, total: dict[str, list[float]], policy: dict[str, list[float]]) -> None:
    import grpc

    a50 = float(np.percentile(total[ANCHOR], 50))
    a99 = float(np.percentile(total[ANCHOR], 99))
    print(f"CPU: {cpu_model()}; Python {platform.python_version()}, grpcio {grpc.__version__}")
    print(f"{args.calls} calls per path in blocks of {args.block} (224x224 raw RGB, 8-float state, a prompt; "
          "guidance off)")
    w = max(len(k) for k in total)
    print(f"| {'path':<{w}} | p50 µs | p99 µs | anchor p50 / p50 | p99 < anchor's | policy µs (server) |")
    print(f"|{'-' * (w + 2)}|-------:|-------:|-----------------:|:--------------:|-------------------:|")
    for name, us in total.items():
        p50, p99 = float(np.percentile(us, 50)), float(np.percentile(us, 99))
        pol = [v for v in policy[name] if v == v]
        pol_s = f"{np.percentile(pol, 50):.0f}" if pol else "-"
        below = "-" if name == ANCHOR else ("yes" if p99 < a99 else "no")
        print(f"| {name:<{w}} | {p50:6.0f} | {p99:6.0f} | {a50 / p50:15.2f}x | {below:^14} | {pol_s:>18} |")


if __name__ == "__main__":
    main()
