#!/usr/bin/env bash
# Coverage-guided fuzzing (libFuzzer via cargo-fuzz) on the stable toolchain:
# - filter-core: the blob loader and arbitrary filter call sequences;
# - firmware-sim: a candump log as replay reads and decodes it, and a DBC file with its
#   mapping as the CAN import parses, checks and builds it;
# - host-train: a sweep plan, expanded and written as a Slurm script.
# scripts/test.sh runs it for a few seconds per target as a smoke test; run it longer by
# hand. A crash fails the script.
# Usage: scripts/fuzz.sh [SECONDS_PER_TARGET] (default 60). FUZZ_STD_DEV=1 builds the
# firmware-sim and host-train targets without optimisation (and with overflow checks): half
# the build time of the full dependency tree, for the smoke test; fuzz long runs optimised.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
secs="${1:-60}"
# firmware-sim and host-train link MuJoCo; the fuzz binaries have no rpath to it.
export LD_LIBRARY_PATH="$root/.deps/mujoco-lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"

# crate folder, cargo-fuzz features, targets
fuzz_crate() {
  local crate="$1" features="$2"
  shift 2
  cd "$root/$crate"
  # firmware-sim and host-train share one target folder and the workspace's lock file, so
  # the dependencies both build alike are compiled once (features host-train adds rebuild
  # the rest).
  local target_dir="$root/$crate/fuzz/target" profile=""
  if [ "$crate" != filter-core ]; then
    target_dir="$root/target/fuzz"
    [ "${FUZZ_STD_DEV:-0}" = 1 ] && profile="--dev"
    # The workspace's lock file: the dependency versions the tests use.
    cp "$root/Cargo.lock" fuzz/Cargo.lock
  fi
  mkdir -p fuzz/target
  for target in "$@"; do
    # The corpus grows in fuzz/corpus (not committed); fuzz/seeds holds committed starting
    # inputs (valid blobs, logs, networks, plans), so every run starts past the easy errors.
    local corpora=("fuzz/corpus/$target")
    mkdir -p "${corpora[0]}"
    [ -d "fuzz/seeds/$target" ] && corpora+=("fuzz/seeds/$target")
    # RUSTC_BOOTSTRAP lets cargo-fuzz pass its unstable flags to the stable compiler.
    if ! RUSTC_BOOTSTRAP=1 cargo fuzz run $features $profile --sanitizer none --target-dir "$target_dir" \
        "$target" "${corpora[@]}" -- -max_total_time="$secs" -rss_limit_mb=2048 \
        > "fuzz/target/fuzz-$target.log" 2>&1; then
      tail -n 30 "fuzz/target/fuzz-$target.log"
      echo "fuzz: $target failed (log: $crate/fuzz/target/fuzz-$target.log)" >&2
      exit 1
    fi
    echo "$crate/$target: $(tail -n 1 "fuzz/target/fuzz-$target.log")"
  done
}

# --all-features: the filter's selftest paths too, as the workspace tests build it.
fuzz_crate filter-core --all-features blob_parse filter_ops
fuzz_crate firmware-sim "" candump_log dbc_import
fuzz_crate host-train "" plan_parse
