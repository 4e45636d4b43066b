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
import sys
from dataclasses import replace
from pathlib import Path

import torch

from .backbone import BackboneVla
from .grounding import load_grounding
from .policy import load_policy
from .pretrain import pretrain

__all__ = ["main", "with_pointer_layers"]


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


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--init", type=Path, required=True, help="a finetuned BackboneVla (.safetensors)")
    ap.add_argument("--data", type=Path, nargs="+", required=True, help="ata_sim.grounding .npz files")
    ap.add_argument("--val", type=Path, default=None, help="held-out grounding .npz (accuracy at the end)")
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
    val = load_grounding([args.val]) if args.val else None
    print(f"grounding frames: {len(data)}", file=sys.stderr)
    command = "python -m ata_sim.pointer_tune " + " ".join(argv if argv is not None else sys.argv[1:])
    _, summary = pretrain(data, model.cfg, steps=args.steps, batch=args.batch, lr=args.lr, warmup=args.warmup,
                          shift=args.shift, grey_prob=args.grey_prob, seed=args.seed, out=args.out,
                          save_every=args.save_every, log_every=args.log_every, val=val,
                          max_seconds=60.0 * args.max_minutes, init=model, head_only=True,
                          where_share=args.where_share,
                          info={"command": command, "threads": args.threads, "init": str(args.init)})
    print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
    main()
