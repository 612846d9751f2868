#pragma once
// LiDAR -> camera extrinsics from calibrator points seen by both sensors (PnP).
//
// Input: intrinsics and >= 6 correspondences (LiDAR-frame points in metres, raw pixels).
// Output: T_camera_lidar (maps LiDAR points into the camera frame), reprojection errors in pixels,
// per-point residuals and inlier flags, and the pose's uncertainty from the Jacobian.
// Methods: the paper's EPnP alone (kEpnpOnly); EPnP on all points refined by Levenberg-Marquardt on
// the unweighted reprojection error (kEpnpLm, paper mode's default: the paper's 1.45-1.71 px are at
// the noise floor, which EPnP alone reaches on nearly coplanar road layouts only by chance); or the
// robust default: RANSAC with a noise-aware threshold, EPnP and SQPnP/IPPE candidates,
// Levenberg-Marquardt refinement of the noise-weighted reprojection error. Calibrators on a road are nearly coplanar; the result says when the layout is degenerate.
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/types.h"

namespace roadcalib {

enum class PnpMethod {
  kRobust,    // project default
  kEpnpOnly,  // paper: EPnP on all points, no refinement
  kEpnpLm,    // paper mode: EPnP on all points, then LM on the unweighted reprojection error
};

struct ExtrinsicsOptions {
  PnpMethod method = PnpMethod::kRobust;
  // RANSAC inlier threshold: a residual is an outlier when it exceeds
  // max(ransac_threshold_px, k * projected LiDAR noise) so that near points are not rejected.
  double ransac_threshold_px = 4.0;
  double lidar_noise_m = 0.03;  // expected 3-D noise of a calibrator point, metres
  int ransac_iterations = 500;
  uint64_t seed = 1;
};
absl::Status ValidateExtrinsicsOptions(const ExtrinsicsOptions& options);

struct PointResidual {
  std::string id;
  double residual_px = 0;  // reprojection error of this point with the final pose
  bool inlier = true;
};

struct ExtrinsicsResult {
  Eigen::Isometry3d T_camera_lidar = Eigen::Isometry3d::Identity();
  std::string solver;  // e.g. "epnp", "ransac+epnp+lm", "sqpnp+lm"
  // Over inliers, pixels.
  double mean_reprojection_error_px = 0;
  double median_reprojection_error_px = 0;
  double max_reprojection_error_px = 0;
  int num_inliers = 0;
  std::vector<PointResidual> residuals;  // one per input point, in input order
  // 1-sigma uncertainties from (J^T J)^-1 scaled by the residual variance.
  double rotation_sigma_deg = 0;
  double translation_sigma_m = 0;
  // The rvec block is a small rotation vector applied on the left of the rotation of
  // T_camera_lidar (camera frame); the t block is its translation. Weighted by each point's
  // expected pixel noise (max(ransac_threshold_px, 3 * projected lidar_noise_m) / 3).
  Eigen::Matrix<double, 6, 6> covariance = Eigen::Matrix<double, 6, 6>::Zero();  // [rvec rad, t m]
  // Layout degeneracy: ratio of the smallest to the largest singular value of the centred points.
  double planarity_ratio = 0;
  bool near_degenerate = false;
  std::string degeneracy_note;  // human-readable, empty when fine
};

// The version of SolveExtrinsics (its solvers, the outlier rejection and the covariance): bumped
// whenever a change makes it give another result for the same inputs and options. An artifact
// records the version that computed it; a server whose version is newer reports the artifact
// `outdated`, and `roadcalib batch` computes it again.
// extrinsics_test's ItsResultIsPinnedToItsAlgorithmVersion fails when the result moves.
inline constexpr int kExtrinsicsAlgorithm = 1;

// INVALID_ARGUMENT for cones that no pose explains: collinear, fewer than 6 inliers, fewer
// inliers than half the cones (kRobust: a systematic fault, such as pixels of an image of another
// size, not a few wrong associations), a wrong association too many, an inlier behind the camera
// or past the lens's field, a cone more than 1 km from the LiDAR (millimetres?).
absl::StatusOr<ExtrinsicsResult> SolveExtrinsics(const CameraIntrinsics& intrinsics,
                                                 const std::vector<ConeObservation>& cones,
                                                 const ExtrinsicsOptions& options);
// SolveExtrinsics's checks of its inputs, without the solve, with the same INVALID_ARGUMENT
// ("cones[3].pixel_px: ... outside the 1920x1080 image"): for a client that checks a bundle before
// it publishes any of it. Before a checkerboard's calibration gives the lens, intrinsics of the
// image's size without distortion check all but whether each pixel is within the lens's field.
absl::Status ValidateExtrinsicsInputs(const CameraIntrinsics& intrinsics,
                                      const std::vector<ConeObservation>& cones);

}  // namespace roadcalib
