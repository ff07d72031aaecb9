#!/usr/bin/env bash
# The Python package's speed: ticks per second of `firmware-sim run` and of the dafilter
# environment stepping the same blob's actor in process, back to back, then the GIL released
# (two threads) and a vector environment of 1 and 2 copies. Both release builds. Extra
# arguments go to scripts/python-bench.py (--help). Results: bench-out/python.json.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --quiet -p firmware-sim
.deps/venv/bin/pip install -q --disable-pip-version-check firmware-sim/python
.deps/venv/bin/python scripts/python-bench.py "$@"
