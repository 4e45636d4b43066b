"""What the adapters share: the adapter file (cameras, action shape), frames to tensors, state vectors."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from ..errors import InvalidArgumentError
from ..types import Observation

ADAPTER_FILE = "ata_adapter.json"


@dataclass(frozen=True)
class AdapterCamera:
    """One camera: its name in the observation and the frame size the policy takes."""

    name: str
    width: int
    height: int


@dataclass(frozen=True)
class AdapterConfig:
    """``ata_adapter.json`` beside a model: what ata needs to know that the model's own config does not say.

    ``action_dim`` x ``action_horizon`` is what ``Predict`` returns (the first rows/columns of the
    policy's chunk).  ``seed`` fixes the flow-matching noise (PI0) so that one observation gives
    one action chunk.  ``extra`` is free per adapter (token ids, normalisation, ...).
    """

    kind: str
    cameras: tuple[AdapterCamera, ...]
    action_dim: int
    action_horizon: int
    state_dim: int = 0
    seed: int = 0
    name: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def load(cls, path: str | Path, kind: str) -> AdapterConfig:
        """Read ``path/ata_adapter.json`` and check it is for ``kind``."""
        p = Path(path) / ADAPTER_FILE
        raw = json.loads(p.read_text(encoding="utf-8"))
        if raw.get("kind") != kind:
            raise ValueError(f"{p}: kind {raw.get('kind')!r}, expected {kind!r}")
        raw["cameras"] = tuple(AdapterCamera(**c) for c in raw["cameras"])
        return cls(**raw)

    def save(self, path: str | Path) -> None:
        """Write ``path/ata_adapter.json``."""
        d = asdict(self)
        d["cameras"] = [asdict(c) for c in self.cameras]
        (Path(path) / ADAPTER_FILE).write_text(json.dumps(d, indent=2) + "\n", encoding="utf-8")


def frame(obs: Observation, cam: AdapterCamera) -> npt.NDArray[np.uint8]:
    """The camera's frame, checked against the size the policy takes."""
    image = obs.image(cam.name)
    if image.shape != (cam.height, cam.width, 3):
        raise InvalidArgumentError(
            f"observation.cameras[{cam.name!r}].image: {image.shape[1]}x{image.shape[0]} but the model expects "
            f"{cam.width}x{cam.height}"
        )
    return image


def to_chw(image: npt.NDArray[np.uint8], device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``H x W x 3`` uint8 -> ``3 x H x W`` in [0, 1]."""
    x = torch.from_numpy(np.ascontiguousarray(image)).to(device)
    return x.permute(2, 0, 1).to(dtype) / 255.0


def state_vector(obs: Observation, dim: int) -> npt.NDArray[np.float32]:
    """The robot state as one vector of ``dim``: ``state.extra["state"]`` if given, else joint
    positions then gripper; zero-padded (or cut) to ``dim``."""
    st = obs.state
    if "state" in st.extra:
        v = np.asarray(st.extra["state"], dtype=np.float32).reshape(-1)
    else:
        v = np.concatenate([np.asarray(st.joint_positions, np.float32), np.asarray(st.gripper, np.float32)])
    out = np.zeros(dim, dtype=np.float32)
    out[: min(dim, v.size)] = v[:dim]
    return out


def byte_tokens(text: str, offset: int, limit: int) -> list[int]:
    """The instruction as token ids ``offset + byte`` (UTF-8, at most ``limit`` bytes): the tiny
    models' tokenizer, needing no files."""
    return [offset + b for b in text.encode("utf-8")[:limit]]


def grid_of(count: int) -> tuple[int, int]:
    """The square grid of ``count`` tokens."""
    side = math.isqrt(count)
    if side * side != count:
        raise ValueError(f"{count} image tokens is not a square grid")
    return side, side


def cameras_from(spec: Sequence[tuple[str, int, int]]) -> tuple[AdapterCamera, ...]:
    """``[(name, width, height), ...]`` -> cameras."""
    return tuple(AdapterCamera(n, w, h) for n, w, h in spec)
