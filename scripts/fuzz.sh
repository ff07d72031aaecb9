#!/usr/bin/env bash
# Coverage-guided fuzzing of filter-core (libFuzzer via cargo-fuzz) on the stable toolchain:
# the blob loader and arbitrary filter call sequences. scripts/test.sh runs it for a few
# seconds per target as a smoke test; run it longer by hand. A crash fails the script.
# Usage: scripts/fuzz.sh [SECONDS_PER_TARGET] (default 60).
set -euo pipefail
cd "$(dirname "$0")/../filter-core"
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
secs="${1:-60}"
mkdir -p fuzz/target
for target in blob_parse filter_ops; do
  # The corpus grows in fuzz/corpus (not committed); fuzz/seeds holds committed starting
  # inputs (a valid f32 and a valid int8 blob), so every run reaches past the CRC at once.
  corpora=("fuzz/corpus/$target")
  mkdir -p "${corpora[0]}"
  [ -d "fuzz/seeds/$target" ] && corpora+=("fuzz/seeds/$target")
  # RUSTC_BOOTSTRAP lets cargo-fuzz pass its unstable flags to the stable compiler.
  # --all-features: the filter's selftest paths too, as the workspace tests build it.
  if ! RUSTC_BOOTSTRAP=1 cargo fuzz run --all-features --sanitizer none "$target" "${corpora[@]}" -- \
      -max_total_time="$secs" -rss_limit_mb=2048 > "fuzz/target/fuzz-$target.log" 2>&1; then
    tail -n 30 "fuzz/target/fuzz-$target.log"
    echo "fuzz: $target failed (log: filter-core/fuzz/target/fuzz-$target.log)" >&2
    exit 1
  fi
  tail -n 1 "fuzz/target/fuzz-$target.log"
done
