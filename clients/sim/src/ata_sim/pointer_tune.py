"""Training the pointer head of a finetuned :class:`~ata_sim.backbone.BackboneVla` on grounding
alone, with the backbone and the action expert frozen.

    python -m ata_sim.pointer_tune --init out/sim/train/vla_bb_ft_s2.safetensors \\
        --data out/sim/grounding/train.npz out/sim/grounding/dense33.npz --pointer-layers 2 \\
        --out out/sim/train/vla_bb_s2_pointer.safetensors --steps 3000

The head (``--pointer-layers`` transformer layers of its own over the backbone's last hidden
states, then the pointer over the 64 image tokens and the yes / no / count classifier) is trained
with cross entropy on :mod:`ata_sim.grounding` questions, as in :mod:`ata_sim.pretrain`; nothing
else moves, so the policy's actions are exactly those of ``--init``. No robot data, no
attention supervision. The written model has ``pointer_probe`` on: its ONNX ``attention``
output carries the pointer's map as row ``layers`` (``ata serve --layer 4``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .backbone import BackboneVla
from .grounding import GroundingSet, load_grounding
from .policy import load_policy, save_policy
from .pretrain import grounding_accuracy, grounding_batch

__all__ = ["main", "pointer_tune", "with_pointer_layers"]


def with_pointer_layers(model: BackboneVla, layers: int, seed: int) -> BackboneVla:
    """A copy of ``model`` whose head has ``layers`` pointer layers of its own (fresh, seeded)
    and the pointer probe on; every other weight is ``model``'s."""
    if layers < 0:
        raise ValueError(f"pointer_layers: must be >= 0, got {layers}")
    torch.manual_seed(seed)
    out = BackboneVla(replace(model.cfg, pointer_layers=layers, pointer_probe=True))
    missing, unexpected = out.load_state_dict(model.state_dict(), strict=False)
    fresh = [k for k in missing if not k.startswith("pointer_blocks.")]
    if fresh or unexpected:
        raise ValueError(f"init: weights do not fit (missing {fresh}, unexpected {unexpected})")
    return out


def pointer_tune(model: BackboneVla, data: GroundingSet, *, steps: int, batch: int = 64, lr: float = 1e-3,
                 warmup: int = 100, shift: int = 4, grey_prob: float = 0.3, where_share: float = 0.8,
                 seed: int = 0, out: Path | None = None, save_every: int = 500, log_every: int = 100,
                 val: dict[str, GroundingSet] | None = None, max_seconds: float = 0.0,
                 info: dict[str, Any] | None = None) -> tuple[BackboneVla, dict[str, Any]]:
    """Train ``model.head_parameters()`` only; returns the model (eval mode) and a summary."""
    if steps < 1:
        raise ValueError(f"steps: must be >= 1, got {steps}")
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    head = model.head_parameters()
    ids_head = {id(p) for p in head}
    for p in model.parameters():
        p.requires_grad_(id(p) in ids_head)
    opt = torch.optim.AdamW(head, lr=lr, weight_decay=1e-4)

    def lr_at(step: int) -> float:
        if step < warmup:
            return lr * (step + 1) / warmup
        return lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, steps - warmup))))

    summary: dict[str, Any] = {"stage": "pointer_tune", "seed": seed, "steps": steps, "batch": batch, "lr": lr,
                               "shift": shift, "grey_prob": grey_prob, "where_share": where_share,
                               "frames": len(data), **(info or {})}
    t0 = time.monotonic()
    running, correct, seen, done = 0.0, 0, 0, 0
    model.eval()  # no dropout anywhere; the frozen parts stay exactly as they were
    for step in range(steps):
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        idx = rng.integers(0, len(data), size=batch)
        x, ids, ans, _ = grounding_batch(data, idx, rng, gen, model.cfg, shift, grey_prob, where_share=where_share)
        with torch.no_grad():
            hidden, _, bias = model.backbone(x, ids)
        logits = model.answer_logits(hidden, bias)
        loss = torch.nn.functional.cross_entropy(logits, ans)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head, 1.0)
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
            summary.update(trained_steps=done, train_seconds=round(el, 1))
            save_policy(model, out, summary)
        if stop:
            break
    summary.update(trained_steps=done, train_seconds=round(time.monotonic() - t0, 1))
    for p in model.parameters():
        p.requires_grad_(True)
    for name, part in (val or {}).items():
        summary[f"val_accuracy_{name}"] = grounding_accuracy(model, part)
        print(f"held-out grounding accuracy ({name}): {summary[f'val_accuracy_{name}']}", file=sys.stderr)
    if out is not None:
        save_policy(model, out, summary)
    return model.eval(), summary


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--init", type=Path, required=True, help="a finetuned BackboneVla (.safetensors)")
    ap.add_argument("--data", type=Path, nargs="+", required=True, help="ata_sim.grounding .npz files")
    ap.add_argument("--val", type=Path, nargs="*", default=[], help="held-out grounding .npz (accuracy at the end)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--pointer-layers", type=int, default=2)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--shift", type=int, default=4)
    ap.add_argument("--grey-prob", type=float, default=0.3)
    ap.add_argument("--where-share", type=float, default=0.8, help="share of location questions")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--save-every", type=int, default=500)
    ap.add_argument("--log-every", type=int, default=100)
    ap.add_argument("--max-minutes", type=float, default=0.0, help="stop (and save) after this wall time")
    args = ap.parse_args(argv)
    if not 0.0 <= args.where_share <= 1.0:
        ap.error(f"--where-share: must be in [0, 1], got {args.where_share}")
    torch.set_num_threads(args.threads)
    base, _ = load_policy(args.init)
    if not isinstance(base, BackboneVla):
        ap.error(f"--init: {args.init} is not a BackboneVla (ata_sim.backbone)")
    model = with_pointer_layers(base, args.pointer_layers, args.seed)
    data = load_grounding(args.data)
    val = {p.stem: load_grounding([p]) for p in args.val}
    print(f"grounding frames: {len(data)}", file=sys.stderr)
    command = "python -m ata_sim.pointer_tune " + " ".join(argv if argv is not None else sys.argv[1:])
    _, summary = pointer_tune(model, data, steps=args.steps, batch=args.batch, lr=args.lr, warmup=args.warmup,
                              shift=args.shift, grey_prob=args.grey_prob, where_share=args.where_share,
                              seed=args.seed, out=args.out, save_every=args.save_every, log_every=args.log_every,
                              val=val, max_seconds=60.0 * args.max_minutes,
                              info={"command": command, "threads": args.threads, "init": str(args.init)})
    print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
    main()
