#!/usr/bin/env bash
# LIBERO through ata: the long runs behind docs/libero.md (needs scripts/setup.sh: .venv-libero).
#
#   scripts/eval-libero.sh camera   [ARGS...]  camera check on real renders (px per camera/transform)
#   scripts/eval-libero.sh expert   [ARGS...]  scripted expert, success per task (Spatial, Object)
#   scripts/eval-libero.sh collect  [ARGS...]  expert demos as npz (out/libero/demos)
#   scripts/eval-libero.sh tiny-vla [ARGS...]  the controller through ata serve in front of a tiny random
#                                              Llama-style VLA (torch backend, main .venv): every arm
#   scripts/eval-libero.sh eval     [ARGS...]  the controller (python -m ata_libero.evaluate ARGS), e.g.
#       scripts/eval-libero.sh eval --backend grpc://gpu-box:50052 --family openvla \
#           --suites libero_spatial,libero_object,libero_goal,libero_10 --tasks 0:10 --inits 0:50 \
#           --arms baseline,blur,randomblur,attn_star,attn,act,ata
#
# Runs niced; results under out/libero/<mode>/ (ARGS override the defaults below).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=egl HF_HUB_OFFLINE=1
py=.venv-libero/bin/python
[ -x "$py" ] || { echo "error: $py missing: run scripts/setup.sh" >&2; exit 1; }
mode=${1:-}
shift || true
ata_bin=${ATA_BIN:-target/debug/ata}
case "$mode" in
  camera)
    nice "$py" -m ata_libero.camera_check --suite libero_spatial --tasks 0,1,2,3,4 --inits 0,1 \
      --resolution 128 --ata-bin "$ata_bin" --out out/libero/camera "$@"
    nice "$py" -m ata_libero.camera_check --suite libero_object --tasks 0,1,2 --inits 0 \
      --resolution 128 --out out/libero/camera-object "$@" ;;
  expert)
    nice "$py" -m ata_libero.expert --suites libero_spatial,libero_object --tasks 0:10 --inits 0:5 \
      --out out/libero/expert "$@" ;;
  collect)
    nice "$py" -m ata_libero.collect --suite libero_spatial --tasks 0:10 --inits 0:10 \
      --out out/libero/demos "$@" ;;
  eval)
    nice "$py" -m ata_libero.evaluate --ata-bin "$ata_bin" "$@" ;;
  tiny-vla)
    model=out/libero/tiny-vla-model
    if [ ! -f "$model/ata_vla.json" ]; then
      .venv/bin/python -c "
from ata_client.torch_backend import ActionHeadCamera, save_action_head_vla
save_action_head_vla('$model', cameras=(ActionHeadCamera('agentview', 224, 224, 16, 16),
                                         ActionHeadCamera('wrist', 224, 224, 16, 16)), seed=0)"
    fi
    port=$(.venv/bin/python -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
    mkdir -p out/libero/tiny-vla
    nice .venv/bin/python -m ata_client.torch_backend --model "$model" --listen "127.0.0.1:$port" \
      --device cpu --threads 1 > out/libero/tiny-vla/backend.log 2>&1 &
    backend=$!
    trap 'kill "$backend" 2>/dev/null || true' EXIT
    for _ in $(seq 120); do
      .venv/bin/python -c "import socket; socket.create_connection(('127.0.0.1', $port), 1)" 2>/dev/null && break
      sleep 1
    done
    # the tiny model has 4 layers: L = 2 replaces the preset's (20 / 16)
    nice "$py" -m ata_libero.evaluate --ata-bin "$ata_bin" --backend "grpc://127.0.0.1:$port" --layer 2 \
      --suites libero_spatial --tasks 0,1 --inits 0 --arms baseline,blur,randomblur,attn_star,attn,act,ata \
      --max-steps 60 --resolution 128 --fast-render --out out/libero/tiny-vla "$@" ;;
  *)
    sed -n '2,14p' "$0" >&2; exit 2 ;;
esac
