# ruff: noqa
# One-off analysis script (run with .venv/bin/python from the repository root):
#   pointer_errors.py WEIGHTS [SUITE] [SEEDS]
# Where the pointer row (attention row `layers` of a model with pointer_probe on) misses the
# target on an episode's first frame, which object does it pick instead: one of the same colour,
# the same shape, or neither? (Object names are objN_<colour>_<shape>.) 200 tuning seeds.
import collections, sys
import numpy as np, torch
from ata_sim.attention_check import _first_frames, _nearest
from ata_sim.evaluate import seed_list
from ata_sim.policy import load_policy

m, _ = load_policy(sys.argv[1]); cfg = m.cfg
suite = sys.argv[2] if len(sys.argv) > 2 else "clutter"
seeds = seed_list("tune", int(sys.argv[3]) if len(sys.argv) > 3 else 200)
cell = cfg.image_size / cfg.grid
centres = (np.arange(cfg.grid) + 0.5) * cell - 0.5
cnt = collections.Counter()
for seed, (x, ids, st), names, uv, target in _first_frames(cfg, suite, seeds):
    with torch.no_grad():
        _, rows = m(x, ids, st)
    att = rows[0, cfg.layers, :, : cfg.image_tokens].mean(0).reshape(cfg.grid, cfg.grid).numpy()
    r, c = np.unravel_index(att.argmax(), att.shape)
    got = _nearest(r, c, centres, uv, names)
    if got == target:
        cnt["on the target"] += 1
        continue
    g, t = got.split("_"), target.split("_")
    cnt[("same colour" if g[1] == t[1] else "other colour") + ", " + ("same shape" if g[2] == t[2] else "other shape")] += 1
print(f"| {sys.argv[1]} | {suite} | " + " | ".join(f"{k}: {v}" for k, v in sorted(cnt.items())) + " |")
