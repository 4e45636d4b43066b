"""Adapters for the torch backend (``python -m ata_client.torch_backend --adapter MODULE:CLASS``).

- :mod:`.pi0_transformers` -- transformers' own ``PI0ForConditionalGeneration``;
- :mod:`.openvla` -- OpenVLA / Prismatic layout (Llama-2 backbone, 256 patch tokens after BOS,
  actions decoded from the last 256 vocabulary ids);
- :mod:`.lerobot` -- LeRobot's SmolVLA, pi0 / pi0.5 and pi0-FAST policies (in ``.venv-lerobot``).

docs/adapters.md says where each reads its attention and what ata adds per guided step.
"""
