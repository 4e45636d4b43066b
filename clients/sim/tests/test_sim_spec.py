"""Scene specs: parsing, errors that name the field, the shipped suites, scene sampling."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import pytest

from ata_sim.scene import sample_scene
from ata_sim.shapes import SHAPES
from ata_sim.spec import SUITES_DIR, SceneSpec, SpecError, load_suite, parse_spec, read_spec_data, suite_names


def clean_dict() -> dict[str, Any]:
    return read_spec_data(SUITES_DIR / "clean.toml")


def test_named_suites_load() -> None:
    assert {"clean", "clutter", "unseen"} <= set(suite_names())
    for name in ("clean", "clutter", "unseen"):
        spec = load_suite(name)
        assert isinstance(spec, SceneSpec)
        assert spec.name == name
        assert spec.max_steps > 0 and spec.max_delta > 0


def test_clean_fields() -> None:
    spec = load_suite("clean")
    assert spec.target.shapes == ("cube", "cylinder")
    assert spec.target.colors == ("red", "green", "blue", "yellow")
    assert spec.distractors[0].count == (2, 3)
    assert spec.placement.min_separation == pytest.approx(0.075)
    assert spec.camera.fovy_deg == pytest.approx(42.0)
    assert spec.image_size == 64


def test_load_by_path_and_json(tmp_path: Path) -> None:
    spec = load_suite(SUITES_DIR / "clean.toml")
    assert spec.name == "clean"
    p = tmp_path / "mine.json"
    d = clean_dict()
    d["name"] = "mine"
    p.write_text(json.dumps(d))
    assert load_suite(p).name == "mine"
    assert load_suite(str(p)).target == spec.target


def test_suites_differ_as_stated() -> None:
    clean, clutter, unseen = (load_suite(n) for n in ("clean", "clutter", "unseen"))
    # the target is drawn alike in every suite
    assert clutter.target == clean.target and unseen.target == clean.target
    # clutter: many more distractors, all of clean's kinds
    assert sum(g.count[0] for g in clutter.distractors) >= 8
    assert sum(g.count[1] for g in clutter.distractors) > 2 * sum(g.count[1] for g in clean.distractors)
    for g in clutter.distractors:
        assert set(g.shapes) <= set(clean.target.shapes) and set(g.colors) <= set(clean.target.colors)
    # unseen: no distractor shape and no distractor colour ever appears in clean
    clean_shapes = {s for g in (clean.target, *clean.distractors) for s in g.shapes}
    clean_colors = {c for g in (clean.target, *clean.distractors) for c in g.colors}
    for g in unseen.distractors:
        assert not set(g.shapes) & clean_shapes, g.shapes
        assert not set(g.colors) & clean_colors, g.colors
    # and the drawn scenes agree
    for seed in range(20):
        sc = sample_scene(unseen, seed)
        for o in sc.objects:
            if not o.is_target:
                assert o.shape not in clean_shapes and o.color not in clean_colors


@pytest.mark.parametrize(
    ("edit", "field", "limit"),
    [
        (lambda d: d.pop("name"), "name", "required"),
        (lambda d: d.update(max_steps=0), "max_steps", "[1, 1000]"),
        (lambda d: d.update(max_delta="big"), "max_delta", "number"),
        (lambda d: d["target"].update(shapes=["cube", "teapot"]), "target.shapes", "teapot"),
        (lambda d: d["target"].update(colors=[]), "target.colors", "non-empty"),
        (lambda d: d["target"].update(size=[0.05, 0.04]), "target.size", "min <= max"),
        (lambda d: d["target"].update(size=[0.01, 0.04]), "target.size", "[0.02, 0.07]"),
        (lambda d: d["target"].update(count=[1, 2]), "target.count", "exactly one"),
        (lambda d: d["distractors"][0].update(count=[3, 2]), "distractors[0].count", "min <= max"),
        (lambda d: d["distractors"][0].update(colour=["red"]), "distractors[0]", "colour"),
        (lambda d: d["placement"].update(x=[-0.5, 0.1]), "placement.x", "[-0.2, 0.2]"),
        (lambda d: d["camera"].update(pos=[0, 0]), "camera.pos", "3 numbers"),
        (lambda d: d["lighting"].update(direction=[0, 0, 1]), "lighting.direction", "z < 0"),
        (lambda d: d["gripper"].update(start=[0, 0, 0.02]), "gripper.start", ">= 0.08"),
        (lambda d: d.update(colors={"teal": [0, 0.5, 1.5]}), "colors.teal", "[0.0, 1.0]"),
        (lambda d: d.update(extra=1), "top level", "extra"),
        (lambda d: d.pop("placement"), "placement", "required"),
    ],
)
def test_bad_spec_names_field(edit: Any, field: str, limit: str) -> None:
    d = clean_dict()
    edit(d)
    with pytest.raises(SpecError) as err:
        parse_spec(d, "bad.toml")
    msg = str(err.value)
    assert msg.startswith("bad.toml: ")
    assert field in msg, msg
    assert limit in msg, msg


def test_bad_file_errors(tmp_path: Path) -> None:
    p = tmp_path / "broken.toml"
    p.write_text("name = \n")
    with pytest.raises(SpecError, match="not valid TOML"):
        load_suite(p)
    with pytest.raises(SpecError, match="unknown suite 'nope'"):
        load_suite("nope")


def test_custom_colours_and_groups() -> None:
    d = clean_dict()
    d["colors"] = {"teal": [0.0, 0.5, 0.5]}
    d["distractors"] = [
        {"count": 2, "shapes": ["sphere"], "colors": ["teal"], "size": [0.03, 0.03]},
        {"count": [0, 1], "shapes": ["bar"], "colors": ["white"], "size": [0.03, 0.03]},
    ]
    spec = parse_spec(copy.deepcopy(d))
    assert spec.rgb("teal") == (0.0, 0.5, 0.5)
    sc = sample_scene(spec, 3)
    kinds = [(o.color, o.shape) for o in sc.objects if not o.is_target]
    assert kinds.count(("teal", "sphere")) == 2


def test_sampling_respects_spec() -> None:
    spec = load_suite("clutter")
    for seed in range(30):
        sc = sample_scene(spec, seed)
        t = sc.target
        assert sc.instruction == f"pick up the {t.color} {t.shape}"
        assert sum(o.is_target for o in sc.objects) == 1
        assert 9 <= len(sc.objects) <= 11
        for o in sc.objects:
            assert spec.placement.x[0] <= o.pos[0] <= spec.placement.x[1]
            assert spec.placement.y[0] <= o.pos[1] <= spec.placement.y[1]
            if not o.is_target:  # the instruction always names exactly one object
                assert (o.color, o.shape) != (t.color, t.shape)
        for i, a in enumerate(sc.objects):
            for b in sc.objects[i + 1 :]:
                assert math.dist(a.pos[:2], b.pos[:2]) >= spec.placement.min_separation - 1e-9
    assert sample_scene(spec, 7) == sample_scene(spec, 7)
    assert sample_scene(spec, 7) != sample_scene(spec, 8)


def test_impossible_placement_is_a_clear_error() -> None:
    d = clean_dict()
    d["distractors"][0]["count"] = [12, 12]
    d["placement"] = {"x": [-0.03, 0.03], "y": [-0.03, 0.03], "min_separation": 0.07}
    spec = parse_spec(d, "tight.toml")
    with pytest.raises(SpecError, match=r"tight.toml: placement: cannot fit 13 objects"):
        sample_scene(spec, 0)


def test_readme_documents_the_format(tmp_path: Path) -> None:
    """The README's example spec loads, and every shape and spec field is documented."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    start = readme.index('```toml\nname = "held_out_teal"') + len("```toml\n")
    example = tmp_path / "held_out_teal.toml"
    example.write_text(readme[start : readme.index("```", start)])
    spec = load_suite(example)
    assert spec.rgb("teal") == (0.0, 0.5, 0.5)
    assert sample_scene(spec, 0).instruction.startswith("pick up the ")
    for shape in SHAPES:
        assert f"| `{shape}` |" in readme, shape
    for name in (
        "max_steps",
        "control_hz",
        "max_delta",
        "success_height",
        "image_size",
        "count",
        "yaw_deg",
        "min_separation",
        "color_jitter",
        "direction_jitter_deg",
        "intensity",
        "shadows",
        "fovy_deg",
        "pos_jitter",
        "lookat_jitter",
        "fovy_jitter_deg",
        "start_jitter",
    ):
        assert f"`{name}`" in readme or f".{name}`" in readme, name
