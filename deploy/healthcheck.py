#!/usr/bin/env python3
"""A ``grpc.health.v1`` probe for the policy-backend image's health check.

    python healthcheck.py HOST:PORT [--service NAME] [--timeout 2]
    python healthcheck.py ipc:///run/ata/policy.sock [--timeout 2]

Exit status 0 when the server reports SERVING for ``NAME`` (default ``""``: the whole server),
1 otherwise (not serving, unreachable, no answer in time). Needs only ``grpcio`` and
``grpcio-health-checking`` (both dependencies of ``ata-client``). An ``ipc://`` address is a
policy server speaking ata's IPC protocol (``proto/ata/v1/IPC.md``): healthy when it answers
``Info`` with status OK (the standard library only).
"""

from __future__ import annotations

import argparse
import socket
import struct
import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


IPC_MAGIC = b"ATAIPC\x00\x01"
IPC_HEADER = struct.Struct("<IBBHII")  # call, method, code, reserved, timeout_us, length


def check_ipc(address: str, timeout: float) -> int:
    """The probe's exit status for an ``ipc://`` policy server: an ``Info`` call (method 1, an
    empty ``InfoRequest``) answered with code 0."""
    path = address[len("ipc:") :].removeprefix("//")
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(timeout)
            s.connect(path)
            s.sendall(IPC_MAGIC + IPC_HEADER.pack(1, 1, 0, 0, int(timeout * 1e6), 0))
            got = b""
            while len(got) < len(IPC_MAGIC) + IPC_HEADER.size:
                chunk = s.recv(64)
                if not chunk:
                    raise ConnectionError("closed before answering")
                got += chunk
    except OSError as e:
        print(f"{address}: unhealthy: {e}", file=sys.stderr)
        return 1
    if got[: len(IPC_MAGIC)] != IPC_MAGIC:
        print(f"{address}: unhealthy: not an ata IPC v1 server", file=sys.stderr)
        return 1
    code = IPC_HEADER.unpack(got[len(IPC_MAGIC) : len(IPC_MAGIC) + IPC_HEADER.size])[2]
    print(f"{address}: {'SERVING' if code == 0 else f'Info answered code {code}'}", file=sys.stderr)
    return 0 if code == 0 else 1


def check(address: str, service: str, timeout: float) -> int:
    """The probe's exit status for ``address``."""
    if address.startswith("ipc:"):
        return check_ipc(address, timeout)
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
    parser.add_argument("address", help="host:port of the gRPC server, or ipc:///path of an ata IPC one")
    parser.add_argument("--service", default="", help='service name ("" = the whole server)')
    parser.add_argument("--timeout", type=float, default=2.0, help="seconds")
    args = parser.parse_args(argv)
    if args.timeout <= 0:
        parser.error(f"--timeout: must be > 0, got {args.timeout}")
    return check(args.address, args.service, args.timeout)


if __name__ == "__main__":
    sys.exit(main())
