"""The generated ``ata.v1`` protobuf and gRPC modules, under short names.

    from ata_client.proto import ata_pb2, backend_pb2, types_pb2, ata_pb2_grpc, backend_pb2_grpc

They are generated from the repository's ``proto/ata/v1/*.proto`` by
``clients/python/scripts/gen_protos.py`` into ``ata_client/_proto`` (committed; a test fails when
they drift from the ``.proto`` files).  Never edit them by hand.
"""

from __future__ import annotations

from ._proto.ata.v1 import (
    ata_pb2,
    ata_pb2_grpc,
    backend_pb2,
    backend_pb2_grpc,
    types_pb2,
)

#: Full gRPC service names.
ATA_SERVICE = "ata.v1.AtaService"
POLICY_BACKEND_SERVICE = "ata.v1.PolicyBackend"

__all__ = [
    "ATA_SERVICE",
    "POLICY_BACKEND_SERVICE",
    "ata_pb2",
    "ata_pb2_grpc",
    "backend_pb2",
    "backend_pb2_grpc",
    "types_pb2",
]
