"""Statistics, tables and pictures of an evaluation run (``ata_sim.evaluate`` writes them).

- :func:`wilson` — 95 % Wilson score interval of a success rate;
- :func:`paired_diff` — difference of two success rates measured on the same seeds, with
  Newcombe's hybrid-score interval for paired proportions (method 10 of Newcombe 1998);
- :func:`write_tables` — ``results.csv`` (one row per suite and arm) and ``results.md``
  (rows = methods, columns = suites, then Avg S.R., Avg S.I.C., Avg I.C., like the paper's
  Table 2/3; then the paired differences and the wall time);
- :func:`guided_strip` — a picture of a few guided frames: frame | mask | guided frame. The
  server does not return masks or guided frames, so the pictures recompute them with the
  numpy reference of the algorithm (``tests/golden/ata_reference.py``) from the same frame,
  the ONNX model's attention row (onnxruntime in Python, the same file the server runs) and
  the same camera and pose; the 9x9 blur is OpenCV's kernel (sigma 1.7, edges replicated).
"""

from __future__ import annotations

import csv
import importlib.util
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "ArmResult",
    "guided_strip",
    "load_reference",
    "paired_diff",
    "wilson",
    "write_tables",
]

Z95 = 1.959963984540054
CSV_COLUMNS = [
    "suite", "arm", "attention_freq", "layer", "action_step", "blur", "episodes", "successes",
    "success_rate", "ci_low", "ci_high", "diff_vs_baseline", "diff_ci_low", "diff_ci_high",
    "sic", "ic", "attention_applied_per_ep", "action_applied_per_ep", "fail_open", "errors",
    "wall_s", "seeds",
]


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for ``successes / n`` (``(0, 1)`` when ``n == 0``)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_diff(arm: Sequence[bool], base: Sequence[bool], z: float = Z95) -> tuple[float, float, float]:
    """``p_arm - p_base`` on paired outcomes and its Newcombe (method 10) interval."""
    if len(arm) != len(base):
        raise ValueError(f"paired_diff: {len(arm)} outcomes vs {len(base)} baseline outcomes (must pair by seed)")
    n = len(arm)
    if n == 0:
        return 0.0, -1.0, 1.0
    a = sum(1 for x, y in zip(arm, base, strict=True) if x and y)
    b = sum(1 for x, y in zip(arm, base, strict=True) if x and not y)
    c = sum(1 for x, y in zip(arm, base, strict=True) if not x and y)
    d = n - a - b - c
    p1, p2 = (a + b) / n, (a + c) / n
    l1, u1 = wilson(a + b, n, z)
    l2, u2 = wilson(a + c, n, z)
    den = (a + b) * (c + d) * (a + c) * (b + d)
    phi = (a * d - b * c) / math.sqrt(den) if den > 0 else 0.0
    diff = p1 - p2
    dl = math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    du = math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return diff, max(-1.0, diff - dl), min(1.0, diff + du)


@dataclass
class ArmResult:
    """All episodes of one arm on one suite, in seed order."""

    suite: str
    arm: str
    settings: dict[str, Any]
    seeds: list[int]
    success: list[bool]
    calls: list[int]
    attention_applied: list[int]
    action_applied: list[int]
    fail_open: int
    errors: int
    wall_s: float

    @property
    def n(self) -> int:
        return len(self.success)

    @property
    def successes(self) -> int:
        return sum(self.success)

    @property
    def rate(self) -> float:
        return self.successes / self.n if self.n else 0.0

    @property
    def sic(self) -> float:
        """Average inference calls of the successful episodes (the paper's S.I.C.)."""
        ok = [c for c, s in zip(self.calls, self.success, strict=True) if s]
        return float(np.mean(ok)) if ok else float("nan")

    @property
    def ic(self) -> float:
        """Average inference calls over all episodes (the paper's I.C.)."""
        return float(np.mean(self.calls)) if self.calls else float("nan")


def _paired(res: ArmResult, base: ArmResult | None) -> tuple[float, float, float] | None:
    if base is None or res is base:
        return None
    b = dict(zip(base.seeds, base.success, strict=True))
    common = [s for s in res.seeds if s in b]
    if not common:
        return None
    a = dict(zip(res.seeds, res.success, strict=True))
    return paired_diff([a[s] for s in common], [b[s] for s in common])


def _fmt(x: float, digits: int = 1) -> str:
    return "-" if x != x else f"{x:.{digits}f}"  # NaN -> dash


def write_tables(results: list[ArmResult], out: Path, title: str, notes: Sequence[str] = ()) -> str:
    """Write ``results.csv`` and ``results.md`` under ``out``; returns the Markdown."""
    out.mkdir(parents=True, exist_ok=True)
    suites = list(dict.fromkeys(r.suite for r in results))
    arms = list(dict.fromkeys(r.arm for r in results))
    by = {(r.suite, r.arm): r for r in results}
    base = {s: by.get((s, "baseline")) for s in suites}
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in results:
            lo, hi = wilson(r.successes, r.n)
            pd = _paired(r, base[r.suite])
            s = r.settings
            w.writerow([
                r.suite, r.arm, s.get("attention_freq", ""), s.get("layer", ""), s.get("action_step", ""),
                s.get("blur", ""), r.n, r.successes, f"{r.rate:.4f}", f"{lo:.4f}", f"{hi:.4f}",
                "" if pd is None else f"{pd[0]:.4f}", "" if pd is None else f"{pd[1]:.4f}",
                "" if pd is None else f"{pd[2]:.4f}", _fmt(r.sic, 2), _fmt(r.ic, 2),
                f"{np.mean(r.attention_applied) if r.n else 0:.3f}",
                f"{np.mean(r.action_applied) if r.n else 0:.3f}", r.fail_open, r.errors, f"{r.wall_s:.1f}",
                f"{min(r.seeds)}-{max(r.seeds)}" if r.seeds else "",
            ])
    lines = [f"# {title}", ""]
    head = ["Method", *suites, "Avg S.R.", "Avg S.I.C.↓", "Avg I.C.↓"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for arm in arms:
        rows = [by.get((suite, arm)) for suite in suites]
        cells = []
        for row in rows:
            if row is None:
                cells.append("-")
                continue
            lo, hi = wilson(row.successes, row.n)
            cells.append(f"{100 * row.rate:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]")
        got = [row for row in rows if row is not None]
        avg = float(np.mean([r.rate for r in got])) * 100 if got else float("nan")
        sic = float(np.nanmean([r.sic for r in got])) if got and any(r.successes for r in got) else float("nan")
        ic = float(np.mean([r.ic for r in got])) if got else float("nan")
        lines.append(f"| {arm} | " + " | ".join(cells) + f" | {_fmt(avg)} | {_fmt(sic)} | {_fmt(ic)} |")
    lines += ["", "Success rate in %, [95 % Wilson interval]. S.I.C.: average inference calls of the successful",
              "episodes; I.C.: of all episodes.", ""]
    if any(base.values()):
        lines += ["## Paired difference against baseline (same seeds), percentage points [95 % Newcombe]", ""]
        lines += ["| Method | " + " | ".join(suites) + " |", "|" + "---|" * (len(suites) + 1)]
        for arm in arms:
            if arm == "baseline":
                continue
            cells = []
            for suite in suites:
                res = by.get((suite, arm))
                pd = _paired(res, base[suite]) if res is not None else None
                cells.append("-" if pd is None else f"{100 * pd[0]:+.1f} [{100 * pd[1]:+.1f}, {100 * pd[2]:+.1f}]")
            lines.append(f"| {arm} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Settings, guidance that fired, wall time", "",
              "| Suite | Method | Freq | L | i_act | blur | episodes | attn applied/ep | act applied/ep | "
              "fail-open | errors | wall s |", "|" + "---|" * 12]
    for r in results:
        s = r.settings
        lines.append(
            f"| {r.suite} | {r.arm} | {s.get('attention_freq', '')} | {s.get('layer', '')} | "
            f"{s.get('action_step', '')} | {s.get('blur', '')} | {r.n} | "
            f"{np.mean(r.attention_applied) if r.n else 0:.2f} | {np.mean(r.action_applied) if r.n else 0:.2f} | "
            f"{r.fail_open} | {r.errors} | {r.wall_s:.1f} |"
        )
    lines += ["", *notes, ""]
    text = "\n".join(lines)
    (out / "results.md").write_text(text)
    return text


# ---------------------------------------------------------------------------------------------
# Pictures


def load_reference(repo_root: Path) -> ModuleType:
    """Import ``tests/golden/ata_reference.py`` (the numpy reference of the algorithm)."""
    path = repo_root / "tests" / "golden" / "ata_reference.py"
    if not path.is_file():
        raise FileNotFoundError(f"pictures: the numpy reference {path} is missing")
    spec = importlib.util.spec_from_file_location("ata_reference", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("ata_reference", mod)
    spec.loader.exec_module(mod)
    return mod


def blur9(image: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """OpenCV-style 9x9 Gaussian blur (sigma 1.7), edges replicated (as the server's ablation)."""
    k = 9
    sigma = 0.3 * ((k - 1) / 2 - 1) + 0.8
    t = np.exp(-((np.arange(k) - (k - 1) / 2) ** 2) / (2 * sigma * sigma))
    t /= t.sum()
    x = np.pad(image.astype(np.float64), ((4, 4), (4, 4), (0, 0)), mode="edge")
    h = sum(t[i] * x[:, i : i + image.shape[1]] for i in range(k))
    v = sum(t[i] * h[i : i + image.shape[0]] for i in range(k))
    return np.clip(np.rint(v), 0, 255).astype(np.uint8)


def guided_strip(
    frames: Sequence[Mapping[str, Any]], ref: ModuleType, attention_fn: Any, scale: int = 4
) -> npt.NDArray[np.uint8] | None:
    """Rows of ``frame | mask | guided frame`` for frames the server guided.

    Each frame dict holds ``image`` (H x W x 3 uint8 as sent), ``step``, ``applied`` (strategy
    names the server applied, in its order: attention, action, blur), ``layer``, ``scene``
    (the ``ata mask action`` scene dict) and ``blur``. ``attention_fn(frame, layer)`` returns
    the (heads, gh, gw) grid. Returns None when there is nothing to draw.
    """
    rows = []
    for fr in frames:
        img = np.asarray(fr["image"], dtype=np.uint8)
        h, w = img.shape[:2]
        mask = np.ones((h, w), dtype=np.float64)
        out = img
        for strat in fr["applied"]:
            if strat == "attention":
                res = ref.guide_with_attention(out, attention_fn(fr, int(fr["layer"])))
            elif strat == "action":
                res = ref.guide_with_action(out, fr["scene"])
            elif strat == "blur":
                out = blur9(out)
                continue
            else:
                continue
            if res.applied:
                mask = mask * np.asarray(res.mask, dtype=np.float64)
                out = res.image
        m = np.repeat((np.clip(mask, 0, 1) * 255).round().astype(np.uint8)[..., None], 3, axis=-1)
        sep = np.full((h, 2, 3), 255, dtype=np.uint8)
        rows.append(np.concatenate([img, sep, m, sep, out], axis=1))
    if not rows:
        return None
    pic = np.concatenate([np.concatenate([r, np.full((2, r.shape[1], 3), 255, np.uint8)]) for r in rows])
    return np.kron(pic, np.ones((scale, scale, 1), dtype=np.uint8))


def results_from_episodes(paths: Sequence[Path]) -> list[ArmResult]:
    """Rebuild :class:`ArmResult` rows from ``episodes.jsonl`` files (suites and arms in file order)."""
    import json

    eps: list[dict[str, Any]] = []
    settings: dict[str, dict[str, Any]] = {}
    for p in paths:
        p = Path(p)
        folder = p if p.is_dir() else p.parent
        run = folder / "run.json"
        if run.is_file():
            for arm in json.loads(run.read_text()).get("arms", []):
                s = {"attention_freq": arm["attention_freq"], "layer": arm["layer"],
                     "action_step": arm["action_step"], "blur": arm["blur"]}
                uses_attn = s["attention_freq"] != "never"
                settings[arm["name"]] = {
                    "attention_freq": s["attention_freq"] if uses_attn else "-",
                    "layer": s["layer"] if uses_attn else "-",
                    "action_step": s["action_step"] if s["action_step"] >= 0 else "-",
                    "blur": s["blur"].replace(":{seed}", "") if s["blur"] != "never" else "-",
                }
        file = folder / "episodes.jsonl" if p.is_dir() else p
        eps.extend(json.loads(line) for line in file.read_text().splitlines() if line.strip())
    out: list[ArmResult] = []
    keys = list(dict.fromkeys((e["suite"], e["arm"]) for e in eps))
    suites = list(dict.fromkeys(k[0] for k in keys))
    order = ["baseline", "blur", "randomblur", "attn_star", "attn", "act", "ata"]  # evaluate.ARMS
    arms = sorted(dict.fromkeys(k[1] for k in keys), key=lambda a: (order.index(a) if a in order else len(order)))
    for suite in suites:
        for arm in arms:
            rs = sorted((e for e in eps if e["suite"] == suite and e["arm"] == arm), key=lambda e: e["seed"])
            if not rs:
                continue
            out.append(ArmResult(
                suite=suite, arm=arm, settings=settings.get(arm, {}), seeds=[e["seed"] for e in rs],
                success=[bool(e["success"]) for e in rs], calls=[int(e["calls"]) for e in rs],
                attention_applied=[int(e["attention_applied"]) for e in rs],
                action_applied=[int(e["action_applied"]) for e in rs],
                fail_open=sum(int(e["fail_open"]) for e in rs), errors=sum(int(e["errors"]) for e in rs),
                wall_s=sum(float(e["wall_s"]) for e in rs),
            ))
    return out


def main(argv: list[str] | None = None) -> None:
    """``python -m ata_sim.report --out DIR RUN_DIR...``: one table from several evaluation runs."""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("runs", type=Path, nargs="+", help="evaluation output folders (or episodes.jsonl files)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--title", default="Closed-loop evaluation through `ata serve`")
    ap.add_argument("--note", action="append", default=[], help="a line under the table (repeatable)")
    args = ap.parse_args(argv)
    for p in args.runs:
        if not p.exists():
            ap.error(f"runs: no such file or folder {p}")
    print(write_tables(results_from_episodes(args.runs), args.out, args.title, args.note))


if __name__ == "__main__":
    main()
