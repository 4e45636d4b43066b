"""onnxruntime vs the torch original for the shipped ONNX test policies, and the shipped
reference data vs a fresh run of ``scripts/make_test_model.py``.

    .venv/bin/python -m pytest crates/ata-backend-onnx/tests_py -q
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

CRATE = Path(__file__).resolve().parents[1]
TESTDATA = CRATE / "testdata"
REFERENCE = TESTDATA / "reference"
TOLERANCE = 1e-4


def _script():
    spec = importlib.util.spec_from_file_location("make_test_model", CRATE / "scripts" / "make_test_model.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules["make_test_model"] = module
    spec.loader.exec_module(module)
    return module


mtm = _script()


@pytest.fixture(scope="module")
def index() -> dict:
    return json.loads((REFERENCE / "cases.json").read_text())


@pytest.fixture(scope="module")
def models() -> dict:
    main_model, small = mtm.build_models()
    return {"tiny_vla": main_model, "tiny_vla_noattn": small}


def _session(name: str):
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(str(TESTDATA / f"{name}.onnx"), opts, providers=["CPUExecutionProvider"])


def _feeds(model, case: dict) -> dict[str, np.ndarray]:
    feeds = {}
    for cam, _, _ in model.cameras:
        feeds[f"image_{cam}"] = mtm.preprocess(np.load(REFERENCE / case["images"][cam]))
    feeds["instruction"] = mtm.tokenize(case["instruction"])
    feeds["state"] = mtm.state_vector(case)
    return feeds


@pytest.mark.parametrize("name", ["tiny_vla", "tiny_vla_noattn"])
def test_onnxruntime_matches_torch(name: str, index: dict, models: dict) -> None:
    model = models[name]
    sess = _session(name)
    outputs = [o.name for o in sess.get_outputs()]
    assert outputs == (["actions", "attention"] if model.attention else ["actions"])
    inputs = [i.name for i in sess.get_inputs()]
    for case in index[name]["cases"]:
        feeds = _feeds(model, case)
        got = sess.run(outputs, feeds)
        with torch.no_grad():
            want = model(*[torch.from_numpy(feeds[n]) for n in inputs])
        for n, g, w in zip(outputs, got, want):
            diff = float(np.max(np.abs(g - w.numpy())))
            assert diff <= TOLERANCE, f"{name} {n}: {diff:e}"


@pytest.mark.parametrize("name", ["tiny_vla", "tiny_vla_noattn"])
def test_shipped_reference_is_current(name: str, index: dict, models: dict) -> None:
    """The .npy files the Rust tests compare against are what the shipped model computes."""
    model = models[name]
    sess = _session(name)
    for case in index[name]["cases"]:
        feeds = _feeds(model, case)
        for n, file in case["feeds"].items():
            np.testing.assert_array_equal(np.load(REFERENCE / file), feeds[n])
        for n, files in case["outputs"].items():
            got = sess.run([n], feeds)[0]
            np.testing.assert_allclose(got, np.load(REFERENCE / files["ort"]), rtol=0, atol=1e-6)
            with torch.no_grad():
                ref = dict(zip([o.name for o in sess.get_outputs()],
                               model(*[torch.from_numpy(feeds[i.name]) for i in sess.get_inputs()])))
            np.testing.assert_allclose(ref[n].numpy(), np.load(REFERENCE / files["torch"]), rtol=0, atol=1e-6)


def test_metadata_follows_the_contract() -> None:
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(TESTDATA / "tiny_vla.onnx")).metadata_props}
    assert meta["ata.contract"] == "1"
    assert meta["ata.cameras"] == "agentview,wrist"
    assert (meta["ata.camera.agentview.token_offset"], meta["ata.camera.wrist.token_offset"]) == ("1", "65")
    assert meta["ata.state_layout"] == "eef_pos,eef_axis_angle,gripper:2"
    sess = _session("tiny_vla")
    shapes = {o.name: o.shape for o in sess.get_outputs()}
    assert shapes["actions"][1:] == [4, 7]
    assert shapes["attention"][1:3] == [3, 4]


def test_readout_attention_is_a_distribution() -> None:
    """Each exported row is a softmax over the whole sequence; padding gets no weight."""
    case = json.loads((REFERENCE / "cases.json").read_text())["tiny_vla"]["cases"][0]
    att = np.load(REFERENCE / case["outputs"]["attention"]["ort"])
    np.testing.assert_allclose(att.sum(axis=-1), 1.0, atol=1e-5)
    n_text = len(case["instruction"].encode())
    pad = att[..., 1 + 64 + 16 + n_text : 1 + 64 + 16 + 64]
    assert float(np.abs(pad).max()) == 0.0


def test_regeneration_reproduces_the_reference(tmp_path: Path, index: dict) -> None:
    """A fresh run of the script (fixed seed) gives the same outputs as the shipped files."""
    argv = sys.argv
    sys.argv = ["make_test_model.py", "--out", str(tmp_path)]
    try:
        mtm.main()
    finally:
        sys.argv = argv
    fresh = json.loads((tmp_path / "reference" / "cases.json").read_text())
    for name in ["tiny_vla", "tiny_vla_noattn"]:
        for old, new in zip(index[name]["cases"], fresh[name]["cases"]):
            assert old["instruction"] == new["instruction"]
            for n, files in old["outputs"].items():
                a = np.load(REFERENCE / files["ort"])
                b = np.load(tmp_path / "reference" / new["outputs"][n]["ort"])
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
