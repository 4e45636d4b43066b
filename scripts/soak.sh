#!/usr/bin/env bash
# Soak test of the middleware: measures the peak closed-loop throughput of `ata serve` (mock
# policy in process, half the episodes guided with attention on every step) with ata-loadgen,
# then runs SOAK_MINUTES (default 10) one-minute open-loop runs back to back at SOAK_FRACTION
# (default 0.8) of that peak, and reports per minute: throughput, p50/p99/p999, errors,
# unanswered calls and the server's resident memory (process_resident_memory_bytes from
# /metrics). The summary gives the memory growth after the first (warm-up) minute (target
# < 5 %), the lost responses (target 0) and the p99 spread. It loads the CPU for the whole
# run.
#
#   scripts/soak.sh                   # 20 s peak measurement + 10 minutes
#   SOAK_MINUTES=2 scripts/soak.sh    # shorter
#
# Environment: SOAK_MINUTES, SOAK_FRACTION, SOAK_EPISODES (default 16), PEAK_SECONDS (20),
# SOAK_NO_BUILD=1 (skip the release build).
# Output: out/soak/report.txt and one JSON report per minute in out/soak/.
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${SOAK_MINUTES:-10}
fraction=${SOAK_FRACTION:-0.8}
episodes=${SOAK_EPISODES:-16}
peak_s=${PEAK_SECONDS:-20}
python=python3
[ -x .venv/bin/python ] && python=.venv/bin/python

# SOAK_NO_BUILD=1: use the release binaries already in target/release.
[ "${SOAK_NO_BUILD:-0}" = 1 ] || cargo build --release --locked -p ata -p ata-loadgen
out=out/soak
rm -rf "$out"
mkdir -p "$out"
read -r port mport < <("$python" -c '
import socket
s = [socket.socket() for _ in range(2)]
for x in s: x.bind(("127.0.0.1", 0))
print(*[x.getsockname()[1] for x in s])')
target/release/ata serve --listen "127.0.0.1:$port" --metrics-listen "127.0.0.1:$mport" \
  > "$out/serve.stdout" 2> "$out/serve.log" &
serve_pid=$!
trap 'kill "$serve_pid" 2>/dev/null || true' EXIT
for _ in $(seq 100); do
  grep -q "listening on" "$out/serve.stdout" 2>/dev/null && break
  sleep 0.1
done
grep -q "listening on" "$out/serve.stdout" || { echo "soak.sh: ata serve did not start" >&2; exit 1; }
load=(target/release/ata-loadgen --target "127.0.0.1:$port" --episodes "$episodes"
      --metrics-url "http://127.0.0.1:$mport/metrics" --deadline-ms 2000 --json)

echo "== peak: closed loop, $episodes episodes, ${peak_s} s"
"${load[@]}" --duration "$peak_s" > "$out/peak.json"
peak=$("$python" -c 'import json,sys; print(json.load(open(sys.argv[1]))["throughput_steps_per_s"])' "$out/peak.json")
rate=$("$python" -c "print(round($peak * $fraction, 1))")
echo "peak $peak steps/s; soak at $rate steps/s ($fraction of peak) for $minutes min"

for m in $(seq "$minutes"); do
  "${load[@]}" --duration 60 --rate "$rate" > "$out/minute-$m.json"
  if ! kill -0 "$serve_pid" 2>/dev/null; then
    echo "soak.sh: ata serve exited during minute $m" >&2
    exit 1
  fi
  "$python" - "$out/minute-$m.json" "$m" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
mem = r["server_memory_end"]
rss = mem.get("rss_bytes", 0) / 2**20
print(f"minute {sys.argv[2]:>2}: {r['throughput_steps_per_s']:8.1f} steps/s  "
      f"p50 {r['latency']['p50_us']/1e3:6.2f} ms  p99 {r['latency']['p99_us']/1e3:6.2f} ms  "
      f"p999 {r['latency']['p999_us']/1e3:6.2f} ms  "
      f"service p99 {r['service_time']['p99_us']/1e3:6.2f} ms  errors {r['act_errors']}  "
      f"unanswered {r['act_cancelled']}  rss {rss:7.1f} MiB", flush=True)
PY
done

"$python" - "$out" "$minutes" "$peak" "$rate" <<'PY' | tee "$out/report.txt"
import json, sys
out, minutes, peak, rate = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
rows = [json.load(open(f"{out}/minute-{m}.json")) for m in range(1, minutes + 1)]
print(f"ata soak: peak {peak:.1f} steps/s (closed loop), soak at {rate:.1f} steps/s, {minutes} x 60 s")
print("p50/p99/p999 count from each step's scheduled send time (coordinated omission corrected);")
print("service p50/p99 from the actual send, i.e. the middleware's own answer time.")
print("| minute | steps/s | p50 ms | p99 ms | p999 ms | service p50 ms | service p99 ms | errors | unanswered | RSS MiB |")
print("|---|---|---|---|---|---|---|---|---|---|")
rss = []
for i, r in enumerate(rows, 1):
    b = r["server_memory_end"].get("rss_bytes")
    rss.append(b)
    print(f"| {i} | {r['throughput_steps_per_s']:.1f} | {r['latency']['p50_us']/1e3:.2f} | "
          f"{r['latency']['p99_us']/1e3:.2f} | {r['latency']['p999_us']/1e3:.2f} | "
          f"{r['service_time']['p50_us']/1e3:.2f} | {r['service_time']['p99_us']/1e3:.2f} | "
          f"{r['act_errors']} | {r['act_cancelled']} | {(b or 0)/2**20:.1f} |")
lost = sum(r["act_cancelled"] for r in rows)
errors = sum(r["act_errors"] for r in rows)
calls = sum(r["act_calls"] for r in rows)
p99 = [r["latency"]["p99_us"] / 1e3 for r in rows]
after = p99[1:] or p99
ok = True
if len(rss) >= 2 and all(rss):
    growth = (rss[-1] - rss[0]) / rss[0] * 100
    peak_growth = (max(rss[1:]) - rss[0]) / rss[0] * 100
    print(f"memory after warm-up (minute 1) {rss[0]/2**20:.1f} MiB -> end {rss[-1]/2**20:.1f} MiB: "
          f"{growth:+.2f} % (target < 5 %; largest sample {peak_growth:+.2f} %)")
    ok &= growth < 5
else:
    print("memory: not available (need >= 2 minutes and /metrics)")
print(f"calls {calls}, errors {errors}, lost responses (unanswered) {lost} (target 0)")
print(f"p99 per minute after warm-up: min {min(after):.2f} ms, max {max(after):.2f} ms")
sp99 = [r["service_time"]["p99_us"] / 1e3 for r in rows][1:] or [0.0]
print(f"service p99 per minute after warm-up: min {min(sp99):.2f} ms, max {max(sp99):.2f} ms")
slow = [i for i, r in enumerate(rows, 1) if r["throughput_steps_per_s"] < 0.95 * rate]
if slow:
    print(f"WARNING: minutes {slow} ran below 95 % of the target rate: the machine did not "
          "sustain it (other load?), so latencies from the schedule include the client's backlog")
ok &= lost == 0 and errors == 0
print("PASS" if ok else "FAIL")
sys.exit(0 if ok else 1)
PY
