#!/usr/bin/env python3
"""Builds the small ONNX test policies of ``ata-backend-onnx`` and their reference data.

Run from the repository root (torch on CPU, fixed seed, deterministic output):

    .venv/bin/python crates/ata-backend-onnx/scripts/make_test_model.py

It writes, under ``crates/ata-backend-onnx/testdata/``:

- ``tiny_vla.onnx``: a VLA-style transformer following the ata ONNX contract (see the
  crate README): two cameras (``agentview`` 64x64 -> 8x8 patch grid, ``wrist`` 32x32 -> 4x4),
  64 byte-level instruction tokens, one state token (eef position, axis-angle, 2 gripper
  values), one readout token; 3 causal attention layers of 4 heads; outputs ``actions``
  (batch x 4 x 7) and ``attention`` (batch x layers x heads x sequence: the readout token's
  attention row in each layer). Batch is dynamic.
- ``tiny_vla_noattn.onnx``: a one-camera, one-layer model with ``actions`` only (static batch).
- ``bad_input_name.onnx``, ``bad_input_shape.onnx``, ``bad_metadata.onnx``: tiny graphs that
  break the contract (wrong input name / wrong image shape / missing metadata key).
- ``reference/``: for a few observations, the uint8 images, instruction, raw state, the exact
  tensors fed to the model, and the outputs of onnxruntime (``*_ort.npy``) and of the torch
  original (``*_torch.npy``). ``reference/cases.json`` indexes them.

The script checks onnxruntime against torch (max |diff| <= 1e-4) before writing anything.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import TensorProto, helper
from torch import nn

SEED = 1234
OPSET = 17
PATCH = 8
D_MODEL = 32
HEADS = 4
TOKENS = 64
HORIZON = 4
ACTION_DIM = 7
STATE_LAYOUT = "eef_pos,eef_axis_angle,gripper:2"
STATE_DIM = 8
IMAGE_MEAN = (0.5, 0.5, 0.5)
IMAGE_STD = (0.25, 0.25, 0.25)
NEG = -1.0e9
TOLERANCE = 1e-4

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE.parent / "testdata"


class Attention(nn.Module):
    """Multi-head self-attention that also returns the last query row of its weights."""

    def __init__(self, d: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = d // heads
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, s, d = x.shape
        qkv = self.qkv(x).reshape(b, s, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        logits = (q @ k.transpose(-1, -2)) * (1.0 / math.sqrt(self.head_dim)) + bias
        weights = logits.softmax(dim=-1)
        out = (weights @ v).transpose(1, 2).reshape(b, s, d)
        return self.proj(out), weights[:, :, -1, :]


class Block(nn.Module):
    """Pre-norm transformer layer."""

    def __init__(self, d: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(d)
        self.attn = Attention(d, heads)
        self.norm2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, d))

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h, row = self.attn(self.norm1(x), bias)
        x = x + h
        return x + self.mlp(self.norm2(x)), row


class TinyVla(nn.Module):
    """[BOS][camera patch tokens...][instruction tokens][state][readout] -> actions.

    Patch stem: one conv (kernel = stride = PATCH) shared by all cameras plus a learned
    per-camera embedding; tokens are the row-major patch grid. Attention is causal with the
    padding (id 0) instruction tokens masked out as keys.
    """

    def __init__(self, cameras: list[tuple[str, int, int]], layers: int, attention: bool) -> None:
        super().__init__()
        self.cameras = cameras
        self.attention = attention
        self.stem = nn.Conv2d(3, D_MODEL, kernel_size=PATCH, stride=PATCH)
        self.camera_embed = nn.Parameter(torch.randn(len(cameras), D_MODEL) * 0.1)
        self.bos = nn.Parameter(torch.randn(1, 1, D_MODEL) * 0.1)
        self.readout = nn.Parameter(torch.randn(1, 1, D_MODEL) * 0.1)
        self.tok = nn.Embedding(257, D_MODEL)
        self.state = nn.Linear(STATE_DIM, D_MODEL)
        self.seq_len = 1 + sum((h // PATCH) * (w // PATCH) for _, w, h in cameras) + TOKENS + 2
        self.pos = nn.Parameter(torch.randn(1, self.seq_len, D_MODEL) * 0.1)
        self.blocks = nn.ModuleList([Block(D_MODEL, HEADS) for _ in range(layers)])
        self.norm = nn.LayerNorm(D_MODEL)
        self.head = nn.Linear(D_MODEL, HORIZON * ACTION_DIM)

    def token_offsets(self) -> dict[str, int]:
        offsets, at = {}, 1
        for name, w, h in self.cameras:
            offsets[name] = at
            at += (h // PATCH) * (w // PATCH)
        return offsets

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        images = inputs[: len(self.cameras)]
        ids, state = inputs[len(self.cameras)], inputs[len(self.cameras) + 1]
        b = ids.shape[0]
        parts = [self.bos.expand(b, -1, -1)]
        for i, img in enumerate(images):
            patches = self.stem(img).flatten(2).transpose(1, 2)
            parts.append(patches + self.camera_embed[i])
        parts.append(self.tok(ids))
        parts.append(self.state(state).unsqueeze(1))
        parts.append(self.readout.expand(b, -1, -1))
        x = torch.cat(parts, dim=1) + self.pos
        n_img = self.seq_len - TOKENS - 2
        pad = (ids == 0).to(x.dtype) * NEG
        key_bias = torch.cat(
            [torch.zeros(b, n_img, dtype=x.dtype), pad, torch.zeros(b, 2, dtype=x.dtype)], dim=1
        )
        # Computed in the graph from the sequence length (not stored: keeps the file small).
        idx = torch.arange(x.shape[1])
        causal = (idx[None, :] > idx[:, None]).to(x.dtype) * NEG
        bias = causal[None, None] + key_bias[:, None, None, :]
        rows = []
        for block in self.blocks:
            x, row = block(x, bias)
            rows.append(row)
        actions = self.head(self.norm(x[:, -1])).reshape(b, HORIZON, ACTION_DIM)
        if not self.attention:
            return (actions,)
        return actions, torch.stack(rows, dim=1)


def tokenize(text: str) -> np.ndarray:
    """The contract's ``bytes`` tokenizer: UTF-8 byte + 1, right-padded with 0."""
    raw = text.encode("utf-8")
    if len(raw) > TOKENS:
        raise ValueError(f"instruction is {len(raw)} bytes, at most {TOKENS}")
    ids = np.zeros((1, TOKENS), dtype=np.int64)
    ids[0, : len(raw)] = np.frombuffer(raw, dtype=np.uint8).astype(np.int64) + 1
    return ids


def quat_xyzw_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """robosuite's quat2axisangle (the contract's ``eef_axis_angle``), in float64."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q)
    if q[3] < 0:  # the same rotation with angle in [0, pi]
        q = -q
    w = min(max(q[3], -1.0), 1.0)
    den = math.sqrt(1.0 - w * w)
    if den < 1e-12:
        return np.zeros(3)
    return q[:3] * 2.0 * math.acos(w) / den


def preprocess(image: np.ndarray) -> np.ndarray:
    """uint8 HxWx3 -> float32 1x3xHxW, (x / 255 - mean) / std (what the backend does)."""
    x = image.astype(np.float32) / np.float32(255.0)
    mean = np.asarray(IMAGE_MEAN, dtype=np.float32)
    std = np.asarray(IMAGE_STD, dtype=np.float32)
    x = (x - mean) / std
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def metadata(model: TinyVla, name: str, layers: int) -> dict[str, str]:
    meta = {
        "ata.contract": "1",
        "ata.name": name,
        "ata.version": "1",
        "ata.cameras": ",".join(c for c, _, _ in model.cameras),
        "ata.image_layout": "nchw",
        "ata.image_mean": ",".join(str(v) for v in IMAGE_MEAN),
        "ata.image_std": ",".join(str(v) for v in IMAGE_STD),
        "ata.instruction": "bytes",
        "ata.instruction_tokens": str(TOKENS),
        "ata.state_layout": STATE_LAYOUT,
        "ata.action_horizon": str(HORIZON),
        "ata.action_dim": str(ACTION_DIM),
        "ata.num_layers": str(layers),
    }
    offsets = model.token_offsets()
    for cam, w, h in model.cameras:
        meta[f"ata.camera.{cam}.image_width"] = str(w)
        meta[f"ata.camera.{cam}.image_height"] = str(h)
        meta[f"ata.camera.{cam}.grid_rows"] = str(h // PATCH)
        meta[f"ata.camera.{cam}.grid_cols"] = str(w // PATCH)
        meta[f"ata.camera.{cam}.token_offset"] = str(offsets[cam])
    if model.attention:
        meta["ata.attention_layers"] = ",".join(str(i) for i in range(layers))
    return meta


def export(model: TinyVla, path: Path, meta: dict[str, str], dynamic_batch: bool) -> None:
    cams = model.cameras
    args = tuple(torch.zeros(1, 3, h, w) for _, w, h in cams)
    args += (torch.ones(1, TOKENS, dtype=torch.int64), torch.zeros(1, STATE_DIM))
    inputs = [f"image_{c}" for c, _, _ in cams] + ["instruction", "state"]
    outputs = ["actions", "attention"] if model.attention else ["actions"]
    axes = {n: {0: "batch"} for n in inputs + outputs} if dynamic_batch else None
    with warnings.catch_warnings():
        # The legacy TorchScript exporter needs no onnxscript and gives plain opset-17 ops.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model,
            args,
            str(path),
            input_names=inputs,
            output_names=outputs,
            dynamic_axes=axes,
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=False,
        )
    proto = onnx.load(str(path))
    proto.producer_name = "ata make_test_model.py"
    proto.producer_version = "1"
    helper.set_model_props(proto, dict(sorted(meta.items())))
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))


def cases(rng: np.random.Generator, cams: list[tuple[str, int, int]]) -> list[dict]:
    instructions = [
        "pick up the red block",
        "put both the alphabet soup and the tomato sauce in the basket",
        "",
    ]
    out = []
    for i, text in enumerate(instructions):
        images = {}
        for cam, w, h in cams:
            img = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
            if i == 1:  # a smooth image too
                yy, xx = np.mgrid[0:h, 0:w]
                img = np.stack([xx * 255 // max(w - 1, 1), yy * 255 // max(h - 1, 1),
                                np.full_like(xx, 128)], axis=-1).astype(np.uint8)
            images[cam] = img
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        out.append({
            "instruction": text,
            "images": images,
            "eef_position": rng.uniform(-0.5, 0.5, size=3).tolist(),
            "eef_quaternion_xyzw": quat.tolist(),
            "gripper": rng.uniform(0.0, 0.04, size=2).tolist(),
        })
    return out


def state_vector(case: dict) -> np.ndarray:
    aa = quat_xyzw_to_axis_angle(np.asarray(case["eef_quaternion_xyzw"]))
    v = np.concatenate([case["eef_position"], aa, case["gripper"]])
    return v.astype(np.float32)[None]


def max_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))


def reference(model: TinyVla, path: Path, out: Path, tag: str, rng: np.random.Generator) -> dict:
    """Runs torch and onnxruntime on a few cases, writes inputs/outputs, returns the index."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    index = []
    worst = 0.0
    for i, case in enumerate(cases(rng, model.cameras)):
        feeds = {f"image_{c}": preprocess(case["images"][c]) for c, _, _ in model.cameras}
        feeds["instruction"] = tokenize(case["instruction"])
        feeds["state"] = state_vector(case)
        got = dict(zip(names, sess.run(names, feeds)))
        with torch.no_grad():
            ref = model(*[torch.from_numpy(feeds[n]) for n in [i.name for i in sess.get_inputs()]])
        ref = dict(zip(names, [r.numpy() for r in ref]))
        entry = {
            "instruction": case["instruction"],
            "eef_position": case["eef_position"],
            "eef_quaternion_xyzw": case["eef_quaternion_xyzw"],
            "gripper": case["gripper"],
            "images": {},
            "feeds": {},
            "outputs": {},
        }
        for cam, img in case["images"].items():
            fname = f"{tag}_case{i}_{cam}_u8.npy"
            np.save(out / fname, img)
            entry["images"][cam] = fname
        for n, v in feeds.items():
            if n.startswith("image_") and (i > 0 or v.size > 3 * 32 * 32):
                continue  # the small cameras' case-0 feeds suffice to check preprocessing
            fname = f"{tag}_case{i}_{n}_feed.npy"
            np.save(out / fname, v)
            entry["feeds"][n] = fname
        for n in names:
            diff = max_diff(got[n], ref[n])
            worst = max(worst, diff)
            np.save(out / f"{tag}_case{i}_{n}_ort.npy", got[n])
            np.save(out / f"{tag}_case{i}_{n}_torch.npy", ref[n])
            entry["outputs"][n] = {
                "ort": f"{tag}_case{i}_{n}_ort.npy",
                "torch": f"{tag}_case{i}_{n}_torch.npy",
                "max_abs_diff_ort_torch": diff,
            }
        index.append(entry)
    if worst > TOLERANCE:
        sys.exit(f"{tag}: onnxruntime differs from torch by {worst:.3e} > {TOLERANCE}")
    print(f"{tag}: onnxruntime vs torch max |diff| = {worst:.3e}")
    return {"model": path.name, "cases": index}


def tiny_graph(path: Path, image_name: str, shape: list[int], meta: dict[str, str]) -> None:
    """A minimal graph with the contract's input set (one camera) and an ``actions`` output."""
    inputs = [
        helper.make_tensor_value_info(image_name, TensorProto.FLOAT, shape),
        helper.make_tensor_value_info("instruction", TensorProto.INT64, [1, 8]),
        helper.make_tensor_value_info("state", TensorProto.FLOAT, [1, 3]),
    ]
    nodes = [
        helper.make_node("ReduceMean", [image_name], ["m"], keepdims=0),
        helper.make_node("Expand", ["m", "shape"], ["actions"]),
    ]
    shape_init = helper.make_tensor("shape", TensorProto.INT64, [3], [1, 2, 3])
    graph = helper.make_graph(
        nodes, "bad", inputs,
        [helper.make_tensor_value_info("actions", TensorProto.FLOAT, [1, 2, 3])],
        initializer=[shape_init],
    )
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    proto.ir_version = 8
    proto.producer_name = "ata make_test_model.py"
    helper.set_model_props(proto, dict(sorted(meta.items())))
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))


def bad_models(out: Path) -> None:
    meta = {
        "ata.contract": "1",
        "ata.cameras": "front",
        "ata.camera.front.image_width": "16",
        "ata.camera.front.image_height": "16",
        "ata.camera.front.grid_rows": "2",
        "ata.camera.front.grid_cols": "2",
        "ata.camera.front.token_offset": "0",
        "ata.instruction": "bytes",
        "ata.state_layout": "eef_pos",
        "ata.action_horizon": "2",
        "ata.action_dim": "3",
        "ata.num_layers": "1",
    }
    tiny_graph(out / "bad_input_name.onnx", "img_front", [1, 3, 16, 16], meta)
    tiny_graph(out / "bad_input_shape.onnx", "image_front", [1, 3, 16, 24], meta)
    broken = {k: v for k, v in meta.items() if k != "ata.action_dim"}
    tiny_graph(out / "bad_metadata.onnx", "image_front", [1, 3, 16, 16], broken)


def build_models() -> tuple[TinyVla, TinyVla]:
    """The two torch models, with weights drawn from ``SEED`` (same weights on every call)."""
    torch.manual_seed(SEED)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    main_model = TinyVla([("agentview", 64, 64), ("wrist", 32, 32)], layers=3, attention=True)
    small = TinyVla([("front", 32, 32)], layers=1, attention=False)
    return main_model.eval(), small.eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder")
    args = ap.parse_args()
    out: Path = args.out
    ref_dir = out / "reference"
    ref_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)
    main_model, small = build_models()

    path = out / "tiny_vla.onnx"
    export(main_model, path, metadata(main_model, "ata-tiny-vla", 3), dynamic_batch=True)
    index = {"tiny_vla": reference(main_model, path, ref_dir, "tiny_vla", rng)}

    path = out / "tiny_vla_noattn.onnx"
    export(small, path, metadata(small, "ata-tiny-vla-noattn", 1), dynamic_batch=False)
    index["tiny_vla_noattn"] = reference(small, path, ref_dir, "tiny_vla_noattn", rng)

    bad_models(out)
    index["seed"] = SEED
    index["tolerance"] = TOLERANCE
    index["command"] = "python crates/ata-backend-onnx/scripts/make_test_model.py"
    (ref_dir / "cases.json").write_text(json.dumps(index, indent=1) + "\n")
    for p in sorted(out.glob("*.onnx")):
        print(f"wrote {p.relative_to(out.parent)} ({os.path.getsize(p)} bytes)")


if __name__ == "__main__":
    main()
