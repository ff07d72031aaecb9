#!/usr/bin/env bash
# filter-core benchmark: host ns/tick vs the paper's recompute-from-checkpoint filter, MACs,
# and QEMU Cortex-M4F instruction counts, flash and RAM. Extra arguments go to filter-bench
# (--help lists them). Results: bench-out/filter-core.json.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo run --release --quiet -p da-tests --bin filter-bench -- "$@"
