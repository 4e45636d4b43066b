# syntax=docker/dockerfile:1
# The Python policy backend (an ata.v1.PolicyBackend) and the benchmark controller: the
# ata-client package (backend SDK, torch backend, mock server) and the ata-sim benchmark
# (`python -m ata_sim.serve`, `python -m ata_sim.evaluate`), torch on the CPU by default.
#
#   docker build -f deploy/policy.Dockerfile -t ata-policy .            (from the repository root)
#
# Build arguments:
#   BASE_IMAGE       default python:3.11-slim-bookworm. For a GPU, a CUDA runtime image, e.g.
#                    nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04 (python3 is installed if missing).
#   TORCH_INDEX_URL  extra package index for torch, e.g. https://download.pytorch.org/whl/cu128
#                    (CUDA) or https://download.pytorch.org/whl/cpu (smaller CPU-only wheels).
#                    Empty (default): torch from PyPI, whose Linux wheel runs on CPU and GPU.
#   TORCH_SPEC       default "torch>=2.6".
#   WITH_SIM         1 (default): also install ata-sim (MuJoCo, EGL libraries); 0: only ata-client.

ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}
ARG TORCH_INDEX_URL=
ARG TORCH_SPEC="torch>=2.6"
ARG WITH_SIM=1
ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    HF_HUB_OFFLINE=1 \
    MUJOCO_GL=egl \
    PATH=/opt/venv/bin:$PATH
# python3 + venv where the base lacks them (CUDA images); EGL/GL for MuJoCo's offscreen renderer.
RUN apt-get update \
    && if ! command -v python3 >/dev/null || ! python3 -c "import venv, ensurepip" 2>/dev/null; then \
         apt-get install -y --no-install-recommends python3 python3-venv; fi \
    && if [ "$WITH_SIM" = 1 ]; then \
         apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1; fi \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/venv \
    && groupadd --system --gid 10001 ata \
    && useradd --system --uid 10001 --gid ata --home-dir /home/ata --create-home --shell /usr/sbin/nologin ata \
    && mkdir -p /out /run/ata && chown ata:ata /out /run/ata
RUN if [ -n "$TORCH_INDEX_URL" ]; then \
      pip install --extra-index-url "$TORCH_INDEX_URL" "$TORCH_SPEC"; \
    else \
      pip install "$TORCH_SPEC"; \
    fi
WORKDIR /opt/ata
COPY clients/python clients/python
COPY clients/sim clients/sim
COPY examples examples
COPY deploy/healthcheck.py deploy/healthcheck.py
RUN pip install './clients/python[torch]' \
    && if [ "$WITH_SIM" = 1 ]; then pip install ./clients/sim; fi
USER 10001:10001
EXPOSE 50052
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=5s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "/opt/ata/deploy/healthcheck.py", "127.0.0.1:50052"]
CMD ["python", "-m", "ata_sim.serve", "--weights", "/opt/ata/clients/sim/models/vla.safetensors", "--listen", "0.0.0.0:50052"]
