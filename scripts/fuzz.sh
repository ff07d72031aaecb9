#!/usr/bin/env bash
# Coverage-guided fuzzing (libFuzzer, through the libfuzzer-sys crate) on the stable toolchain:
# - blob_parse, filter_ops: filter-core's blob loader and arbitrary filter call sequences
#   (sources in filter-core/fuzz, a standalone crate without the std dependency tree);
# - candump_log, dbc_import: a candump log as replay reads and decodes it, a DBC file with its
#   mapping as the CAN import parses, checks and builds it (firmware-sim);
# - plan_parse: a sweep plan, expanded and written as a Slurm script (host-train).
# A crash fails the script (its input is kept in <crate>/artifacts/<target>/).
#
# Usage: scripts/fuzz.sh [SECONDS_PER_TARGET] (default 60): fuzzing proper. filter-core/fuzz
# and tests/fuzz are built optimised with everything instrumented, dependencies included (their
# own target folders), with the flags `cargo fuzz run --sanitizer none` passes (cargo-fuzz 0.13:
# SanitizerCoverage with 8-bit counters, the PC table, comparison tracing and stack depth,
# `--cfg fuzzing`, no branch folding, debug assertions and with them overflow checks), so no
# tool has to be installed first (`cargo fuzz run` in either folder works as well).
#
# FUZZ_SMOKE=1 (scripts/test.sh, 10 s per target): the five targets from tests/fuzz, a member
# of the workspace, built unoptimised in the workspace's target folder with only the
# workspace's own crates instrumented (scripts/sancov-rustc as RUSTC_WORKSPACE_WRAPPER): the
# dependencies are the test build's, already compiled, so the smoke build is the workspace's
# crates and libFuzzer (a few minutes less on 2 cores than building the instrumented std tree).
# Coverage then guides through our parsers and checks, not through the dependencies'.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
secs="${1:-60}"
# firmware-sim and host-train link MuJoCo; the fuzz binaries have no rpath to it.
export LD_LIBRARY_PATH="$root/.deps/mujoco-lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
sancov="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4"
sancov+=" -Cllvm-args=-sanitizer-coverage-inline-8bit-counters"
sancov+=" -Cllvm-args=-sanitizer-coverage-pc-table"
sancov+=" -Cllvm-args=-sanitizer-coverage-trace-compares"
sancov+=" -Cllvm-args=-sanitizer-coverage-stack-depth"
sancov+=" -Cllvm-args=-simplifycfg-branch-fold-threshold=0"
sancov+=" --cfg fuzzing -Cdebug-assertions"

# Runs the built fuzz binaries of the crate in folder `dir`: folder, binaries' folder, targets.
run_targets() {
  local dir="$1" bin_dir="$2"
  shift 2
  cd "$root/$dir"
  mkdir -p target
  for target in "$@"; do
    # The corpus grows in corpus/ (not committed); seeds/ holds committed starting inputs
    # (valid blobs, logs, networks, plans), so every run starts past the easy errors.
    local seeds="seeds/$target"
    [ -d "$seeds" ] || seeds="$root/filter-core/fuzz/seeds/$target"
    local corpora=("corpus/$target")
    mkdir -p "${corpora[0]}" "artifacts/$target"
    [ -d "$seeds" ] && corpora+=("$seeds")
    if ! "$bin_dir/$target" "${corpora[@]}" -max_total_time="$secs" -rss_limit_mb=2048 \
        -artifact_prefix="artifacts/$target/" > "target/fuzz-$target.log" 2>&1; then
      tail -n 30 "target/fuzz-$target.log"
      echo "fuzz: $target failed (log: $dir/target/fuzz-$target.log)" >&2
      exit 1
    fi
    echo "$dir/$target: $(tail -n 1 "target/fuzz-$target.log")"
  done
}

# Builds with cargo, its output in `log`; on failure prints its end and exits.
build() {
  local log="$1"
  shift
  mkdir -p "$(dirname "$log")"
  if ! "$@" > "$log" 2>&1; then
    tail -n 30 "$log"
    echo "fuzz: the build failed (log: $log)" >&2
    exit 1
  fi
}

all_std=(candump_log dbc_import plan_parse)
if [ "${FUZZ_SMOKE:-0}" = 1 ]; then
  bins=()
  for target in blob_parse filter_ops "${all_std[@]}"; do bins+=(--bin "$target"); done
  # --all-features as the test build: the same features, so the same dependency builds.
  SANCOV_FLAGS="$sancov" RUSTC_WORKSPACE_WRAPPER="$root/scripts/sancov-rustc" \
    build "$root/target/fuzz-smoke-build.log" \
    cargo build --manifest-path "$root/Cargo.toml" -p da-fuzz --all-features "${bins[@]}"
  run_targets tests/fuzz "$root/target/debug" blob_parse filter_ops "${all_std[@]}"
  exit 0
fi

# An explicit --target keeps the flags off build scripts and proc-macros (as cargo-fuzz).
triple="$(rustc -vV | sed -n 's/^host: //p')"
# As cargo-fuzz: with several codegen units the sancov pass blocks ThinLTO's inlining.
release=(--release --config 'profile.release.debug="line-tables-only"')
fuzz_rustflags="$sancov -Ccodegen-units=1"

cd "$root/filter-core/fuzz"
RUSTFLAGS="$fuzz_rustflags" build target/fuzz-build.log \
  cargo build --target "$triple" "${release[@]}" --all-features --bin blob_parse --bin filter_ops
run_targets filter-core/fuzz "$root/filter-core/fuzz/target/$triple/release" blob_parse filter_ops

bins=()
for target in "${all_std[@]}"; do bins+=(--bin "$target"); done
RUSTFLAGS="$fuzz_rustflags" build "$root/target/fuzz/build.log" \
  cargo build --manifest-path "$root/Cargo.toml" -p da-fuzz --target "$triple" "${release[@]}" \
  --target-dir "$root/target/fuzz" "${bins[@]}"
run_targets tests/fuzz "$root/target/fuzz/$triple/release" "${all_std[@]}"
