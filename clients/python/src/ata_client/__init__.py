"""ata_client: the Python side of ata.

Modules:

- ``ata_client.client``        -- controller client (``AtaClient``, ``Episode``, ``EpisodeStream``).
- ``ata_client.aio``           -- the same on ``grpc.aio`` (``AsyncAtaClient``).
- ``ata_client.wire``          -- the Act hot path: ``ActRequest`` encoded as bytes, replies read lazily.
- ``ata_client.types``         -- typed views of the ``ata.v1`` messages (camera params, poses,
  guidance overrides and reports, backend info, decoded observations).
- ``ata_client.errors``        -- ``AtaError`` and one subclass per gRPC status code.
- ``ata_client.backend``       -- policy-backend SDK (``BackendServer``, ``serve``).
- ``ata_client.mock_server``   -- deterministic mock policy (mirrors the Rust mock; no torch).
- ``ata_client.torch_backend`` -- torch backend for Hugging Face VLAs (needs the ``torch`` extra).
- ``ata_client.probe``         -- FlashAttention-compatible attention probe (needs ``torch``).
- ``ata_client.proto``         -- the generated ``ata.v1`` protobuf / gRPC modules.

``import ata_client`` imports nothing heavy (no grpc, no torch); the names below are loaded on
first use (``ata_client.AtaClient`` imports grpc, ``ata_client.AttentionProbe`` imports torch).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY: dict[str, str] = {
    # probe (torch)
    "AttentionProbe": "probe",
    "ImageSpan": "probe",
    "ProbeCapture": "probe",
    "ProbeError": "probe",
    "ProbeResult": "probe",
    "find_decoder_layers": "probe",
    "probe_attention": "probe",
    "spans_from_token_id": "probe",
    # client
    "AtaClient": "client",
    "AsyncAtaClient": "aio",
    "Episode": "client",
    "EpisodeStream": "client",
    # backend SDK
    "BackendServer": "backend",
    "serve": "backend",
    # errors
    "AtaError": "errors",
    "error_for_code": "errors",
    # types
    "ActResult": "types",
    "AxisAngle": "types",
    "BackendInfo": "types",
    "CallContext": "types",
    "CameraFrame": "types",
    "CameraParams": "types",
    "CameraSpec": "types",
    "Description": "types",
    "EefPose": "types",
    "EpisodeSummary": "types",
    "FailMode": "types",
    "GuidanceConfig": "types",
    "GuidanceOverrides": "types",
    "GuidanceReport": "types",
    "ImageTransform": "types",
    "Intrinsics": "types",
    "Observation": "types",
    "Outcome": "types",
    "Quaternion": "types",
    "RobotState": "types",
    "RotationMatrix": "types",
    "Strategy": "types",
    "StrategyReport": "types",
    "TokenLayout": "types",
}

__all__ = [
    "ActResult",
    "AsyncAtaClient",
    "AtaClient",
    "AtaError",
    "AttentionProbe",
    "AxisAngle",
    "BackendInfo",
    "BackendServer",
    "CallContext",
    "CameraFrame",
    "CameraParams",
    "CameraSpec",
    "Description",
    "EefPose",
    "Episode",
    "EpisodeStream",
    "EpisodeSummary",
    "FailMode",
    "GuidanceConfig",
    "GuidanceOverrides",
    "GuidanceReport",
    "ImageSpan",
    "ImageTransform",
    "Intrinsics",
    "Observation",
    "Outcome",
    "ProbeCapture",
    "ProbeError",
    "ProbeResult",
    "Quaternion",
    "RobotState",
    "RotationMatrix",
    "Strategy",
    "StrategyReport",
    "TokenLayout",
    "__version__",
    "error_for_code",
    "find_decoder_layers",
    "probe_attention",
    "serve",
    "spans_from_token_id",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is not None:
        return getattr(importlib.import_module(f".{module}", __name__), name)
    raise AttributeError(f"module 'ata_client' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
