"""A Python policy server behind ``ata serve``: gRPC (TCP) against ata IPC (Unix socket).

Two ``python -m ata_client.mock_server`` processes (one per transport) each behind its own
``ata serve --preset none``; a Python controller sends unguided 224x224 steps to both in turn,
in blocks.  Prints, per transport, the controller's round trip and the middleware's own backend
call (``timings.predict_us``), p50 and p99 in microseconds.

    python clients/python/benchmarks/bench_transport.py --ata target/release/ata [--steps 2000]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ata_client.client import AtaClient

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "clients" / "python" / "tests"))

import support  # noqa: E402  (the test helpers start and stop the processes)


def percentiles(values: list[float]) -> str:
    a = np.asarray(values)
    return f"p50 {np.percentile(a, 50):8.1f} us   p99 {np.percentile(a, 99):8.1f} us"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ata", type=Path, default=REPO / "target" / "release" / "ata", help="the ata binary")
    ap.add_argument("--steps", type=int, default=2000, help="steps per transport")
    ap.add_argument("--block", type=int, default=100, help="steps in a row before switching transport")
    args = ap.parse_args()
    os.environ["ATA_BIN"] = str(args.ata)
    frame = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    images = {"agentview": frame, "wrist": frame}
    with tempfile.TemporaryDirectory(prefix="ata-bt-") as tmp:
        logs = Path(tmp)
        ipc = f"ipc://{logs / 'policy.sock'}"
        with (
            support.python_backend_process("ata_client.mock_server", logs, name="grpc-policy") as grpc_at,
            support.python_backend_process(
                "ata_client.mock_server", logs, "--listen", ipc, name="ipc-policy"
            ) as ipc_at,
            support.ata_serve(f"grpc://{grpc_at}", logs, "--preset", "none", name="ata-grpc") as via_grpc,
            support.ata_serve(ipc_at, logs, "--preset", "none", name="ata-ipc") as via_ipc,
            AtaClient(via_grpc, timeout=20) as c_grpc,
            AtaClient(via_ipc, timeout=20) as c_ipc,
        ):
            clients = {"gRPC over TCP": c_grpc, "ata IPC": c_ipc}
            for c in clients.values():
                c.wait_until_ready(20)
                for i in range(50):
                    c.act(images, "go", step=i)
            total: dict[str, list[float]] = {k: [] for k in clients}
            inner: dict[str, list[float]] = {k: [] for k in clients}
            for start in range(0, args.steps, args.block):
                for name, c in clients.items():
                    for i in range(start, min(start + args.block, args.steps)):
                        t0 = time.perf_counter()
                        res = c.act(images, "go", step=i)
                        total[name].append((time.perf_counter() - t0) * 1e6)
                        inner[name].append(float(res.guidance.timings.predict_us))
    print(f"unguided 224x224 steps (2 cameras), {args.steps} per transport, Python mock policy server:")
    for name in clients:
        print(f"  {name:<14} controller round trip  {percentiles(total[name])}")
        print(f"  {name:<14} middleware -> policy   {percentiles(inner[name])}")


if __name__ == "__main__":
    main()
