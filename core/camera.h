#pragma once
// Camera model: projection of camera-frame points to raw pixels and back, with OpenCV's
// distortion model, done so that it is safe on wide lenses.
//
// Contract:
// - Project() rejects points behind the camera and points past the fold of the distortion: beyond
//   the radius where the radial distortion polynomial stops increasing, or, with tangential,
//   thin-prism or tilt terms, beyond the radius along the point's bearing where the distortion's
//   Jacobian first stops preserving orientation (which can come earlier). Such points would fold
//   back into the image.
// - Undistort() iterates to convergence (not OpenCV's fixed 5 iterations) and verifies the result
//   by re-projecting it; it returns nullopt when the pixel does not converge.
// Units: camera frame in metres, pixels, normalized image coordinates (x/z, y/z).
#include <atomic>
#include <cstdint>
#include <memory>
#include <optional>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "core/types.h"

namespace roadcalib {

// The largest image: 65536 px a side and 2^27 px (134 MP, e.g. 16384 x 8192) in all. Per-pixel
// buffers grow with the area (a training z-buffer holds 24 bytes a pixel).
inline constexpr int kMaxImageSidePx = 65536;
inline constexpr int64_t kMaxImagePixels = int64_t{1} << 27;

// INVALID_ARGUMENT naming `field` unless width and height lie in 1..kMaxImageSidePx and their
// product within kMaxImagePixels (64-bit, so that a wire's uint32 is checked before narrowing).
absl::Status ValidateImageSize(int64_t width_px, int64_t height_px, absl::string_view field);

// Checks the image size (ValidateImageSize), finite K with fx, fy > 0, a supported distortion
// length, finite values.
absl::Status ValidateIntrinsics(const CameraIntrinsics& intrinsics);

// Whether the principal point lies within half an image of the image. Decentred and cropped
// sensors put it off-centre by a fraction of the image; farther out is a unit or field mix-up, or
// a calibration that traded it against the board poses: not a lens. Not part of
// ValidateIntrinsics, so that intrinsics stored before the rule keep loading.
bool PrincipalPointPlausible(const CameraIntrinsics& intrinsics);

class CameraModel {
 public:
  static absl::StatusOr<CameraModel> Create(const CameraIntrinsics& intrinsics);

  // Raw pixel of a camera-frame point, or nullopt (behind the camera, or past the distortion's
  // fold). The pixel may lie outside the image: check with InImage().
  std::optional<Eigen::Vector2d> Project(const Eigen::Vector3d& p_camera_m) const;

  // Normalized undistorted coordinates (x/z, y/z) of a raw pixel, or nullopt if the iteration does
  // not converge to within `tolerance_px` (re-projection error) or lands past the fold.
  std::optional<Eigen::Vector2d> Undistort(const Eigen::Vector2d& pixel_px,
                                           double tolerance_px = 1e-3) const;

  // Unit ray direction in the camera frame through a raw pixel (z > 0), or nullopt.
  std::optional<Eigen::Vector3d> Ray(const Eigen::Vector2d& pixel_px) const;

  // Inside [-0.5, width - 0.5) x [-0.5, height - 0.5), or within margin_px (>= 0) of it.
  bool InImage(const Eigen::Vector2d& pixel_px, double margin_px = 0) const;

  // Largest undistorted normalized radius up to which the radial distortion is monotonic
  // (infinity when it never stops increasing). Tangential, thin-prism and tilt terms can fold the
  // image earlier along some bearings: InsideFold() is the full test.
  double max_undistorted_radius() const { return max_radius_; }

  // Whether normalized undistorted coordinates lie inside the fold (see Project()).
  bool InsideFold(const Eigen::Vector2d& xy_normalized) const;

  const CameraIntrinsics& intrinsics() const { return intrinsics_; }

 private:
  CameraModel() = default;
  Eigen::Vector2d Distort(const Eigen::Vector2d& xy_normalized) const;
  // Raw pixel of normalized undistorted coordinates and, if `jacobian` is non-null, d pixel / d xy.
  // False when the rational denominator or the tilt makes the model undefined there.
  bool DistortWithJacobian(const Eigen::Vector2d& xy, Eigen::Vector2d* pixel,
                           Eigen::Matrix2d* jacobian) const;

  CameraIntrinsics intrinsics_;
  double coeffs_[14] = {};
  double max_radius_ = 0;
  // The fold's radius (at most max_radius_) along bearing b of kFoldBearings, evenly spaced from
  // +x towards +y; found on first use.
  double FoldRadius(int b) const;
  // The smallest FoldRadius of all bearings: inside it no bearing need be looked up.
  double MinFoldRadius() const;
  // With tangential, thin-prism or tilt terms: FoldRadius's cache (then MinFoldRadius's), NaN
  // until found, shared by copies (the model is immutable); null for a radial model, whose fold
  // is max_radius_.
  std::shared_ptr<std::vector<std::atomic<double>>> fold_radius_;
  bool tilted_ = false;                                 // tx or ty non-zero
  Eigen::Matrix3d tilt_ = Eigen::Matrix3d::Identity();  // OpenCV's tilt projection matrix
};

}  // namespace roadcalib
