# ruff: noqa
# One-off analysis script of clients/sim/results/vla_bb (run with .venv/bin/python from the repository root):
#   layer_auto.py sharpest|consensus MODEL   -> layer_auto_<criterion>.md
"""Offline check of a --layer auto criterion on first frames (300 tuning seeds), against each
fixed layer's peak-on-target rate. `sharpest`: the layer with the lowest-entropy head-mean image
attention. `consensus`: the layer whose peak is within one patch of the most other layers'
peaks (ties to the deeper layer)."""
import sys, numpy as np, torch
torch.set_num_threads(1)
from ata_sim.attention_check import _first_frames, _target_peak_rank
from ata_sim.evaluate import seed_list
from ata_sim.policy import load_policy

def sharpest(maps):
    return int(np.argmin([float(-(a * np.log(a + 1e-12)).sum()) for a in maps]))

def consensus(maps, g):
    pk = [divmod(int(np.argmax(a)), g) for a in maps]
    agree = [sum(max(abs(pk[a][0] - pk[b][0]), abs(pk[a][1] - pk[b][1])) <= 1 for b in range(len(maps)) if b != a) + 0.01 * a
             for a in range(len(maps))]
    return int(np.argmax(agree))

criterion = sys.argv[1]
m, _ = load_policy(sys.argv[2]); cfg = m.cfg; g = cfg.grid; patch = cfg.image_size / g
centres = (np.arange(g) + 0.5) * patch - 0.5
print("| Suite | " + " | ".join(f"layer {i}" for i in range(cfg.layers)) + f" | auto: {criterion} | auto: mean chosen layer |")
print("|---|" + "---|" * (cfg.layers + 2))
for suite in ["clean", "clutter", "unseen"]:
    hits = np.zeros(cfg.layers); auto = 0; chosen = []; n = 0
    for _, inputs, names, uv, target in _first_frames(cfg, suite, seed_list("tune", 300)):
        with torch.no_grad(): _, rows = m.forward_raw(*inputs)
        maps = [rows[0, L].mean(0)[:g * g].numpy() for L in range(cfg.layers)]
        maps = [a / a.sum() for a in maps]
        hit = [_target_peak_rank(a.reshape(g, g), centres, uv, names, target, k=1) == "1" for a in maps]
        k = sharpest(maps) if criterion == "sharpest" else consensus(maps, g)
        hits += hit; auto += hit[k]; chosen.append(k); n += 1
    print(f"| {suite} | " + " | ".join(f"{100*h/n:.1f}" for h in hits) + f" | {100*auto/n:.1f} | {np.mean(chosen):.2f} |")
