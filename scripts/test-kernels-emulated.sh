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
bin=$(cargo test --locked -p ata-guidance --lib --no-run --message-format=json 2>/dev/null \
  | .venv/bin/python -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == "ata_guidance":
        print(m["executable"])')
# EPYC Rome (Zen 2) without the features qemu's TCG does not emulate (it warns about each on
# every thread otherwise); AVX2, FMA and F16C stay.
rome=EPYC-Rome,-rdseed,-sha-ni,-rdpid,-fxsr-opt,-misalignsse,-3dnowprefetch,-osvw,-topoext
rome=$rome,-perfctr-core,-clzero,-xsaveerptr,-wbnoinvd,-ibpb,-amd-stibp,-nrip-save,-xsavec,-xsaves
for cpu_path in "$rome:avx2" Nehalem:baseline; do
  cpu=${cpu_path%%:*} path=${cpu_path##*:}
  echo "== ata-guidance unit tests on an emulated ${cpu%%,*} (expects the $path kernels)"
  ATA_EXPECT_KERNEL_PATH=$path qemu-x86_64 -cpu "$cpu" "$bin" -q
done
