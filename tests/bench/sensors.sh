#!/usr/bin/env bash
# Other sensors and setups: the ray cast against paper mode (paper_rf) on the benchmark's sites,
# once per variant of the simulated camera, LiDAR, cones, traffic, road profile and intrinsics, so
# that a figure
# tuned to the default sensors shows. Builds, runs two variants at a time, and writes
# docs/sensors-table.md. Extra arguments go to every accuracy_bench run (e.g. --seeds 1,2,3,4).
set -euo pipefail
cd "$(dirname "$0")/../.."
scripts/build.sh
bin="${BUILD_DIR:-build}/bin/accuracy_bench"
out=docs/sensors-table.md
rows=$(mktemp -d)
trap 'rm -rf "$rows"' EXIT
variants=(
  "default|"
  "8 mm lens (TUM Traffic)|--lens tumtraf8mm"
  "pinhole lens|--lens pinhole"
  "3840x2160 image|--image_width_px 3840 --image_height_px 2160"
  "1280x720 image|--image_width_px 1280 --image_height_px 720"
  "32-beam LiDAR|--lidar_beams 32"
  "128-beam LiDAR|--lidar_beams 128"
  "one LiDAR frame|--lidar_frames 1"
  "LiDAR range noise 3 cm|--lidar_range_noise_m 0.03"
  "12 cones|--num_cones 12"
  "48 cones|--num_cones 48"
  "camera 12 m high, 25 deg down|--camera_height_m 12 --camera_pitch_deg 25"
  "20 parked vehicles|--num_vehicles 20"
  "40 parked vehicles|--num_vehicles 40"
  "crest through the crossing, R 1500 m|--vertical_curve_radius_m 1500"
  "sag through the crossing, R 1500 m|--vertical_curve_radius_m -1500"
  "intrinsics from a checkerboard|--checkerboard_corners"
  "2 wrong cone associations|--wrong_associations 2"
)
run() {
  local i=$1 label=${2%%|*} flags=${2#*|}
  # shellcheck disable=SC2086  # the flags are words
  "$bin" --configs raycast,paper_rf --summary_row "$label" --summary_file "$rows/$i" \
    $flags "${@:3}" >/dev/null 2>"$rows/$i.err" || { cat "$rows/$i.err" >&2; return 1; }
}
pids=()
for i in "${!variants[@]}"; do
  run "$i" "${variants[$i]}" "$@" &
  pids+=($!)
  if (( ${#pids[@]} == 2 || i == ${#variants[@]} - 1 )); then
    for p in "${pids[@]}"; do wait "$p"; done
    pids=()
  fi
done
{
  echo "| variant | raycast mean / p95 m | paper_rf mean / p95 m | ratio | within bound | > 1 m uncovered | held-out raycast | held-out paper_rf | ratio | within bound | > 1 m uncovered |"
  echo "|---|---|---|---|---|---|---|---|---|---|---|"
  for i in "${!variants[@]}"; do cat "$rows/$i"; done
} > "$out"
cat "$out"
