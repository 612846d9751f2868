#pragma once
// LiDAR -> ENU -> WGS84 from surveyed control points.
//
// kRigid (default): weighted Umeyama/Kabsch rotation + translation, weights 1/sigma^2 from the
// survey sigmas when given. kAffine12: the paper's 12-parameter linear least squares (a general
// 3x4 affine map). Residuals (ENU metres) per control point.
//
// Weights (use_survey_sigmas): both fits weigh a point's east and north residuals by 1/sigma_h^2
// and its up residual by 1/sigma_v^2 (kRigid: the closed form with 1/sigma_h^2 a point, refined
// by Gauss-Newton with the per-axis weights; kAffine12 on coplanar points takes its out-of-plane
// direction from that rigid fit). A sigma of 0 (unknown) counts as the median of the known sigmas
// of that kind, or of the other kind when no point gives this one; with none known, or
// use_survey_sigmas off, all weights are equal. A known sigma must lie within [1e-6, 1e6] m.
#include <optional>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/geodesy.h"
#include "core/types.h"

namespace roadcalib {

enum class GeoreferenceMethod { kRigid, kAffine12 };

struct GeoreferenceOptions {
  GeoreferenceMethod method = GeoreferenceMethod::kRigid;
  bool use_survey_sigmas = true;
  EnuModel enu_model = EnuModel::kEllipsoid;
  // A control point whose horizontal residual exceeds max(max_residual_m, 5 sigma_h) is a gross
  // error (mislabelled, mis-surveyed, lat/lon swapped, other units): INVALID_ARGUMENT naming it,
  // rather than a georeference that puts every pixel metres off. A survey that is really that
  // coarse says so in its sigma_h.
  double max_residual_m = 1.0;
};
absl::Status ValidateGeoreferenceOptions(const GeoreferenceOptions& options);

struct ControlResidual {
  std::string id;
  Eigen::Vector3d residual_enu_m = Eigen::Vector3d::Zero();  // fitted minus surveyed
  double horizontal_m = 0;                                   // |east, north| of residual_enu_m
  double vertical_m = 0;                                     // up of residual_enu_m, signed
};

struct GeoreferenceResult {
  GeodeticPoint origin;  // ENU origin
  EnuModel enu_model = EnuModel::kEllipsoid;
  GeoreferenceMethod method = GeoreferenceMethod::kRigid;
  // p_enu = A * p_lidar + b. For kRigid, A is a rotation.
  Eigen::Matrix<double, 3, 4> T_enu_lidar = Eigen::Matrix<double, 3, 4>::Zero();
  std::vector<ControlResidual> residuals;
  double rms_horizontal_m = 0;
  double rms_vertical_m = 0;
  double max_horizontal_m = 0;
  std::string note;  // how a degenerate layout was handled; empty when fine
};

// The version of Georeference (its fits and weights): bumped whenever a change makes it give
// another result for the same inputs and options. An artifact records the version that computed it;
// a server whose version is newer reports the artifact `outdated`, and `roadcalib batch` computes
// it again.
// georeference_test's ItsResultIsPinnedToItsAlgorithmVersion fails when the result moves.
inline constexpr int kGeoreferenceAlgorithm = 1;

// >= 4 non-collinear points. Origin default: the mean of the control points' WGS84 coordinates;
// a given origin more than 100 km from every point is INVALID_ARGUMENT (lat and lon swapped?).
// INVALID_ARGUMENT too for a fit no survey explains: a point's horizontal residual beyond
// max(options.max_residual_m, 5 sigma_h), or a map (kAffine12) that scales the LiDAR's metres by
// less than 0.5 or more than 2 (other units).
// INVALID_ARGUMENT names the field ("points[2].wgs84.lat_deg: not finite"). Collinear means an
// RMS spread across the line below 0.5 m (or below 1e-3 of the largest spread), in the LiDAR or in
// the surveyed points. Coplanar points (a flat site's usual survey) are fine for kRigid; kAffine12,
// whose 12 parameters they leave undetermined off their plane, is fitted in the plane and
// extended along the rigid fit's normal, and `note` says so.
absl::StatusOr<GeoreferenceResult> Georeference(const std::vector<ControlPoint>& points,
                                                const std::optional<GeodeticPoint>& origin,
                                                const GeoreferenceOptions& options);
// Georeference's checks of its inputs, without the fit, with the same INVALID_ARGUMENT: for a
// client that checks a bundle before it publishes any of it.
absl::Status ValidateGeoreferenceInputs(const std::vector<ControlPoint>& points,
                                        const std::optional<GeodeticPoint>& origin,
                                        const GeoreferenceOptions& options);

// The default origin: the mean of the points' WGS84 coordinates (longitudes as offsets from the
// first point's, so that a site on the antimeridian stays there). `points` must not be empty; a
// site of several LiDARs takes the mean of all their points, so that they share one ENU frame.
GeodeticPoint MeanOrigin(const std::vector<ControlPoint>& points);

// The radius (metres) that holds 95% of a zero-mean 2-D Gaussian error with covariance cov_m2
// (m^2): from 1.960 sigma of its major axis for a line-like ellipse (a far ray's error lies along
// the range) to 2.448 sigma for a circle, exact to ~1e-4 relative. Infinite for a non-finite
// covariance.
double RadialError95(const Eigen::Matrix2d& cov_m2);

// Applies a georeference: LiDAR frame <-> WGS84. Thread-safe, cheap to copy.
class LidarGeoreference {
 public:
  static absl::StatusOr<LidarGeoreference> Create(const GeoreferenceResult& result);
  GeodeticPoint ToWgs84(const Eigen::Vector3d& p_lidar_m) const;
  Eigen::Vector3d ToEnu(const Eigen::Vector3d& p_lidar_m) const;
  Eigen::Vector3d ToLidar(const GeodeticPoint& p) const;  // inverse (A must be invertible)

  // 95% bound (metres) of the horizontal error of a located point whose LiDAR-frame covariance is
  // cov_lidar_m2: mapped into ENU by T_enu_lidar's 3x3 part, plus the fit's horizontal residual
  // RMS as a per-axis sigma (residuals at the control points understate the error between them),
  // then the radius that holds 95% of that 2-D Gaussian (RadialError95). Infinite when the
  // covariance is.
  double HorizontalBound95M(const Eigen::Matrix3d& cov_lidar_m2) const;
  // The 2-D Gaussian that bound is taken from: the horizontal error's covariance (m^2) in ENU,
  // rows and columns (east, north), for a fusion filter's measurement noise. Non-finite entries
  // where cov_lidar_m2 has them.
  Eigen::Matrix2d HorizontalCovarianceEnuM2(const Eigen::Matrix3d& cov_lidar_m2) const;

 private:
  LidarGeoreference(EnuConverter enu, Eigen::Matrix<double, 3, 4> T, Eigen::Matrix3d A_inv,
                    double rms_horizontal_m)
      : enu_(enu), T_enu_lidar_(T), A_inv_(A_inv), rms_horizontal_m_(rms_horizontal_m) {}
  EnuConverter enu_;
  Eigen::Matrix<double, 3, 4> T_enu_lidar_;
  Eigen::Matrix3d A_inv_;
  double rms_horizontal_m_ = 0;
};

}  // namespace roadcalib
