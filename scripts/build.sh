#!/usr/bin/env bash
# Installs what is missing (bootstrap.sh) and builds roadcalib incrementally into build/.
# BUILD_DIR, BUILD_TYPE and JOBS override the defaults (build, RelWithDebInfo, 2).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
BUILD_DIR=${BUILD_DIR:-build}
if [ ! -f "$BUILD_DIR/CMakeCache.txt" ]; then
  cmake -S . -B "$BUILD_DIR" -DCMAKE_BUILD_TYPE="${BUILD_TYPE:-RelWithDebInfo}" >/dev/null
fi
# The full log goes to a file; the terminal gets errors only, so that a demo stays readable.
if ! cmake --build "$BUILD_DIR" -j"${JOBS:-2}" >"$BUILD_DIR/build.log" 2>&1; then
  { grep -E -B2 -A6 "error|Error" "$BUILD_DIR/build.log" || tail -50 "$BUILD_DIR/build.log"; } | head -200 || true
  echo "build failed: see $BUILD_DIR/build.log" >&2
  exit 1
fi
