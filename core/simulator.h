#pragma once
// Digital twin of a roadside site: a seeded, deterministic generator of site bundles
// (../shared/docs/site-bundle.md) with their ground truth.
//
// The world: an intersection of two roads with a crowned, graded carriageway, raised kerbs and
// sidewalks, parked vehicles and poles; a LiDAR and a camera on separate poles several metres up;
// a multi-beam scan with range noise, several frames merged; calibrator cones with noisy LiDAR and
// pixel measurements (optionally a few wrong associations); RTK control points with survey noise;
// a real wide lens's distortion. Query pixels are sampled on the visible road with occlusion
// checked, and their true positions written to ground_truth/.
//
// Output folder layout: the bundle itself, plus
//   ground_truth/queries_truth.csv  id,u,v,lat,lon,alt,x_lidar,y_lidar,z_lidar,range_m,surface,
//                                   camera_range_m,e,n,up,lidar_points_1m
//       range_m from the LiDAR, camera_range_m from the camera centre (both 3-D, metres);
//       surface = carriageway | sidewalk; e,n,up the true ENU point; lidar_points_1m the number of
//       scan returns within 1 m horizontally and 0.3 m vertically of it (0 = a hole in the scan).
//   ground_truth/cones_truth.csv    id,x,y,z,u,v,wrong,pixel_of: the exact LiDAR-frame point and
//       exact pixel of each cone; wrong = 1 when the bundle's row carries the pixel of cone
//       `pixel_of` instead of its own.
//   ground_truth/control_points_truth.csv  id,x,y,z,lat,lon,alt,e,n,up: exact, noise-free.
//   ground_truth/truth.yaml         simple YAML text:
//       T_camera_lidar, T_enu_lidar, T_enu_camera: 4x4 as a list of 4 rows (T_a_b maps b -> a);
//       origin {lat, lon, h}; camera_id, lidar_id; intrinsics {image_width, image_height,
//       camera_matrix (9, row-major), distortion_coefficients (5), max_undistorted_radius};
//       wrong_cone_associations: [ids]; wrong_cone_pixel_sources: {id: source id};
//       checkerboard_views: per view [rx, ry, rz, tx, ty, tz] (OpenCV rvec/tvec, board ->
//       camera) when checkerboard_corners is set; world: figures of the generated world.
// Camera and LiDAR ids default to cam-1 and lidar-1. With checkerboard_corners the camera folder
// holds checkerboard/ and a stale intrinsics.yaml there is removed (and vice versa), so that the
// bundle is never ambiguous.
//
// The ground truth is computed here independently of the modules it tests (own projection with
// OpenCV's distortion model, GeographicLib's LocalCartesian, own PCD writer), so that a bug in
// those modules cannot hide itself in its own ground truth.
#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/types.h"

namespace roadcalib {

// Lenses of real cameras. kWide: a ~95 degree horizontal field of view surveillance lens
// (fx = 0.62 * width, k1 = -0.32, k2 = 0.12, k3 = -0.02, small tangential terms).
// kTumTraf8mm: the TUM Traffic s110 south1 8 mm Basler (fx = 0.73 * width, k1 = -0.17).
// kPinhole: no distortion, fx = 0.7 * width.
enum class LensPreset { kWide, kTumTraf8mm, kPinhole };
std::string_view LensPresetName(LensPreset lens);  // "wide", "tumtraf8mm", "pinhole"
absl::StatusOr<LensPreset> ParseLensPreset(std::string_view name);

// How the LiDAR's rays sweep the scene. kSpinning: a rotating multi-beam LiDAR, lidar_beams fixed
// elevations, 0.2 degree azimuth steps, so its returns lie on rings. kNonRepetitive: a
// prism-scanning or solid-state LiDAR (Livox-like) whose rays never repeat: every ray's azimuth
// is drawn uniformly over 360 degrees and its elevation from the same density as the spinning
// beams' (lidar_beams only sets the rays a frame), so the returns cover the road without rings.
enum class LidarPattern { kSpinning, kNonRepetitive };
std::string_view LidarPatternName(LidarPattern pattern);  // "spinning", "non_repetitive"
absl::StatusOr<LidarPattern> ParseLidarPattern(std::string_view name);

struct SimulatorOptions {
  uint64_t seed = 1;
  std::string site_id = "sim-0001";
  GeodeticPoint origin{48.2378, 11.6374, 540.0};
  int image_width_px = 1920;
  int image_height_px = 1080;
  int lidar_beams = 64;
  int lidar_frames = 2;
  double lidar_range_noise_m = 0.02;
  double arm_length_m = 80;  // length of each road arm from the centre
  int num_cones = 24;
  double cone_pixel_noise_px = 0.9;
  double cone_lidar_noise_m = 0.025;
  int wrong_associations = 1;
  int num_control_points = 6;
  double survey_noise_m = 0.01;
  int num_queries = 400;
  int num_vehicles = 6;
  // Write cameras/<id>/checkerboard/ (board.yaml + corners.yaml) instead of intrinsics.yaml.
  bool checkerboard_corners = false;

  // --- Additions beyond the original interface. ---
  std::string camera_id = "cam-1";
  std::string lidar_id = "lidar-1";
  LensPreset lens = LensPreset::kWide;
  double lidar_max_range_m = 200;
  LidarPattern lidar_pattern = LidarPattern::kSpinning;
  // Per-axis noise of the control points' LiDAR-frame coordinates (picked in the scan).
  double control_point_lidar_noise_m = 0.015;
  // Share of the queries placed on sidewalks (flagged surface=sidewalk in the truth).
  double sidewalk_query_fraction = 0.1;
  int num_bushes = 4;
  int checkerboard_views = 12;
  double checkerboard_noise_px = 0.2;
  // Pose overrides; 0 = drawn from the seed (camera 6-9 m, pitch 8-20 deg down; LiDAR 5.2-7.8 m),
  // heights above the road edge level below the sensor.
  double camera_height_m = 0;
  double camera_pitch_deg = 0;
  double lidar_height_m = 0;
  // Seed of the cones' measurement noise alone (0: drawn from `seed`, with the rest of the
  // cones). Another value redraws the cones' pixel and LiDAR noise of the same site, so that a
  // benchmark can average over noise draws without changing the world, the cones' places, the
  // wrong associations or the queries.
  uint64_t cone_noise_seed = 0;
  // A vertical curve centred on the crossing, bending all the ground alike (0: none, the base is
  // a plane). > 0: a dome (each road over a crest) of this radius, metres: the ground falls by
  // d^2 / (2 R) at d metres from the crossing's centre; < 0: a bowl (a sag) of radius |R|.
  // |R| >= 1000, so that the sensors see past the crest and no beam meets a bowl's rim in the sky.
  double vertical_curve_radius_m = 0;
};
absl::Status ValidateSimulatorOptions(const SimulatorOptions& options);

// Figures of a generated site, for the command line and the benchmarks.
struct SimulatedSiteSummary {
  double camera_height_m = 0;   // above the road edge level below the camera
  double lidar_height_m = 0;    // above the road edge level below the LiDAR
  double camera_pitch_deg = 0;  // optical axis below the horizon
  double lidar_pitch_deg = 0;   // LiDAR x axis below the horizon
  double camera_lidar_distance_m = 0;
  double crossing_angle_deg = 0;
  double road_width_a_m = 0;  // the road the camera looks along
  double road_width_b_m = 0;
  double kerb_height_m = 0;
  int64_t lidar_points = 0;
  int cones = 0;
  int wrong_associations = 0;
  int control_points = 0;
  int queries = 0;  // produced (may be fewer than requested when the view is crowded)
  int sidewalk_queries = 0;
  double query_range_min_m = 0;  // from the LiDAR
  double query_range_max_m = 0;
  double cone_camera_range_min_m = 0;
  double cone_camera_range_max_m = 0;
  int64_t bytes_written = 0;
};

// Writes the bundle and ground_truth/ into out_dir (created if missing).
absl::Status WriteSimulatedSite(const SimulatorOptions& options, const std::string& out_dir,
                                SimulatedSiteSummary* summary = nullptr);

// The true ground of the world that WriteSimulatedSite builds for `options` (it depends only on
// the seed and the world's options, not on the counts of cones, queries, ...): ENU height and
// surface class ("carriageway", "sidewalk", "off_road") at ENU (east, north) metres. For tests.
struct SimulatedGroundPoint {
  double up_m = 0;
  std::string surface;
};
absl::StatusOr<std::vector<SimulatedGroundPoint>> SimulatedGround(
    const SimulatorOptions& options, const std::vector<Eigen::Vector2d>& east_north_m);

// What the simulator's ray march assumes of that ground, so that a test can check it: over a
// horizontal run of r metres within `radius_m` of the crossing's centre (ENU east, north), the
// ground rises by at most slope_bound * r, plus kerb_m where the run crosses a kerb line. A bound
// too small would let a step skip a crossing and lose a return. For tests.
struct SimulatedGroundBound {
  double slope_bound = 0;  // rise over run
  double kerb_m = 0;
  Eigen::Vector2d centre_en_m = Eigen::Vector2d::Zero();
  double radius_m = 0;
};
absl::StatusOr<SimulatedGroundBound> SimulatedGroundSlopeBound(const SimulatorOptions& options);

}  // namespace roadcalib
