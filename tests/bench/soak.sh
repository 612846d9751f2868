#!/usr/bin/env bash
# The bounded soak in one command (about 70 s after the build): several clients mixing locate,
# read and recalibration calls against the server binary, its RSS sampled, then SIGTERM under
# load. Exit 0 when no call failed, the RSS stayed flat and the server drained cleanly.
set -euo pipefail
cd "$(dirname "$0")/../.."
scripts/build.sh
ROADCALIB_BINARY_DIR="${BUILD_DIR:-build}" "${BUILD_DIR:-build}/bin/soak_bench" "$@" 2>/dev/null
