#!/usr/bin/env bash
# Kill/restart run: `ata serve` in front of a remote `ata mock-backend` process, continuous
# closed-loop load (ata-loadgen's driver, 8 episodes, 500 ms deadlines), the backend SIGKILLed
# and restarted RESTARTS times (default 100). Prints middleware crashes (must be 0), Act calls
# sent / OK / UNAVAILABLE / DEADLINE_EXCEEDED / other (must be 0) / unanswered (must be 0), the
# slowest answer, and whether the episodes resumed after every restart; exits 1 when a check
# fails. Extra arguments go to ata-fault-run (see `ata-fault-run --help`).
#
#   scripts/fault-run.sh [--restarts N] [--episodes N] [--deadline-ms MS] [--json]
#
# The report and the middleware's log are written to out/fault-run/.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p ata -p ata-loadgen
mkdir -p out/fault-run
log=out/fault-run/serve.log
: > "$log"
target/release/ata-fault-run --ata target/release/ata --serve-log "$log" "$@" \
  | tee out/fault-run/report.txt
