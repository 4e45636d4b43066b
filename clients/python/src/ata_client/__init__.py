"""ata_client: the Python side of ata.

Modules (some land with later issues):

- ``ata_client.probe``   -- FlashAttention-compatible attention probe for Hugging Face
  transformers decoder models (needs the ``torch`` extra).
- ``ata_client.client``  -- controller client (gRPC), later.
- ``ata_client.backend`` -- policy-backend SDK (gRPC server), later.
- ``ata_client.torch_backend``, ``ata_client.mock`` -- later.

``import ata_client`` imports nothing heavy and works without torch; the probe's names
are re-exported lazily (``ata_client.AttentionProbe`` imports torch on first use).
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_PROBE_NAMES = frozenset(
    {
        "AttentionProbe",
        "ImageSpan",
        "ProbeCapture",
        "ProbeError",
        "ProbeResult",
        "find_decoder_layers",
        "probe_attention",
        "spans_from_token_id",
    }
)

__all__ = [
    "AttentionProbe",
    "ImageSpan",
    "ProbeCapture",
    "ProbeError",
    "ProbeResult",
    "__version__",
    "find_decoder_layers",
    "probe_attention",
    "spans_from_token_id",
]


def __getattr__(name: str) -> Any:
    if name in _PROBE_NAMES:
        from . import probe

        return getattr(probe, name)
    raise AttributeError(f"module 'ata_client' has no attribute {name!r}")
