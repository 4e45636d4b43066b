"""Golden tests of ``ata mask``, malformed input: exit 2, stderr names the bad field, no panic or
backtrace text (see ``test_mask_cli.py`` for the cases that run)."""


from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import ata_reference as ref
import numpy as np
import pytest
from mask_cli import (
    SEED,
    assert_bad_input,
    attention_args,
    look_at,
    make_image,
    run_action,
    run_cli,
    write_png,
)
from numpy.typing import NDArray

# ---------------------------------------------------------------------------------------
# Malformed input (exit 2)
# ---------------------------------------------------------------------------------------

GOOD_SCENE: dict[str, Any] = {
    "camera": {
        "fx": 200.0,
        "fy": 210.0,
        "cx": 20.0,
        "cy": 15.0,
        "camera_to_world": look_at(np.array([1.2, 0.3, 1.4]), np.array([0.0, 0.0, 0.8])).tolist(),
        "image_transform": "none",
    },
    "eef": {"position": [0.05, 0.02, 0.85], "quaternion_xyzw": [0.1, 0.2, 0.3, 0.9]},
    "tool_axis": [0.0, 0.0, 1.0],
    "z_depth": 0.15,
    "alpha_deg": 150.0,
}


def _mutate(
    path: tuple[str, ...], value: Any = None, *, delete: bool = False, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    """A deep copy of GOOD_SCENE with one entry replaced, deleted or added."""
    scene = json.loads(json.dumps(GOOD_SCENE))
    node = scene
    for key in path[:-1]:
        node = node[key]
    if delete:
        del node[path[-1]]
    elif path:
        node[path[-1]] = value
    for key, v in (extra or {}).items():
        scene["eef"][key] = v
    return scene


def _c2w(transform: NDArray[np.float64]) -> list[list[float]]:
    return transform.tolist()


_GOOD_C2W = np.array(GOOD_SCENE["camera"]["camera_to_world"])
_SCALED = _GOOD_C2W.copy()
_SCALED[:3, :3] *= 2.0
_BAD_LAST_ROW = _GOOD_C2W.copy()
_BAD_LAST_ROW[3] = [0.0, 0.0, 1.0, 1.0]
_REFLECTION = _GOOD_C2W.copy()
_REFLECTION[:3, 0] *= -1.0  # orthonormal but det -1

BAD_SCENES: dict[str, tuple[dict[str, Any], tuple[str, ...]]] = {
    "missing-camera": (_mutate(("camera",), delete=True), ("camera",)),
    "missing-fx": (_mutate(("camera", "fx"), delete=True), ("fx",)),
    "missing-cy": (_mutate(("camera", "cy"), delete=True), ("cy",)),
    "missing-camera_to_world": (_mutate(("camera", "camera_to_world"), delete=True), ("camera_to_world",)),
    "missing-eef": (_mutate(("eef",), delete=True), ("eef",)),
    "missing-position": (_mutate(("eef", "position"), delete=True), ("position",)),
    "missing-z_depth": (_mutate(("z_depth",), delete=True), ("z_depth",)),
    "quaternion-and-axis-angle": (
        _mutate((), extra={"axis_angle": [0.1, 0.2, 0.3]}),
        ("quaternion_xyzw", "axis_angle", "orientation"),
    ),
    "no-orientation": (_mutate(("eef", "quaternion_xyzw"), delete=True), ("quaternion", "axis_angle", "rotation", "orientation")),
    "nan-position": (_mutate(("eef", "position"), [0.05, float("nan"), 0.85]), ("position",)),
    "nan-quaternion": (_mutate(("eef", "quaternion_xyzw"), [float("nan"), 0.0, 0.0, 1.0]), ("quaternion_xyzw",)),
    "zero-quaternion": (_mutate(("eef", "quaternion_xyzw"), [0.0, 0.0, 0.0, 0.0]), ("quaternion",)),
    "fx-zero": (_mutate(("camera", "fx"), 0.0), ("fx",)),
    "fx-negative": (_mutate(("camera", "fx"), -200.0), ("fx",)),
    "c2w-scaled-rotation": (_mutate(("camera", "camera_to_world"), _c2w(_SCALED)), ("camera_to_world",)),
    "c2w-bad-last-row": (_mutate(("camera", "camera_to_world"), _c2w(_BAD_LAST_ROW)), ("camera_to_world",)),
    "c2w-reflection": (_mutate(("camera", "camera_to_world"), _c2w(_REFLECTION)), ("camera_to_world",)),
    "c2w-15-numbers": (_mutate(("camera", "camera_to_world"), _GOOD_C2W.reshape(-1)[:15].tolist()), ("camera_to_world",)),
    "image_transform-rot90": (_mutate(("camera", "image_transform"), "rot90"), ("image_transform",)),
    # Beyond the brief's list, but malformed by any reading of the spec:
    "rotation-not-orthonormal": (
        _mutate(("eef", "quaternion_xyzw"), delete=True, extra={"rotation": [[2.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]}),
        ("rotation",),
    ),
    "tool_axis-zero": (_mutate(("tool_axis",), [0.0, 0.0, 0.0]), ("tool_axis",)),
    "z_depth-negative": (_mutate(("z_depth",), -0.1), ("z_depth",)),
    "alpha_deg-zero": (_mutate(("alpha_deg",), 0.0), ("alpha_deg",)),
    "fy-string": (_mutate(("camera", "fy"), "210"), ("fy",)),
}


def test_good_scene_is_good(workdir: Path) -> None:
    """The scene the bad cases are derived from is itself accepted (so each mutation is what fails)."""
    image = make_image(np.random.default_rng(SEED + 17), 30, 40)
    assert ref.guide_with_action(image, GOOD_SCENE).applied
    proc = run_action(workdir, image, GOOD_SCENE, None)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("name", list(BAD_SCENES))
def test_action_bad_scene(name: str, workdir: Path) -> None:
    scene, names = BAD_SCENES[name]
    with pytest.raises(ref.InvalidInput):  # the reference agrees that the input is malformed
        ref.parse_scene(scene)
    image = make_image(np.random.default_rng(SEED + 19), 30, 40)
    proc = run_action(workdir, image, scene, None)
    assert_bad_input(proc, names, workdir, f"bad scene {name}: {json.dumps(scene)}")


def test_action_scene_not_json(workdir: Path) -> None:
    write_png(workdir / "in.png", make_image(np.random.default_rng(1), 10, 10))
    (workdir / "scene.json").write_text('{"camera": {"fx": 1.0,')
    proc = run_cli(
        "mask", "action", "--image", workdir / "in.png", "--scene", workdir / "scene.json", "--out", workdir / "out.png"
    )
    # The CLI reports the JSON path where parsing stopped ("camera.?: EOF while parsing ...").
    assert_bad_input(proc, ("scene", "json", "camera"), workdir, "truncated scene JSON")


def test_action_scene_missing_file(workdir: Path) -> None:
    write_png(workdir / "in.png", make_image(np.random.default_rng(1), 10, 10))
    proc = run_cli(
        "mask", "action", "--image", workdir / "in.png", "--scene", workdir / "nope.json", "--out", workdir / "out.png"
    )
    assert_bad_input(proc, ("scene", "nope.json"), workdir, "nonexistent scene file")


def _good_attention_inputs(workdir: Path) -> None:
    write_png(workdir / "in.png", make_image(np.random.default_rng(SEED + 23), 20, 30))
    np.save(workdir / "att.npy", np.random.default_rng(SEED + 29).random((8, 8)).astype(np.float32))


def _nan_grid() -> NDArray[np.float32]:
    a = np.random.default_rng(3).random((16, 16)).astype(np.float32)
    a[3, 4] = np.nan
    return a


def _inf_heads() -> NDArray[np.float64]:
    a = np.random.default_rng(4).random((4, 8, 8))
    a[2, 1, 1] = np.inf
    return a


BAD_ATTENTION: dict[str, tuple[NDArray[Any], tuple[str, ...]]] = {
    "1-D": (np.random.default_rng(5).random(256).astype(np.float32), ("attention", "ndim", "dimension", "shape")),
    "4-D": (np.random.default_rng(6).random((1, 2, 16, 16)).astype(np.float32), ("attention", "ndim", "dimension", "shape")),
    "nan": (_nan_grid(), ("attention",)),
    "inf-in-a-head": (_inf_heads(), ("attention",)),
}


@pytest.mark.parametrize("name", list(BAD_ATTENTION))
def test_attention_bad_array(name: str, workdir: Path) -> None:
    attention, names = BAD_ATTENTION[name]
    with pytest.raises(ref.InvalidInput):
        ref.head_mean(attention)
    _good_attention_inputs(workdir)
    np.save(workdir / "att.npy", attention)
    proc = run_cli(*attention_args(workdir))
    assert_bad_input(proc, names, workdir, f"attention {name}: {attention.dtype} {attention.shape}")


@pytest.mark.parametrize("bg", ["1,2", "300,0,0", "-1,0,0", "1,2,3,4", "a,b,c", ""])
def test_bad_bg(bg: str, workdir: Path) -> None:
    with pytest.raises(ref.InvalidInput):
        ref.parse_bg(bg)
    _good_attention_inputs(workdir)
    proc = run_cli(*attention_args(workdir, f"--bg={bg}"))
    assert_bad_input(proc, ("bg",), workdir, f"--bg {bg!r}")


def test_bad_bg_action(workdir: Path) -> None:
    image = make_image(np.random.default_rng(SEED + 31), 30, 40)
    proc = run_action(workdir, image, GOOD_SCENE, None)
    assert proc.returncode == 0
    proc = run_cli(
        "mask",
        "action",
        "--image",
        workdir / "in.png",
        "--scene",
        workdir / "scene.json",
        "--out",
        workdir / "out.png",
        "--bg",
        "300,0,0",
    )
    assert_bad_input(proc, ("bg",), workdir, "--bg 300,0,0 (action)")


def _write_corrupt_png(path: Path) -> None:
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)


def _write_truncated_png(path: Path) -> None:
    write_png(path, make_image(np.random.default_rng(7), 40, 40))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _write_text_as_png(path: Path) -> None:
    path.write_text("this is not an image\n")


IMAGE_BREAKERS = {"corrupt": _write_corrupt_png, "truncated": _write_truncated_png, "text": _write_text_as_png}


@pytest.mark.parametrize("subcommand", ["attention", "action"])
@pytest.mark.parametrize("breaker", list(IMAGE_BREAKERS))
def test_bad_image(subcommand: str, breaker: str, workdir: Path) -> None:
    _good_attention_inputs(workdir)
    (workdir / "scene.json").write_text(json.dumps(GOOD_SCENE))
    IMAGE_BREAKERS[breaker](workdir / "in.png")
    if subcommand == "attention":
        args = attention_args(workdir)
    else:
        args = ["mask", "action", "--image", workdir / "in.png", "--scene", workdir / "scene.json", "--out", workdir / "out.png"]
    proc = run_cli(*args)
    assert_bad_input(proc, ("image", "in.png"), workdir, f"{breaker} image file ({subcommand})")


def test_nonexistent_image(workdir: Path) -> None:
    _good_attention_inputs(workdir)
    proc = run_cli(
        "mask", "attention", "--image", workdir / "missing.png", "--attention", workdir / "att.npy", "--out", workdir / "out.png"
    )
    assert_bad_input(proc, ("image", "missing.png"), workdir, "nonexistent image")


def test_nonexistent_attention(workdir: Path) -> None:
    _good_attention_inputs(workdir)
    proc = run_cli(
        "mask", "attention", "--image", workdir / "in.png", "--attention", workdir / "missing.npy", "--out", workdir / "out.png"
    )
    assert_bad_input(proc, ("attention", "missing.npy"), workdir, "nonexistent attention file")


def test_corrupt_attention_file(workdir: Path) -> None:
    _good_attention_inputs(workdir)
    (workdir / "att.npy").write_bytes(b"\x93NUMPY\x01\x00garbage")
    proc = run_cli(*attention_args(workdir))
    assert_bad_input(proc, ("attention", "att.npy", "npy"), workdir, "corrupt attention file")
