"""The probe's data types: image spans, results, the self-check's report, the error."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import torch


class ProbeError(RuntimeError):
    """The probe cannot handle this model or these inputs (or refused after its self-check)."""


class _EarlyExit(Exception):
    """Raised from a probe hook to stop the forward pass; never escapes the probe."""


@dataclass(frozen=True)
class ImageSpan:
    """A contiguous run of image tokens in the sequence (one camera).

    ``offset`` is the index of the camera's first image token.  With
    ``relative_to="first_token"`` (default) it is counted from the first
    non-padding token of each row, i.e. it is the offset in the unpadded
    prompt (OpenVLA: ``offset=1`` right after BOS; pi0-FAST / PaliGemma:
    ``offset=0`` and ``256 * k`` for camera ``k``), and the probe adds each
    row's left-padding length from the attention mask.  With
    ``relative_to="sequence"`` it is an absolute index into the padded
    sequence.  ``offset`` may be one int for every row or one per row.

    ``grid`` is the ``(rows, cols)`` patch grid (row-major patch order);
    ``None`` means a square grid of ``count`` tokens.
    """

    offset: int | Sequence[int]
    count: int
    grid: tuple[int, int] | None = None
    name: str = "image"
    relative_to: Literal["first_token", "sequence"] = "first_token"

    def resolved_grid(self) -> tuple[int, int]:
        """The ``(rows, cols)`` grid, checked against ``count``."""
        if self.grid is not None:
            gh, gw = (int(g) for g in self.grid)
            if gh * gw != self.count:
                raise ProbeError(f"span {self.name!r}: grid {gh}x{gw} does not hold {self.count} tokens")
            return gh, gw
        side = math.isqrt(self.count)
        if side * side != self.count:
            raise ProbeError(f"span {self.name!r}: {self.count} tokens is not a square grid; pass grid=(rows, cols)")
        return side, side


@dataclass
class ProbeResult:
    """Attention of the query token to the image tokens at one layer.

    All attention values are softmax-normalised over the *full* key
    sequence (as in the model), then restricted to the image columns.
    """

    layer: int
    #: ``[B, H, N]``: per query head, image tokens of all spans concatenated in span order.
    per_head: torch.Tensor = field(repr=False)
    #: ``[B, H, S]``: the full attention row of the query token.
    row: torch.Tensor = field(repr=False)
    #: ``[B]``: index of the query token in each row.
    query_positions: torch.Tensor = field(repr=False)
    #: ``[B, len(spans)]``: absolute index of each span's first token in each row.
    span_offsets: torch.Tensor = field(repr=False)
    spans: tuple[ImageSpan, ...]
    #: camera name -> ``[B, gh, gw]`` head-mean attention on the patch grid.
    maps: dict[str, torch.Tensor] = field(repr=False)
    #: camera name -> ``[B, H, gh, gw]`` per-head attention on the patch grid.
    maps_per_head: dict[str, torch.Tensor] = field(repr=False)
    #: decoder layers entered during the forward pass (``layer + 1`` with early exit).
    layers_run: int = 0
    early_exit: bool = False
    #: the model's output when ``early_exit=False``.
    output: Any = field(default=None, repr=False)
    #: ``"intercepted"``: from the query/key the model itself handed to its attention function;
    #: ``"module-weights"``: the module calls no such function; its own weights, from running it once
    #: more with ``output_attentions=True``; ``"recomputed"``: recomputed from the layer's parameters
    #: (no weights to be had: a cache in use, or none returned).
    method: str = "intercepted"

    @property
    def mean(self) -> torch.Tensor:
        """``[B, N]``: head-mean attention over the image tokens of all spans."""
        return self.per_head.mean(dim=1)

    @property
    def num_heads(self) -> int:
        """Number of query heads."""
        return int(self.per_head.shape[1])


@dataclass
class ProbeCapture:
    """Filled by :meth:`AttentionProbe.capture`: one result per prefill pass."""

    results: list[ProbeResult] = field(default_factory=list)

    @property
    def result(self) -> ProbeResult:
        """The first prefill's result."""
        if not self.results:
            raise ProbeError("nothing was captured: the model did not run a prefill pass through the probed layer")
        return self.results[0]


@dataclass
class VerifyReport:
    """What :meth:`AttentionProbe.verify` found: the probe's row against eager attention, per layer."""

    #: the model family (``config.model_type``, else the class name).
    family: str
    #: layer -> max absolute difference between the probe's row and eager attention.
    errors: dict[int, float]
    tolerance: float
    #: layer -> why the layer could not be checked or was refused (error text).
    failures: dict[int, str] = field(default_factory=dict)
    #: wall time of the check (both passes), seconds.
    seconds: float = 0.0
    #: decoder layers entered by the probe pass and by the eager reference pass.
    layers_run: int = 0

    @property
    def ok(self) -> bool:
        """True when every checked layer is within tolerance."""
        return not self.failures and all(e <= self.tolerance for e in self.errors.values())

    def message(self) -> str:
        """One line naming the family, the failing layers and their errors."""
        if self.ok:
            worst = max(self.errors.values(), default=0.0)
            return (
                f"{self.family}: probe matches eager attention on layers {sorted(self.errors)} (max error {worst:.2g})"
            )
        parts = [f"layer {k}: {v}" for k, v in sorted(self.failures.items())]
        parts += [
            f"layer {k}: max error {e:.3g} > tolerance {self.tolerance:.2g}"
            for k, e in sorted(self.errors.items())
            if e > self.tolerance and k not in self.failures
        ]
        return f"{self.family}: the probe's attention differs from eager attention: " + "; ".join(parts)

    def raise_if_failed(self) -> None:
        """Raise :class:`ProbeError` with :meth:`message` unless :attr:`ok`."""
        if not self.ok:
            raise ProbeError(self.message())
