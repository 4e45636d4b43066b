# Override for a smoke test of the stack without a trained policy:
#
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.mock.yml up --build \
#       --abort-on-container-exit --exit-code-from controller
#
# The policy service serves the deterministic mock policy (ata_client.mock_server, same
# protocol as a real policy server) and the controller drives one guided 12-step episode
# (examples/run_episode.py) instead of the MuJoCo evaluation.
services:
  policy:
    command: ["python", "-m", "ata_client.mock_server"]
  controller:
    command: ["python", "/opt/ata/examples/run_episode.py", "--address", "ata:50051", "--steps", "12"]
