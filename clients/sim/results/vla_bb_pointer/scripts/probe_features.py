# ruff: noqa
# One-off analysis script (run with .venv/bin/python from the repository root):
#   probe_features.py WEIGHTS shape|colour [GROUNDING_NPZ]
# Does a BackboneVla's vision encode an object's shape / colour? For the first 3000 frames of a
# grounding set, the feature vector of the patch under each object (after the conv stem, after
# backbone layers 1 and 3) is fed to a linear classifier (Adam, 300 full-batch steps) trained on
# the objects of frames 0..2399 and scored on those of frames 2400..2999. Prints held-out accuracy
# and the majority-class rate ("chance").
import sys
import numpy as np, torch
from ata_sim.encoding import tokenize
from ata_sim.grounding import GRID, load_grounding
from ata_sim.policy import load_policy
from ata_sim.train import _normalise

torch.set_num_threads(1)
torch.manual_seed(0)
m, _ = load_policy(sys.argv[1]); cfg = m.cfg
attr = sys.argv[2]
d = load_grounding([sys.argv[3] if len(sys.argv) > 3 else "out/sim/grounding/dense42.npz"])
N = 3000
x = torch.from_numpy(d.images[:N]).permute(0, 3, 1, 2).float() / 255.0
ids = torch.from_numpy(np.stack([tokenize("how many objects?", cfg.instruction_tokens)] * N))
feats = {"stem": [], "layer 1": [], "layer 3": []}
with torch.no_grad():
    for s in range(0, N, 250):
        xx = _normalise(x[s:s + 250], cfg)
        img = torch.cat([xx, m.coord_grid.expand(xx.shape[0], -1, -1, -1)], 1)
        feats["stem"].append(m.stem(img).flatten(2).transpose(1, 2))
        hidden, _, _ = m.backbone(xx, ids[s:s + 250])
        feats["layer 1"].append(hidden[1][:, :64]); feats["layer 3"].append(hidden[3][:, :64])
feats = {k: torch.cat(v) for k, v in feats.items()}
X = {k: [] for k in feats}; y = []; train = []
cell = cfg.image_size / GRID
for i in range(N):
    for j in range(d.shape.shape[1]):
        if d.shape[i, j] < 0 or not np.isfinite(d.uv[i, j]).all():
            continue
        u, v = d.uv[i, j]
        c, r = int(np.clip((u + .5) // cell, 0, GRID - 1)), int(np.clip((v + .5) // cell, 0, GRID - 1))
        for k in feats:
            X[k].append(feats[k][i, r * GRID + c])
        y.append(int(d.shape[i, j] if attr == "shape" else d.colour[i, j])); train.append(i < 2400)
y = torch.tensor(y); train = torch.tensor(train)
classes = int(y.max()) + 1
for k in feats:
    Xk = torch.stack(X[k]); Xk = (Xk - Xk[train].mean(0)) / (Xk[train].std(0) + 1e-6)
    lin = torch.nn.Linear(Xk.shape[1], classes); opt = torch.optim.Adam(lin.parameters(), 1e-2)
    for _ in range(300):
        loss = torch.nn.functional.cross_entropy(lin(Xk[train]), y[train]); opt.zero_grad(); loss.backward(); opt.step()
    acc = float((lin(Xk[~train]).argmax(-1) == y[~train]).float().mean())
    chance = float((y[~train] == y[train].mode().values).float().mean())
    print(f"| {attr} | {k} | {100 * acc:.1f} | {100 * chance:.1f} | {int((~train).sum())} |")
