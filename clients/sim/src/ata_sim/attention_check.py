"""Where does the policy look? ``python -m ata_sim.attention_check``.

    python -m ata_sim.attention_check --weights clients/sim/models/vla.safetensors \\
        --suites clean,clutter,unseen --episodes 300 --seeds eval --layer 2

For each seed the first frame of the episode goes through the policy (torch, no server); the
readout's head-mean attention over the image patches at ``--layer`` (what ATA's attention
probe returns) is compared with the scene's privileged state: the share of episodes whose
attention peak lies on the target object (the object nearest to the peak patch's centre, in
pixels, is the target), the attention mass within 1 patch of the target's projected centre, and
that mass for a uniform map. Prints a Markdown table; nothing is written.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch

from .evaluate import seed_list
from .policy import load_policy, preprocess_image, state_vector, tokenize

__all__ = ["check_suite", "main"]


def check_suite(weights: Path, suite: str, seeds: list[int], layer: int) -> dict[str, float]:
    """Attention-peak-on-target share and mass near the target over ``seeds`` of ``suite``."""
    from .env import TabletopEnv
    from .spec import load_suite

    model, _ = load_policy(weights)
    cfg = model.cfg
    if not 0 <= layer < cfg.layers:
        raise ValueError(f"--layer: must be in 0..{cfg.layers - 1}, got {layer}")
    g, patch = cfg.grid, cfg.image_size / cfg.grid
    centres = (np.arange(g) + 0.5) * patch - 0.5
    on_target, near_mass, n = 0, 0.0, 0
    with TabletopEnv(load_suite(suite), image_size=cfg.image_size) as env:
        for seed in seeds:
            obs = env.reset(seed)
            x = torch.from_numpy(preprocess_image(obs.image, cfg))[None]
            ids = torch.from_numpy(tokenize(obs.instruction, cfg.instruction_tokens))[None]
            st = torch.from_numpy(state_vector(obs.eef_pos, obs.gripper))[None]
            with torch.no_grad():
                _, rows = model.forward_raw(x, ids, st)
            att = rows[0, layer].mean(dim=0)[: g * g].numpy().reshape(g, g)
            att = att / att.sum()
            names = [o.name for o in env.scene.objects]
            uv = obs.camera.project(np.stack([env.object_pos(name) for name in names]))
            r, c = np.unravel_index(int(att.argmax()), att.shape)
            peak = np.array([centres[c], centres[r]])
            nearest = names[int(np.nanargmin(np.linalg.norm(uv - peak, axis=1)))]
            on_target += int(nearest == env.scene.target.name)
            tu, tv = uv[names.index(env.scene.target.name)]
            rr, cc = np.meshgrid(centres, centres, indexing="ij")
            near = (np.abs(rr - tv) <= 1.5 * patch) & (np.abs(cc - tu) <= 1.5 * patch)
            near_mass += float(att[near].sum())
            n += 1
    return {"episodes": n, "peak_on_target": on_target / max(n, 1), "mass_near_target": near_mass / max(n, 1),
            "uniform_mass": 9.0 / (g * g)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, default=Path(__file__).resolve().parents[2] / "models" / "vla.safetensors")
    ap.add_argument("--suites", default="clean,clutter,unseen")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seeds", default="eval", help="tune, eval or A:B")
    ap.add_argument("--layer", type=int, default=2)
    args = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(1)
    try:
        seeds = seed_list(args.seeds, args.episodes)
    except ValueError as e:
        ap.error(str(e))
    print(f"attention of {args.weights} at layer {args.layer}, first frame of {len(seeds)} {args.seeds} seeds",
          file=sys.stderr)
    print("| Suite | episodes | attention peak on the target % | mass within 1 patch of the target | uniform |")
    print("|---|---|---|---|---|")
    for suite in [s.strip() for s in args.suites.split(",") if s.strip()]:
        try:
            r = check_suite(args.weights, suite, seeds, args.layer)
        except (ValueError, FileNotFoundError) as e:
            ap.error(str(e))
        print(f"| {suite} | {r['episodes']} | {100 * r['peak_on_target']:.1f} | {r['mass_near_target']:.2f} | "
              f"{r['uniform_mass']:.2f} |")


if __name__ == "__main__":
    main()
