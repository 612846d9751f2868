#!/usr/bin/env bash
# Every test: C++ unit tests per module, the end-to-end tests against the real server binary,
# and the Python client test. ctest's summary line ends the output.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/build.sh
BUILD_DIR=${BUILD_DIR:-build}
exec ctest --test-dir "$BUILD_DIR" --output-on-failure -j"${JOBS:-2}" "$@"
