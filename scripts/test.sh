#!/usr/bin/env bash
# The project's test command: set-up, the embedded build with -D warnings, clippy, and every
# test (including the QEMU firmware checksum test and the 10,000-case oracle property test),
# then the fuzz smoke. About 15 minutes on a fresh clone of a 2-core machine (README).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh

echo "== dead links in README.md, docs/ and results/README.md"
python3 scripts/check-links.py

echo "== filter-core for thumbv7em-none-eabihf (release, -D warnings)"
RUSTFLAGS="-D warnings" cargo build -p filter-core --target thumbv7em-none-eabihf --release

echo "== clippy of the QEMU firmware (-D warnings)"
(cd filter-core/qemu-firmware && cargo clippy --release -- -D warnings)

echo "== clippy of the CAN node firmware (STM32F405, bxCAN; -D warnings)"
(cd filter-core/can-node && cargo clippy --release -- -D warnings)

# Clippy and the test build in one pass: `cargo clippy` is a check build of the whole
# dependency tree that the test build cannot reuse (5-6 of the command's minutes on 2 cores).
# Here clippy's driver compiles the workspace's own crates in the test build itself, as
# `cargo clippy` runs it (RUSTC_WORKSPACE_WRAPPER, the lint arguments in CLIPPY_ARGS): the
# same lints on the same targets (libraries, binaries, unit and integration tests), failing
# the build on any warning; the dependencies are compiled by rustc once, for the tests.
# The two variables stay set for the test run (or cargo would compile the crates again without
# the driver) and are unset before the fuzz builds.
clippy_driver="$(rustc --print sysroot)/bin/clippy-driver"
if [ -x "$clippy_driver" ]; then
  echo "== clippy (-D warnings) and the test build"
  export RUSTC_WORKSPACE_WRAPPER="$clippy_driver"
  export CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
else
  echo "== clippy (-D warnings)"
  cargo clippy --workspace --all-targets --all-features -- -D warnings
  echo "== the test build"
fi
cargo test --workspace --all-features --no-run

# cargo-nextest (on the machine image; not installed here) runs the tests of all binaries side
# by side, where `cargo test` runs one binary after another; the phase is CPU-bound on 2
# cores (the three QEMU tests and the crash test take 40-65 s each), so it gains little but
# never leaves a core idle. It does not run doc tests, so they run after it.
if cargo nextest --version >/dev/null 2>&1; then
  echo "== tests (cargo nextest) and doc tests"
  cargo nextest run --workspace --all-features --no-fail-fast
  cargo test --workspace --all-features --doc
else
  echo "== cargo test"
  cargo test --workspace --all-features
fi

# The Python package (firmware-sim/python): its extension built in the test profile with the
# test build's package selection and features, so that it reuses the test build's compiled
# crates (only the extension compiles) and clippy's driver lints it (a wheel from
# `pip install firmware-sim/python` is a release build of the same crate), staged beside the
# package's Python sources; then its tests, which also run the test build's firmware-sim.
echo "== the Python package (its extension in the test profile) and its tests (pytest)"
cargo build --quiet --profile test --workspace --all-features --lib
stage=target/python-test
rm -rf "$stage" && mkdir -p "$stage"
cp -r firmware-sim/python/python/dafilter "$stage/"
cp target/debug/lib_dafilter.so "$stage/dafilter/_dafilter.abi3.so"
PYTHONPATH="$(pwd)/$stage" FIRMWARE_SIM="$(pwd)/target/debug/firmware-sim" \
  .deps/venv/bin/python -m pytest -q -p no:cacheprovider firmware-sim/python/tests

# A short coverage-guided fuzz of the blob parser, filter call sequences (step budgets
# included), candump logs, DBC networks and sweep plans: libFuzzer, FUZZ_SECONDS per target
# (default 10).
unset RUSTC_WORKSPACE_WRAPPER CLIPPY_ARGS
echo "== fuzz smoke (libFuzzer, ${FUZZ_SECONDS:-10} s per target)"
FUZZ_SMOKE=1 scripts/fuzz.sh "${FUZZ_SECONDS:-10}"
