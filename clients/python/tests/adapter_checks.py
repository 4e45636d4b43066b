"""Checks every adapter test runs on its tiny model (the same list for each adapter):

- through the real ``ata serve``: with guidance off the actions equal the policy's own inference
  on the same observation; on a guided step they equal the policy's own inference on the guided
  frame the backend received, and the attention it served equals a fresh probe of that frame;
- the attention equals eager (``AttentionProbe.verify`` against the model's eager weights on
  every layer) and early exit holds (``layers_run == L + 1``);
- ``Info``'s token layout points at the image tokens: perturbing one patch's pixels changes that
  patch's embedding alone (before the vision transformer mixes them) and, at the decoder's input,
  only tokens inside that camera's span.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import support
import torch

from ata_client.backend import BackendServer
from ata_client.client import AtaClient
from ata_client.torch_backend import TorchBackend, VlaAdapter
from ata_client.types import Observation, observation_from_proto, observation_to_proto


def decoded(images: dict[str, np.ndarray], instruction: str) -> Observation:
    """An observation as the backend decodes it."""
    return observation_from_proto(observation_to_proto(images, instruction))


class Recording:
    """Wraps a backend and keeps what it received and answered."""

    def __init__(self, inner: TorchBackend) -> None:
        self.inner = inner
        self.lock = threading.Lock()
        self.predicts: list[tuple[Observation, np.ndarray]] = []
        self.attentions: list[tuple[Observation, int, dict[str, np.ndarray]]] = []

    def info(self) -> Any:
        return self.inner.info()

    def predict(self, obs: Observation) -> np.ndarray:
        a = self.inner.predict(obs)
        with self.lock:
            self.predicts.append((obs, a))
        return a

    def attention(
        self, obs: Observation, layer: int, *, cameras: Sequence[str], per_head: bool
    ) -> dict[str, np.ndarray]:
        g = self.inner.attention(obs, layer, cameras=cameras, per_head=per_head)
        with self.lock:
            self.attentions.append((obs, layer, g))
        return g


def sizes_of(backend: TorchBackend) -> dict[str, tuple[int, int]]:
    """Camera name -> (width, height) from Info."""
    return {c.name: (c.width, c.height) for c in backend.info().cameras}


def check_through_ata_serve(
    served: TorchBackend, reference: TorchBackend, tmp: Path, instruction: str, layer: int, steps: int = 4
) -> None:
    """Guidance every other step on the first camera, through ``ata serve --preset none``."""
    rec = Recording(served)
    sizes = sizes_of(served)
    cam = served.info().camera_names[0]
    with (
        BackendServer(rec) as server,
        support.ata_serve(f"grpc://{server.target}", tmp, "--preset", "none") as addr,
        AtaClient(addr, timeout=60) as client,
    ):
        client.wait_until_ready(20)
        assert client.describe().backend.camera_names == served.info().camera_names
        with client.episode(attention_freq=2, layer=layer, action_step=-1, cameras=[cam]) as ep:
            for t in range(steps):
                images = support.frames(100 + t, sizes)
                res = ep.act(images, instruction, support.robot_state(t))
                got, actions = rec.predicts[-1]
                np.testing.assert_array_equal(res.actions, actions)
                guided = res.guidance.attention_scheduled
                assert guided == (t % 2 == 0)
                if guided:
                    a_obs, a_layer, grids = rec.attentions[-1]
                    assert a_layer == layer and support.same_frames(a_obs, images)
                    fresh = reference.attention(a_obs, layer, cameras=[cam])
                    np.testing.assert_allclose(grids[cam], fresh[cam], atol=1e-6)
                    assert not np.array_equal(got.image(cam), images[cam])  # the frame was guided
                    # the actions are the policy's own on the guided frame
                    np.testing.assert_allclose(actions, reference.predict(got), rtol=1e-5, atol=1e-5)
                else:  # the backend saw exactly these frames (and this state): the policy's own actions
                    assert support.same_frames(got, images) and got.instruction == instruction
                    np.testing.assert_allclose(actions, reference.predict(got), rtol=1e-5, atol=1e-5)


def check_attention_is_eager(backend: TorchBackend, obs: Observation) -> None:
    """The probe against the model's eager weights on every layer, and early exit."""
    enc = backend.adapter.encode(obs)
    probe = backend.adapter.make_probe(0)
    layers = list(getattr(probe, "attention_layers", range(probe.num_layers)))
    with torch.inference_mode():
        rep = probe.verify(enc.inputs, enc.spans, layers=layers, tolerance=1e-5)
        assert rep.ok, rep.message()
        for layer in layers:
            res = backend.adapter.make_probe(layer).run(enc.inputs, enc.spans)
            assert res.early_exit and res.layers_run == layer + 1
            assert {s.name for s in enc.spans} == set(backend.info().camera_names)
            total = sum(float(m.sum()) for m in res.maps.values())
            assert 0.0 < total <= 1.0 + 1e-5


def check_layout(
    adapter: VlaAdapter,
    obs: Observation,
    patch_module: Callable[[], torch.nn.Module],
    decoder_input: Callable[[], torch.nn.Module],
    cell: tuple[int, int] = (1, 2),
    patches_per_token: int = 1,
) -> None:
    """Perturb one token's pixels of each camera: its patch embedding(s) alone change, and at the
    decoder's input only tokens inside that camera's span (``Info``'s ``TokenLayout``) change.
    ``patches_per_token``: the side of the patch block one token merges (SmolVLA's pixel shuffle: 2)."""
    info = adapter.info()
    for k, cam in enumerate(info.cameras):
        lay = cam.tokens
        ph, pw = cam.height // lay.grid_rows, cam.width // lay.grid_cols
        r, c = cell
        img = obs.image(cam.name).copy()
        img[r * ph : (r + 1) * ph, c * pw : (c + 1) * pw] = 255 - img[r * ph : (r + 1) * ph, c * pw : (c + 1) * pw]
        other = decoded({**obs.images, cam.name: img}, obs.instruction)
        seen: list[list[torch.Tensor]] = [[], []]
        for j, o in enumerate((obs, other)):
            patches: list[torch.Tensor] = []
            inputs: list[torch.Tensor] = []
            h1 = patch_module().register_forward_hook(lambda m, a, out, p=patches: p.append(out.detach().clone()))
            h2 = decoder_input().register_forward_pre_hook(
                lambda m, a, kw, x=inputs: x.append((a[0] if a else kw["hidden_states"]).detach().clone()),
                with_kwargs=True,
            )
            try:
                with torch.inference_mode():
                    adapter.make_probe(0).run(adapter.encode(o).inputs, [])
            finally:
                h1.remove()
                h2.remove()
            seen[j] = [torch.cat(patches, 0), inputs[0]]
        (p0, x0), (p1, x1) = seen
        # patch embeddings: [cams, C, gh, gw] (conv) or [cams, gh*gw, C]
        d = (p0 - p1).abs()
        s = patches_per_token
        gh, gw = lay.grid_rows * s, lay.grid_cols * s
        d = d.sum(1) if d.dim() == 4 else d.sum(-1).reshape(d.shape[0], gh, gw)
        changed = {tuple(int(v) for v in ix) for ix in torch.nonzero(d > 1e-6)}
        assert changed == {(k, r * s + i, c * s + j) for i in range(s) for j in range(s)}, changed
        tokens = set(torch.nonzero((x0 - x1).abs().sum(-1)[0] > 1e-6).flatten().tolist())
        span = set(range(lay.token_offset, lay.token_offset + lay.count))
        assert tokens and tokens <= span, (cam.name, sorted(tokens)[:8], lay)
