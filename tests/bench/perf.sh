#!/usr/bin/env bash
# The performance benchmark in one command: builds, then measures locating pixels in process
# (against scikit-learn's forest) and over gRPC (against the server's empty health Check), and
# writes docs/performance-table.md. Extra arguments go to perf_bench (e.g. --seconds 5).
set -euo pipefail
cd "$(dirname "$0")/../.."
scripts/build.sh
ROADCALIB_BINARY_DIR="${BUILD_DIR:-build}" "${BUILD_DIR:-build}/bin/perf_bench" \
  --markdown docs/performance-table.md "$@" 2>/dev/null
