"""Finetuning of :class:`~ata_sim.backbone.BackboneVla`'s action expert on demonstrations.

    python -m ata_sim.finetune --init out/sim/train/backbone.safetensors --demos out/sim/demos/clean \\
        --out clients/sim/models/vla_bb.safetensors --steps 2000 --seed 0

Behaviour cloning as :mod:`ata_sim.train` does it (normalised action chunk MSE plus the
auxiliary target-position loss on the expert's readout, random shift and brightness/contrast
jitter), but only the action expert learns by default: the pretrained backbone is frozen
(``--backbone-lr-scale 0``; its features are computed without gradients) as SmolVLA / pi0
freeze or slow down their VLM. A positive scale trains the backbone too at that fraction of
``--lr``. ``--guided-prob`` / ``--cone-prob``: that share of frames is greyed out with the
backbone's own attention mask at ``--attn-layer`` / the action cone, as ``ata serve`` does.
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
from .guided_aug import attention_masks, blend
from .policy import load_policy, save_policy, tokenize
from .pretrain import grounding_batch
from .train import DemoSet, _normalise, augment, cone_guided, load_demos, normalised

__all__ = ["finetune", "main"]


def finetune(model: BackboneVla, data: DemoSet, *, steps: int, batch: int = 64, lr: float = 1e-3,
             backbone_lr_scale: float = 0.0, warmup: int = 100, shift: int = 4, seed: int = 0,
             aux_weight: float = 1.0, guided_prob: float = 0.0, cone_prob: float = 0.0, attn_layer: int = -1,
             val_episodes: int = 10, out: Path | None = None, save_every: int = 500, log_every: int = 100,
             info: dict[str, Any] | None = None, max_seconds: float = 0.0,
             read_layer: int | None = None, grounding: GroundingSet | None = None,
             grounding_weight: float = 1.0, grounding_batch_size: int = 32) -> tuple[BackboneVla, dict[str, Any]]:
    if steps < 1:
        raise ValueError(f"steps: must be >= 1, got {steps}")
    if grounding is not None and backbone_lr_scale <= 0:
        raise ValueError("grounding: co-training needs a trained backbone (backbone_lr_scale > 0)")
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    # the data's action / state normalisation goes into the model (as ata_sim.train does)
    cfg = normalised(model.cfg, data)
    if read_layer is not None:  # which backbone layer the (still untrained) expert reads
        cfg = replace(cfg, read_layer=read_layer)  # type: ignore[call-arg]
    tuned = BackboneVla(cfg)  # type: ignore[arg-type]
    state = {k: v for k, v in model.state_dict().items()
             if k not in ("action_scale", "action_offset", "state_offset", "state_scale")}
    tuned.load_state_dict(state, strict=False)
    model = tuned
    frozen = backbone_lr_scale <= 0
    for p in model.backbone_parameters():
        p.requires_grad_(not frozen)
    groups: list[dict[str, Any]] = [{"params": model.expert_parameters(), "scale": 1.0}]
    if not frozen and grounding is not None:  # the answer head learns at the expert's rate
        groups += [{"params": model.trunk_parameters(), "scale": backbone_lr_scale},
                   {"params": model.head_parameters(), "scale": 1.0}]
    elif not frozen:
        groups.append({"params": model.backbone_parameters(), "scale": backbone_lr_scale})
    opt = torch.optim.AdamW(groups, lr=lr, weight_decay=1e-4)
    layer = attn_layer if attn_layer >= 0 else model.cfg.layers + attn_layer
    val_eps = set(rng.choice(data.episodes, size=val_episodes, replace=False).tolist()) if val_episodes else set()
    is_val = np.isin(data.episode_of, list(val_eps))
    train_idx, val_idx = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    tokens = np.stack([tokenize(t, model.cfg.instruction_tokens) for t in data.instructions])
    scale = torch.tensor(model.cfg.action_scale)

    def lr_at(step: int) -> float:
        if step < warmup:
            return lr * (step + 1) / warmup
        p = (step - warmup) / max(1, steps - warmup)
        return lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, p)))

    def run(x01: torch.Tensor, ids: torch.Tensor, st: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = _normalise(x01, model.cfg)
        if frozen:
            with torch.no_grad():
                hidden, rows, bias = model.backbone(x, ids)
        else:
            hidden, rows, bias = model.backbone(x, ids)
        raw, aux = model.act(hidden, bias, st)
        return raw, aux, rows

    def guide(x: torch.Tensor, ids: torch.Tensor, idx: np.ndarray, moved: torch.Tensor) -> torch.Tensor:
        n, _, h, w = x.shape
        out = x
        pick = torch.rand(n, generator=gen) < guided_prob
        if bool(pick.any()):
            with torch.no_grad():
                _, rows, _ = model.backbone(_normalise(x[pick], model.cfg), ids[pick])
            out = out.clone()
            out[pick] = blend(x[pick], attention_masks(rows, layer, model.cfg.grid, h, w))
        return cone_guided(out, x, data, idx, moved, cone_prob, gen)

    def val_loss() -> float:
        model.eval()
        sel = val_idx[:: max(1, val_idx.size // 1024)][:1024]
        total, count = 0.0, 0
        with torch.no_grad():
            for s in range(0, sel.size, 256):
                i = sel[s:s + 256]
                x = torch.from_numpy(data.images[i]).permute(0, 3, 1, 2).float() / 255.0
                raw, _, _ = run(x, torch.from_numpy(tokens[data.episode_of[i]]), torch.from_numpy(data.states[i]))
                target = torch.from_numpy(data.chunk(i, model.cfg.horizon)) / scale
                total += float(torch.nn.functional.mse_loss(raw, target, reduction="sum"))
                count += target.numel()
        model.train()
        return total / max(count, 1)

    summary: dict[str, Any] = {"stage": "finetune", "seed": seed, "steps": steps, "batch": batch, "lr": lr,
                               "backbone_lr_scale": backbone_lr_scale, "guided_prob": guided_prob,
                               "cone_prob": cone_prob, "attn_layer": layer, "episodes": data.episodes,
                               "read_layer": model.cfg.read_index, "frames": len(data),
                               "val_episodes": sorted(int(e) for e in val_eps),
                               "grounding_frames": len(grounding) if grounding is not None else 0,
                               "grounding_weight": grounding_weight if grounding is not None else 0.0,
                               **(info or {})}
    t0 = time.monotonic()
    running, g_running, done = 0.0, 0.0, 0
    model.train()
    for step in range(steps):
        for g in opt.param_groups:
            g["lr"] = lr_at(step) * g["scale"]
        idx = rng.choice(train_idx, size=batch, replace=train_idx.size < batch)
        x, moved = augment(torch.from_numpy(data.images[idx]), shift, gen)
        ids = torch.from_numpy(tokens[data.episode_of[idx]])
        st = torch.from_numpy(data.states[idx])
        if guided_prob > 0 or cone_prob > 0:
            x = guide(x, ids, idx, moved)
        raw, aux, _ = run(x, ids, st)
        target = torch.from_numpy(data.chunk(idx, model.cfg.horizon)) / scale
        loss = torch.nn.functional.mse_loss(raw, target)
        uv = torch.from_numpy(data.target_uv[data.episode_of[idx]]) + moved * (2.0 / (model.cfg.image_size - 1))
        ok = torch.isfinite(uv).all(dim=1)
        if aux_weight > 0 and bool(ok.any()):
            loss = loss + aux_weight * torch.nn.functional.mse_loss(aux[ok], uv[ok])
        if grounding is not None:
            gi = rng.integers(0, len(grounding), size=grounding_batch_size)
            xg, idg, ans, _ = grounding_batch(grounding, gi, rng, gen, model.cfg, shift, 0.3, where_share=0.8)
            hidden_g, _, bias_g = model.backbone(xg, idg)
            g_loss = torch.nn.functional.cross_entropy(model.answer_logits(hidden_g, bias_g), ans)
            g_running += g_loss.item()
            loss = loss + grounding_weight * g_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for g in groups for p in g["params"]], 1.0)
        opt.step()
        running += loss.item()
        done = step + 1
        el = time.monotonic() - t0
        stop = bool(max_seconds) and el > max_seconds
        if done % log_every == 0 or done == steps or stop:
            n = log_every if done % log_every == 0 else done % log_every
            msg = f"step {done}/{steps} loss {running / max(n, 1):.4f} {done * batch / el:.0f} samples/s {el:.0f}s"
            if grounding is not None:
                msg += f" grounding loss {g_running / max(n, 1):.4f}"
                summary["grounding_loss"] = g_running / max(n, 1)
                g_running = 0.0
            if val_idx.size and (done % (5 * log_every) == 0 or done == steps or stop):
                summary["val_loss"] = val_loss()
                msg += f" val {summary['val_loss']:.4f}"
            print(msg, file=sys.stderr, flush=True)
            summary["train_loss"] = running / max(n, 1)
            running = 0.0
        if out is not None and (done % save_every == 0 or done == steps or stop):
            summary["trained_steps"] = done
            summary["train_seconds"] = round(el, 1)
            save_policy(model.eval(), out, summary)
            model.train()
        if stop:
            break
    summary["trained_steps"] = done
    summary["train_seconds"] = round(time.monotonic() - t0, 1)
    if out is not None:
        save_policy(model.eval(), out, summary)
    return model.eval(), summary


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--init", type=Path, required=True, help="pretrained backbone (ata_sim.pretrain)")
    ap.add_argument("--demos", type=Path, nargs="+", required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--backbone-lr-scale", type=float, default=0.0, help="0: backbone frozen")
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--shift", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--aux-weight", type=float, default=1.0)
    ap.add_argument("--guided-prob", type=float, default=0.0)
    ap.add_argument("--cone-prob", type=float, default=0.0)
    ap.add_argument("--attn-layer", type=int, default=-1)
    ap.add_argument("--val-episodes", type=int, default=10)
    ap.add_argument("--save-every", type=int, default=500)
    ap.add_argument("--log-every", type=int, default=100)
    ap.add_argument("--max-minutes", type=float, default=0.0)
    ap.add_argument("--grounding", type=Path, nargs="*", default=[],
                    help="ata_sim.grounding .npz files to co-train on (needs --backbone-lr-scale > 0)")
    ap.add_argument("--grounding-weight", type=float, default=1.0)
    ap.add_argument("--grounding-batch", type=int, default=32)
    ap.add_argument("--read-layer", type=int, default=None,
                    help="backbone layer the expert cross-attends to (default: the pretrained config's)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, prev = load_policy(args.init)
    if not isinstance(model, BackboneVla):
        ap.error(f"--init: {args.init} is not a BackboneVla (ata_sim.pretrain) model")
    if args.grounding and args.backbone_lr_scale <= 0:
        ap.error("--grounding: co-training needs --backbone-lr-scale > 0 (a frozen backbone learns nothing from it)")
    if args.grounding_batch < 1:
        ap.error(f"--grounding-batch: must be >= 1, got {args.grounding_batch}")
    if not args.grounding_weight >= 0:
        ap.error(f"--grounding-weight: must be >= 0, got {args.grounding_weight}")
    grounding = load_grounding(args.grounding) if args.grounding else None
    data = load_demos(args.demos, model.cfg.image_size)
    print(f"loaded {data.episodes} episodes, {len(data)} frames", file=sys.stderr)
    command = f"{prev.get('command', '?')} && python -m ata_sim.finetune " + " ".join(
        argv if argv is not None else sys.argv[1:])
    _, summary = finetune(model, data, steps=args.steps, batch=args.batch, lr=args.lr,
                          backbone_lr_scale=args.backbone_lr_scale, warmup=args.warmup, shift=args.shift,
                          seed=args.seed, aux_weight=args.aux_weight, guided_prob=args.guided_prob,
                          cone_prob=args.cone_prob, attn_layer=args.attn_layer, val_episodes=args.val_episodes,
                          out=args.out, save_every=args.save_every, log_every=args.log_every,
                          max_seconds=60.0 * args.max_minutes, read_layer=args.read_layer,
                          grounding=grounding, grounding_weight=args.grounding_weight,
                          grounding_batch_size=args.grounding_batch,
                          info={"command": command, "threads": args.threads,
                                "pretrain": {k: prev.get(k) for k in ("steps", "trained_steps", "train_seconds",
                                                                      "val_accuracy", "frames")}})
    print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
    main()
