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
//   ground_truth/queries_truth.csv  id,u,v,lat,lon,alt,x_lidar,y_lidar,z_lidar,range_m
//   ground_truth/truth.yaml         T_camera_lidar (4x4), T_enu_lidar (4x4), origin, intrinsics
#include <string>

#include "absl/status/status.h"
#include "core/types.h"

namespace roadcalib {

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
};
absl::Status ValidateSimulatorOptions(const SimulatorOptions& options);

// Writes the bundle and ground_truth/ into out_dir (created if missing).
absl::Status WriteSimulatedSite(const SimulatorOptions& options, const std::string& out_dir);

}  // namespace roadcalib
