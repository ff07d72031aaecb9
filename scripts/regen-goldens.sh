#!/usr/bin/env bash
# Regenerates firmware-sim's closed-loop golden summaries and fixture blobs on purpose.
# Review the diff (git diff firmware-sim/tests) before committing.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
DA_UPDATE_GOLDENS=1 cargo test -p firmware-sim --test regression
git status --short firmware-sim/tests/golden firmware-sim/tests/fixtures
