# ruff: noqa
# One-off diagnostic (run with .venv/bin/python from the repository root):
#   stem_shape_capacity.py [STEPS] [fine]
# Can BackboneVla's conv stem encode shape at all? A fresh stem (same architecture) plus a
# linear layer is trained directly on the shape of the object under each patch (privileged
# labels, frames 0..5599 of the dense 4-colour x 2-shape grounding set; batch 64 frames,
# Adam 1e-3), then scored on frames 5600..6999. A diagnostic of the architecture, not a model
# anything uses. `fine`: a stem with one more convolution at full resolution (stride 1, 32
# channels) before the three stride-2 ones, to see whether resolution is what shape needs.
import sys, time
import numpy as np, torch
from ata_sim.backbone import BackboneConfig, BackboneVla
from ata_sim.grounding import GRID, load_grounding
from ata_sim.train import _normalise

torch.set_num_threads(1)
torch.manual_seed(0)
steps = int(sys.argv[1]) if len(sys.argv) > 1 else 600
d = load_grounding(["out/sim/grounding/dense42.npz"])
cfg = BackboneConfig()
m = BackboneVla(cfg)
if len(sys.argv) > 2 and sys.argv[2] == "fine":
    m.stem = torch.nn.Sequential(torch.nn.Conv2d(5, 32, 3, padding=1), torch.nn.GELU(),
                                 torch.nn.Conv2d(32, 32, 3, stride=2, padding=1), torch.nn.GELU(), *list(m.stem)[2:])
head = torch.nn.Linear(cfg.d_model, 9)
cell = cfg.image_size / GRID
labels = np.full((len(d), GRID * GRID), -1, dtype=np.int64)
for i in range(len(d)):
    for j in range(d.shape.shape[1]):
        if d.shape[i, j] >= 0 and np.isfinite(d.uv[i, j]).all():
            u, v = d.uv[i, j]
            c, r = int(np.clip((u + .5) // cell, 0, GRID - 1)), int(np.clip((v + .5) // cell, 0, GRID - 1))
            labels[i, r * GRID + c] = d.shape[i, j]
params = [*m.stem.parameters(), *head.parameters()]
opt = torch.optim.Adam(params, 1e-3)
rng = np.random.default_rng(0)

def logits(idx):
    x = _normalise(torch.from_numpy(d.images[idx]).permute(0, 3, 1, 2).float() / 255.0, cfg)
    img = torch.cat([x, m.coord_grid.expand(len(idx), -1, -1, -1)], 1)
    return head(m.stem(img).flatten(2).transpose(1, 2))  # [B, 64, 9]

t0 = time.monotonic()
for step in range(steps):
    idx = rng.integers(0, 5600, size=64)
    y = torch.from_numpy(labels[idx]).reshape(-1)
    out = logits(idx).reshape(-1, 9)
    loss = torch.nn.functional.cross_entropy(out[y >= 0], y[y >= 0])
    opt.zero_grad(); loss.backward(); opt.step()
with torch.no_grad():
    idx = np.arange(5600, 7000)
    y = torch.from_numpy(labels[idx]).reshape(-1)
    pred = logits(idx).reshape(-1, 9).argmax(-1)
    acc = float((pred[y >= 0] == y[y >= 0]).float().mean())
    chance = float((y[y >= 0] == torch.mode(y[y >= 0]).values).float().mean())
print(f"fresh {'fine ' if len(sys.argv) > 2 else ''}stem trained on patch shape for {steps} steps ({time.monotonic() - t0:.0f} s): held-out {100 * acc:.1f} %, "
      f"majority {100 * chance:.1f} %")
