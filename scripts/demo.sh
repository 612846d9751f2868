#!/usr/bin/env bash
# The main job: install, build, start the server on loopback with a local registry, calibrate a
# simulated intersection (the project's own digital twin, generated on the fly with its ground
# truth) through the roadcalib CLI, and print the figures: reprojection error, road fit residual,
# and the pixel -> WGS84 error against ground truth.
#   scripts/demo.sh                 runs the demo, then stops the server cleanly
#   scripts/demo.sh --keep-running  leaves the server running and says how to query it
#   SEED=5 MAPPER=random_forest scripts/demo.sh    another site, another mapper
set -euo pipefail
cd "$(dirname "$0")/.."
KEEP=0
[ "${1:-}" = "--keep-running" ] && KEEP=1
scripts/build.sh
BIN=${BUILD_DIR:-build}/bin
RUN=demo-run
SEED=${SEED:-2026}
MAPPER=${MAPPER:-raycast}
rm -rf "$RUN"
mkdir -p "$RUN"

echo "== generating a simulated site (seed $SEED) into $RUN/bundle"
"$BIN/roadcalib-sim" --seed "$SEED" --site_id demo-site --out "$RUN/bundle"

echo "== starting roadcalib-server (registry $RUN/registry)"
"$BIN/roadcalib-server" --listen 127.0.0.1:0 --registry "$RUN/registry" \
  --port_file "$RUN/port" 2>"$RUN/server.log" &
SERVER_PID=$!
stop_server() {
  if kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -TERM "$SERVER_PID"
    wait "$SERVER_PID" || true
  fi
}
trap 'stop_server' EXIT
trap 'exit 130' INT TERM
for _ in $(seq 1 200); do
  [ -s "$RUN/port" ] && break
  sleep 0.05
done
if [ ! -s "$RUN/port" ]; then
  echo "the server did not start; its log:" >&2
  tail -20 "$RUN/server.log" >&2
  exit 1
fi
ADDR="127.0.0.1:$(cat "$RUN/port")"
echo "   serving on $ADDR (pid $SERVER_PID)"

echo "== roadcalib calibrate --server $ADDR --bundle $RUN/bundle --mapper $MAPPER"
"$BIN/roadcalib" calibrate --server "$ADDR" --bundle "$RUN/bundle" --mapper "$MAPPER"

echo "== roadcalib locate (the bundle's query pixels) -> $RUN/answers.csv"
"$BIN/roadcalib" locate --server "$ADDR" --site demo-site --camera cam-1 \
  --pixels "$RUN/bundle/queries/cam-1.csv" --out "$RUN/answers.csv"
head -4 "$RUN/answers.csv"

echo "== pixel -> WGS84 error against the simulator's ground truth"
"$BIN/roadcalib" compare --answers "$RUN/answers.csv" \
  --truth "$RUN/bundle/ground_truth/queries_truth.csv"

echo "== roadcalib show --site demo-site"
"$BIN/roadcalib" show --server "$ADDR" --site demo-site

if [ "$KEEP" = 1 ]; then
  trap - EXIT
  cat <<TXT
== the server keeps running on $ADDR (pid $SERVER_PID, log $RUN/server.log). Query it with:
   $BIN/roadcalib locate --server $ADDR --site demo-site --camera cam-1 --pixels FILE.csv
   PYTHONPATH=build/python /usr/bin/python3 -c "import roadcalib; print(roadcalib.Client('$ADDR').pixel_to_wgs84('demo-site','cam-1',[(960,900)]))"
   Stop it with: kill -TERM $SERVER_PID
TXT
else
  stop_server
  echo "== server stopped cleanly (log: $RUN/server.log). Run with --keep-running to query it."
fi
