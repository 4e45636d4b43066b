#!/usr/bin/env python3
"""A ``grpc.health.v1`` probe for the policy-backend image's health check.

    python healthcheck.py HOST:PORT [--service NAME] [--timeout 2]

Exit status 0 when the server reports SERVING for ``NAME`` (default ``""``: the whole server),
1 otherwise (not serving, unreachable, no answer in time). Needs only ``grpcio`` and
``grpcio-health-checking`` (both dependencies of ``ata-client``).
"""

from __future__ import annotations

import argparse
import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def check(address: str, service: str, timeout: float) -> int:
    """The probe's exit status for ``address``."""
    try:
        with grpc.insecure_channel(address) as channel:
            stub = health_pb2_grpc.HealthStub(channel)
            reply = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout)
    except grpc.RpcError as e:
        print(f"{address}: unhealthy: {e.code().name}: {e.details()}", file=sys.stderr)
        return 1
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
    print(f"{address}: {status}", file=sys.stderr)
    return 0 if reply.status == health_pb2.HealthCheckResponse.SERVING else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("address", help="host:port of the gRPC server")
    parser.add_argument("--service", default="", help='service name ("" = the whole server)')
    parser.add_argument("--timeout", type=float, default=2.0, help="seconds")
    args = parser.parse_args(argv)
    if args.timeout <= 0:
        parser.error(f"--timeout: must be > 0, got {args.timeout}")
    return check(args.address, args.service, args.timeout)


if __name__ == "__main__":
    sys.exit(main())
