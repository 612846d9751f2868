#pragma once
// Camera intrinsics by Zhang's method (OpenCV calibrateCamera) from checkerboard views.
//
// Inputs: the board geometry, and either encoded images (corners are detected and refined to
// sub-pixel) or corners already detected per view. Outputs: K, distortion, the RMS reprojection
// error over all corners and the per-view RMS errors, in pixels. Views whose board is not found
// are skipped and named. The board's square size (metres) only scales the per-view poses.
//
// Corners outside the image are an INVALID_ARGUMENT. So are views that cannot determine the
// intrinsics (the same pose repeated, boards never tilted, fewer than 3 distinct orientations)
// and results that are not a lens (RMS over 2 px, focal length or principal point implausible,
// fx or fy uncertain by more than 10%), with a message saying which views and what is missing:
// OpenCV returns numbers for them anyway.
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "core/image.h"
#include "core/types.h"

namespace roadcalib {

struct CheckerboardSpec {
  int inner_corners_cols = 0;  // inner corners per row
  int inner_corners_rows = 0;  // inner corners per column
  double square_size_m = 0;
};
inline constexpr int kMaxInnerCorners = 100;  // per side
// 2..kMaxInnerCorners inner corners per side, a square size positive and finite.
absl::Status ValidateCheckerboardSpec(const CheckerboardSpec& board);

struct IntrinsicsOptions {
  // Number of distortion coefficients to estimate: 4, 5, 8 (rational), 12 or 14.
  int num_distortion_coeffs = 5;
  // Extra OpenCV calibration flags (cv::CALIB_*), OR-ed with those implied by the model size.
  // 14 = CALIB_FIX_ASPECT_RATIO | CALIB_FIX_PRINCIPAL_POINT | CALIB_ZERO_TANGENT_DIST.
  int opencv_flags = 0;
  // With CALIB_FIX_ASPECT_RATIO: the fx/fy ratio to keep (another value than 1 without the flag
  // is refused: OpenCV would ignore it).
  double fixed_aspect_ratio = 1.0;
  // Fewest views in distinct poses (views repeating a pose count once).
  int min_views = 3;
};
absl::Status ValidateIntrinsicsOptions(const IntrinsicsOptions& options);

// The cv::CALIB_* flag of that name ("CALIB_FIX_K3"; "cv::CALIB_FIX_K3" too), for configuration
// files that name flags rather than OR their values; INVALID_ARGUMENT listing the names known.
absl::StatusOr<int> CalibFlagByName(absl::string_view name);

struct CornerView {
  std::string name;
  std::vector<Eigen::Vector2f> corners_px;  // row-major board order, raw image pixels
};

struct IntrinsicsResult {
  CameraIntrinsics intrinsics;
  double rms_reprojection_error_px = 0;  // over all corners of all used views
  std::vector<std::string> used_views;
  std::vector<double> per_view_rms_error_px;  // parallel to used_views
  // 1-sigma uncertainty of fx and fy from the fit's covariance (OpenCV's stdDeviationsIntrinsics).
  double fx_std_px = 0;
  double fy_std_px = 0;
  std::vector<std::string> skipped_views;     // board not found, or wrong corner count
  std::vector<std::string> skipped_reasons;   // parallel to skipped_views
  // Share of the image (sampled every 8 px, or on ~240 columns) whose pixels undistort: below 1
  // when the fitted distortion folds back inside the image (its corners), where no position can
  // be found.
  double undistortable_share = 1;
  // What the caller should hear though the fit stands (the fold above).
  std::vector<std::string> warnings;
};

// The version of CalibrateFromCorners and CalibrateFromImages (Zhang's method, the corner
// refinement, the view selection): bumped whenever a change makes it give another result for the
// same inputs and options. An artifact records the version that computed it; a server whose
// version is newer reports the artifact `outdated`, and `roadcalib batch` computes it again.
// intrinsics_test's ItsResultIsPinnedToItsAlgorithmVersion fails when the result moves.
inline constexpr int kIntrinsicsAlgorithm = 1;

absl::StatusOr<IntrinsicsResult> CalibrateFromCorners(const CheckerboardSpec& board,
                                                      int image_width_px, int image_height_px,
                                                      const std::vector<CornerView>& views,
                                                      const IntrinsicsOptions& options);

// All images must have the same size; a view of a different size is an INVALID_ARGUMENT.
absl::StatusOr<IntrinsicsResult> CalibrateFromImages(const CheckerboardSpec& board,
                                                     const std::vector<EncodedImage>& images,
                                                     const IntrinsicsOptions& options);

// CalibrateFromImages' checks of its images, in its words, without the corner search: each
// image's header and decoding, one size for all. The size; INVALID_ARGUMENT for none given. For a
// client to refuse a bundle before anything is published; the bytes are read where they lie
// (a bundle's images can be gigabytes).
struct EncodedImageRef {
  absl::string_view name;
  absl::string_view bytes;
};
absl::StatusOr<ImageSize> CheckCheckerboardImages(const std::vector<EncodedImageRef>& images);

}  // namespace roadcalib
