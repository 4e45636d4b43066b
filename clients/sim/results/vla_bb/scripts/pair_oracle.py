# ruff: noqa
# One-off analysis script of clients/sim/results/vla_bb (run with .venv/bin/python from the repository root).
import json
from ata_sim.report import paired_diff
def load(p):
    out={}
    for l in open(p):
        r=json.loads(l); out[(r["suite"].split("/")[-1].replace(".toml",""), r["arm"], int(r["seed"]))]=bool(r["success"])
    return out
a=load("out/eval/table300_bb/episodes.jsonl"); b=load("out/eval/oracle300_bb/episodes.jsonl")
print("| suite | seeds | baseline % | oracle % | paired oracle − baseline [95 % Newcombe] |\n|---|---|---|---|---|")
for s in ["clutter","unseen"]:
    seeds=sorted(k[2] for k in b if k[0]==s and (s,"baseline",k[2]) in a)
    o=[b[(s,"oracle",x)] for x in seeds]; base=[a[(s,"baseline",x)] for x in seeds]
    d,lo,hi=paired_diff(o,base)
    print(f"| {s} | {len(seeds)} | {100*sum(base)/len(seeds):.1f} | {100*sum(o)/len(seeds):.1f} | {100*d:+.1f} [{100*lo:+.1f}, {100*hi:+.1f}] |")
