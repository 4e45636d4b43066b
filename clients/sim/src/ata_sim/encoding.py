"""The ata ONNX contract's input encodings for the ata-sim policy, numpy only: the policy's
configuration (:class:`PolicyConfig`), the instruction's ``bytes`` encoding, the normalised image
and the state vector. Shared by the torch policy (:mod:`ata_sim.policy`), its exporter and the
evaluation harness, which must run without torch (the main job's set-up has no torch).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import numpy.typing as npt

__all__ = ["PolicyConfig", "preprocess_image", "state_vector", "tokenize"]


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture and I/O conventions of :class:`VlaPolicy` (saved with the weights)."""

    camera: str = "front"
    image_size: int = 64
    grid: int = 8
    d_model: int = 96
    heads: int = 4
    layers: int = 3
    mlp_ratio: int = 2
    instruction_tokens: int = 64
    byte_group: int = 4
    state_layout: str = "eef_pos,gripper:1"
    state_dim: int = 4
    horizon: int = 4
    action_dim: int = 4
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_std: tuple[float, float, float] = (0.25, 0.25, 0.25)
    #: Per action dimension: ``action = raw_output * action_scale + action_offset``.
    action_scale: tuple[float, ...] = (0.01, 0.01, 0.01, 1.0)
    action_offset: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    #: ``state_normalised = (state - state_offset) / state_scale``.
    state_offset: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    state_scale: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    #: Append two pixel-coordinate channels (x, y in [-1, 1]) to the frame before the stem
    #: (CoordConv) and layer-normalise the patch tokens.
    coords: bool = False
    #: An auxiliary head on the readout that predicts the target's pixel position (training only).
    aux_target: bool = False
    #: FiLM: the pooled instruction tokens scale and shift the stem's 16x16 feature map
    #: (RT-1-style language conditioning of the vision stem).
    film: bool = False
    #: An observer token after the readout: no other token attends to it, nothing is read from
    #: its output, and its attention rows are the model's ``attention`` output (what ATA
    #: probes) instead of the readout's. Its attention can then be taught to find the target
    #: without the action path attending the same way (the paper's "attention right, action
    #: distracted" case of a large VLA's middle layer).
    observer: bool = False
    extra: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        checks = [
            ("image_size", self.image_size % self.grid == 0 and self.image_size >= 8,
             f"must be a multiple of grid ({self.grid}) and >= 8"),
            ("grid", self.grid > 0 and self.image_size // self.grid == 8,
             "the conv stem has stride 8: image_size / grid must be 8"),
            ("d_model", self.d_model % self.heads == 0, f"must be divisible by heads ({self.heads})"),
            ("instruction_tokens", self.instruction_tokens % self.byte_group == 0,
             f"must be a multiple of byte_group ({self.byte_group})"),
            ("layers", self.layers >= 1, "must be >= 1"),
            ("horizon", self.horizon >= 1, "must be >= 1"),
            ("action_scale", len(self.action_scale) == self.action_dim, f"needs {self.action_dim} values"),
            ("action_offset", len(self.action_offset) == self.action_dim, f"needs {self.action_dim} values"),
            ("state_offset", len(self.state_offset) == self.state_dim, f"needs {self.state_dim} values"),
            ("state_scale", len(self.state_scale) == self.state_dim and min(self.state_scale) > 0,
             f"needs {self.state_dim} positive values"),
        ]
        for name, ok, why in checks:
            if not ok:
                raise ValueError(f"PolicyConfig.{name}: {why} (got {getattr(self, name)!r})")

    @property
    def probe_layers(self) -> int:
        """Rows of the model's ``attention`` output, the probe layers ``0..probe_layers``."""
        return self.layers

    @property
    def image_tokens(self) -> int:
        """Patch tokens of the camera (``grid * grid``), at sequence positions ``0..image_tokens``."""
        return self.grid * self.grid

    @property
    def text_tokens(self) -> int:
        """Instruction tokens after byte grouping."""
        return self.instruction_tokens // self.byte_group

    @property
    def seq_len(self) -> int:
        """Whole sequence: image + instruction + state + readout (+ observer)."""
        return self.image_tokens + self.text_tokens + 2 + int(self.observer)

    def to_json(self) -> str:
        """JSON of every field (tuples as lists)."""
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PolicyConfig:
        """Inverse of :meth:`to_json`; unknown keys are an error naming them."""
        raw = json.loads(text)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(raw) - known)
        if unknown:
            raise ValueError(f"PolicyConfig: unknown key(s) {unknown}")
        for k, v in list(raw.items()):
            if isinstance(v, list):
                raw[k] = tuple(v)
        return cls(**raw)


def tokenize(text: str, tokens: int = 64) -> npt.NDArray[np.int64]:
    """The contract's ``bytes`` encoding: UTF-8 byte + 1, right-padded with 0 to ``tokens``."""
    raw = text.encode("utf-8")
    if len(raw) > tokens:
        raise ValueError(f"instruction: {len(raw)} UTF-8 bytes, at most {tokens}")
    ids = np.zeros(tokens, dtype=np.int64)
    ids[: len(raw)] = np.frombuffer(raw, dtype=np.uint8).astype(np.int64) + 1
    return ids


def preprocess_image(image: npt.NDArray[np.uint8], cfg: PolicyConfig) -> npt.NDArray[np.float32]:
    """``H x W x 3`` uint8 -> ``3 x H x W`` float32 ``(v / 255 - mean) / std`` (what the backend does)."""
    if image.shape != (cfg.image_size, cfg.image_size, 3) or image.dtype != np.uint8:
        raise ValueError(
            f"image: expected {cfg.image_size}x{cfg.image_size}x3 uint8, got {image.shape} {image.dtype}"
        )
    x = image.astype(np.float32) / np.float32(255.0)
    x = (x - np.asarray(cfg.image_mean, dtype=np.float32)) / np.asarray(cfg.image_std, dtype=np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def state_vector(eef_pos: npt.ArrayLike, gripper: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """The ``eef_pos,gripper:1`` state layout: ``[x, y, z, gripper]`` float32."""
    pos = np.asarray(eef_pos, dtype=np.float32).reshape(-1)
    grip = np.asarray(gripper, dtype=np.float32).reshape(-1)
    if pos.shape != (3,):
        raise ValueError(f"state.eef_pos: expected 3 values, got {pos.shape}")
    if grip.shape[0] < 1:
        raise ValueError("state.gripper: expected at least 1 value")
    return np.concatenate([pos, grip[:1]]).astype(np.float32)
