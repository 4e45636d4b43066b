"""ata's added cost per guided step next to the policy's own step, per adapter (tiny random models).

For each adapter that imports here: the policy's own step (``Predict``: encode + the policy's
inference) and the probe (``Attention`` at the first and the last layer: encode + the prefix up to
layer L, early exit), medians interleaved, one torch thread; and the start-up self-check once.

    .venv/bin/python clients/python/benchmarks/bench_adapters.py              # PI0, OpenVLA stand-in
    .venv-lerobot/bin/python clients/python/benchmarks/bench_adapters.py      # + SmolVLA
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import argparse
import importlib.util
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import transformers

from ata_client.torch_backend import TorchBackend, VlaAdapter


def builders() -> dict[str, Callable[[Path], VlaAdapter]]:
    out: dict[str, Callable[[Path], VlaAdapter]] = {}
    if hasattr(transformers, "PI0ForConditionalGeneration"):
        from ata_client.adapters.pi0_transformers import PI0Adapter, save_tiny_pi0

        out["transformers PI0"] = lambda d: PI0Adapter.from_pretrained(save_tiny_pi0(d))
    from ata_client.adapters.openvla import OpenVLAAdapter, save_tiny_openvla

    out["OpenVLA (stand-in)"] = lambda d: OpenVLAAdapter.from_pretrained(save_tiny_openvla(d))
    try:
        import lerobot  # noqa: F401
    except ImportError:
        pass
    else:
        from ata_client.adapters.lerobot import LeRobotAdapter, save_tiny_smolvla

        out["LeRobot SmolVLA"] = lambda d: LeRobotAdapter.from_pretrained(save_tiny_smolvla(d))
        if importlib.util.find_spec("lerobot.policies.common") is not None:  # lerobot >= 0.5
            from ata_client.adapters.lerobot import tiny_pi_policy

            out["LeRobot pi0"] = lambda d: LeRobotAdapter(*tiny_pi_policy("pi0"))
            out["LeRobot pi0.5"] = lambda d: LeRobotAdapter(*tiny_pi_policy("pi05"))
            out["LeRobot pi0-FAST"] = lambda d: LeRobotAdapter(*tiny_pi_policy("pi0_fast"))
    return out


def medians(fns: dict[str, Callable[[], Any]], repeats: int) -> dict[str, float]:
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t0) * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, transformers {transformers.__version__}, CPU, {args.threads} thread(s)")
    print(f"{'adapter':>20} {'step ms':>8} {'probe L=0':>10} {'probe L=last':>13} {'÷ step':>13} {'self-check':>11}")
    for name, build in builders().items():
        with tempfile.TemporaryDirectory() as tmp:
            backend = TorchBackend(build(Path(tmp) / "m"), self_check=False)
            backend.check()  # warm-up
            rep = statistics.median(backend.check().seconds * 1e3 for _ in range(5))
            obs = backend.adapter.sample_observation()
            last = backend.info().num_layers - 1
            med = medians(
                {
                    "step": lambda b=backend, o=obs: b.predict(o),
                    "l0": lambda b=backend, o=obs: b.attention(o, 0),
                    "last": lambda b=backend, o=obs, n=last: b.attention(o, n),
                },
                args.repeats,
            )
            ratio = f"{med['l0'] / med['step']:.2f} / {med['last'] / med['step']:.2f}"
            print(f"{name:>20} {med['step']:8.1f} {med['l0']:10.1f} {med['last']:13.1f} {ratio:>13} {rep:9.1f}ms")
            assert np.isfinite(backend.predict(obs)).all()


if __name__ == "__main__":
    main()
