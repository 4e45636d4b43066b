"""Serve the torch policy as an ``ata.v1.PolicyBackend`` (the Python backend SDK).

    python -m ata_sim.serve --weights clients/sim/models/vla.safetensors --listen 127.0.0.1:50052
    ata serve --backend grpc://127.0.0.1:50052 ...

Same pre-processing and outputs as the exported ONNX file (``ata_sim.export``): ``predict``
returns the action chunk, ``attention`` the readout token's softmax row at layer ``L`` over the
camera's 8x8 image tokens (per head; not renormalised, as the ONNX backend does).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from ata_client.backend import LISTEN_HELP, default_listen, serve
from ata_client.errors import InvalidArgumentError
from ata_client.types import BackendInfo, CameraSpec, Observation, TokenLayout

from .policy import VlaPolicy, load_policy, preprocess_image, state_vector, tokenize

__all__ = ["TorchSimPolicy", "main"]


class TorchSimPolicy:
    """``info`` / ``predict`` / ``attention`` around a :class:`VlaPolicy` for ``ata_client.backend``."""

    def __init__(self, model: VlaPolicy, name: str = "ata-sim-vla-torch") -> None:
        self.model = model.eval()
        self.cfg = model.cfg
        self.name = name

    def info(self) -> BackendInfo:
        """The model's description: one camera, 8x8 tokens from offset 0."""
        cfg = self.cfg
        cam = CameraSpec(cfg.camera, TokenLayout(cfg.grid, cfg.grid, 0), cfg.image_size, cfg.image_size, True)
        return BackendInfo(
            name=self.name, num_layers=cfg.probe_layers, cameras=(cam,),
            action_dim=cfg.action_dim,
            action_horizon=cfg.horizon, supports_attention=True, supports_per_head=True, version="1",
        )

    def _inputs(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        img = obs.image(cfg.camera)
        if img.shape != (cfg.image_size, cfg.image_size, 3):
            raise InvalidArgumentError(
                f"observation.cameras[{cfg.camera!r}].image: expected {cfg.image_size}x{cfg.image_size}, "
                f"got {img.shape[1]}x{img.shape[0]}"
            )
        try:
            ids = tokenize(obs.instruction, cfg.instruction_tokens)
        except ValueError as e:
            raise InvalidArgumentError(str(e)) from None
        eef = obs.state.eef
        if eef is None:
            raise InvalidArgumentError("state.eef: the policy needs the end-effector position")
        if obs.state.gripper.size < 1:
            raise InvalidArgumentError("state.gripper: the policy needs 1 gripper value")
        st = state_vector(eef.position, obs.state.gripper)
        return (
            torch.from_numpy(preprocess_image(img, cfg))[None],
            torch.from_numpy(ids)[None],
            torch.from_numpy(st)[None],
        )

    def predict(self, obs: Observation) -> npt.NDArray[np.float32]:
        """The action chunk ``horizon x 4``."""
        with torch.no_grad():
            actions, _ = self.model(*self._inputs(obs))
        return actions[0].numpy()

    def attention(
        self, obs: Observation, layer: int, cameras: list[str] | None = None, per_head: bool = False
    ) -> dict[str, npt.NDArray[np.float32]]:
        """``{camera: (heads, 8, 8)}``: the readout row at ``layer`` over the image tokens."""
        cfg = self.cfg
        with torch.no_grad():
            _, att = self.model(*self._inputs(obs))
        row = att[0, layer, :, : cfg.image_tokens].numpy()
        return {cfg.camera: row.reshape(cfg.heads, cfg.grid, cfg.grid)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, required=True, help=".safetensors from ata_sim.train")
    ap.add_argument("--listen", default=default_listen(), help=LISTEN_HELP)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    torch.set_num_threads(max(1, args.threads))
    model, _ = load_policy(args.weights)
    serve(TorchSimPolicy(model), args.listen)


if __name__ == "__main__":
    main()
