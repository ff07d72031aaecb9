#!/usr/bin/env bash
# The project's test command: set-up, the embedded build with -D warnings, clippy, and every
# test (including the QEMU firmware checksum test and the 10,000-case oracle property test).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh

echo "== filter-core for thumbv7em-none-eabihf (release, -D warnings)"
RUSTFLAGS="-D warnings" cargo build -p filter-core --target thumbv7em-none-eabihf --release

echo "== clippy (-D warnings)"
cargo clippy --workspace --all-targets --all-features -- -D warnings
(cd filter-core/qemu-firmware && cargo clippy --release -- -D warnings)

echo "== cargo test"
cargo test --workspace --all-features

# A short coverage-guided fuzz of the blob parser, filter call sequences (step budgets
# included), candump logs, DBC networks and sweep plans: libFuzzer through cargo-fuzz,
# FUZZ_SECONDS per target (default 10).
echo "== fuzz smoke (cargo fuzz, ${FUZZ_SECONDS:-10} s per target)"
FUZZ_STD_DEV=1 scripts/fuzz.sh "${FUZZ_SECONDS:-10}"
