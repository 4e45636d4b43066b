"""Behaviour cloning of :class:`~ata_sim.policy.VlaPolicy` on the scripted expert's demos.

    python -m ata_sim.train --demos out/sim/demos/clean --out clients/sim/models/vla.safetensors \\
        --steps 6000 --seed 0

Demos are the collector's ``*.npz`` files, one per episode: ``images (T, H, W, 3)`` uint8,
``states (T, 8)`` float32 (``eef_pos(3), eef_quat_xyzw(4), gripper(1)``), ``actions (T, 4)``
float32, ``instruction`` (str), ``success`` (bool); only successful episodes are used.

Each sample is one frame with its instruction and state; the target is the action chunk
``actions[t : t + horizon]`` (the last action repeated past the episode's end), normalised
per dimension (xyz by their largest absolute value, gripper as is). Loss: mean squared error
on the normalised chunk. Augmentation: a random shift of up to ``--shift`` pixels (edge
padding) and a brightness/contrast jitter. AdamW with a linear warm-up and a cosine decay over
``--steps``; a checkpoint is written every ``--save-every`` steps and at the end, so an
interrupted run leaves usable weights. The run is deterministic for a given seed, data and
thread count (``--threads``, default 1: on a shared 2-core machine one thread is faster).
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
import numpy.typing as npt
import torch

from .guided_aug import attention_masks, attention_target, blend, cone_masks, localisation_loss
from .policy import PolicyConfig, VlaPolicy, save_policy, tokenize

__all__ = ["DemoSet", "load_demos", "main", "train"]

#: Indices of ``eef_pos`` (3) and the gripper (1) in the collector's 8-value state.
STATE_COLUMNS = (0, 1, 2, 7)


class DemoSet:
    """All frames of a set of demos in memory, with per-frame episode index and time step."""

    def __init__(
        self,
        images: npt.NDArray[np.uint8],
        states: npt.NDArray[np.float32],
        actions: npt.NDArray[np.float32],
        instructions: list[str],
        episode_of: npt.NDArray[np.int64],
        episode_start: npt.NDArray[np.int64],
        episode_len: npt.NDArray[np.int64],
        target_uv: npt.NDArray[np.float32] | None = None,
        *,
        quats: npt.NDArray[np.float32] | None = None,
        camera_k: npt.NDArray[np.float64] | None = None,
        cam_to_world: npt.NDArray[np.float64] | None = None,
        frame_uv: npt.NDArray[np.float32] | None = None,
    ) -> None:
        self.images = images
        self.states = states
        self.actions = actions
        self.instructions = instructions
        self.episode_of = episode_of
        self.episode_start = episode_start
        self.episode_len = episode_len
        #: per episode: the target's pixel position in [-1, 1] (x, y), NaN when unknown
        self.target_uv = (
            target_uv if target_uv is not None else np.full((len(instructions), 2), np.nan, dtype=np.float32)
        )
        n, e = int(images.shape[0]), len(instructions)
        #: per frame: the end effector's orientation quaternion (x, y, z, w)
        self.quats = quats if quats is not None else np.tile(np.array([0, 0, 0, 1], dtype=np.float32), (n, 1))
        #: per episode: the front camera's intrinsics (3x3) and camera-to-world pose (4x4), NaN if unknown
        self.camera_k = camera_k if camera_k is not None else np.full((e, 3, 3), np.nan)
        self.cam_to_world = cam_to_world if cam_to_world is not None else np.full((e, 4, 4), np.nan)
        #: per frame: where the target object is in the image, in [-1, 1], NaN when unknown
        self.frame_uv = frame_uv if frame_uv is not None else np.full((n, 2), np.nan, dtype=np.float32)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def episodes(self) -> int:
        return len(self.instructions)

    def chunk(self, idx: npt.NDArray[np.int64], horizon: int) -> npt.NDArray[np.float32]:
        """Action chunks ``[len(idx), horizon, dim]`` (the episode's last action past its end)."""
        ep = self.episode_of[idx]
        start, length = self.episode_start[ep], self.episode_len[ep]
        t = idx - start
        steps = np.minimum(t[:, None] + np.arange(horizon)[None, :], (length - 1)[:, None])
        return self.actions[start[:, None] + steps]


def cone_guided(out: torch.Tensor, x: torch.Tensor, data: DemoSet, idx: npt.NDArray[np.int64],
                moved: torch.Tensor, prob: float, gen: torch.Generator) -> torch.Tensor:
    """``out`` (a batch of ``x``, maybe already guided) with a random share ``prob`` of the frames
    whose episode has camera params greyed out by the action cone, as ``ata serve`` would."""
    n, _, h, w = x.shape
    pick = torch.rand(n, generator=gen) < prob
    ep = data.episode_of[idx]
    pick &= torch.from_numpy(np.isfinite(data.cam_to_world[ep]).all(axis=(1, 2)))
    if bool(pick.any()):
        sel, sel_ep = idx[pick.numpy()], ep[pick.numpy()]
        m = cone_masks(torch.from_numpy(data.states[sel, :3]), torch.from_numpy(data.quats[sel]),
                       torch.from_numpy(data.camera_k[sel_ep]), torch.from_numpy(data.cam_to_world[sel_ep]),
                       h, w, shift_px=moved[pick])
        out = out.clone() if out is x else out
        out[pick] = blend(out[pick], m)
    return out


def load_demos(paths: list[Path], image_size: int) -> DemoSet:
    """Read successful episodes from ``*.npz`` files (directories are globbed)."""
    files: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            files.extend(sorted(p.glob("*.npz")))
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(f"demos: no such file or directory {p}")
    if not files:
        raise ValueError(f"demos: no *.npz files under {[str(p) for p in paths]}")
    imgs, sts, acts, instr, lens, uvs = [], [], [], [], [], []
    quats, ks, c2ws, fuvs = [], [], [], []
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            if "success" in z and not bool(z["success"]):
                continue
            im, st, ac = z["images"], z["states"], z["actions"]
            text = str(z["instruction"])
            cam = (z["camera_K"], z["cam_to_world"]) if "camera_K" in z and "cam_to_world" in z else None
        if im.ndim != 4 or im.shape[1:] != (image_size, image_size, 3) or im.dtype != np.uint8:
            raise ValueError(
                f"{f}: images: expected (T, {image_size}, {image_size}, 3) uint8, got {im.shape} {im.dtype}"
            )
        if st.ndim != 2 or st.shape[1] < 8 or st.shape[0] != im.shape[0]:
            raise ValueError(f"{f}: states: expected (T={im.shape[0]}, 8), got {st.shape}")
        if ac.ndim != 2 or ac.shape[1] != 4 or ac.shape[0] != im.shape[0]:
            raise ValueError(f"{f}: actions: expected (T={im.shape[0]}, 4), got {ac.shape}")
        imgs.append(im)
        sts.append(st[:, list(STATE_COLUMNS)].astype(np.float32))
        acts.append(ac.astype(np.float32))
        instr.append(text)
        lens.append(im.shape[0])
        uvs.append(grasp_pixel(st, ac, cam, image_size))
        quats.append(st[:, 3:7].astype(np.float32))
        ks.append(np.asarray(cam[0], dtype=np.float64) if cam else np.full((3, 3), np.nan))
        c2ws.append(np.asarray(cam[1], dtype=np.float64) if cam else np.full((4, 4), np.nan))
        fuvs.append(object_pixels(st, ac, cam, image_size))
    if not imgs:
        raise ValueError("demos: no successful episodes")
    length = np.asarray(lens, dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(length)[:-1]]).astype(np.int64)
    episode_of = np.repeat(np.arange(len(lens), dtype=np.int64), length)
    return DemoSet(np.concatenate(imgs), np.concatenate(sts), np.concatenate(acts), instr, episode_of, start, length,
                   np.asarray(uvs, dtype=np.float32), quats=np.concatenate(quats), camera_k=np.stack(ks),
                   cam_to_world=np.stack(c2ws), frame_uv=np.concatenate(fuvs))


def grasp_pixel(
    states: npt.NDArray[np.floating], actions: npt.NDArray[np.floating], cam: tuple[Any, Any] | None, size: int
) -> tuple[float, float]:
    """Where the target is in the image, in [-1, 1]: the TCP at the first "close" action, projected.

    Used only for the auxiliary loss; NaN when the episode has no close action or no camera.
    """
    close = np.flatnonzero(actions[:, 3] > 0)
    if cam is None or close.size == 0:
        return (float("nan"), float("nan"))
    k, c2w = np.asarray(cam[0], dtype=np.float64), np.asarray(cam[1], dtype=np.float64)
    p = states[close[0], :3].astype(np.float64)
    pc = c2w[:3, :3].T @ (p - c2w[:3, 3])
    if pc[2] <= 0:
        return (float("nan"), float("nan"))
    u = k[0, 0] * pc[0] / pc[2] + k[0, 2]
    v = k[1, 1] * pc[1] / pc[2] + k[1, 2]
    return (float(2 * u / (size - 1) - 1), float(2 * v / (size - 1) - 1))


def _project_uv(points: npt.NDArray[np.float64], cam: tuple[Any, Any], size: int) -> npt.NDArray[np.float32]:
    """World points ``[N, 3]`` to normalised pixels ``[N, 2]`` in [-1, 1]; NaN behind the camera."""
    k, c2w = np.asarray(cam[0], dtype=np.float64), np.asarray(cam[1], dtype=np.float64)
    pc = (points - c2w[:3, 3]) @ c2w[:3, :3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = k[0, 0] * pc[:, 0] / z + k[0, 2]
        v = k[1, 1] * pc[:, 1] / z + k[1, 2]
    uv = np.stack([2 * u / (size - 1) - 1, 2 * v / (size - 1) - 1], axis=1)
    uv[z <= 0] = np.nan
    return uv.astype(np.float32)


def object_pixels(
    states: npt.NDArray[np.floating], actions: npt.NDArray[np.floating], cam: tuple[Any, Any] | None, size: int
) -> npt.NDArray[np.float32]:
    """Per frame, where the target object is in the image, in [-1, 1] (for the attention target).

    Before the expert's first "close" action the object rests where the gripper will close on
    it; from then on it travels with the tool centre point. NaN without a close action or camera.
    """
    n = states.shape[0]
    close = np.flatnonzero(actions[:, 3] > 0)
    if cam is None or close.size == 0:
        return np.full((n, 2), np.nan, dtype=np.float32)
    pts = states[:, :3].astype(np.float64).copy()
    pts[: close[0]] = pts[close[0]]
    return _project_uv(pts, cam, size)


def normalised(cfg: PolicyConfig, data: DemoSet) -> PolicyConfig:
    """``cfg`` with action scale/offset and state offset/scale from the data (saved inside the model)."""
    amax = np.abs(data.actions[:, :3]).max(axis=0)
    s_mean = data.states.mean(axis=0)
    s_std = data.states.std(axis=0)
    return replace(
        cfg,
        action_scale=(*(float(max(v, 1e-4)) for v in amax), 1.0),
        action_offset=(0.0, 0.0, 0.0, 0.0),
        state_offset=tuple(float(v) for v in s_mean),
        state_scale=tuple(float(max(v, 1e-3)) for v in s_std),
    )


def augment(images: torch.Tensor, shift: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Random shift (edge padding) and brightness/contrast jitter of a uint8 NHWC batch.

    Returns float NCHW in 0..1 and each image's content displacement in pixels ``(dx, dy)``.
    """
    x = images.permute(0, 3, 1, 2).float() / 255.0
    n, _, h, w = x.shape
    moved = torch.zeros(n, 2)
    if shift > 0:
        padded = torch.nn.functional.pad(x, (shift, shift, shift, shift), mode="replicate")
        off = torch.randint(0, 2 * shift + 1, (n, 2), generator=gen)
        x = torch.stack([padded[i, :, oy : oy + h, ox : ox + w] for i, (oy, ox) in enumerate(off.tolist())])
        moved = torch.stack([shift - off[:, 1], shift - off[:, 0]], dim=1).float()
    bright = (torch.rand(n, 1, 1, 1, generator=gen) - 0.5) * 0.2
    contrast = 1.0 + (torch.rand(n, 1, 1, 1, generator=gen) - 0.5) * 0.2
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    return ((x - mean) * contrast + mean + bright).clamp(0.0, 1.0), moved


def _normalise(x01: torch.Tensor, cfg: PolicyConfig) -> torch.Tensor:
    mean = torch.tensor(cfg.image_mean).view(1, 3, 1, 1)
    std = torch.tensor(cfg.image_std).view(1, 3, 1, 1)
    return (x01 - mean) / std


def train(
    data: DemoSet,
    cfg: PolicyConfig,
    *,
    steps: int,
    batch: int = 64,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    warmup: int = 200,
    shift: int = 4,
    seed: int = 0,
    val_episodes: int = 0,
    out: Path | None = None,
    save_every: int = 1000,
    log_every: int = 100,
    info: dict[str, Any] | None = None,
    aux_weight: float = 1.0,
    init: VlaPolicy | None = None,
    attn_weight: float = 0.0,
    attn_layer: int = -1,
    attn_sigma: float = 1.0,
    guided_prob: float = 0.0,
    cone_prob: float = 0.0,
    attn_data: DemoSet | None = None,
    attn_batch: int = 0,
) -> tuple[VlaPolicy, dict[str, Any]]:
    """Train from scratch (or on from ``init``); returns the model (eval mode) and a summary dict.

    ``attn_weight`` / ``attn_layer`` / ``attn_sigma``: the attention-localisation term, and
    ``guided_prob`` / ``cone_prob``: the share of frames greyed out with the model's own
    attention mask / the action cone (see :mod:`ata_sim.guided_aug`). ``attn_data``: frames
    that only the attention term sees (``attn_batch`` of them per step, no behaviour cloning on
    them), e.g. denser scenes of the training kinds.
    """
    if steps < 1:
        raise ValueError(f"steps: must be >= 1, got {steps}")
    if batch < 1:
        raise ValueError(f"batch: must be >= 1, got {batch}")
    if val_episodes >= data.episodes:
        raise ValueError(f"val_episodes: must be < the number of episodes ({data.episodes}), got {val_episodes}")
    for name, p in (("guided_prob", guided_prob), ("cone_prob", cone_prob)):
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"{name}: must be in [0, 1], got {p}")
    if attn_weight < 0:
        raise ValueError(f"attn_weight: must be >= 0, got {attn_weight}")
    if attn_data is not None and (attn_batch < 1 or attn_weight <= 0):
        raise ValueError(f"attn_data: needs attn_batch >= 1 and attn_weight > 0, got {attn_batch} and {attn_weight}")
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    if init is not None:  # continue from a checkpoint: its architecture and normalisation
        model, cfg = init, init.cfg
    else:
        cfg = normalised(cfg, data)
        model = VlaPolicy(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    layer = attn_layer if attn_layer >= 0 else cfg.layers + attn_layer
    if (attn_weight > 0 or guided_prob > 0) and not 0 <= layer < cfg.layers:
        raise ValueError(f"attn_layer: must be in -{cfg.layers}..{cfg.layers - 1}, got {attn_layer}")

    val_eps = set(rng.choice(data.episodes, size=val_episodes, replace=False).tolist()) if val_episodes else set()
    is_val = np.isin(data.episode_of, list(val_eps))
    train_idx, val_idx = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    def instruction_ids(demos: DemoSet) -> npt.NDArray[np.int64]:
        return np.stack([tokenize(t, cfg.instruction_tokens) for t in demos.instructions])

    tokens = instruction_ids(data)
    attn_tokens = instruction_ids(attn_data) if attn_data is not None else None
    scale = torch.tensor(cfg.action_scale)

    def batch_tensors(idx: npt.NDArray[np.int64], aug: bool) -> tuple[torch.Tensor, ...]:
        x, ids, st, target, uv, _, _ = raw_batch(idx, aug)
        return _normalise(x, cfg), ids, st, target, uv

    def raw_batch(idx: npt.NDArray[np.int64], aug: bool, src: DemoSet = data,
                  src_tokens: npt.NDArray[np.int64] = tokens) -> tuple[torch.Tensor, ...]:
        """Images in 0..1 (augmented), tokens, state, target chunk, aux target, frame target, shift."""
        imgs = torch.from_numpy(src.images[idx])
        if aug:
            x, moved = augment(imgs, shift, gen)
        else:
            x, moved = imgs.permute(0, 3, 1, 2).float() / 255.0, torch.zeros(len(idx), 2)
        ids = torch.from_numpy(src_tokens[src.episode_of[idx]])
        st = torch.from_numpy(src.states[idx])
        target = torch.from_numpy(src.chunk(idx, cfg.horizon)) / scale
        to_uv = moved * (2.0 / (cfg.image_size - 1))
        uv = torch.from_numpy(src.target_uv[src.episode_of[idx]]) + to_uv
        frame_uv = torch.from_numpy(src.frame_uv[idx]) + to_uv
        return x, ids, st, target, uv, frame_uv, moved

    def guide(x: torch.Tensor, ids: torch.Tensor, st: torch.Tensor, idx: npt.NDArray[np.int64],
              moved: torch.Tensor) -> torch.Tensor:
        """Grey out a random share of the batch the way ``ata serve`` would (own attention, cone)."""
        n, _, h, w = x.shape
        out = x
        pick = torch.rand(n, generator=gen) < guided_prob
        if bool(pick.any()):
            was_training = model.training
            model.eval()
            with torch.no_grad():
                _, rows, _ = model.forward_train(_normalise(x[pick], cfg), ids[pick], st[pick])
            model.train(was_training)
            out = out.clone()
            out[pick] = blend(x[pick], attention_masks(rows, layer, cfg.grid, h, w))
        return cone_guided(out, x, data, idx, moved, cone_prob, gen)

    def attention_only_loss() -> torch.Tensor:
        """The localisation term on a batch of ``attn_data`` (shift/jitter augmented)."""
        assert attn_data is not None and attn_tokens is not None
        idx = rng.integers(0, len(attn_data), size=attn_batch)
        x, ids, st, _, _, frame_uv, _ = raw_batch(idx, True, attn_data, attn_tokens)
        _, rows, _ = model.forward_train(_normalise(x, cfg), ids, st)
        return localisation_loss(rows, layer, attention_target(frame_uv, cfg.grid, cfg.image_size, attn_sigma))

    def lr_at(step: int) -> float:
        if step < warmup:
            return lr * (step + 1) / warmup
        p = (step - warmup) / max(1, steps - warmup)
        return lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, p)))

    summary: dict[str, Any] = {
        "seed": seed, "steps": steps, "batch": batch, "lr": lr, "shift": shift, "aux_weight": aux_weight,
        "attn_weight": attn_weight, "attn_layer": layer, "attn_sigma": attn_sigma, "guided_prob": guided_prob,
        "cone_prob": cone_prob, "attn_batch": attn_batch if attn_data is not None else 0,
        "attn_episodes": attn_data.episodes if attn_data is not None else 0,
        "episodes": data.episodes, "frames": len(data), "train_frames": int(train_idx.size),
        "val_episodes": sorted(int(e) for e in val_eps), **(info or {}),
    }
    t0 = time.monotonic()
    running, running_attn = 0.0, 0.0
    model.train()
    for step in range(steps):
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        idx = rng.choice(train_idx, size=batch, replace=train_idx.size < batch)
        x, ids, st, target, uv, frame_uv, moved = raw_batch(idx, aug=True)
        if guided_prob > 0 or cone_prob > 0:
            x = guide(x, ids, st, idx, moved)
        raw, rows, aux = model.forward_train(_normalise(x, cfg), ids, st)
        loss = torch.nn.functional.mse_loss(raw, target)
        if attn_weight > 0:
            q = attention_target(frame_uv, cfg.grid, cfg.image_size, attn_sigma)
            attn_loss = localisation_loss(rows, layer, q)
            if attn_data is not None:
                attn_loss = 0.5 * (attn_loss + attention_only_loss())
            loss = loss + attn_weight * attn_loss
            running_attn += attn_loss.item()
        if aux is not None:
            ok = torch.isfinite(uv).all(dim=1)
            if bool(ok.any()):
                loss = loss + aux_weight * torch.nn.functional.mse_loss(aux[ok], uv[ok])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        running += loss.item()
        done = step + 1
        if done % log_every == 0 or done == steps:
            n = log_every if done % log_every == 0 else done % log_every
            el = time.monotonic() - t0
            msg = (f"step {done}/{steps} loss {running / n:.4f} lr {lr_at(step):.2e} "
                   f"{done * batch / el:.0f} samples/s {el:.0f}s")
            if attn_weight > 0:
                msg += f" attn-ce {running_attn / n:.3f}"
                summary["attn_ce"] = running_attn / n
            if val_idx.size and (done % (log_every * 5) == 0 or done == steps):
                msg += f" val {evaluate_loss(model, val_idx, batch_tensors):.4f}"
                model.train()
            print(msg, file=sys.stderr, flush=True)
            summary["train_loss"] = running / n
            running, running_attn = 0.0, 0.0
        if out is not None and (done % save_every == 0 or done == steps):
            summary["trained_steps"] = done
            summary["train_seconds"] = round(time.monotonic() - t0, 1)
            if val_idx.size:
                summary["val_loss"] = evaluate_loss(model, val_idx, batch_tensors)
                model.train()
            save_policy(model.eval(), out, summary)
            model.train()
    summary["trained_steps"] = steps
    summary["train_seconds"] = round(time.monotonic() - t0, 1)
    return model.eval(), summary


def evaluate_loss(model: VlaPolicy, idx: npt.NDArray[np.int64], make: Any, limit: int = 2048) -> float:
    """Mean normalised-chunk MSE on (up to ``limit``) held-out frames, no augmentation."""
    model.eval()
    idx = idx[:: max(1, idx.size // limit)][:limit]
    total, count = 0.0, 0
    with torch.no_grad():
        for s in range(0, idx.size, 256):
            img, ids, st, target, _ = make(idx[s : s + 256], False)
            raw, _ = model.forward_raw(img, ids, st)
            total += float(torch.nn.functional.mse_loss(raw, target, reduction="sum"))
            count += target.numel()
    return total / max(count, 1)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", type=Path, nargs="+", required=True, help="*.npz files or directories")
    ap.add_argument("--out", type=Path, required=True, help="output .safetensors")
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--shift", type=int, default=4, help="random-shift augmentation, pixels")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--val-episodes", type=int, default=10)
    ap.add_argument("--save-every", type=int, default=500)
    ap.add_argument("--log-every", type=int, default=100)
    ap.add_argument("--camera", default="front")
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--d-model", type=int, default=96)
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=4)
    ap.add_argument("--no-coords", action="store_true", help="no CoordConv channels / patch-token norm")
    ap.add_argument("--no-film", action="store_true", help="no FiLM conditioning of the stem on the instruction")
    ap.add_argument("--init", type=Path, default=None,
                    help="continue from these weights (their architecture; the flags above are ignored)")
    ap.add_argument("--aux-weight", type=float, default=1.0,
                    help="weight of the auxiliary target-position loss (0: no auxiliary head)")
    ap.add_argument("--attn-weight", type=float, default=0.0,
                    help="weight of the attention-localisation loss (readout attention -> target patch)")
    ap.add_argument("--attn-layer", type=int, default=-1, help="layer of that loss and of --guided-prob masks")
    ap.add_argument("--attn-sigma", type=float, default=1.0, help="width of the target Gaussian, in patches")
    ap.add_argument("--guided-prob", type=float, default=0.0,
                    help="share of frames greyed out with the model's own attention mask, as ata serve does")
    ap.add_argument("--cone-prob", type=float, default=0.0,
                    help="share of frames greyed out with the action cone of their end-effector pose")
    ap.add_argument("--attn-demos", type=Path, nargs="+", default=None,
                    help="demos seen only by the attention term (e.g. denser scenes), no behaviour cloning")
    ap.add_argument("--attn-batch", type=int, default=32, help="frames of --attn-demos per step")
    ap.add_argument("--observer", action="store_true",
                    help="add an observer token (PolicyConfig.observer): its attention is the probed one")
    args = ap.parse_args(argv)
    if args.threads < 1:
        ap.error(f"--threads: must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    cfg = PolicyConfig(camera=args.camera, image_size=args.image_size, grid=args.image_size // 8,
                       d_model=args.d_model, layers=args.layers, heads=args.heads, horizon=args.horizon,
                       coords=not args.no_coords, aux_target=args.aux_weight > 0, film=not args.no_film,
                       observer=args.observer)
    t = time.monotonic()
    data = load_demos(args.demos, args.image_size)
    print(f"loaded {data.episodes} episodes, {len(data)} frames in {time.monotonic() - t:.1f}s", file=sys.stderr)
    attn_data = load_demos(args.attn_demos, args.image_size) if args.attn_demos else None
    if attn_data is not None:
        print(f"attention-only: {attn_data.episodes} episodes, {len(attn_data)} frames", file=sys.stderr)
    command = "python -m ata_sim.train " + " ".join(argv if argv is not None else sys.argv[1:])
    init = None
    if args.init is not None:
        from .policy import load_policy

        init, prev = load_policy(args.init)
        if args.observer:
            from .policy import with_observer

            init = with_observer(init)
        init.train()
        command = f"{prev.get('command', '?')} && {command}"
    _, summary = train(
        data, cfg, steps=args.steps, batch=args.batch, lr=args.lr, warmup=args.warmup, shift=args.shift,
        seed=args.seed, val_episodes=args.val_episodes, out=args.out, save_every=args.save_every,
        log_every=args.log_every, info={"command": command, "threads": args.threads}, aux_weight=args.aux_weight,
        init=init, attn_weight=args.attn_weight, attn_layer=args.attn_layer, attn_sigma=args.attn_sigma,
        guided_prob=args.guided_prob, cone_prob=args.cone_prob, attn_data=attn_data, attn_batch=args.attn_batch,
    )
    print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
    main()
