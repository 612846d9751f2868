#!/usr/bin/env bash
# The accuracy benchmark in one command: builds, runs the chain on simulated sites for every
# mapper method and for paper mode, prints the tables, and writes docs/accuracy-table.md and the
# error-vs-distance plot docs/accuracy-vs-range.svg. Extra arguments go to accuracy_bench
# (e.g. --seeds 1,2,3,4 --holdout_seeds 101).
set -euo pipefail
cd "$(dirname "$0")/../.."
scripts/build.sh
"${BUILD_DIR:-build}/bin/accuracy_bench" --markdown docs/accuracy-table.md \
  --svg docs/accuracy-vs-range.svg "$@" 2>/dev/null
