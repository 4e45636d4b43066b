#!/usr/bin/env python3
"""The module import graph of one crate, from its `crate::` paths, and any cycle in it.

    scripts/module_graph.py [CRATE_SRC]     (default crates/ata-server/src)

Prints each module with the crate modules it uses (comments, and unit tests after
`#[cfg(test)]`, are left out), then either "no cycle" or every cycle found, and exits 1 on a cycle. scripts/lint.sh runs
it on the server crate, so a circle cannot come back.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path


def module_name(src: Path, path: Path) -> str:
    parts = list(path.relative_to(src).with_suffix("").parts)
    if parts[-1] in ("mod", "lib", "main"):
        parts = parts[:-1]
    return "::".join(parts) or "crate"


def crate_paths(text: str) -> list[str]:
    """Every `crate::a::b` path, with `use crate::{a, b::c}` groups expanded one level."""
    paths = re.findall(r"crate::((?:[a-z_][a-z0-9_]*::)*[a-z_][a-z0-9_]*)", text)
    for group in re.findall(r"crate::\{([^}]*)\}", text):
        paths += [p.strip() for p in group.split(",") if p.strip()]
    return paths


def graph(src: Path) -> dict[str, set[str]]:
    files = sorted(src.rglob("*.rs"))
    modules = {module_name(src, f): f for f in files}
    edges: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        text = path.read_text()
        text = text.split("#[cfg(test)]", 1)[0]
        text = re.sub(r"//[^\n]*", "", text)  # doc links are not imports
        for p in crate_paths(text):
            segs = p.split("::")
            target = next(
                ("::".join(segs[:n]) for n in range(len(segs), 0, -1) if "::".join(segs[:n]) in modules),
                None,
            )
            if target and target != name and not name.startswith(target + "::") and target != "crate":
                edges[name].add(target)
    return edges


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    found: list[list[str]] = []
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(edges[m]):
            if state.get(n) == 1:
                found.append(stack[stack.index(n) :] + [n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m)
    return found


def main() -> int:
    src = Path(sys.argv[1] if len(sys.argv) > 1 else "crates/ata-server/src")
    edges = graph(src)
    for m in sorted(edges):
        print(f"{m:28} -> {', '.join(sorted(edges[m])) or '-'}")
    found = cycles(edges)
    if not found:
        print(f"no cycle among the {len(edges)} modules of {src}")
        return 0
    for c in found:
        print("cycle: " + " -> ".join(c))
    return 1


if __name__ == "__main__":
    sys.exit(main())
