"""An image-text grounding set the simulator renders without an expert, and its questions.

    python -m ata_sim.grounding --images 16000 --seed-start 500000 --out out/sim/grounding/train.npz

Frames of ``suites/training/pretrain.toml`` (every shape and colour the package knows, 1-11
objects, wide table / lighting / camera / gripper variation; the gripper moved to a random
pose after the reset so it appears anywhere over the table) with the privileged object list:
per image and object its colour, shape and projected pixel position. Questions are drawn
afresh at training time (:func:`sample_questions`), so one frame serves many questions:

- ``where is the <colour> <shape>?`` / ``pick up the <colour> <shape>`` / ``point to the
  <colour> <shape>`` / ``find the <colour> <shape>``: the answer is the object's patch (one of
  the 8 x 8 = 64 location tokens), asked only of kinds the frame holds exactly once;
- ``is there a <colour> <shape>?`` / ``is there a <colour> object?`` / ``is there a <shape>?``:
  yes / no, asked as often of an absent kind as of a present one;
- ``how many <colour> <shape>s?`` / ``how many <colour> objects?`` / ``how many <shape>s?`` /
  ``how many objects?``: the count 0..11.

The answer vocabulary (one classifier over the query token): 64 location tokens, ``no``,
``yes``, counts ``0``..``11`` (:data:`ANSWERS`).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import numpy.typing as npt

from .spec import SceneSpec, SpecError

__all__ = [
    "ANSWERS",
    "COLOURS",
    "SHAPE_NAMES",
    "GroundingSet",
    "load_grounding",
    "palette_spec",
    "render_set",
    "sample_questions",
]

COLOURS = ("red", "green", "blue", "yellow", "purple", "orange", "cyan", "white", "black", "pink", "brown",
           "gray", "magenta")
SHAPE_NAMES = ("cube", "cylinder", "sphere", "ellipsoid", "disc", "cross", "post", "bar", "capsule")
MAX_OBJECTS = 12
GRID = 8
#: answer classes: 64 location tokens, then no, yes, then counts 0..MAX_OBJECTS-1
LOC, NO, YES, COUNT0 = 0, GRID * GRID, GRID * GRID + 1, GRID * GRID + 2
ANSWERS = COUNT0 + MAX_OBJECTS
SPEC = Path(__file__).resolve().parents[2] / "suites" / "training" / "pretrain.toml"


class GroundingSet:
    """Frames ``[N, H, W, 3]`` and per frame up to :data:`MAX_OBJECTS` objects: colour id,
    shape id (-1: no object), pixel (u, v)."""

    def __init__(self, images: npt.NDArray[np.uint8], colour: npt.NDArray[np.int64],
                 shape: npt.NDArray[np.int64], uv: npt.NDArray[np.float32]) -> None:
        self.images, self.colour, self.shape, self.uv = images, colour, shape, uv

    def __len__(self) -> int:
        return int(self.images.shape[0])


def palette_spec(spec: SceneSpec, rng: np.random.Generator, colours: int, shapes: int) -> SceneSpec:
    """``spec`` with every group's colours and shapes cut to one random subset of ``colours``
    colours and ``shapes`` shapes: scenes of many look-alike objects (same colour or same shape),
    where naming the object takes both words."""
    cols = tuple(rng.choice(spec.target.colors, size=min(colours, len(spec.target.colors)), replace=False))
    shps = tuple(rng.choice(spec.target.shapes, size=min(shapes, len(spec.target.shapes)), replace=False))
    groups = tuple(dataclasses.replace(g, colors=cols, shapes=shps) for g in spec.distractors)
    return dataclasses.replace(spec, target=dataclasses.replace(spec.target, colors=cols, shapes=shps),
                               distractors=groups)


def render_set(count: int, seed_start: int, image_size: int = 64, spec: Path = SPEC,
               log_every: int = 1000, palette: tuple[int, int] | None = None) -> GroundingSet:
    """Render ``count`` frames (seeds ``seed_start..``); the gripper is moved to a random pose.
    With ``palette`` (colours, shapes), each frame draws from its own small palette
    (:func:`palette_spec`)."""
    from .env import TabletopEnv
    from .spec import load_suite

    images = np.zeros((count, image_size, image_size, 3), dtype=np.uint8)
    colour = np.full((count, MAX_OBJECTS), -1, dtype=np.int64)
    shape = np.full((count, MAX_OBJECTS), -1, dtype=np.int64)
    uv = np.full((count, MAX_OBJECTS, 2), np.nan, dtype=np.float32)
    t0 = time.monotonic()
    base = load_suite(spec)
    seed, skipped = seed_start, 0
    with TabletopEnv(base, image_size=image_size) as env:
        for i in range(count):
            while True:  # a seed whose objects do not fit on the table is skipped
                rng = np.random.default_rng(seed)
                if palette is not None:
                    env.spec = palette_spec(base, rng, *palette)
                try:
                    obs = env.reset(seed)
                    break
                except SpecError:
                    skipped += 1
                finally:
                    seed += 1
            for _ in range(int(rng.integers(0, 3))):  # a few random moves: the gripper anywhere
                a = np.concatenate([rng.uniform(-1, 1, 3) * env.max_delta, rng.uniform(-1, 1, 1)])
                obs, _, _ = env.step(a.astype(np.float32))
            images[i] = obs.image
            objs = env.scene.objects[:MAX_OBJECTS]
            pts = obs.camera.project(np.stack([env.object_pos(o.name) for o in objs]))
            for j, o in enumerate(objs):
                colour[i, j] = COLOURS.index(o.color)
                shape[i, j] = SHAPE_NAMES.index(o.shape)
                uv[i, j] = pts[j]
            if log_every and (i + 1) % log_every == 0:
                print(f"rendered {i + 1}/{count} in {time.monotonic() - t0:.0f}s ({skipped} seeds skipped: "
                      "objects did not fit)", file=sys.stderr, flush=True)
    return GroundingSet(images, colour, shape, uv)


def save_grounding(data: GroundingSet, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, images=data.images, colour=data.colour, shape=data.shape, uv=data.uv)


def load_grounding(paths: list[Path]) -> GroundingSet:
    parts = []
    for p in paths:
        with np.load(p, allow_pickle=False) as z:
            parts.append((z["images"], z["colour"], z["shape"], z["uv"]))
    return GroundingSet(*(np.concatenate([p[k] for p in parts]) for k in range(4)))  # type: ignore[arg-type]


def _plural(shape: str) -> str:
    return shape + ("es" if shape.endswith("s") else "s")


def _patch(u: float, v: float, size: int) -> int:
    cell = size / GRID
    c = int(np.clip(np.floor((u + 0.5) / cell), 0, GRID - 1))
    r = int(np.clip(np.floor((v + 0.5) / cell), 0, GRID - 1))
    return r * GRID + c


WHERE = ("where is the {c} {s}?", "pick up the {c} {s}", "point to the {c} {s}", "find the {c} {s}",
         "pick up the {c} {s}")


def sample_questions(data: GroundingSet, idx: npt.NDArray[np.int64], rng: np.random.Generator,
                     image_size: int = 64, where_share: float = 0.6
                     ) -> tuple[list[str], npt.NDArray[np.int64], npt.NDArray[np.float32]]:
    """One question per frame of ``idx``: texts, answer classes, and the named object's pixel
    (u, v) for location questions (NaN otherwise)."""
    texts: list[str] = []
    answers = np.zeros(len(idx), dtype=np.int64)
    target_uv = np.full((len(idx), 2), np.nan, dtype=np.float32)
    for k, i in enumerate(idx):
        col, shp, uv = data.colour[i], data.shape[i], data.uv[i]
        present = shp >= 0
        kinds = list(zip(col[present].tolist(), shp[present].tolist(), strict=True))
        unique = [j for j in np.flatnonzero(present) if kinds.count((int(col[j]), int(shp[j]))) == 1
                  and np.all(np.isfinite(uv[j])) and -0.5 <= uv[j, 0] <= image_size - 0.5
                  and -0.5 <= uv[j, 1] <= image_size - 0.5]
        roll = rng.random()
        if unique and roll < where_share:
            j = int(rng.choice(unique))
            tmpl = WHERE[int(rng.integers(len(WHERE)))]
            texts.append(tmpl.format(c=COLOURS[col[j]], s=SHAPE_NAMES[shp[j]]))
            answers[k] = LOC + _patch(float(uv[j, 0]), float(uv[j, 1]), image_size)
            target_uv[k] = uv[j]
        elif roll < where_share + (1 - where_share) / 2:  # is there ...?
            form = int(rng.integers(3))
            if rng.random() < 0.5 and kinds:
                c, s = kinds[int(rng.integers(len(kinds)))]
            else:
                c, s = int(rng.integers(len(COLOURS))), int(rng.integers(len(SHAPE_NAMES)))
            if form == 0:
                texts.append(f"is there a {COLOURS[c]} {SHAPE_NAMES[s]}?")
                hit = (c, s) in kinds
            elif form == 1:
                texts.append(f"is there a {COLOURS[c]} object?")
                hit = any(kc == c for kc, _ in kinds)
            else:
                texts.append(f"is there a {SHAPE_NAMES[s]}?")
                hit = any(ks == s for _, ks in kinds)
            answers[k] = YES if hit else NO
        else:  # how many ...?
            form = int(rng.integers(4))
            c, s = kinds[int(rng.integers(len(kinds)))] if kinds and rng.random() < 0.7 else (
                int(rng.integers(len(COLOURS))), int(rng.integers(len(SHAPE_NAMES))))
            if form == 0:
                texts.append(f"how many {COLOURS[c]} {_plural(SHAPE_NAMES[s])}?")
                n = kinds.count((c, s))
            elif form == 1:
                texts.append(f"how many {COLOURS[c]} objects?")
                n = sum(kc == c for kc, _ in kinds)
            elif form == 2:
                texts.append(f"how many {_plural(SHAPE_NAMES[s])}?")
                n = sum(ks == s for _, ks in kinds)
            else:
                texts.append("how many objects?")
                n = len(kinds)
            answers[k] = COUNT0 + min(n, MAX_OBJECTS - 1)
    return texts, answers, target_uv


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=16000)
    ap.add_argument("--seed-start", type=int, default=500000)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--spec", type=Path, default=SPEC)
    ap.add_argument("--palette", default=None, metavar="COLOURS,SHAPES",
                    help="each frame from its own random palette of this many colours and shapes")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    palette = None
    if args.palette:
        try:
            c, s_ = (int(v) for v in args.palette.split(","))
        except ValueError:
            ap.error(f"--palette: expected COLOURS,SHAPES (two integers), got {args.palette!r}")
        if c < 1 or s_ < 1:
            ap.error(f"--palette: both counts must be >= 1, got {args.palette!r}")
        palette = (c, s_)
    t0 = time.monotonic()
    data = render_set(args.images, args.seed_start, args.image_size, args.spec, palette=palette)
    save_grounding(data, args.out)
    print(f"wrote {args.out}: {len(data)} frames in {time.monotonic() - t0:.0f}s", file=sys.stderr)


if __name__ == "__main__":
    main()
