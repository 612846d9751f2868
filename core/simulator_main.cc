// roadcalib-sim: writes a simulated roadside site bundle with its ground truth.
//
//   roadcalib-sim --out /tmp/site --seed 7 [--checkerboard_corners] [--num_cones 30] ...
//
// Every flag maps to a SimulatorOptions field (core/simulator.h); --help lists them.
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <string>

#include "absl/flags/flag.h"
#include "absl/flags/usage.h"
#include "absl/flags/usage_config.h"
#include "absl/status/statusor.h"
#include "absl/strings/match.h"
#include "absl/strings/str_format.h"
#include "core/command_line.h"
#include "core/simulator.h"

namespace {
const roadcalib::SimulatorOptions kDefaults;
}  // namespace

ABSL_FLAG(std::string, out, "", "Output folder (created if missing). Required.");
ABSL_FLAG(uint64_t, seed, kDefaults.seed, "Seed of the world and of all noise.");
ABSL_FLAG(std::string, site_id, kDefaults.site_id, "Site id, [a-z0-9][a-z0-9_-]{0,62}.");
ABSL_FLAG(std::string, camera_id, kDefaults.camera_id, "Camera id.");
ABSL_FLAG(std::string, lidar_id, kDefaults.lidar_id, "LiDAR id.");
ABSL_FLAG(double, origin_lat, kDefaults.origin.lat_deg, "ENU origin latitude, degrees.");
ABSL_FLAG(double, origin_lon, kDefaults.origin.lon_deg, "ENU origin longitude, degrees.");
ABSL_FLAG(double, origin_h, kDefaults.origin.alt_m, "ENU origin ellipsoidal height, metres.");
ABSL_FLAG(int, image_width, kDefaults.image_width_px, "Image width, pixels.");
ABSL_FLAG(int, image_height, kDefaults.image_height_px, "Image height, pixels.");
ABSL_FLAG(std::string, lens, "wide", "Lens preset: wide, tumtraf8mm or pinhole.");
ABSL_FLAG(int, lidar_beams, kDefaults.lidar_beams, "LiDAR beams (-25..+15 deg, denser at 0).");
ABSL_FLAG(int, lidar_frames, kDefaults.lidar_frames, "Scan frames merged into road.pcd.");
ABSL_FLAG(std::string, lidar_pattern, "spinning",
          "LiDAR scan pattern: spinning (rings of fixed beams) or non_repetitive (Livox-like: "
          "every ray in its own direction, the same rays a frame).");
ABSL_FLAG(double, lidar_range_noise_m, kDefaults.lidar_range_noise_m,
          "LiDAR range noise sigma, metres.");
ABSL_FLAG(double, lidar_max_range_m, kDefaults.lidar_max_range_m, "LiDAR max range, metres.");
ABSL_FLAG(double, lidar_height_m, kDefaults.lidar_height_m,
          "LiDAR height above the road; 0 = random 5.2-7.8 m.");
ABSL_FLAG(double, camera_height_m, kDefaults.camera_height_m,
          "Camera height above the road; 0 = random 6-9 m.");
ABSL_FLAG(double, camera_pitch_deg, kDefaults.camera_pitch_deg,
          "Camera pitch below the horizon; 0 = random 8-20 deg.");
ABSL_FLAG(double, arm_length_m, kDefaults.arm_length_m, "Length of each road arm, metres.");
ABSL_FLAG(int, num_vehicles, kDefaults.num_vehicles, "Parked vehicles.");
ABSL_FLAG(int, num_bushes, kDefaults.num_bushes, "Bushes off the road.");
ABSL_FLAG(int, num_cones, kDefaults.num_cones, "Calibrator cones (>= 6).");
ABSL_FLAG(double, cone_pixel_noise_px, kDefaults.cone_pixel_noise_px,
          "Cone pixel noise sigma per axis, pixels.");
ABSL_FLAG(double, cone_lidar_noise_m, kDefaults.cone_lidar_noise_m,
          "Cone LiDAR noise sigma per axis, metres.");
ABSL_FLAG(double, vertical_curve_radius_m, kDefaults.vertical_curve_radius_m,
          "Vertical curve centred on the crossing, metres: > 0 a dome (crests), < 0 a bowl "
          "(sags) of that radius (0: none; |R| >= 1000).");
ABSL_FLAG(uint64_t, cone_noise_seed, kDefaults.cone_noise_seed,
          "Seed of the cones' measurement noise alone (0: from --seed): the same site with "
          "another draw of the cones' pixel and LiDAR noise.");
ABSL_FLAG(int, wrong_associations, kDefaults.wrong_associations,
          "Cone rows carrying another cone's pixel.");
ABSL_FLAG(int, num_control_points, kDefaults.num_control_points, "RTK control points (>= 4).");
ABSL_FLAG(double, survey_noise_m, kDefaults.survey_noise_m,
          "Horizontal survey sigma per axis, metres (vertical: 1.5x).");
ABSL_FLAG(double, control_point_lidar_noise_m, kDefaults.control_point_lidar_noise_m,
          "Noise of the control points' LiDAR-frame coordinates, metres.");
ABSL_FLAG(int, num_queries, kDefaults.num_queries, "Query pixels on the visible road.");
ABSL_FLAG(double, sidewalk_query_fraction, kDefaults.sidewalk_query_fraction,
          "Share of the queries on sidewalks.");
ABSL_FLAG(bool, checkerboard_corners, kDefaults.checkerboard_corners,
          "Write checkerboard corners (board.yaml + corners.yaml) instead of intrinsics.yaml.");
ABSL_FLAG(int, checkerboard_views, kDefaults.checkerboard_views, "Checkerboard views.");
ABSL_FLAG(double, checkerboard_noise_px, kDefaults.checkerboard_noise_px,
          "Checkerboard corner noise sigma per axis, pixels.");

int main(int argc, char** argv) {
  // --help lists the flags of the file named after the program by default; ours is
  // simulator_main.cc, so say which file holds the tool's flags.
  absl::FlagsUsageConfig usage_config;
  usage_config.contains_help_flags = [](absl::string_view file) {
    return absl::EndsWith(file, "simulator_main.cc");
  };
  usage_config.contains_helpshort_flags = usage_config.contains_help_flags;
  absl::SetFlagsUsageConfig(usage_config);
  absl::SetProgramUsageMessage(
      "Writes a simulated roadside site bundle (site.yaml, cameras/, lidars/, pairs/, queries/) "
      "and its ground truth (ground_truth/) into --out.\n"
      "Usage: roadcalib-sim --out DIR [--seed N] [--checkerboard_corners] [flags]");
  roadcalib::ParseCommandLine(argc, argv);

  const std::string out = absl::GetFlag(FLAGS_out);
  if (out.empty()) {
    std::fprintf(stderr, "roadcalib-sim: --out is required (see --help)\n");
    return 2;
  }
  roadcalib::SimulatorOptions options;
  options.seed = absl::GetFlag(FLAGS_seed);
  options.site_id = absl::GetFlag(FLAGS_site_id);
  options.camera_id = absl::GetFlag(FLAGS_camera_id);
  options.lidar_id = absl::GetFlag(FLAGS_lidar_id);
  options.origin = {absl::GetFlag(FLAGS_origin_lat), absl::GetFlag(FLAGS_origin_lon),
                    absl::GetFlag(FLAGS_origin_h)};
  options.image_width_px = absl::GetFlag(FLAGS_image_width);
  options.image_height_px = absl::GetFlag(FLAGS_image_height);
  absl::StatusOr<roadcalib::LensPreset> lens =
      roadcalib::ParseLensPreset(absl::GetFlag(FLAGS_lens));
  if (!lens.ok()) {
    std::fprintf(stderr, "roadcalib-sim: %s\n", std::string(lens.status().message()).c_str());
    return 2;
  }
  options.lens = *lens;
  options.lidar_beams = absl::GetFlag(FLAGS_lidar_beams);
  options.lidar_frames = absl::GetFlag(FLAGS_lidar_frames);
  absl::StatusOr<roadcalib::LidarPattern> pattern =
      roadcalib::ParseLidarPattern(absl::GetFlag(FLAGS_lidar_pattern));
  if (!pattern.ok()) {
    std::fprintf(stderr, "roadcalib-sim: %s\n", std::string(pattern.status().message()).c_str());
    return 2;
  }
  options.lidar_pattern = *pattern;
  options.lidar_range_noise_m = absl::GetFlag(FLAGS_lidar_range_noise_m);
  options.lidar_max_range_m = absl::GetFlag(FLAGS_lidar_max_range_m);
  options.lidar_height_m = absl::GetFlag(FLAGS_lidar_height_m);
  options.camera_height_m = absl::GetFlag(FLAGS_camera_height_m);
  options.camera_pitch_deg = absl::GetFlag(FLAGS_camera_pitch_deg);
  options.arm_length_m = absl::GetFlag(FLAGS_arm_length_m);
  options.num_vehicles = absl::GetFlag(FLAGS_num_vehicles);
  options.num_bushes = absl::GetFlag(FLAGS_num_bushes);
  options.num_cones = absl::GetFlag(FLAGS_num_cones);
  options.cone_pixel_noise_px = absl::GetFlag(FLAGS_cone_pixel_noise_px);
  options.cone_lidar_noise_m = absl::GetFlag(FLAGS_cone_lidar_noise_m);
  options.wrong_associations = absl::GetFlag(FLAGS_wrong_associations);
  options.cone_noise_seed = absl::GetFlag(FLAGS_cone_noise_seed);
  options.vertical_curve_radius_m = absl::GetFlag(FLAGS_vertical_curve_radius_m);
  options.num_control_points = absl::GetFlag(FLAGS_num_control_points);
  options.survey_noise_m = absl::GetFlag(FLAGS_survey_noise_m);
  options.control_point_lidar_noise_m = absl::GetFlag(FLAGS_control_point_lidar_noise_m);
  options.num_queries = absl::GetFlag(FLAGS_num_queries);
  options.sidewalk_query_fraction = absl::GetFlag(FLAGS_sidewalk_query_fraction);
  options.checkerboard_corners = absl::GetFlag(FLAGS_checkerboard_corners);
  options.checkerboard_views = absl::GetFlag(FLAGS_checkerboard_views);
  options.checkerboard_noise_px = absl::GetFlag(FLAGS_checkerboard_noise_px);

  if (absl::Status s = roadcalib::ValidateSimulatorOptions(options); !s.ok()) {
    std::fprintf(stderr, "roadcalib-sim: %s\n", std::string(s.message()).c_str());
    return 2;
  }
  const auto start = std::chrono::steady_clock::now();
  roadcalib::SimulatedSiteSummary summary;
  if (absl::Status s = roadcalib::WriteSimulatedSite(options, out, &summary); !s.ok()) {
    std::fprintf(stderr, "roadcalib-sim: %s\n", s.ToString().c_str());
    return 1;
  }
  const double seconds =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  std::printf(
      "%s",
      absl::StrFormat(
          "wrote %s (site %s, seed %d) in %.2f s, %.2f MB\n"
          "  roads: crossing %.1f deg, widths %.1f m / %.1f m, kerb %.3f m\n"
          "  camera %.2f m above the road, pitch %.1f deg down; LiDAR %.2f m, pitch %.1f deg; "
          "%.2f m apart\n"
          "  scan: %d points; cones: %d (%d wrong), %.1f-%.1f m from the camera; "
          "control points: %d\n"
          "  queries: %d (%d on sidewalks), %.1f-%.1f m from the LiDAR\n",
          out, options.site_id, options.seed, seconds, summary.bytes_written / 1e6,
          summary.crossing_angle_deg, summary.road_width_a_m, summary.road_width_b_m,
          summary.kerb_height_m, summary.camera_height_m, summary.camera_pitch_deg,
          summary.lidar_height_m, summary.lidar_pitch_deg, summary.camera_lidar_distance_m,
          summary.lidar_points, summary.cones, summary.wrong_associations,
          summary.cone_camera_range_min_m, summary.cone_camera_range_max_m, summary.control_points,
          summary.queries, summary.sidewalk_queries, summary.query_range_min_m,
          summary.query_range_max_m)
          .c_str());
  return 0;
}
