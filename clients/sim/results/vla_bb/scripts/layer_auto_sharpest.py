# ruff: noqa
# One-off analysis script of clients/sim/results/vla_bb (run with .venv/bin/python from the repository root).
"""Offline check of a --layer auto criterion: per first frame, the layer with the sharpest
(lowest-entropy) head-mean image attention; its peak-on-target rate vs each fixed layer."""
import sys, numpy as np, torch
torch.set_num_threads(1)
from ata_sim.attention_check import _first_frames, _target_peak_rank
from ata_sim.evaluate import seed_list
from ata_sim.policy import load_policy
m,_=load_policy(sys.argv[1]); cfg=m.cfg; g=cfg.grid; patch=cfg.image_size/g
centres=(np.arange(g)+0.5)*patch-0.5
print("| Suite | " + " | ".join(f"layer {i}" for i in range(cfg.layers)) + " | auto: sharpest | auto: mean chosen layer |")
print("|---|" + "---|"*(cfg.layers+2))
for suite in ["clean","clutter","unseen"]:
    hits=np.zeros(cfg.layers); auto=0; chosen=[]; n=0
    for _, inputs, names, uv, target in _first_frames(cfg, suite, seed_list("tune", 300)):
        with torch.no_grad(): _, rows = m.forward_raw(*inputs)
        ents=[]; hit=[]
        for L in range(cfg.layers):
            a=rows[0,L].mean(0)[:g*g].numpy(); a=a/a.sum()
            ents.append(float(-(a*np.log(a+1e-12)).sum()))
            hit.append(_target_peak_rank(a.reshape(g,g), centres, uv, names, target, k=1)=="1")
        hits+=hit; k=int(np.argmin(ents)); auto+=hit[k]; chosen.append(k); n+=1
    print(f"| {suite} | " + " | ".join(f"{100*h/n:.1f}" for h in hits) + f" | {100*auto/n:.1f} | {np.mean(chosen):.2f} |")
