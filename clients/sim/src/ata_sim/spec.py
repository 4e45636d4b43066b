"""Declarative scene specs: a suite is a TOML (or JSON) file, not code.

``load_suite("clean")`` reads ``suites/clean.toml`` of this package's source tree (or the
directory named by ``$ATA_SIM_SUITES``); ``load_suite(path)`` reads any file. The format is
documented field by field in ``clients/sim/README.md``. Every field is validated on load; a bad
value raises :class:`SpecError` naming the field and the limit it broke.
"""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .shapes import PALETTE, SHAPES

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: Where the named suites live (``clean``, ``clutter``, ``unseen``); override with $ATA_SIM_SUITES.
SUITES_DIR = Path(os.environ.get("ATA_SIM_SUITES", Path(__file__).resolve().parents[2] / "suites"))

Range = tuple[float, float]
Vec3 = tuple[float, float, float]


class SpecError(ValueError):
    """A scene spec is malformed; the message names the field and the limit."""


@dataclass(frozen=True)
class ObjectGroup:
    """A set of objects drawn alike: how many, which shapes/colours, how big, how turned."""

    count: tuple[int, int]
    shapes: tuple[str, ...]
    colors: tuple[str, ...]
    size: Range
    yaw_deg: Range


@dataclass(frozen=True)
class Placement:
    """Where object centres may go on the table (world metres, table top at z = 0)."""

    x: Range
    y: Range
    min_separation: float


@dataclass(frozen=True)
class Lighting:
    """One directional light plus the headlight's ambient term, with per-episode jitter."""

    direction: Vec3
    direction_jitter_deg: float
    diffuse: Vec3
    ambient: Vec3
    intensity: Range
    shadows: bool


@dataclass(frozen=True)
class CameraSpec:
    """The fixed ``front`` camera: position, look-at point, vertical field of view, jitter."""

    pos: Vec3
    lookat: Vec3
    fovy_deg: float
    pos_jitter: float
    lookat_jitter: float
    fovy_jitter_deg: float


@dataclass(frozen=True)
class GripperSpec:
    """Where the tool centre point starts each episode (uniform ± jitter per axis)."""

    start: Vec3
    start_jitter: Vec3


@dataclass(frozen=True)
class SceneSpec:
    """A whole suite: task settings plus the distributions a scene is drawn from."""

    name: str
    description: str
    max_steps: int
    control_hz: float
    max_delta: float
    success_height: float
    image_size: int
    target: ObjectGroup
    distractors: tuple[ObjectGroup, ...]
    placement: Placement
    table_color: Vec3
    table_color_jitter: float
    lighting: Lighting
    camera: CameraSpec
    gripper: GripperSpec
    colors: dict[str, Vec3] = field(default_factory=dict)
    source: str = "<memory>"

    def rgb(self, color: str) -> Vec3:
        """The RGB of a colour name (the spec's own ``[colors]`` first, then the palette)."""
        return self.colors.get(color) or PALETTE[color]

    def seen_kinds(self) -> set[tuple[str, str]]:
        """Every (colour, shape) pair an object of this suite can have."""
        groups = (self.target, *self.distractors)
        return {(c, s) for g in groups for c in g.colors for s in g.shapes}


# ---------------------------------------------------------------------------------- parsing


class _Reader:
    """Reads one table of the spec, naming fields by their dotted path in errors."""

    def __init__(self, data: Any, path: str, source: str) -> None:
        if not isinstance(data, dict):
            raise SpecError(f"{source}: {path or 'spec'}: expected a table, got {type(data).__name__}")
        self.data = data
        self.path = path
        self.source = source
        self.used: set[str] = set()

    def name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def fail(self, key: str, msg: str) -> SpecError:
        return SpecError(f"{self.source}: {self.name(key)}: {msg}")

    def get(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise self.fail(key, "required field is missing")
            return default
        return self.data[key]

    def number(self, key: str, lo: float, hi: float, default: Any = ...) -> float:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(key, f"expected a number in [{lo}, {hi}], got {v!r}")
        if not lo <= v <= hi:
            raise self.fail(key, f"must be in [{lo}, {hi}], got {v}")
        return float(v)

    def integer(self, key: str, lo: int, hi: int, default: Any = ...) -> int:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(key, f"expected an integer in [{lo}, {hi}], got {v!r}")
        if not lo <= v <= hi:
            raise self.fail(key, f"must be in [{lo}, {hi}], got {v}")
        return v

    def boolean(self, key: str, default: Any = ...) -> bool:
        v = self.get(key, default)
        if not isinstance(v, bool):
            raise self.fail(key, f"expected true or false, got {v!r}")
        return v

    def string(self, key: str, default: Any = ...) -> str:
        v = self.get(key, default)
        if not isinstance(v, str):
            raise self.fail(key, f"expected a string, got {v!r}")
        return v

    def vec(self, key: str, n: int, lo: float, hi: float, default: Any = ...) -> tuple[float, ...]:
        v = self.get(key, default)
        ok = isinstance(v, (list, tuple)) and len(v) == n
        ok = ok and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
        if not ok:
            raise self.fail(key, f"expected a list of {n} numbers in [{lo}, {hi}], got {v!r}")
        for x in v:
            if not (math.isfinite(x) and lo <= x <= hi):
                raise self.fail(key, f"every entry must be in [{lo}, {hi}], got {list(v)}")
        return tuple(float(x) for x in v)

    def range(self, key: str, lo: float, hi: float, default: Any = ...) -> Range:
        a, b = self.vec(key, 2, lo, hi, default)
        if a > b:
            raise self.fail(key, f"expected [min, max] with min <= max, got [{a}, {b}]")
        return (a, b)

    def int_range(self, key: str, lo: int, hi: int, default: Any = ...) -> tuple[int, int]:
        v = self.get(key, default)
        if isinstance(v, int) and not isinstance(v, bool):
            v = [v, v]
        ok = isinstance(v, (list, tuple)) and len(v) == 2
        ok = ok and all(isinstance(x, int) and not isinstance(x, bool) for x in v)
        if not ok or not (lo <= v[0] <= v[1] <= hi):
            raise self.fail(key, f"expected an integer or [min, max] with {lo} <= min <= max <= {hi}, got {v!r}")
        return (v[0], v[1])

    def names(self, key: str, known: set[str], what: str) -> tuple[str, ...]:
        v = self.get(key)
        if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
            raise self.fail(key, f"expected a non-empty list of {what} names, got {v!r}")
        for x in v:
            if x not in known:
                raise self.fail(key, f"unknown {what} {x!r}; known: {', '.join(sorted(known))}")
        if len(set(v)) != len(v):
            raise self.fail(key, f"duplicate {what} names in {v}")
        return tuple(v)

    def table(self, key: str, required: bool = False) -> _Reader:
        v = self.get(key, ... if required else {})
        return _Reader(v, self.name(key), self.source)

    def finish(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            where = self.path or "top level"
            raise SpecError(f"{self.source}: {where}: unknown field(s) {', '.join(extra)}")


def _group(r: _Reader, colors: set[str], max_count: int) -> ObjectGroup:
    g = ObjectGroup(
        count=r.int_range("count", 0, max_count, default=[1, 1]),
        shapes=r.names("shapes", set(SHAPES), "shape"),
        colors=r.names("colors", colors, "colour"),
        size=r.range("size", 0.02, 0.07),
        yaw_deg=r.range("yaw_deg", -180.0, 180.0, default=[0.0, 0.0]),
    )
    r.finish()
    return g


def parse_spec(data: dict[str, Any], source: str = "<memory>") -> SceneSpec:
    """Validate a spec given as a parsed TOML/JSON table and build a :class:`SceneSpec`."""
    top = _Reader(data, "", source)
    colors_r = top.table("colors")
    extra_colors: dict[str, Vec3] = {}
    for name in list(colors_r.data):
        if not name.isidentifier():
            raise colors_r.fail(name, "colour names must be single words (letters, digits, _)")
        extra_colors[name] = colors_r.vec(name, 3, 0.0, 1.0)  # type: ignore[assignment]
    colors_r.finish()
    known_colors = set(PALETTE) | set(extra_colors)

    tr = top.table("target", required=True)
    target = _group(tr, known_colors, 30)
    if target.count != (1, 1):
        raise SpecError(f"{source}: target.count: the target is exactly one object, got {list(target.count)}")

    dist_raw = top.get("distractors", [])
    if isinstance(dist_raw, dict):
        dist_raw = [dist_raw]
    if not isinstance(dist_raw, list):
        raise SpecError(f"{source}: distractors: expected a list of tables ([[distractors]]), got {dist_raw!r}")
    distractors = tuple(
        _group(_Reader(d, f"distractors[{i}]", source), known_colors, 30) for i, d in enumerate(dist_raw)
    )
    total_max = 1 + sum(g.count[1] for g in distractors)
    if total_max > 30:
        raise SpecError(f"{source}: distractors: at most 29 distractors in all, got up to {total_max - 1}")
    for i, g in enumerate(distractors):
        if g.count[1] > 0 and set(g.colors) <= set(target.colors) and set(g.shapes) <= set(target.shapes):
            if len(g.colors) * len(g.shapes) < 2:
                raise SpecError(
                    f"{source}: distractors[{i}]: a distractor may never look like the target; with one "
                    "colour and one shape that the target can also have, no distractor can be drawn"
                )

    pr = top.table("placement", required=True)
    placement = Placement(
        x=pr.range("x", -0.2, 0.2),
        y=pr.range("y", -0.2, 0.2),
        min_separation=pr.number("min_separation", 0.0, 0.3, default=0.06),
    )
    pr.finish()

    tab = top.table("table")
    table_color = tab.vec("color", 3, 0.0, 1.0, default=[0.62, 0.52, 0.40])
    table_jitter = tab.number("color_jitter", 0.0, 0.5, default=0.0)
    tab.finish()

    lr = top.table("lighting")
    lighting = Lighting(
        direction=lr.vec("direction", 3, -1.0, 1.0, default=[0.3, 0.5, -1.0]),  # type: ignore[arg-type]
        direction_jitter_deg=lr.number("direction_jitter_deg", 0.0, 90.0, default=0.0),
        diffuse=lr.vec("diffuse", 3, 0.0, 1.0, default=[0.6, 0.6, 0.6]),  # type: ignore[arg-type]
        ambient=lr.vec("ambient", 3, 0.0, 1.0, default=[0.35, 0.35, 0.35]),  # type: ignore[arg-type]
        intensity=lr.range("intensity", 0.1, 2.0, default=[1.0, 1.0]),
        shadows=lr.boolean("shadows", default=False),
    )
    if lighting.direction[2] >= 0:
        raise SpecError(f"{source}: lighting.direction: must point down (z < 0), got {list(lighting.direction)}")
    lr.finish()

    cr = top.table("camera")
    camera = CameraSpec(
        pos=cr.vec("pos", 3, -2.0, 2.0, default=[0.0, -0.48, 0.42]),  # type: ignore[arg-type]
        lookat=cr.vec("lookat", 3, -1.0, 1.0, default=[0.0, 0.03, 0.02]),  # type: ignore[arg-type]
        fovy_deg=cr.number("fovy_deg", 10.0, 120.0, default=45.0),
        pos_jitter=cr.number("pos_jitter", 0.0, 0.1, default=0.0),
        lookat_jitter=cr.number("lookat_jitter", 0.0, 0.1, default=0.0),
        fovy_jitter_deg=cr.number("fovy_jitter_deg", 0.0, 10.0, default=0.0),
    )
    if math.dist(camera.pos, camera.lookat) < 0.1:
        raise SpecError(f"{source}: camera.pos: must be at least 0.1 m from camera.lookat")
    cr.finish()

    gr = top.table("gripper")
    gripper = GripperSpec(
        start=gr.vec("start", 3, -0.2, 0.3, default=[0.0, -0.05, 0.18]),  # type: ignore[arg-type]
        start_jitter=gr.vec("start_jitter", 3, 0.0, 0.1, default=[0.0, 0.0, 0.0]),  # type: ignore[arg-type]
    )
    if gripper.start[2] < 0.08:
        raise SpecError(f"{source}: gripper.start: z must be >= 0.08 (above the objects), got {gripper.start[2]}")
    gr.finish()

    spec = SceneSpec(
        name=top.string("name"),
        description=top.string("description", default=""),
        max_steps=top.integer("max_steps", 1, 1000, default=80),
        control_hz=top.number("control_hz", 2.0, 100.0, default=20.0),
        max_delta=top.number("max_delta", 0.001, 0.1, default=0.02),
        success_height=top.number("success_height", 0.01, 0.2, default=0.05),
        image_size=top.integer("image_size", 16, 1024, default=64),
        target=target,
        distractors=distractors,
        placement=placement,
        table_color=table_color,  # type: ignore[arg-type]
        table_color_jitter=table_jitter,
        lighting=lighting,
        camera=camera,
        gripper=gripper,
        colors=extra_colors,
        source=source,
    )
    top.finish()
    return spec


def read_spec_data(path: str | Path) -> dict[str, Any]:
    """The raw table of a spec file (``.toml`` or ``.json``), not yet validated."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SpecError(f"{p}: cannot read the spec: {exc}") from exc
    try:
        data = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        kind = "JSON" if p.suffix == ".json" else "TOML"
        raise SpecError(f"{p}: not valid {kind}: {exc}") from exc
    if not isinstance(data, dict):
        raise SpecError(f"{p}: the spec must be a table (a JSON object), got {type(data).__name__}")
    return data


def load_spec_file(path: str | Path) -> SceneSpec:
    """Read and validate a spec file (``.toml`` or ``.json``)."""
    return parse_spec(read_spec_data(path), str(path))


def suite_names() -> list[str]:
    """The named suites found in :data:`SUITES_DIR`."""
    return sorted(p.stem for p in SUITES_DIR.glob("*.toml"))


def load_suite(name_or_path: str | Path) -> SceneSpec:
    """A named suite (``"clean"``, ``"clutter"``, ``"unseen"``) or a spec file path."""
    s = str(name_or_path)
    if os.sep in s or s.endswith((".toml", ".json")) or Path(s).is_file():
        return load_spec_file(s)
    p = SUITES_DIR / f"{s}.toml"
    if not p.is_file():
        raise SpecError(f"unknown suite {s!r}: no {p}; named suites: {', '.join(suite_names()) or 'none'}")
    return load_spec_file(p)
