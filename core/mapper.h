#pragma once
// Pixel -> LiDAR-frame road point (the paper's step 5, and the project's exact ray cast).
//
// kRayCast (default): undistort the pixel to convergence, cast its ray through T_camera_lidar and
// intersect it with the fitted road surface. kRandomForest / kDecisionTree (paper): up-sample the
// road surface, project it into the image (points behind the camera or past the distortion's
// monotonic radius are rejected, a z-buffer keeps the nearest point per pixel) to get pixel-point
// pairs, and learn (u, v) -> (x, y, z) with OpenCV ml, one model per output axis. A share of the
// pairs is held out and the hold-out error reported.
// A MapperModel is self-contained: it holds copies of the intrinsics, extrinsics and road model it
// was built from. Units: pixels in, LiDAR-frame metres out.
#include <limits>
#include <memory>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/road.h"
#include "core/types.h"

namespace roadcalib {

enum class MapperMethod { kRayCast, kRandomForest, kDecisionTree };
std::string_view MapperMethodName(MapperMethod method);  // "raycast", "random_forest", ...
absl::StatusOr<MapperMethod> ParseMapperMethod(std::string_view name);

struct MapperOptions {
  MapperMethod method = MapperMethod::kRayCast;
  // Learned methods: surface up-sampling spacing (paper: 1 cm) and training size.
  // Defaults keep a random forest for a 1920 x 1080 camera at ~5 s of training on one core and
  // ~50 MB of model text (three models of 10 trees), at a few centimetres of mean error within
  // 40 m: time grows with pairs x trees and the text with the leaves, i.e. with
  // pairs / min_sample_count x trees. More pairs, trees or smaller leaves buy little accuracy on a
  // smooth pixel -> ground mapping; the ray cast is exact anyway.
  double upsample_spacing_m = 0.01;
  int64_t max_training_pairs = 100000;
  double holdout_fraction = 0.1;
  int forest_trees = 10;
  int max_depth = 20;
  int min_sample_count = 20;
  uint64_t seed = 1;
  double max_range_m = 200;  // road points farther from the camera give no pairs
};
absl::Status ValidateMapperOptions(const MapperOptions& options);

struct MapperReport {
  int64_t pairs = 0;  // pixel-point pairs after the z-buffer
  int64_t train_pairs = 0;
  int64_t holdout_pairs = 0;
  int64_t rejected_behind_camera = 0;
  int64_t rejected_past_distortion_radius = 0;
  int64_t upsampled_points = 0;        // surface points generated (culled cells included)
  int64_t rejected_outside_image = 0;  // projected outside the image
  int64_t rejected_beyond_range = 0;   // farther than max_range_m from the camera
  double train_seconds = 0;            // fitting the three ml models
  // Distance between the prediction and the held-out pair's point, metres (3-D).
  double holdout_mean_error_m = 0;
  double holdout_p95_error_m = 0;
  double holdout_max_error_m = 0;
};

struct MapperModel {
  MapperMethod method = MapperMethod::kRayCast;
  CameraIntrinsics intrinsics;
  Eigen::Isometry3d T_camera_lidar = Eigen::Isometry3d::Identity();
  RoadModel road;
  // Learned methods: OpenCV ml models as FileStorage YAML text, for the x, y and z outputs.
  std::vector<std::string> ml_models;
  // Learned methods: which blocks of coverage_block_px x coverage_block_px pixels held pairs.
  int coverage_block_px = 8;
  int coverage_cols = 0;
  int coverage_rows = 0;
  std::vector<uint8_t> coverage;  // row-major, 1 = pairs seen
  MapperReport report;
};

absl::StatusOr<MapperModel> TrainMapper(const CameraIntrinsics& intrinsics,
                                        const Eigen::Isometry3d& T_camera_lidar,
                                        const RoadModel& road, const MapperOptions& options);

enum class LocateStatus {
  kOk,
  kInvalidPixel,     // NaN or Inf
  kOutsideImage,
  kUndistortFailed,  // the distortion model does not invert there
  kAboveHorizon,     // the ray never reaches the ground
  kOffRoad,          // the ray meets no fitted road (or the learned model has no data there)
};
std::string_view LocateStatusName(LocateStatus status);  // "ok", "outside_image", ...

struct PixelLocation {
  LocateStatus status = LocateStatus::kOffRoad;
  Eigen::Vector3d p_lidar_m = Eigen::Vector3d::Zero();
  double range_m = 0;          // distance from the LiDAR origin
  bool extrapolated = false;   // the answer lies over a filled hole of the road model
};

// Thread-safe: Locate() may be called concurrently.
class PixelLocator {
 public:
  virtual ~PixelLocator() = default;
  static absl::StatusOr<std::unique_ptr<PixelLocator>> Create(const MapperModel& model);
  virtual PixelLocation Locate(const Eigen::Vector2d& pixel_px) const = 0;
};

// Why ProjectToPixels dropped points.
struct ProjectionCounts {
  int64_t non_finite = 0;
  int64_t behind_camera = 0;
  int64_t past_distortion_radius = 0;  // would fold back into the image
  int64_t outside_image = 0;
  int64_t beyond_range = 0;  // farther than max_range_m from the camera
  int64_t occluded = 0;      // keep_nearest_per_pixel: a nearer point took the pixel
};

// LiDAR-frame points -> (raw pixel, point) pairs under the same rules as the learned mappers'
// training: points behind the camera, past the distortion's monotonic radius, outside the image or
// beyond max_range_m from the camera are dropped. keep_nearest_per_pixel: a z-buffer keeps the
// point nearest to the camera per pixel (pixel (round(u), round(v))), and pairs come out in pixel
// row-major order; otherwise in input order. `counts` (optional) receives the rejections.
absl::StatusOr<std::vector<std::pair<Eigen::Vector2d, Eigen::Vector3d>>> ProjectToPixels(
    const CameraIntrinsics& intrinsics, const Eigen::Isometry3d& T_camera_lidar,
    const std::vector<Eigen::Vector3d>& points_lidar_m, bool keep_nearest_per_pixel,
    double max_range_m = std::numeric_limits<double>::infinity(),
    ProjectionCounts* counts = nullptr);

}  // namespace roadcalib
