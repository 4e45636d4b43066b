"""Pretraining of :class:`~ata_sim.backbone.BackboneVla`'s backbone on image-text grounding.

    python -m ata_sim.pretrain --data out/sim/grounding/train.npz --out out/sim/train/backbone.safetensors \\
        --steps 3000 --seed 0

The data are :mod:`ata_sim.grounding` frames (rendered without an expert, no actions); each
step draws one fresh question per frame ("where is the <colour> <shape>?", "pick up the ...",
"is there a ...?", "how many ...?") and trains the backbone and its answer head with cross
entropy on the answer token (location answers: a pointer over the 64 final image tokens).
Augmentation: random shift (the location answer follows the shifted object), brightness /
contrast jitter, and on ``--grey-prob`` of the location questions a soft grey-out that keeps a
Gaussian around the named object, as ATA's attention mask does when the attention is right.
The action expert's weights stay at their initialisation (saved too, so the file loads as a
whole model). One torch thread; AdamW with warm-up and cosine decay; deterministic for a seed.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .backbone import BackboneConfig, BackboneVla
from .encoding import tokenize
from .grounding import ANSWERS, COUNT0, GRID, LOC, GroundingSet, load_grounding, sample_questions
from .guided_aug import blend
from .policy import load_policy, save_policy
from .train import _normalise, augment

__all__ = ["grey_keep", "grounding_accuracy", "grounding_batch", "main", "pretrain"]


def grey_keep(uv: torch.Tensor, size: int, sigma_px: torch.Tensor) -> torch.Tensor:
    """Masks ``[N, size, size]`` in 0..1: a Gaussian of ``sigma_px`` around each ``uv``, floor 0."""
    lin = torch.arange(size, dtype=torch.float32)
    du = lin[None, None, :] - uv[:, 0, None, None]
    dv = lin[None, :, None] - uv[:, 1, None, None]
    return torch.exp(-(du**2 + dv**2) / (2 * sigma_px[:, None, None] ** 2))


def grounding_batch(data: GroundingSet, idx: np.ndarray, rng: np.random.Generator, gen: torch.Generator,
                    cfg: BackboneConfig, shift: int, grey_prob: float, aug: bool = True, where_share: float = 0.6
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[str]]:
    texts, answers, tuv = sample_questions(data, idx, rng, cfg.image_size, where_share)
    imgs = torch.from_numpy(data.images[idx])
    if aug:
        x, moved = augment(imgs, shift, gen)
    else:
        x, moved = imgs.permute(0, 3, 1, 2).float() / 255.0, torch.zeros(len(idx), 2)
    uv = torch.from_numpy(tuv) + moved
    loc = torch.isfinite(uv).all(dim=1)
    ans = torch.from_numpy(answers)
    if bool(loc.any()):
        cell = cfg.image_size / GRID
        c = ((uv[loc, 0] + 0.5) / cell).floor().clamp(0, GRID - 1).long()
        r = ((uv[loc, 1] + 0.5) / cell).floor().clamp(0, GRID - 1).long()
        ans[loc] = LOC + r * GRID + c
    if aug and grey_prob > 0:
        pick = loc & (torch.rand(len(idx), generator=gen) < grey_prob)
        if bool(pick.any()):
            sigma = 4.0 + 12.0 * torch.rand(int(pick.sum()), generator=gen)
            jitter = (torch.rand(int(pick.sum()), 2, generator=gen) - 0.5) * 8.0
            m = grey_keep(uv[pick] + jitter, cfg.image_size, sigma)
            floor = 0.3 * torch.rand(int(pick.sum()), 1, 1, generator=gen)
            x = x.clone()
            x[pick] = blend(x[pick], floor + (1 - floor) * m)
    ids = torch.from_numpy(np.stack([tokenize(t, cfg.instruction_tokens) for t in texts]))
    return _normalise(x, cfg), ids, ans, texts


def grounding_accuracy(model: BackboneVla, data: GroundingSet, frames: int = 1024, seed: int = 12345
                       ) -> dict[str, float]:
    """Answer accuracy by question kind on ``frames`` frames (no augmentation, fixed questions)."""
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    idx = np.arange(min(frames, len(data)))
    hits: dict[str, list[bool]] = {"where": [], "yes/no": [], "count": []}
    model.eval()
    with torch.no_grad():
        for s in range(0, idx.size, 256):
            x, ids, ans, _ = grounding_batch(data, idx[s:s + 256], rng, gen, model.cfg, 0, 0.0, aug=False)
            hidden, _, bias = model.backbone(x, ids)
            pred = model.answer_logits(hidden, bias).argmax(dim=-1)
            for a, p in zip(ans.tolist(), pred.tolist(), strict=True):
                kind = "where" if a < COUNT0 - 2 else ("yes/no" if a < COUNT0 else "count")
                hits[kind].append(a == p)
    return {k: float(np.mean(v)) if v else float("nan") for k, v in hits.items()}


def pretrain(data: GroundingSet, cfg: BackboneConfig, *, steps: int, batch: int = 64, lr: float = 1e-3,
             warmup: int = 200, shift: int = 4, grey_prob: float = 0.3, seed: int = 0, out: Path | None = None,
             save_every: int = 500, log_every: int = 100, info: dict[str, Any] | None = None,
             val: GroundingSet | None = None, max_seconds: float = 0.0,
             init: BackboneVla | None = None, head_only: bool = False,
             where_share: float = 0.6) -> tuple[BackboneVla, dict[str, Any]]:
    """Train the backbone on grounding questions; returns the model (eval mode) and a summary.
    ``init``: continue from this model (its expert, and its action normalisation, kept as they are)
    instead of a fresh one of ``cfg``. ``head_only``: train only the answer head
    (:meth:`BackboneVla.head_parameters`); the backbone runs without gradients, unchanged.
    ``where_share``: share of location questions."""
    if steps < 1:
        raise ValueError(f"steps: must be >= 1, got {steps}")
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = BackboneVla(cfg) if init is None else init
    cfg = model.cfg
    params = model.head_parameters() if head_only else model.backbone_parameters()
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)

    def lr_at(step: int) -> float:
        if step < warmup:
            return lr * (step + 1) / warmup
        p = (step - warmup) / max(1, steps - warmup)
        return lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, p)))

    summary: dict[str, Any] = {"stage": "pointer_tune" if head_only else "pretrain", "seed": seed, "steps": steps,
                               "batch": batch, "lr": lr, "shift": shift, "grey_prob": grey_prob,
                               "where_share": where_share, "frames": len(data), **(info or {})}
    t0 = time.monotonic()
    running, correct, seen = 0.0, 0, 0
    model.train()
    done = 0
    for step in range(steps):
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        idx = rng.integers(0, len(data), size=batch)
        x, ids, ans, _ = grounding_batch(data, idx, rng, gen, cfg, shift, grey_prob, where_share=where_share)
        with torch.set_grad_enabled(not head_only):
            hidden, _, bias = model.backbone(x, ids)
        logits = model.answer_logits(hidden, bias)
        loss = torch.nn.functional.cross_entropy(logits, ans)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        running += loss.item()
        correct += int((logits.argmax(-1) == ans).sum())
        seen += batch
        done = step + 1
        el = time.monotonic() - t0
        stop = bool(max_seconds) and el > max_seconds
        if done % log_every == 0 or done == steps or stop:
            n = log_every if done % log_every == 0 else done % log_every
            print(f"step {done}/{steps} loss {running / max(n, 1):.4f} acc {correct / max(seen, 1):.3f} "
                  f"lr {lr_at(step):.2e} {done * batch / el:.0f} samples/s {el:.0f}s", file=sys.stderr, flush=True)
            summary["train_loss"] = running / max(n, 1)
            running, correct, seen = 0.0, 0, 0
        if out is not None and (done % save_every == 0 or done == steps or stop):
            summary["trained_steps"] = done
            summary["train_seconds"] = round(el, 1)
            save_policy(model.eval(), out, summary)
            model.train()
        if stop:
            break
    summary["trained_steps"] = done
    summary["train_seconds"] = round(time.monotonic() - t0, 1)
    if val is not None:
        summary["val_accuracy"] = grounding_accuracy(model, val)
        print(f"held-out grounding accuracy: {summary['val_accuracy']}", file=sys.stderr)
    if out is not None:
        save_policy(model.eval(), out, summary)
    return model.eval(), summary


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, nargs="+", required=True, help="ata_sim.grounding .npz files")
    ap.add_argument("--val", type=Path, default=None, help="held-out grounding .npz (accuracy at the end)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--shift", type=int, default=4)
    ap.add_argument("--grey-prob", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--save-every", type=int, default=500)
    ap.add_argument("--log-every", type=int, default=100)
    ap.add_argument("--max-minutes", type=float, default=0.0, help="stop (and save) after this wall time")
    ap.add_argument("--init", type=Path, default=None,
                    help="continue from this BackboneVla (a second pretraining stage; the shape options are ignored)")
    ap.add_argument("--layers", type=int, default=4)
    ap.add_argument("--d-model", type=int, default=96)
    ap.add_argument("--expert-layers", type=int, default=2)
    ap.add_argument("--read-layer", type=int, default=-1)
    ap.add_argument("--fine-stem", action="store_true", help="a stride-1 convolution before the stride-2 stem")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = BackboneConfig(layers=args.layers, d_model=args.d_model, expert_d=args.d_model,
                         expert_layers=args.expert_layers, read_layer=args.read_layer, answers=ANSWERS,
                         fine_stem=args.fine_stem)
    init = None
    if args.init is not None:
        init, prev = load_policy(args.init)
        if not isinstance(init, BackboneVla):
            ap.error(f"--init: {args.init} is not a BackboneVla (ata_sim.backbone)")
        cfg = init.cfg
    data = load_grounding(args.data)
    val = load_grounding([args.val]) if args.val else None
    print(f"grounding frames: {len(data)}", file=sys.stderr)
    command = "python -m ata_sim.pretrain " + " ".join(argv if argv is not None else sys.argv[1:])
    if args.init is not None:
        command = f"{prev.get('command', '?')} && {command}"
    _, summary = pretrain(data, cfg, steps=args.steps, batch=args.batch, lr=args.lr, warmup=args.warmup,
                          shift=args.shift, grey_prob=args.grey_prob, seed=args.seed, out=args.out,
                          save_every=args.save_every, log_every=args.log_every, val=val,
                          max_seconds=60.0 * args.max_minutes, init=init,
                          info={"command": command, "threads": args.threads})
    print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
    main()
