# Override: the middleware reaches the policy server over ata's IPC protocol (the
# ata.v1.PolicyBackend messages without HTTP/2, proto/ata/v1/IPC.md; the lowest-latency remote
# backend) on a Unix socket in a volume both containers mount, instead of gRPC over the
# network. Add it after the other files:
#
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.ipc.yml up --build
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.mock.yml \
#       -f deploy/docker-compose.ipc.yml up --build --abort-on-container-exit --exit-code-from controller
#
# Both images run as uid 10001 and ship /run/ata owned by it, so the policy creates the socket
# there and the middleware may connect to it. The controller still reaches ata over gRPC.
#
# On a small host, giving both containers the same CPU set (`cpuset: "1"` under each service,
# and `ATA_WORKER_THREADS: "1"` for ata) keeps the IPC hop on one CPU: in
# `cargo bench -p ata-server --bench middleware` on 2 vCPUs that halved what the middleware
# adds (see the README's Benchmarks section). Leave it out when the policy needs every core.
# Where idle CPUs are slow to wake (virtual machines), `ATA_CPU_WAKEUP_LATENCY_US: "0"` for ata
# cut that again to a third there; it needs `devices: ["/dev/cpu_dma_latency"]` and a user
# that may write that device (`user: "0"`), and costs power (idle CPUs poll).
services:
  policy:
    environment:
      ATA_POLICY_LISTEN: ipc:///run/ata/policy.sock
    volumes:
      - policy-socket:/run/ata
    healthcheck:
      test: ["CMD", "python", "/opt/ata/deploy/healthcheck.py", "ipc:///run/ata/policy.sock"]
  ata:
    environment:
      ATA_BACKEND: ipc:///run/ata/policy.sock
    volumes:
      - policy-socket:/run/ata

volumes:
  policy-socket: {}
