#pragma once
// Pixel -> LiDAR-frame road point (the paper's step 5, and the project's exact ray cast).
//
// kRayCast (default): undistort the pixel to convergence, cast its ray through T_camera_lidar and
// intersect it with the fitted road surface. kRandomForest / kDecisionTree (paper): up-sample the
// road surface, project it into the image (points behind the camera or past the distortion's
// monotonic radius are rejected, a z-buffer keeps the nearest point per pixel) to get pixel-point
// pairs, and learn (u, v) -> (x, y, z) with a multi-output CART forest or tree (core/forest.h,
// scikit-learn's algorithm). A share of the pairs is held out and the hold-out error reported. A
// learned model answers only inside its domain, the projected road: blocks of pixels that received
// a training pair or lie under a road cell's projected quad (a cell within max_range_m in part);
// elsewhere kOffRoad (a sky pixel too: a learned model casts no ray to call it kAboveHorizon).
// A MapperModel is self-contained: it holds copies of the intrinsics, extrinsics and road model it
// was built from. Units: pixels in, LiDAR-frame metres out.
#include <cstdint>
#include <functional>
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

class CameraModel;  // core/camera.h

enum class MapperMethod { kRayCast, kRandomForest, kDecisionTree };
std::string_view MapperMethodName(MapperMethod method);  // "raycast", "random_forest", ...
absl::StatusOr<MapperMethod> ParseMapperMethod(std::string_view name);

struct MapperOptions {
  MapperMethod method = MapperMethod::kRayCast;
  // Learned methods: surface up-sampling spacing (paper: 1 cm) and training size. The z-buffer
  // keeps one pair per pixel, so a 1920 x 1080 camera gives up to ~1 M pairs. Near the horizon
  // one pixel row spans metres of road, so the learners need fine leaves there; model size grows
  // as pairs / min_samples_leaf x trees x 20 bytes.
  double upsample_spacing_m = 0.01;
  int64_t max_training_pairs = 400000;
  double holdout_fraction = 0.1;
  int forest_trees = 10;
  int max_depth = 40;
  int min_samples_leaf = 2;
  uint64_t seed = 1;
  double max_range_m = 200;  // road points farther from the camera give no pairs
  // Uncertainty: 1-sigma height error assumed over a filled hole (the fit has no returns there to
  // measure it), metres; observed cells use their plane's residual RMS.
  double filled_surface_sigma_m = 0.05;
  // ... growing by this much per metre the cell lies from the data: the slope a surface is
  // carried with away from its returns is uncertain (a road's cross-fall and grade are a few
  // percent and change at crowns, gutters and ramps), so the height error grows with the
  // distance: in a hole sigma = max(region RMS, hypot(filled_surface_sigma_m, filled_slope_sigma *
  // distance)), on an observed cell without returns of its own (between far rings) sigma =
  // max(region RMS, filled_slope_sigma * distance). The distance is to the nearest cell holding
  // road returns (RayHit::return_distance_m), or for a model without a residual map to the
  // nearest observed cell. Near a step (a kerb within two grid cells, or within the distance to the
  // returns: RayHit::step_m) a sigma of the whole step is added in quadrature along the ray (on a
  // kerb's face too, RayHit::dp_dlevel_lidar): which side of it a point lies on is not resolved
  // there, and the 95% bound must reach the other level and that level's own error. A road model
  // stored without its residual map (older registries) has neither the distance to the returns
  // nor the step term: only a hole's sigma grows, from the nearest observed cell.
  double filled_slope_sigma = 0.01;
  // Polled while up-sampling and between trees: true stops training with CANCELLED.
  std::function<bool()> cancelled;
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
  double train_seconds = 0;            // fitting the forest or tree
  int64_t forest_nodes = 0;            // nodes of all trees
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
  // Covariance of T_camera_lidar (ExtrinsicsResult::covariance: [left rotation vector rad, t m]),
  // set by the caller; zero: unknown, and the pose adds nothing to the uncertainty.
  Eigen::Matrix<double, 6, 6> extrinsics_covariance = Eigen::Matrix<double, 6, 6>::Zero();
  double filled_surface_sigma_m = 0.05;  // MapperOptions::filled_surface_sigma_m
  // MapperOptions::filled_slope_sigma; 0 (no growth) is what a model stored without the field
  // reads as: TrainMapper sets it from the options.
  double filled_slope_sigma = 0;
  // Learned methods: RegressionForest::Serialize() bytes (one tree for the decision tree).
  std::string forest_model;
  // Learned methods: which blocks of coverage_block_px x coverage_block_px pixels held pairs.
  int coverage_block_px = 1;
  int coverage_cols = 0;
  int coverage_rows = 0;
  std::vector<uint8_t> coverage;  // row-major, 1 = pairs seen
  MapperReport report;
};

// The version of TrainMapper (the learners' training, the pixel table's build): bumped whenever a
// change makes it give another result for the same inputs and options. A mapper records the
// version that computed it; a server whose version is newer reports it `outdated`, and
// `roadcalib batch` trains it again. (A table of another uncertainty rule, kUncertaintyModel
// below, is not used at all, and its mapper is stale.)
// mapper_test's ItsResultIsPinnedToItsAlgorithmVersion fails when a decision tree's answers move.
inline constexpr int kMapperAlgorithm = 1;

absl::StatusOr<MapperModel> TrainMapper(const CameraIntrinsics& intrinsics,
                                        const Eigen::Isometry3d& T_camera_lidar,
                                        const RoadModel& road, const MapperOptions& options);

// The rule by which the ray cast turns the extrinsics' covariance and the surface's uncertainty
// into a position's covariance, and by which a pixel table decides where it may interpolate. A
// pixel table stores covariances computed by one rule; when the rule changes, this number does,
// and tables of an older rule are not used. 2: a kerb's reach grows with the distance to the
// returns and kerb faces carry the step (2026-12-13); 3: a step's sigma is the whole step, not
// half (2026-12-13, later); 4: a table interpolates a cell only where every whole pixel of it
// agrees with the ray cast, not five points (2026-12-22); 5: a height error moves the hit along
// the more grazing of the patch's and its region's incidence (2026-12-25); tables stored before
// the number existed read as 0.
inline constexpr uint32_t kUncertaintyModel = 5;

enum class LocateStatus {
  kOk,
  kInvalidPixel,  // NaN or Inf
  kOutsideImage,
  kUndistortFailed,  // the distortion model does not invert there
  kAboveHorizon,     // the ray never reaches the ground
  kOffRoad,          // the ray meets no fitted road (or the learned model has no data there)
};
std::string_view LocateStatusName(LocateStatus status);  // "ok", "outside_image", ...

struct PixelLocation {
  LocateStatus status = LocateStatus::kOffRoad;
  Eigen::Vector3d p_lidar_m = Eigen::Vector3d::Zero();
  double range_m = 0;         // distance from the LiDAR origin
  bool extrapolated = false;  // the answer lies over a filled hole of the road model
  // Ray cast: covariance of p_lidar_m (LiDAR frame, m^2) from the extrinsics' covariance and the
  // surface's height uncertainty, propagated through the ray-plane intersection; infinite where
  // the ray grazes the surface. Zero for the learned methods (not estimated).
  Eigen::Matrix3d covariance_lidar_m2 = Eigen::Matrix3d::Zero();
};

enum class ProjectStatus {
  kOk,
  kInvalidPoint,
  kBehindCamera,
  kPastDistortionRadius,
  kOutsideImage
};
std::string_view ProjectStatusName(ProjectStatus status);  // "ok", "behind_camera", ...

struct PointProjection {
  ProjectStatus status = ProjectStatus::kInvalidPoint;
  Eigen::Vector2d pixel_px = Eigen::Vector2d::Zero();  // raw image
  double depth_m = 0;                                  // camera-frame z
};

// Thread-safe: Locate() and Project() may be called concurrently.
class PixelLocator {
 public:
  virtual ~PixelLocator() = default;
  static absl::StatusOr<std::unique_ptr<PixelLocator>> Create(const MapperModel& model);
  virtual PixelLocation Locate(const Eigen::Vector2d& pixel_px) const = 0;
  // The inverse, through the same intrinsics and T_camera_lidar: a LiDAR-frame point to its raw
  // pixel (points past the lens model's monotonic radius are refused, as in training).
  virtual PointProjection Project(const Eigen::Vector3d& p_lidar_m) const;
  PixelLocator(const PixelLocator&) = delete;
  PixelLocator& operator=(const PixelLocator&) = delete;

 protected:
  PixelLocator(const CameraModel* camera, const Eigen::Isometry3d& T_camera_lidar)
      : projection_camera_(camera), T_camera_lidar_(T_camera_lidar) {}
  PixelLocator() = default;  // a subclass that overrides Project()

 private:
  const CameraModel* projection_camera_ = nullptr;  // owned by the subclass
  Eigen::Isometry3d T_camera_lidar_ = Eigen::Isometry3d::Identity();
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
