"""Training-time helpers that make the policy's attention and inputs match what ATA does at run time.

Two optional terms of :func:`ata_sim.train.train`:

- **attention localisation** (``--attn-weight``): a cross-entropy between the readout token's
  head-averaged attention over the image tokens at one layer (renormalised to sum 1) and a
  Gaussian over the patch grid centred on the target's pixel (before the grasp: where the
  expert closes the gripper; after it: the projected tool centre point, which carries the
  object). Large VLAs attend to the object of the instruction without being told to (the
  paper's premise); a 400k-parameter policy trained on 2,000 demos does not, so it is taught.
- **guided-frame augmentation** (``--guided-prob``, ``--cone-prob``): a share of the training
  frames is greyed out exactly the way ``ata serve`` does it, with the model's own attention
  (a no-grad forward of the same batch: z-score -> sigmoid -> bilinear upsample, paper
  Eq. M_attn) or the action cone from the frame's end-effector pose and camera (Eq. M_act),
  blended onto the background grey (Eq. o_attn / o_act). A policy that never saw a greyed
  frame meets one only when guidance fires; this makes a guided frame in-distribution.

The formulas follow ``tests/golden/ata_reference.py`` (the specification of the Rust core), in
torch and batched; ``clients/sim/tests/test_guided_aug.py`` checks them against it.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = [
    "BACKGROUND",
    "attention_masks",
    "attention_target",
    "blend",
    "cone_masks",
    "localisation_loss",
]

#: The server's default blend background (128, 128, 128), in 0..1.
BACKGROUND = 128.0 / 255.0
#: Below this standard deviation an attention map is constant: the server does not guide.
STD_EPS = 1e-12


def attention_target(uv: torch.Tensor, grid: int, image_size: int, sigma_patches: float) -> torch.Tensor:
    """Gaussian distributions over the ``grid x grid`` patches (row-major), ``[B, grid*grid]``.

    ``uv``: ``[B, 2]`` target pixel (x, y) normalised to [-1, 1] (``2 * px / (size - 1) - 1``).
    Rows whose ``uv`` is not finite are all zero (no target: no loss).
    """
    if sigma_patches <= 0:
        raise ValueError(f"sigma_patches: must be > 0, got {sigma_patches}")
    patch = image_size / grid
    px = (uv + 1.0) * 0.5 * (image_size - 1)  # pixel coordinates
    centres = (torch.arange(grid, dtype=uv.dtype) + 0.5) * patch - 0.5
    dx = (centres[None, :] - px[:, :1]) / (sigma_patches * patch)  # [B, grid] over columns
    dy = (centres[None, :] - px[:, 1:]) / (sigma_patches * patch)  # [B, grid] over rows
    logits = -0.5 * (dy[:, :, None] ** 2 + dx[:, None, :] ** 2)
    q = torch.softmax(logits.reshape(uv.shape[0], -1), dim=-1)
    ok = torch.isfinite(uv).all(dim=1, keepdim=True)
    return torch.where(ok, q, torch.zeros_like(q))


def _image_attention(rows: torch.Tensor, layer: int, image_tokens: int) -> torch.Tensor:
    """Head-mean attention of the readout over the image tokens at ``layer``: ``[B, image_tokens]``."""
    if not 0 <= layer < rows.shape[1]:
        raise ValueError(f"layer: must be in 0..{rows.shape[1] - 1}, got {layer}")
    return rows[:, layer].mean(dim=1)[:, :image_tokens]


def localisation_loss(rows: torch.Tensor, layer: int, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the renormalised image attention at ``layer`` against ``target``.

    ``rows``: ``[B, layers, heads, seq]`` (the model's attention output); ``target``:
    :func:`attention_target`. Rows with an all-zero target are ignored; 0 when none is left.
    """
    p = _image_attention(rows, layer, target.shape[1])
    p = p / p.sum(dim=-1, keepdim=True).clamp(min=1e-12)
    has = target.sum(dim=-1) > 0
    if not bool(has.any()):
        return rows.new_zeros(())
    ce = -(target * torch.log(p.clamp(min=1e-8))).sum(dim=-1)
    return ce[has].mean()


def attention_masks(rows: torch.Tensor, layer: int, grid: int, height: int, width: int) -> torch.Tensor:
    """The server's attention mask (paper Eq. M_attn) for each sample: ``[B, height, width]``.

    A constant map (std below :data:`STD_EPS`) gives an all-ones mask (the server does not guide).
    """
    psi = _image_attention(rows, layer, grid * grid).to(torch.float64)
    mean = psi.mean(dim=-1, keepdim=True)
    std = psi.std(dim=-1, keepdim=True, unbiased=False)
    s = torch.sigmoid((psi - mean) / std.clamp(min=STD_EPS))
    m = F.interpolate(s.reshape(-1, 1, grid, grid), size=(height, width), mode="bilinear", align_corners=False)
    m = m[:, 0]
    return torch.where((std >= STD_EPS)[:, :, None], m, torch.ones_like(m)).to(torch.float32)


def _quat_xyzw_to_matrix(q: torch.Tensor) -> torch.Tensor:
    q = q / q.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*q.shape[:-1], 3, 3)


def cone_masks(
    eef_pos: torch.Tensor,
    eef_quat_xyzw: torch.Tensor,
    k: torch.Tensor,
    cam_to_world: torch.Tensor,
    height: int,
    width: int,
    *,
    tool_axis: tuple[float, float, float] = (0.0, 0.0, 1.0),
    z_depth: float = 0.1,
    alpha_deg: float = 150.0,
    shift_px: torch.Tensor | None = None,
) -> torch.Tensor:
    """The server's action-cone mask (paper Eq. M_act) per sample: ``[B, height, width]``.

    ``k`` ``[B, 3, 3]`` intrinsics and ``cam_to_world`` ``[B, 4, 4]`` (OpenCV axes) of the frame
    as rendered; ``shift_px`` ``[B, 2]`` moves the cone with a shift augmentation of the image.
    Where the server would not guide (base or tip behind the camera, the axis projecting to a
    point) the mask is all ones.
    """
    dtype = torch.float64
    pos, k, c2w = eef_pos.to(dtype), k.to(dtype), cam_to_world.to(dtype)
    axis = torch.tensor(tool_axis, dtype=dtype)
    d = _quat_xyzw_to_matrix(eef_quat_xyzw.to(dtype)) @ (axis / axis.norm())
    rot, t = c2w[:, :3, :3], c2w[:, :3, 3]

    def project(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c = (rot.transpose(1, 2) @ (p - t)[:, :, None])[:, :, 0]
        z = c[:, 2]
        zs = torch.where(z > 0, z, torch.ones_like(z))
        return k[:, 0, 0] * c[:, 0] / zs + k[:, 0, 2], k[:, 1, 1] * c[:, 1] / zs + k[:, 1, 2], z

    u0, v0, z0 = project(pos)
    ut, vt, zt = project(pos + z_depth * d)
    du, dv = ut - u0, vt - v0
    if shift_px is not None:
        u0, v0 = u0 + shift_px[:, 0].to(dtype), v0 + shift_px[:, 1].to(dtype)
    dir_len = torch.hypot(du, dv)
    ok = (z0 > 0) & (zt > 0) & (dir_len >= 1e-6)
    u = torch.arange(width, dtype=dtype)[None, None, :] - u0[:, None, None]
    v = torch.arange(height, dtype=dtype)[None, :, None] - v0[:, None, None]
    off = torch.hypot(u, v)
    at_base = off < 1e-6
    psi = (u * du[:, None, None] + v * dv[:, None, None]) / (
        torch.where(at_base, torch.ones_like(off), off) * dir_len.clamp(min=1e-12)[:, None, None]
    )
    c = math.cos(math.radians(alpha_deg) / 2.0)
    m = torch.where(at_base, torch.ones_like(psi), ((psi - c) / (1.0 - c)).clamp(0.0, 1.0))
    return torch.where(ok[:, None, None], m, torch.ones_like(m)).to(torch.float32)


def blend(x01: torch.Tensor, mask: torch.Tensor, background: float = BACKGROUND) -> torch.Tensor:
    """``o * M + (1 - M) * bg`` (paper Eq. o_attn / o_act) on ``[B, 3, H, W]`` images in 0..1,
    rounded to the 8-bit levels the server sends."""
    m = mask[:, None]
    out = x01 * m + (1.0 - m) * background
    return torch.round(out * 255.0) / 255.0
