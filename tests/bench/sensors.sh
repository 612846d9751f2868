#!/usr/bin/env bash
# Other sensors and setups: the ray cast against paper mode (paper_rf) on the benchmark's sites,
# once per variant of the simulated camera, LiDAR, cones, traffic, ground and intrinsics, so that
# a figure tuned to the default sensors shows. Builds, runs two variants at a time, and writes
# docs/sensors-table.md (one summary row a variant) and docs/sensors-runs.md (each run's full
# tables). Extra arguments go to every accuracy_bench run (e.g. --seeds 1,2,3,4).
set -euo pipefail
cd "$(dirname "$0")/../.."
scripts/build.sh
bin="${BUILD_DIR:-build}/bin/accuracy_bench"
work=$(mktemp -d)
pids=()
# On any exit (a failed run, Ctrl-C) stop the runs still going before their files go.
cleanup() {
  if ((${#pids[@]})); then kill "${pids[@]}" 2>/dev/null || true; fi
  wait || true
  rm -rf "$work"
}
trap cleanup EXIT
trap 'exit 130' INT TERM
variants=(
  "default|"
  "8 mm lens (TUM Traffic)|--lens tumtraf8mm"
  "pinhole lens|--lens pinhole"
  "3840x2160 image|--image_width_px 3840 --image_height_px 2160"
  "1280x720 image|--image_width_px 1280 --image_height_px 720"
  "32-beam LiDAR|--lidar_beams 32"
  "128-beam LiDAR|--lidar_beams 128"
  "non-repetitive LiDAR (no rings)|--lidar_pattern non_repetitive"
  "one LiDAR frame|--lidar_frames 1"
  "LiDAR range noise 3 cm|--lidar_range_noise_m 0.03"
  "12 cones|--num_cones 12"
  "48 cones|--num_cones 48"
  "camera 12 m high, 25 deg down|--camera_height_m 12 --camera_pitch_deg 25"
  "20 parked vehicles|--num_vehicles 20"
  "40 parked vehicles|--num_vehicles 40"
  "ground a dome (crests), R 1500 m|--vertical_curve_radius_m 1500"
  "ground a bowl (sags), R 1500 m|--vertical_curve_radius_m -1500"
  "intrinsics from a checkerboard|--checkerboard_corners"
  "2 wrong cone associations|--wrong_associations 2"
)
run() {
  local i=$1 label=${2%%|*} flags=${2#*|}
  # shellcheck disable=SC2086  # the flags are words
  "$bin" --configs raycast,paper_rf --summary_row "$label" --summary_file "$work/$i.row" \
    --markdown "$work/$i.md" $flags "${@:3}" >/dev/null 2>"$work/$i.err" ||
    { echo "variant '$label' failed:" >&2; tail -5 "$work/$i.err" >&2; return 1; }
}
failed=0
for i in "${!variants[@]}"; do
  run "$i" "${variants[$i]}" "$@" &
  pids+=($!)
  if ((${#pids[@]} == 2 || i == ${#variants[@]} - 1)); then
    for p in "${pids[@]}"; do wait "$p" || failed=1; done
    pids=()
    ((failed == 0)) || exit 1
  fi
done
# Assemble both files aside, then move them in: a failure leaves the committed ones as they were.
{
  head -n 2 "$work/0.row"
  for i in "${!variants[@]}"; do tail -n 1 "$work/$i.row"; done
} >"$work/table.md"
{
  echo "# Other sensors and setups: each run's tables"
  echo
  echo "Written by \`tests/bench/sensors.sh\`; the summary is [sensors-table.md](sensors-table.md)."
  for i in "${!variants[@]}"; do
    label=${variants[$i]%%|*}
    flags=${variants[$i]#*|}
    echo
    echo "## ${label}"
    echo
    echo "\`accuracy_bench --configs raycast,paper_rf${flags:+ ${flags}}\`"
    echo
    sed 's/^### /### '"${label//\//\\/}"': /' "$work/$i.md"
  done
} >"$work/runs.md"
mv "$work/table.md" docs/sensors-table.md
mv "$work/runs.md" docs/sensors-runs.md
cat docs/sensors-table.md
