# ata next to a robot: the policy server, the ata middleware in front of it, and a controller.
#
#   docker compose -f deploy/docker-compose.yml up --build --abort-on-container-exit
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.mock.yml up --build
#       (smoke test without a trained policy: mock policy + examples/run_episode.py)
#   ... -f deploy/docker-compose.ipc.yml (added last): the middleware reaches the policy over
#       ata's IPC protocol on a Unix socket in a shared volume instead of gRPC over the network
#
# The controller here is the benchmark's quick closed-loop evaluation; on a robot, drop it and
# point the robot's controller at 127.0.0.1:50051 (ata.v1.AtaService). Everything the
# middleware does is set by the ATA_* variables below (`ata serve --help` lists them all).
# Ports are published on the host's loopback only: on a network, set a bearer token and TLS
# (ATA_AUTH_TOKEN_FILE, ATA_TLS_CERT, ATA_TLS_KEY) before publishing them further.
# (No top-level `name:`: the Compose schema shipped in deploy/schema predates it; use `-p ata`.)

services:
  policy:
    image: ata-policy:latest
    build:
      context: ..
      dockerfile: deploy/policy.Dockerfile
      args:
        BASE_IMAGE: python:3.11-slim-bookworm
        TORCH_INDEX_URL: ""
    command: ["python", "-m", "ata_sim.serve", "--weights", "/opt/ata/clients/sim/models/vla.safetensors"]
    environment:
      # Where the policy server listens (every ata_client policy server reads it; the
      # docker-compose.ipc.yml override moves it to a Unix socket).
      ATA_POLICY_LISTEN: 0.0.0.0:50052
      HF_HUB_OFFLINE: "1"
      OMP_NUM_THREADS: "2"
    expose:
      - "50052"
    healthcheck:
      test: ["CMD", "python", "/opt/ata/deploy/healthcheck.py", "127.0.0.1:50052"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 60s
    restart: unless-stopped
    stop_grace_period: 10s

  ata:
    image: ata:latest
    build:
      context: ..
      dockerfile: deploy/ata.Dockerfile
    command: ["serve"]
    environment:
      ATA_LISTEN: 0.0.0.0:50051
      ATA_METRICS_LISTEN: 0.0.0.0:9464
      ATA_BACKEND: grpc://policy:50052
      ATA_BACKEND_TIMEOUT_MS: "5000"
      ATA_BACKEND_RETRIES: "3"
      ATA_PRESET: none
      ATA_FAIL_MODE: open
      ATA_PROBE_BUDGET_MS: "1000"
      ATA_MAX_EPISODES: "64"
      ATA_LOG_FORMAT: json
      ATA_LOG: info
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:9464:9464"
    depends_on:
      policy:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "ata", "health", "--addr", "127.0.0.1:50051"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 10s
    restart: unless-stopped
    # Drains in-flight calls on SIGTERM (shutdown_grace_s, 30 s by default).
    stop_grace_period: 35s

  controller:
    image: ata-policy:latest
    command: ["python", "-m", "ata_sim.evaluate", "--quick", "--server", "ata:50051", "--pictures", "0", "--out", "/out/eval"]
    environment:
      MUJOCO_GL: egl
      OMP_NUM_THREADS: "2"
    volumes:
      - eval-out:/out
    depends_on:
      ata:
        condition: service_healthy
    restart: "no"

volumes:
  eval-out: {}
