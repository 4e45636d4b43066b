# ruff: noqa
# One-off analysis script (run with .venv/bin/python from the repository root):
#   peak_ratio.py WEIGHTS [SEEDS]
# For the pointer row's map on each first frame (100 tuning seeds): with `peaks:2:1:R`, how often
# are two peaks kept, and how often does the kept map cover the target (its peak, or either of
# the two when both are kept)?
import sys
import numpy as np, torch
from ata_sim.attention_check import _first_frames, _nearest
from ata_sim.evaluate import peak_cells, seed_list
from ata_sim.policy import load_policy

m, _ = load_policy(sys.argv[1]); cfg = m.cfg
n = int(sys.argv[2]) if len(sys.argv) > 2 else 100
cell = cfg.image_size / cfg.grid
centres = (np.arange(cfg.grid) + 0.5) * cell - 0.5
print("| suite | MIN_RATIO | two peaks kept % | target covered % |")
print("|---|---|---|---|")
for suite in ("clutter", "unseen"):
    rows = []
    for seed, (x, ids, st), names, uv, target in _first_frames(cfg, suite, seed_list("tune", n)):
        with torch.no_grad():
            _, att = m(x, ids, st)
        psi = att[0, cfg.layers, :, : cfg.image_tokens].mean(0).reshape(cfg.grid, cfg.grid).numpy()
        cells = peak_cells(psi, 2)
        hit = [_nearest(r, c, centres, uv, names) == target for r, c in cells]
        rows.append((psi[cells[1]] / psi[cells[0]], hit[0], hit[1]))
    a = np.array(rows, dtype=float)
    for t in (0.0, 0.01, 0.05, 0.1, 0.2, 0.5, 1.01):
        two = a[:, 0] >= t
        covered = np.where(two, a[:, 1] + a[:, 2] > 0, a[:, 1] > 0)
        print(f"| {suite} | {t:g} | {100 * two.mean():.0f} | {100 * covered.mean():.0f} |")
