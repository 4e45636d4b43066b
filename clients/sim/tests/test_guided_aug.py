"""The training-time guidance helpers reproduce the numpy reference of the server's masks."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ata_sim.guided_aug import (  # noqa: E402
    attention_masks,
    attention_target,
    blend,
    cone_masks,
    localisation_loss,
)
from ata_sim.report import load_reference  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
REF = load_reference(REPO)


def test_attention_masks_match_the_reference() -> None:
    rng = np.random.default_rng(3)
    rows = torch.from_numpy(rng.random((3, 2, 4, 82))).float()
    rows[2, 1, :, :64] = 0.25  # a constant map: the server does not guide
    got = attention_masks(rows, 1, 8, 64, 64).numpy()
    for b in range(2):
        want = REF.attention_mask(rows[b, 1, :, :64].numpy().reshape(4, 8, 8), 64, 64)
        np.testing.assert_allclose(got[b], want, atol=1e-5)
    np.testing.assert_array_equal(got[2], np.ones((64, 64), dtype=np.float32))


def _look_down_camera() -> tuple[np.ndarray, np.ndarray]:
    k = np.array([[80.0, 0, 31.5], [0, 80.0, 31.5], [0, 0, 1]])
    # camera 0.6 m in front of and 0.5 m above the origin, looking at it (OpenCV axes)
    eye, at = np.array([0.0, -0.6, 0.5]), np.zeros(3)
    z = (at - eye) / np.linalg.norm(at - eye)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, y, z], axis=1)
    c2w[:3, 3] = eye
    return k, c2w


@pytest.mark.parametrize("quat", [(1.0, 0.0, 0.0, 0.0), (0.9239, 0.0, 0.0, 0.3827), (0.0, 0.0, 0.0, 1.0)])
def test_cone_masks_match_the_reference(quat: tuple[float, float, float, float]) -> None:
    k, c2w = _look_down_camera()
    pos = np.array([0.02, -0.05, 0.15])
    scene = {"camera": {"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2],
                        "camera_to_world": c2w.tolist()},
             "eef": {"position": pos.tolist(), "quaternion_xyzw": list(quat)},
             "tool_axis": [0.0, 0.0, 1.0], "z_depth": 0.1, "alpha_deg": 150.0}
    want = REF.action_mask(REF.parse_scene(scene), 64, 64)
    got = cone_masks(torch.tensor(pos[None]), torch.tensor([quat]), torch.tensor(k[None]), torch.tensor(c2w[None]),
                     64, 64)
    np.testing.assert_allclose(got[0].numpy(), want, atol=1e-5)


def test_cone_moves_with_the_image_shift() -> None:
    k, c2w = _look_down_camera()
    args = (torch.tensor([[0.0, 0.0, 0.1]]), torch.tensor([[1.0, 0.0, 0.0, 0.0]]), torch.tensor(k[None]),
            torch.tensor(c2w[None]), 64, 64)
    plain = cone_masks(*args)[0].numpy()
    moved = cone_masks(*args, shift_px=torch.tensor([[3.0, -2.0]]))[0].numpy()
    np.testing.assert_allclose(moved[10:50, 10:50], plain[12:52, 7:47], atol=1e-5)


def test_blend_matches_the_reference_rounding() -> None:
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    m = rng.random((64, 64)).astype(np.float32)
    want = REF.blend(img, m)
    x = torch.from_numpy(img).permute(2, 0, 1)[None].double() / 255.0
    got = blend(x, torch.from_numpy(m)[None].double())[0].permute(1, 2, 0).numpy() * 255.0
    assert np.abs(np.rint(got) - want.astype(np.float64)).max() <= 1.0


def test_attention_target_peaks_at_the_target_patch_and_the_loss_prefers_it() -> None:
    uv = torch.tensor([[2 * 43.5 / 63 - 1, 2 * 19.5 / 63 - 1], [float("nan"), 0.0]])
    q = attention_target(uv, 8, 64, 1.0)
    assert int(q[0].argmax()) == 2 * 8 + 5  # row 2, column 5
    assert abs(float(q[0].sum()) - 1.0) < 1e-6 and float(q[1].abs().sum()) == 0.0
    rows = torch.full((2, 1, 2, 82), 1.0 / 82)
    focused = rows.clone()
    focused[0, 0, :, :64] = q[0] + 0.01  # attention shaped like the target
    assert localisation_loss(focused, 0, q) < localisation_loss(rows, 0, q)
    with pytest.raises(ValueError, match="sigma_patches"):
        attention_target(uv, 8, 64, 0.0)


def _attention_check(weights: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    # A subprocess: MuJoCo's EGL context in the pytest process breaks later torch imports.
    return subprocess.run([sys.executable, "-m", "ata_sim.attention_check", "--weights", str(weights),
                           "--suites", "clean", "--episodes", "6", *extra],
                          capture_output=True, text=True, timeout=300, env={**os.environ, "MUJOCO_GL": "egl"})


def test_attention_check_scores_the_shipped_models() -> None:
    pytest.importorskip("mujoco")
    models = REPO / "clients" / "sim" / "models"
    mass = {}
    for name in ("vla", "vla_attn"):
        run = _attention_check(models / f"{name}.safetensors")
        assert run.returncode == 0, run.stderr
        row = [line for line in run.stdout.splitlines() if line.startswith("| clean |")]
        assert len(row) == 1, run.stdout
        _, _suite, episodes, peak, near, uniform, _ = (c.strip() for c in row[0].split("|"))
        assert episodes == "6" and 0.0 <= float(peak) <= 100.0 and float(uniform) == 0.14
        mass[name] = float(near)
    assert mass["vla_attn"] > mass["vla"] and mass["vla_attn"] > 2 * 0.14
    bad = _attention_check(models / "vla.safetensors", "--layer", "3")
    assert bad.returncode != 0 and "--layer: must be in 0..2, got 3" in bad.stderr


def test_every_query_scores_the_probe_like_the_probe() -> None:
    pytest.importorskip("mujoco")
    weights = REPO / "clients" / "sim" / "models" / "vla_attn.safetensors"
    probe = _attention_check(weights)
    survey = _attention_check(weights, "--every-query")
    assert probe.returncode == 0 and survey.returncode == 0, probe.stderr + survey.stderr
    peak = next(line for line in probe.stdout.splitlines() if line.startswith("| clean |")).split("|")[3].strip()
    rows = {c[1].strip(): (c[2].strip(), c[3].strip())
            for c in (line.split("|") for line in survey.stdout.splitlines() if line.startswith("| layer")
                      or line.startswith("| readout"))}
    # The recomputed map of the readout at layer 2 is the probe's own: same share of the 6 seeds.
    assert rows["layer 2 readout, head mean"] == (peak, "6"), (peak, rows)
    for layer in range(3):
        for query in ("state token", "instruction tokens, mean", *(f"readout, head {h}" for h in range(4))):
            share, n = rows[f"layer {layer} {query}"]
            assert n == "6" and 0.0 <= float(share) <= 100.0
    assert "readout, product of layers" in rows


def test_split_by_attention_counts_each_part() -> None:
    from ata_sim.attention_check import split_by_attention

    outcomes = {("baseline", 1): True, ("ata", 1): True, ("baseline", 2): False, ("ata", 2): True,
                ("baseline", 3): False, ("ata", 3): False, ("baseline", 4): True}  # seed 4 has no ata episode
    rows = split_by_attention(outcomes, {1: True, 2: False, 3: False, 4: True}, ["ata"])
    assert rows == [("ata", True, 1, 100.0, 100.0), ("ata", False, 2, 0.0, 50.0)]
    by_rank = split_by_attention(outcomes, {1: "2", 2: "none of 3", 3: "1", 4: "2"}, ["ata"])
    assert by_rank == [("ata", "1", 1, 0.0, 0.0), ("ata", "2", 1, 100.0, 100.0), ("ata", "none of 3", 1, 0.0, 100.0)]
