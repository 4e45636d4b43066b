# ruff: noqa
# One-off analysis script (run with .venv/bin/python from the repository root):
#   pair_runs.py BASE_RUN LABEL=RUN:ARM ...   -> Markdown table of each arm paired against BASE_RUN's baseline
import json, sys
from ata_sim.report import paired_diff, wilson
def load(p):
    out = {}
    for l in open(f"{p}/episodes.jsonl"):
        r = json.loads(l)
        out[(r["suite"].split("/")[-1].replace(".toml", ""), r["arm"], int(r["seed"]))] = (bool(r["success"]), int(r["calls"]))
    return out
base = load(sys.argv[1])
suites = list(dict.fromkeys(k[0] for k in base if k[1] == "baseline"))
print("| arm | " + " | ".join(f"{s} % | paired [95 %] | I.C." for s in suites) + " |")
print("|---|" + "---|---|---|" * len(suites))
rows = [("baseline", sys.argv[1], "baseline")] + [(a.split("=")[0], *a.split("=")[1].rsplit(":", 1)) for a in sys.argv[2:]]
for label, run, arm in rows:
    r = load(run); cells = []
    for s in suites:
        seeds = sorted(k[2] for k in r if k[0] == s and k[1] == arm and (s, "baseline", k[2]) in base)
        if not seeds:
            cells.append("- | - | -"); continue
        x = [r[(s, arm, i)][0] for i in seeds]; b = [base[(s, "baseline", i)][0] for i in seeds]
        d, lo, hi = paired_diff(x, b)
        ic = sum(r[(s, arm, i)][1] for i in seeds) / len(seeds)
        cells.append(f"{100*sum(x)/len(x):.1f} | {100*d:+.1f} [{100*lo:+.1f}, {100*hi:+.1f}] | {ic:.1f}")
    print(f"| {label} | " + " | ".join(cells) + " |")
print(f"\n(n per suite: {len([k for k in base if k[0]==suites[0] and k[1]=='baseline'])})")
