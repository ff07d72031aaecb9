#!/usr/bin/env bash
# Coverage-guided fuzzing of filter-core (libFuzzer via cargo-fuzz) on the stable toolchain:
# the blob loader and arbitrary filter call sequences. Not part of the tests (it runs for a
# set time). Usage: scripts/fuzz.sh [SECONDS_PER_TARGET] (default 60).
set -euo pipefail
cd "$(dirname "$0")/../filter-core"
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
secs="${1:-60}"
for target in blob_parse filter_ops; do
  # RUSTC_BOOTSTRAP lets cargo-fuzz pass its unstable flags to the stable compiler.
  RUSTC_BOOTSTRAP=1 cargo fuzz run --sanitizer none "$target" -- -max_total_time="$secs" -rss_limit_mb=2048 2>&1 | tail -n 3
done
