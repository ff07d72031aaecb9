#!/usr/bin/env bash
# The main job: set-up, a release build of firmware-sim, and a closed-loop run (plant -> CAN
# bus -> filter-core -> actuators). Without arguments: the shipped default model on
# HalfCheetah over the default CAN preset, with a plot. Arguments go to `firmware-sim run`
# (see `target/release/firmware-sim run --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --quiet -p firmware-sim
if [ $# -eq 0 ]; then
  set -- --plot
fi
exec target/release/firmware-sim run "$@"
