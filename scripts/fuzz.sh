#!/usr/bin/env bash
# Coverage-guided fuzzing of the input paths (libFuzzer through libfuzzer-sys, on stable Rust):
#   observation  protobuf bytes -> Observation decode + validation (the middleware's path)
#   image        raw RGB8 / JPEG / PNG bytes -> image_from_proto (pixel limit from the header)
#   scene        SCENE.json text -> ata mask's scene parser, then the action mask
#   openpi       openpi websocket message -> msgpack size scan, decode, LIBERO mapping
#   replies      a backend's Info / Attention / Predict reply -> wire scan, decode, the checks
#
#   scripts/fuzz.sh [--smoke|--long] [TARGET...]
#     --smoke  (default) 10 s per target; exits non-zero on any crash (part of scripts/test.sh)
#     --long   at least FUZZ_RUNS (default 1,000,000) executions per target
#
# Stable Rust has no -Zsanitizer, so there is no AddressSanitizer (the targets are safe Rust,
# `unsafe_code` is forbidden in the workspace); coverage feedback comes from SanitizerCoverage
# (-Cpasses=sancov-module: inline 8-bit counters, PC table, compare tracing), which stable rustc
# accepts. Panics, overflow and debug assertions abort, and libFuzzer records a crash file.
# Corpora live in fuzz/corpus/TARGET (seeded from fuzz/seeds/TARGET, generated below, and
# fuzz/regressions/TARGET, inputs that crashed once), crashes in fuzz/artifacts/TARGET; logs and
# a summary per target go to out/fuzz/MODE-TIME/.
set -euo pipefail
cd "$(dirname "$0")/.."

mode=smoke
targets=()
for a in "$@"; do
  case "$a" in
    --smoke) mode=smoke ;;
    --long) mode=long ;;
    -h|--help) sed -n 2,19p "$0"; exit 0 ;;
    observation|image|scene|openpi|replies) targets+=("$a") ;;
    *) echo "fuzz.sh: unknown argument $a (expected --smoke, --long or a target)" >&2; exit 2 ;;
  esac
done
[ ${#targets[@]} -gt 0 ] || targets=(observation image scene openpi replies)

export RUSTFLAGS="--cfg fuzzing -Cpasses=sancov-module \
 -Cllvm-args=-sanitizer-coverage-level=4 \
 -Cllvm-args=-sanitizer-coverage-inline-8bit-counters \
 -Cllvm-args=-sanitizer-coverage-pc-table \
 -Cllvm-args=-sanitizer-coverage-trace-compares \
 -Cdebug-assertions -Coverflow-checks"
# libFuzzer's C++ runtime is compiled by libfuzzer-sys's build script (g++ or clang++).
# An explicit --target keeps the flags off build scripts and proc macros (host artifacts).
host=$(rustc -vV | sed -n 's/^host: //p')
echo "== building fuzz targets (fuzz/target/$host/release, instrumented)"
# Not --locked: fuzz/Cargo.lock pins what it has, and cargo adds what a workspace crate newly
# depends on instead of failing.
cargo build --manifest-path fuzz/Cargo.toml --release --bins --target "$host"
bin="fuzz/target/$host/release"

python=python3
[ -x .venv/bin/python ] && python=.venv/bin/python
"$python" fuzz/make_seeds.py fuzz/seeds

timestamp=$(date -u +%Y%m%dT%H%M%SZ)
logdir="out/fuzz/$mode-$timestamp"
mkdir -p "$logdir"
status=0
summary=()
for t in "${targets[@]}"; do
  corpus="fuzz/corpus/$t"
  artifacts="fuzz/artifacts/$t/"
  mkdir -p "$corpus" "$artifacts"
  args=(-artifact_prefix="$artifacts" -print_final_stats=1 -rss_limit_mb=2048 -timeout=10
        -max_len=65536)
  [ -f "fuzz/dict/$t.dict" ] && args+=(-dict="fuzz/dict/$t.dict")
  if [ "$mode" = smoke ]; then
    args+=(-max_total_time="${FUZZ_SECONDS:-10}")
  else
    args+=(-runs="${FUZZ_RUNS:-1000000}")
  fi
  log="$logdir/$t.log"
  stamp="$logdir/.start-$t"
  touch "$stamp"
  echo "== fuzz $t ($mode) -> $log"
  set +e
  dirs=("$corpus" "fuzz/seeds/$t")
  # Inputs that once crashed (fixed; each has a unit test too) are replayed on every run.
  [ -d "fuzz/regressions/$t" ] && dirs+=("fuzz/regressions/$t")
  "$bin/$t" "${args[@]}" "${dirs[@]}" >"$log" 2>&1
  rc=$?
  set -e
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' || true)
  cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | grep -o '[0-9]*' || true)
  # libFuzzer stops at the first crash, timeout or OOM and writes it under $artifacts.
  found=$(find "$artifacts" -newer "$stamp" -type f \( -name 'crash-*' -o -name 'oom-*' \
          -o -name 'timeout-*' -o -name 'leak-*' \) | sort)
  crashes=$(printf '%s' "$found" | grep -c . || true)
  if grep -q 'no interesting inputs were found' "$log"; then
    echo "fuzz.sh: $t: libFuzzer saw no coverage: the build is not instrumented" >&2
    rc=1
  fi
  line="$t: exit $rc, ${execs:-?} executions, coverage ${cov:-?} edges, $crashes crash(es)"
  [ -n "$found" ] && line="$line: $(echo $found)"
  summary+=("$line")
  if [ "$rc" != 0 ]; then
    status=1
    tail -n 40 "$log" >&2
  fi
done
echo "== fuzz summary ($mode)"
printf '%s\n' "${summary[@]}" | tee "$logdir/summary.txt"
exit $status
