#!/usr/bin/env bash
# filter-core benchmark: host ns/tick vs the paper's recompute-from-checkpoint filter, MACs,
# and QEMU Cortex-M4F instruction counts, flash and RAM. Extra arguments go to filter-bench
# (--help lists them). Results: bench-out/filter-core.json.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo run --release --quiet -p da-tests --bin filter-bench -- "$@"

# The CAN node (filter-core/can-node: the shipped int8 model, the vehicle network's signal
# table, bxCAN): flash = .text + .rodata + .data (its initial values), static RAM = .data +
# .bss; the filter and the model's scratch live on the stack (filter_core::state_bytes).
echo "== CAN node firmware (STM32F405: 1024 KiB flash, 128 KiB RAM)"
(cd filter-core/can-node && cargo build --release --quiet)
arm-none-eabi-size -A filter-core/can-node/target/thumbv7em-none-eabihf/release/filter-core-can-node |
  awk '$1 ~ /^\.(vector_table|text|rodata)$/ {flash += $2}
       $1 == ".data" {flash += $2; ram += $2}
       $1 == ".bss" || $1 == ".uninit" {ram += $2}
       END {printf "can-node   flash %d bytes (%.1f KiB, %.0f%% of 1024 KiB), static RAM %d bytes\n", flash, flash / 1024, 100 * flash / 1048576, ram}'
