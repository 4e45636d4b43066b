#!/usr/bin/env bash
# The guidance kernels' unit tests on emulated CPUs (qemu-user), so that any machine also tests
# the CPUs it is not: an AVX2 + FMA CPU without AVX-512 (AMD EPYC Rome) and one without AVX
# (Intel Nehalem, the baseline path). Each run checks that detection picks that CPU's path and
# refuses the others. Skipped with a warning where qemu-x86_64 is missing (scripts/setup.sh
# installs Debian's qemu-user where it can).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v qemu-x86_64 >/dev/null; then
  echo "warning: qemu-x86_64 not found (Debian package qemu-user): emulated-CPU kernel tests skipped" >&2
  exit 0
fi
# The test binary `cargo test --workspace` built (same features, nothing rebuilt); cargo's own
# messages go to a log that is printed if it fails.
log=$(mktemp)
if ! cargo test --workspace --locked --no-run --message-format=json > "$log.json" 2> "$log"; then
  echo "error: cargo test --no-run failed:" >&2
  cat "$log" >&2
  exit 1
fi
bin=$(.venv/bin/python -c 'import json, sys
for line in open(sys.argv[1]):
    m = json.loads(line)
    if (m.get("reason") == "compiler-artifact" and m.get("executable")
            and m["target"]["name"] == "ata_guidance" and m["target"]["kind"] == ["lib"]):
        print(m["executable"])' "$log.json" | head -n 1)
rm -f "$log" "$log.json"
if [ -z "$bin" ]; then
  echo "error: no ata-guidance unit-test binary among cargo's artifacts" >&2
  exit 1
fi
# EPYC Rome (Zen 2) without the features qemu's TCG does not emulate (it warns about each on
# every thread otherwise); AVX2, FMA and F16C stay.
rome=EPYC-Rome,-rdseed,-sha-ni,-rdpid,-fxsr-opt,-misalignsse,-3dnowprefetch,-osvw,-topoext
rome=$rome,-perfctr-core,-clzero,-xsaveerptr,-wbnoinvd,-ibpb,-amd-stibp,-nrip-save,-xsavec,-xsaves
for cpu_path in "$rome:avx2" Nehalem:baseline; do
  cpu=${cpu_path%%:*} path=${cpu_path##*:}
  echo "== ata-guidance unit tests on an emulated ${cpu%%,*} (expects the $path kernels)"
  ATA_EXPECT_KERNEL_PATH=$path qemu-x86_64 -cpu "$cpu" "$bin" -q
done
