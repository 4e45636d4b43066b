"""Where does the policy look? ``python -m ata_sim.attention_check``.

    python -m ata_sim.attention_check --weights clients/sim/models/vla.safetensors \\
        --suites clean,clutter,unseen --episodes 300 --seeds eval --layer 2

For each seed the first frame of the episode goes through the policy (torch, no server); the
readout's head-mean attention over the image patches at ``--layer`` (what ATA's attention
probe returns) is compared with the scene's privileged state: the share of episodes whose
attention peak lies on the target object (the object nearest to the peak patch's centre, in
pixels, is the target), the attention mass within 1 patch of the target's projected centre, and
that mass for a uniform map. Prints a Markdown table; nothing is written.

    python -m ata_sim.attention_check --weights W --suites clutter --run out/eval/RUN --arms ata,oracle

With ``--run`` (an evaluation's output folder; its ``episodes.jsonl`` for the same model) it
also splits that run's seeds by whether the attention peak is on the target and prints, per
part, the baseline's success and each of ``--arms``': does guidance help where the policy's
own attention is right, and what happens where it is wrong. ``--by-peak-rank`` splits instead
by which of the map's three highest peaks (as ``ata serve --attention-map peaks:3`` picks them)
lies on the target.

    python -m ata_sim.attention_check --weights W --suites clutter --seeds tune --every-query

With ``--every-query`` it scores, instead of the probe alone, the map of every query token the
model has (the readout per head and head-mean, the state token, the instruction tokens), at
every layer, and layer aggregates of the readout's: which token and layer would find the target
best ("which token attends", chosen on tuning seeds).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .evaluate import peak_cells, seed_list
from .policy import Block, load_policy, preprocess_image, state_vector, tokenize

__all__ = ["check_layers", "check_suite", "every_query", "main", "split_by_attention"]


def _nearest(r: int, c: int, centres: np.ndarray, uv: np.ndarray, names: list[str]) -> str:
    return names[int(np.nanargmin(np.linalg.norm(uv - np.array([centres[c], centres[r]]), axis=1)))]


def _target_peak_rank(
    att: np.ndarray, centres: np.ndarray, uv: np.ndarray, names: list[str], target: str, k: int = 3
) -> str:
    """Which of the map's ``k`` highest peaks (as ``ata serve --attention-map peaks:K`` picks them)
    is the first whose nearest object is the target: ``"1"``..``"k"``, or ``"none of k"``."""
    for i, (r, c) in enumerate(peak_cells(att, k)):
        if _nearest(r, c, centres, uv, names) == target:
            return str(i + 1)
    return f"none of {k}"


def _first_frames(
    cfg: Any, suite: str, seeds: list[int]
) -> Iterator[tuple[int, tuple[torch.Tensor, ...], list[str], np.ndarray, str]]:
    """Per seed of ``suite``: the policy's inputs for the episode's first frame (image,
    instruction, state), the scene's object names, their projected pixel positions and the
    target's name."""
    from .env import TabletopEnv
    from .spec import load_suite

    with TabletopEnv(load_suite(suite), image_size=cfg.image_size) as env:
        for seed in seeds:
            obs = env.reset(seed)
            x = torch.from_numpy(preprocess_image(obs.image, cfg))[None]
            ids = torch.from_numpy(tokenize(obs.instruction, cfg.instruction_tokens))[None]
            st = torch.from_numpy(state_vector(obs.eef_pos, obs.gripper))[None]
            names = [o.name for o in env.scene.objects]
            uv = obs.camera.project(np.stack([env.object_pos(name) for name in names]))
            yield seed, (x, ids, st), names, uv, env.scene.target.name


def check_suite(weights: Path, suite: str, seeds: list[int], layer: int) -> dict[str, Any]:
    """Attention-peak-on-target share and mass near the target over ``seeds`` of ``suite``."""
    model, _ = load_policy(weights)
    cfg = model.cfg
    if not 0 <= layer < cfg.probe_layers:
        raise ValueError(f"--layer: must be in 0..{cfg.probe_layers - 1}, got {layer}")
    g, patch = cfg.grid, cfg.image_size / cfg.grid
    centres = (np.arange(g) + 0.5) * patch - 0.5
    on_target, near_mass, n = 0, 0.0, 0
    per_seed: dict[int, bool] = {}
    peak_rank: dict[int, str] = {}
    for seed, inputs, names, uv, target in _first_frames(cfg, suite, seeds):
        with torch.no_grad():
            _, rows = model.forward_raw(*inputs)
        att = rows[0, layer].mean(dim=0)[: g * g].numpy().reshape(g, g)
        att = att / att.sum()
        rank = _target_peak_rank(att, centres, uv, names, target)
        hit = rank == "1"
        on_target += int(hit)
        per_seed[int(seed)] = hit
        peak_rank[int(seed)] = rank
        tu, tv = uv[names.index(target)]
        rr, cc = np.meshgrid(centres, centres, indexing="ij")
        near = (np.abs(rr - tv) <= 1.5 * patch) & (np.abs(cc - tu) <= 1.5 * patch)
        near_mass += float(att[near].sum())
        n += 1
    return {"episodes": n, "peak_on_target": on_target / max(n, 1), "mass_near_target": near_mass / max(n, 1),
            "uniform_mass": 9.0 / (g * g), "per_seed": per_seed,
            "peak_rank": peak_rank}


def check_layers(weights: Path, suite: str, seeds: list[int]) -> list[float]:
    """Per layer: the share of ``seeds`` whose first-frame probe attention (head mean over the
    image patches) peaks on the target, in one pass over the frames."""
    model, _ = load_policy(weights)
    cfg = model.cfg
    g, patch = cfg.grid, cfg.image_size / cfg.grid
    centres = (np.arange(g) + 0.5) * patch - 0.5
    hits = np.zeros(cfg.probe_layers)
    n = 0
    for _, inputs, names, uv, target in _first_frames(cfg, suite, seeds):
        with torch.no_grad():
            _, rows = model.forward_raw(*inputs)
        for layer in range(hits.size):
            att = rows[0, layer].mean(dim=0)[: g * g].numpy().reshape(g, g)
            hits[layer] += _target_peak_rank(att, centres, uv, names, target, k=1) == "1"
        n += 1
    return [float(h / max(n, 1)) for h in hits]


def every_query(weights: Path, suite: str, seeds: list[int]) -> list[tuple[str, float, int]]:
    """For every (layer, query token) map, and the readout's per head and across layers: the share
    of ``seeds`` whose first-frame attention peak lies on the target, best first, with its count of
    episodes (instruction tokens past the shortest instruction exist on fewer seeds)."""
    model, _ = load_policy(weights)
    cfg = model.cfg
    g, patch, ni, nt = cfg.grid, cfg.image_size / cfg.grid, cfg.image_tokens, cfg.text_tokens
    centres = (np.arange(g) + 0.5) * patch - 0.5
    full: list[torch.Tensor] = []

    def keep_weights(module: Any, args: tuple[torch.Tensor, torch.Tensor], _out: object) -> None:
        x, bias = args  # the layer's full attention, recomputed from its own q and k
        b, s, _ = x.shape
        qkv = module.qkv(x).reshape(b, s, 3, module.heads, module.head_dim).permute(2, 0, 3, 1, 4)
        logits = (qkv[0] @ qkv[1].transpose(-1, -2)) / np.sqrt(module.head_dim) + bias
        full.append(logits.softmax(dim=-1)[0])

    hooks = [block.attn.register_forward_hook(keep_weights) for block in model.blocks if isinstance(block, Block)]
    hits: dict[str, list[bool]] = {}
    try:
        for _, inputs, names, uv, target in _first_frames(cfg, suite, seeds):
            full.clear()
            with torch.no_grad():
                model.forward_raw(*inputs)
            words = inputs[1].reshape(nt, cfg.byte_group).sum(dim=-1) > 0
            text = [ni + i for i in range(nt) if words[i]]
            state_row, readout = ni + nt, ni + nt + 1
            maps: dict[str, np.ndarray] = {}
            for layer, layer_weights in enumerate(full):
                w = layer_weights.numpy()
                maps[f"layer {layer} readout, head mean"] = w[:, readout, :ni].mean(0)
                for h in range(w.shape[0]):
                    maps[f"layer {layer} readout, head {h}"] = w[h, readout, :ni]
                maps[f"layer {layer} state token"] = w[:, state_row, :ni].mean(0)
                maps[f"layer {layer} instruction tokens, mean"] = w[:, text, :ni].mean((0, 1))
                for j, t in enumerate(text):
                    maps[f"layer {layer} instruction token {j}"] = w[:, t, :ni].mean(0)
            readouts = [w.numpy()[:, readout, :ni].mean(0) for w in full]
            maps["readout, mean of layers"] = np.mean(readouts, axis=0)
            maps["readout, product of layers"] = np.prod(np.stack(readouts) + 1e-6, axis=0)
            for name, att in maps.items():
                on_target = _target_peak_rank(att.reshape(g, g), centres, uv, names, target, k=1) == "1"
                hits.setdefault(name, []).append(on_target)
    finally:
        for hook in hooks:
            hook.remove()
    rows = [(name, float(np.mean(v)), len(v)) for name, v in hits.items()]
    return sorted(rows, key=lambda r: -r[1])


def split_by_attention(
    outcomes: dict[tuple[str, int], bool], on_target: dict[int, Any], arms: list[str]
) -> list[tuple[str, Any, int, float, float]]:
    """``(arm, part, seeds, baseline %, arm %)`` over the seeds both runs have.

    ``outcomes``: ``(arm, seed) -> success`` of one suite; ``on_target``: seed -> its part (peak on
    target: ``True`` first, then ``False``; or a label, such as the target's peak rank, in sorted order).
    """
    parts = sorted(set(on_target.values()), key=lambda v: (0, not v) if isinstance(v, bool) else (1, str(v)))
    rows = []
    for arm in arms:
        for flag in parts:
            seeds = [s for s, ok in on_target.items()
                     if ok == flag and ("baseline", s) in outcomes and (arm, s) in outcomes]
            if not seeds:
                continue
            base = 100.0 * sum(outcomes[("baseline", s)] for s in seeds) / len(seeds)
            got = 100.0 * sum(outcomes[(arm, s)] for s in seeds) / len(seeds)
            rows.append((arm, flag, len(seeds), base, got))
    return rows


def _outcomes(run: Path, suite: str) -> dict[tuple[str, int], bool]:
    import json

    path = run / "episodes.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"--run: no {path}")
    out = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if Path(str(r["suite"])).stem == Path(suite).stem:
            out[(str(r["arm"]), int(r["seed"]))] = bool(r["success"])
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, default=Path(__file__).resolve().parents[2] / "models" / "vla.safetensors")
    ap.add_argument("--suites", default="clean,clutter,unseen")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seeds", default="eval", help="tune, eval or A:B")
    ap.add_argument("--layer", type=int, default=2)
    ap.add_argument("--run", type=Path, default=None,
                    help="an evaluation's --out folder: split its outcomes by attention (its seeds are used)")
    ap.add_argument("--arms", default="ata", help="with --run: the arms compared with baseline")
    ap.add_argument("--by-peak-rank", action="store_true",
                    help="with --run: split by which of the 3 highest attention peaks is on the target")
    ap.add_argument("--every-query", action="store_true",
                    help="score every layer's map of every query token, not only the probe's")
    ap.add_argument("--all-layers", action="store_true",
                    help="one table: the probe's peak-on-target share at every layer")
    args = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(1)
    try:
        seeds = seed_list(args.seeds, args.episodes)
    except ValueError as e:
        ap.error(str(e))
    if args.all_layers:
        suites = [s.strip() for s in args.suites.split(",") if s.strip()]
        shares = {suite: check_layers(args.weights, suite, seeds) for suite in suites}
        layers = len(next(iter(shares.values())))
        print(f"attention peak on the target %, first frame of {len(seeds)} {args.seeds} seeds of {args.weights}")
        print("| Suite | " + " | ".join(f"layer {i}" for i in range(layers)) + " |")
        print("|---|" + "---|" * layers)
        for suite, row in shares.items():
            print(f"| {suite} | " + " | ".join(f"{100 * v:.1f}" for v in row) + " |")
        return
    if args.every_query:
        for suite in [s.strip() for s in args.suites.split(",") if s.strip()]:
            print(f"\n{suite}, first frame of {len(seeds)} {args.seeds} seeds of {args.weights}:")
            print("| attention map | peak on the target % | episodes |")
            print("|---|---|---|")
            for name, share, n in every_query(args.weights, suite, seeds):
                print(f"| {name} | {100 * share:.1f} | {n} |")
        return
    print(f"attention of {args.weights} at layer {args.layer}, first frame of {len(seeds)} {args.seeds} seeds",
          file=sys.stderr)
    print("| Suite | episodes | attention peak on the target % | mass within 1 patch of the target | uniform |")
    print("|---|---|---|---|---|")
    splits = []
    for suite in [s.strip() for s in args.suites.split(",") if s.strip()]:
        try:
            outcomes = _outcomes(args.run, suite) if args.run else {}
            suite_seeds = sorted({s for _, s in outcomes}) if args.run else seeds
            r = check_suite(args.weights, suite, suite_seeds, args.layer)
        except (ValueError, FileNotFoundError) as e:
            ap.error(str(e))
        print(f"| {suite} | {r['episodes']} | {100 * r['peak_on_target']:.1f} | {r['mass_near_target']:.2f} | "
              f"{r['uniform_mass']:.2f} |")
        arms = [a.strip() for a in args.arms.split(",") if a.strip()]
        parts = r["peak_rank"] if args.by_peak_rank else r["per_seed"]
        splits += [(suite, *row) for row in split_by_attention(outcomes, parts, arms)]
    if args.run:
        part = "the target at attention peak" if args.by_peak_rank else "attention peak on the target"
        print(f"\n| Suite | arm | {part} | seeds | baseline % | arm % | difference |")
        print("|---|---|---|---|---|---|---|")
        for suite, arm, flag, n, base, got in splits:
            label = flag if args.by_peak_rank else ("yes" if flag else "no")
            print(f"| {suite} | {arm} | {label} | {n} | {base:.1f} | {got:.1f} | {got - base:+.1f} |")


if __name__ == "__main__":
    main()
