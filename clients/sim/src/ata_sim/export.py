"""Export a trained :class:`~ata_sim.policy.VlaPolicy` to ONNX under the ata contract (version 1).

    python -m ata_sim.export --weights clients/sim/models/vla.safetensors \\
        --out clients/sim/models/vla.onnx

Inputs ``image_<camera>`` float32 ``[1, 3, 64, 64]`` (nchw, ``(v / 255 - mean) / std``),
``instruction`` int64 ``[1, 64]`` (``bytes``), ``state`` float32 ``[1, 4]``
(``eef_pos,gripper:1``); outputs ``actions`` ``[1, horizon, 4]`` and ``attention``
``[1, layers, heads, seq]`` (the readout token's softmax row per layer). The camera's 8x8
patch tokens are at sequence positions ``0..64`` (``token_offset`` 0). The export is checked
against torch with onnxruntime on a few random inputs (max |diff| <= 1e-4) before the file is
written; the check's figure is printed.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from .policy import PolicyConfig, VlaPolicy, load_policy, save_policy, tokenize

__all__ = ["OPSET", "TOLERANCE", "export_onnx", "main", "metadata", "parity"]

#: ONNX opset (onnxruntime 1.23.2 runs up to 23; 17 is what the legacy exporter knows well).
OPSET = 17
#: Largest |torch - onnxruntime| accepted.
TOLERANCE = 1e-4


def metadata(cfg: PolicyConfig, name: str, version: str) -> dict[str, str]:
    """The contract's ``metadata_props`` for this model."""
    cam = cfg.camera
    return {
        "ata.contract": "1",
        "ata.name": name,
        "ata.version": version,
        "ata.cameras": cam,
        f"ata.camera.{cam}.image_width": str(cfg.image_size),
        f"ata.camera.{cam}.image_height": str(cfg.image_size),
        f"ata.camera.{cam}.grid_rows": str(cfg.grid),
        f"ata.camera.{cam}.grid_cols": str(cfg.grid),
        f"ata.camera.{cam}.token_offset": "0",
        "ata.image_layout": "nchw",
        "ata.image_mean": ",".join(repr(float(v)) for v in cfg.image_mean),
        "ata.image_std": ",".join(repr(float(v)) for v in cfg.image_std),
        "ata.instruction": "bytes",
        "ata.instruction_tokens": str(cfg.instruction_tokens),
        "ata.state_layout": cfg.state_layout,
        "ata.action_horizon": str(cfg.horizon),
        "ata.action_dim": str(cfg.action_dim),
        "ata.num_layers": str(cfg.probe_layers),
        "ata.attention_layers": ",".join(str(i) for i in range(cfg.probe_layers)),
    }


def _example_inputs(cfg: PolicyConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return (
        torch.zeros(1, 3, cfg.image_size, cfg.image_size),
        torch.from_numpy(tokenize("pick up the red cube", cfg.instruction_tokens))[None],
        torch.zeros(1, cfg.state_dim),
    )


def random_feeds(cfg: PolicyConfig, rng: np.random.Generator, text: str) -> dict[str, np.ndarray]:
    """One random observation as the backend would feed it (``image_<camera>``, ``instruction``, ``state``)."""
    pixels = rng.integers(0, 256, size=(cfg.image_size, cfg.image_size, 3)).astype(np.float32) / 255.0
    img = (pixels - np.asarray(cfg.image_mean, dtype=np.float32)) / np.asarray(cfg.image_std, dtype=np.float32)
    state = np.asarray(cfg.state_offset, dtype=np.float32) + rng.normal(size=cfg.state_dim).astype(
        np.float32
    ) * np.asarray(cfg.state_scale, dtype=np.float32)
    return {
        f"image_{cfg.camera}": np.ascontiguousarray(img.transpose(2, 0, 1)[None]).astype(np.float32),
        "instruction": tokenize(text, cfg.instruction_tokens)[None],
        "state": state[None].astype(np.float32),
    }


def parity(model: VlaPolicy, path: Path, cases: int = 3, seed: int = 0) -> float:
    """Max |torch - onnxruntime| over ``actions`` and ``attention`` on ``cases`` random inputs."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    texts = ["pick up the red cube", "pick up the blue cylinder", ""]
    worst = 0.0
    for i in range(cases):
        feeds = random_feeds(model.cfg, rng, texts[i % len(texts)])
        got = sess.run(["actions", "attention"], feeds)
        with torch.no_grad():
            ref = model(*(torch.from_numpy(feeds[k]) for k in (f"image_{model.cfg.camera}", "instruction", "state")))
        for g, r in zip(got, ref, strict=True):
            worst = max(worst, float(np.max(np.abs(g.astype(np.float64) - r.numpy().astype(np.float64)))))
    return worst


def export_onnx(model: VlaPolicy, out: Path, *, name: str = "ata-sim-vla", version: str = "1") -> float:
    """Write ``out`` (checked with onnx.checker and against torch); returns the parity figure."""
    import onnx
    from onnx import helper

    model = model.eval()
    cfg = model.cfg
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.onnx")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            _example_inputs(cfg),
            str(tmp),
            input_names=[f"image_{cfg.camera}", "instruction", "state"],
            output_names=["actions", "attention"],
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )
    proto = onnx.load(str(tmp))
    proto.producer_name = "ata_sim.export"
    proto.producer_version = version
    helper.set_model_props(proto, dict(sorted(metadata(cfg, name, version).items())))
    onnx.checker.check_model(proto)
    onnx.save(proto, str(tmp))
    diff = parity(model, tmp)
    if diff > TOLERANCE:
        tmp.unlink()
        raise RuntimeError(f"onnxruntime differs from torch by {diff:.3e} > {TOLERANCE}")
    tmp.replace(out)
    return diff


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, required=True, help=".safetensors from ata_sim.train")
    ap.add_argument("--out", type=Path, required=True, help="output .onnx")
    ap.add_argument("--name", default="ata-sim-vla")
    ap.add_argument("--version", default="1")
    ap.add_argument("--pointer-probe", action="store_true",
                    help="BackboneVla: append the pointer head's map as one more attention row")
    ap.add_argument("--weights-out", type=Path, default=None,
                    help="with --pointer-probe: also write the weights with that config here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    model, info = load_policy(args.weights)
    if args.pointer_probe:
        if not hasattr(model.cfg, "pointer_probe"):
            ap.error("--pointer-probe: only a BackboneVla (ata_sim.backbone) has a pointer head")
        model.cfg = replace(model.cfg, pointer_probe=True)  # type: ignore[call-arg]
        if args.weights_out is not None:
            cmd = " ".join(argv if argv is not None else sys.argv[1:])
            save_policy(model, args.weights_out, {**info, "command": f"{info.get('command', '?')} && "
                                                  f"python -m ata_sim.export {cmd}"})
    diff = export_onnx(model, args.out, name=args.name, version=args.version)
    size = args.out.stat().st_size
    print(f"wrote {args.out} ({size} bytes); onnxruntime vs torch max |diff| = {diff:.3e}", file=sys.stderr)


if __name__ == "__main__":
    main()
