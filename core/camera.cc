#include "core/camera.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include "absl/strings/str_cat.h"

namespace roadcalib {
namespace {

// Coefficient slots in OpenCV order.
enum Coeff { kK1, kK2, kP1, kP2, kK3, kK4, kK5, kK6, kS1, kS2, kS3, kS4, kTx, kTy };

// Scan range and step for the monotonic-radius search. r = 10 is ~84 degrees off axis, further
// than any lens this model is meant for.
constexpr double kRadiusScanMax = 10.0;
constexpr double kRadiusScanStep = 1e-3;

// The fold of a lens with tangential, thin-prism or tilt terms: sampled at this many bearings,
// each searched outward in steps of kFoldScanStep (then bisected) when first needed. Between two
// bearings the fold's radius is taken as the smaller one's, less kFoldMargin of it (it varies
// smoothly with the bearing: this covers the dip between samples).
constexpr int kFoldBearings = 360;
constexpr double kFoldScanStep = 0.02;
constexpr double kFoldMargin = 1e-3;

constexpr double kMinDepthM = 1e-9;
constexpr int kMaxUndistortIterations = 50;

struct RadialTerms {
  double f = 1;       // N / D
  double df_dr2 = 0;  // d f / d r^2
  bool valid = true;  // denominator positive
};

RadialTerms Radial(const double* c, double r2) {
  const double r4 = r2 * r2;
  const double r6 = r4 * r2;
  const double n = 1 + c[kK1] * r2 + c[kK2] * r4 + c[kK3] * r6;
  const double d = 1 + c[kK4] * r2 + c[kK5] * r4 + c[kK6] * r6;
  RadialTerms t;
  if (!(d > 0)) {
    t.valid = false;
    return t;
  }
  const double dn = c[kK1] + 2 * c[kK2] * r2 + 3 * c[kK3] * r4;
  const double dd = c[kK4] + 2 * c[kK5] * r2 + 3 * c[kK6] * r4;
  t.f = n / d;
  t.df_dr2 = (dn * d - n * dd) / (d * d);
  return t;
}

// d/dr [r * f(r^2)] = f + 2 r^2 df/dr^2. Non-positive (or an invalid denominator) means the
// distorted radius has stopped increasing.
double RadialSlope(const double* c, double r) {
  const RadialTerms t = Radial(c, r * r);
  if (!t.valid) return -1;
  return t.f + 2 * r * r * t.df_dr2;
}

double ComputeMaxRadius(const double* c) {
  double prev = 0;
  for (double r = kRadiusScanStep; r <= kRadiusScanMax + 1e-12; r += kRadiusScanStep) {
    if (RadialSlope(c, r) <= 0) {
      double lo = prev, hi = r;  // slope > 0 at lo, <= 0 at hi
      for (int i = 0; i < 60; ++i) {
        const double mid = 0.5 * (lo + hi);
        (RadialSlope(c, mid) > 0 ? lo : hi) = mid;
      }
      return lo;
    }
    prev = r;
  }
  return std::numeric_limits<double>::infinity();
}

// OpenCV's tilted-sensor projection matrix (cv::detail::computeTiltProjectionMatrix).
Eigen::Matrix3d TiltMatrix(double tau_x, double tau_y) {
  const double cx = std::cos(tau_x), sx = std::sin(tau_x);
  const double cy = std::cos(tau_y), sy = std::sin(tau_y);
  Eigen::Matrix3d rot_x;
  rot_x << 1, 0, 0, 0, cx, sx, 0, -sx, cx;
  Eigen::Matrix3d rot_y;
  rot_y << cy, 0, -sy, 0, 1, 0, sy, 0, cy;
  const Eigen::Matrix3d rot_xy = rot_y * rot_x;
  Eigen::Matrix3d proj_z;
  proj_z << rot_xy(2, 2), 0, -rot_xy(0, 2), 0, rot_xy(2, 2), -rot_xy(1, 2), 0, 0, 1;
  return proj_z * rot_xy;
}

bool AllFinite(const Eigen::Vector2d& v) { return std::isfinite(v.x()) && std::isfinite(v.y()); }

}  // namespace

absl::Status ValidateImageSize(int64_t width_px, int64_t height_px, absl::string_view field) {
  // Per-pixel buffers (the training z-buffer, the pixel table) grow with the image's area.
  if (width_px < 1 || height_px < 1 || width_px > kMaxImageSidePx || height_px > kMaxImageSidePx ||
      width_px * height_px > kMaxImagePixels) {
    return absl::InvalidArgumentError(absl::StrCat(field, ": must be 1..", kMaxImageSidePx,
                                                   " px a side and at most ", kMaxImagePixels,
                                                   " px in all, got ", width_px, "x", height_px));
  }
  return absl::OkStatus();
}

absl::Status ValidateIntrinsics(const CameraIntrinsics& intrinsics) {
  if (absl::Status s = ValidateImageSize(intrinsics.image_width_px, intrinsics.image_height_px,
                                         "intrinsics.image_size");
      !s.ok()) {
    return s;
  }
  const Eigen::Matrix3d& k = intrinsics.K;
  if (!k.allFinite()) return absl::InvalidArgumentError("intrinsics.K: not finite");
  if (!(k(0, 0) > 0) || !(k(1, 1) > 0)) {
    return absl::InvalidArgumentError(
        absl::StrCat("intrinsics.K: fx and fy must be positive, got ", k(0, 0), ", ", k(1, 1)));
  }
  if (k(1, 0) != 0 || k(2, 0) != 0 || k(2, 1) != 0 || std::abs(k(2, 2) - 1) > 1e-12) {
    return absl::InvalidArgumentError(
        "intrinsics.K: not a camera matrix (lower row must be [0 0 1], K(1,0) must be 0)");
  }
  // OpenCV's projection ignores K(0,1); accepting it would make this model and OpenCV disagree.
  if (k(0, 1) != 0) {
    return absl::InvalidArgumentError("intrinsics.K: skew K(0,1) must be 0 (OpenCV model)");
  }
  const size_t n = intrinsics.distortion.size();
  if (n != 0 && n != 4 && n != 5 && n != 8 && n != 12 && n != 14) {
    return absl::InvalidArgumentError(absl::StrCat(
        "intrinsics.distortion: ", n, " coefficients; supported are 0, 4, 5, 8, 12 or 14"));
  }
  for (size_t i = 0; i < n; ++i) {
    if (!std::isfinite(intrinsics.distortion[i])) {
      return absl::InvalidArgumentError(absl::StrCat("intrinsics.distortion[", i, "]: not finite"));
    }
  }
  return absl::OkStatus();
}

absl::StatusOr<CameraModel> CameraModel::Create(const CameraIntrinsics& intrinsics) {
  if (absl::Status s = ValidateIntrinsics(intrinsics); !s.ok()) return s;
  CameraModel model;
  model.intrinsics_ = intrinsics;
  std::copy(intrinsics.distortion.begin(), intrinsics.distortion.end(), model.coeffs_);
  model.max_radius_ = ComputeMaxRadius(model.coeffs_);
  model.tilted_ = model.coeffs_[kTx] != 0 || model.coeffs_[kTy] != 0;
  if (model.tilted_) model.tilt_ = TiltMatrix(model.coeffs_[kTx], model.coeffs_[kTy]);
  const double* c = model.coeffs_;
  const bool radial_only = c[kP1] == 0 && c[kP2] == 0 && c[kS1] == 0 && c[kS2] == 0 &&
                           c[kS3] == 0 && c[kS4] == 0 && !model.tilted_;
  if (!radial_only) {
    model.fold_radius_ = std::make_shared<std::vector<std::atomic<double>>>(kFoldBearings + 1);
    for (std::atomic<double>& f : *model.fold_radius_) {
      f.store(std::numeric_limits<double>::quiet_NaN());
    }
  }
  return model;
}

double CameraModel::FoldRadius(int b) const {
  std::atomic<double>& cached = (*fold_radius_)[b];
  if (const double f = cached.load(std::memory_order_relaxed); !std::isnan(f)) return f;
  // The first radius along the bearing where det(d pixel / d xy) stops being positive (or the
  // model stops being defined): beyond it the image folds back over itself. Two threads may both
  // compute it; they find the same value.
  const double t = 2 * M_PI * b / kFoldBearings, ct = std::cos(t), st = std::sin(t);
  auto unfolded = [&](double r) {
    Eigen::Vector2d px;
    Eigen::Matrix2d j;
    return DistortWithJacobian(Eigen::Vector2d(r * ct, r * st), &px, &j) && j.determinant() > 0;
  };
  double fold = max_radius_;
  const double limit = std::min(max_radius_, kRadiusScanMax);
  // The last step ends at the limit itself: a fold in the band before it is found too.
  for (double prev = 0, r = std::min(kFoldScanStep, limit); prev < limit;
       prev = r, r = std::min(r + kFoldScanStep, limit)) {
    if (!unfolded(r)) {
      double lo = prev, hi = r;
      for (int i = 0; i < 40; ++i) {
        const double mid = 0.5 * (lo + hi);
        (unfolded(mid) ? lo : hi) = mid;
      }
      fold = lo;
      break;
    }
  }
  cached.store(fold, std::memory_order_relaxed);
  return fold;
}

double CameraModel::MinFoldRadius() const {
  std::atomic<double>& cached = (*fold_radius_)[kFoldBearings];
  if (const double f = cached.load(std::memory_order_relaxed); !std::isnan(f)) return f;
  double smallest = max_radius_;
  for (int b = 0; b < kFoldBearings; ++b) smallest = std::min(smallest, FoldRadius(b));
  cached.store(smallest, std::memory_order_relaxed);
  return smallest;
}

bool CameraModel::InsideFold(const Eigen::Vector2d& xy) const {
  const double r = xy.norm();
  if (!(r <= max_radius_)) return false;
  if (fold_radius_ == nullptr) return true;
  // The same answer without the bearing's atan2, which the undistortion asks for at every Newton
  // step: what lies inside every bearing's fold lies inside its own.
  if (r <= (1 - kFoldMargin) * MinFoldRadius()) return true;
  double t = std::atan2(xy.y(), xy.x());
  if (t < 0) t += 2 * M_PI;
  const double f = t / (2 * M_PI) * kFoldBearings;
  const int b0 = std::clamp(static_cast<int>(f), 0, kFoldBearings - 1);
  const int b1 = (b0 + 1) % kFoldBearings;
  return r <= (1 - kFoldMargin) * std::min(FoldRadius(b0), FoldRadius(b1));
}

bool CameraModel::DistortWithJacobian(const Eigen::Vector2d& xy, Eigen::Vector2d* pixel,
                                      Eigen::Matrix2d* jacobian) const {
  const double* c = coeffs_;
  const double x = xy.x(), y = xy.y();
  const double r2 = x * x + y * y;
  const RadialTerms rt = Radial(c, r2);
  if (!rt.valid) return false;
  const double prism_x = c[kS1] + 2 * c[kS2] * r2;  // d(s1 r2 + s2 r4)/d r2
  const double prism_y = c[kS3] + 2 * c[kS4] * r2;
  Eigen::Vector2d d0(
      x * rt.f + 2 * c[kP1] * x * y + c[kP2] * (r2 + 2 * x * x) + c[kS1] * r2 + c[kS2] * r2 * r2,
      y * rt.f + c[kP1] * (r2 + 2 * y * y) + 2 * c[kP2] * x * y + c[kS3] * r2 + c[kS4] * r2 * r2);
  Eigen::Matrix2d j0;
  j0(0, 0) = rt.f + 2 * x * x * rt.df_dr2 + 2 * c[kP1] * y + 6 * c[kP2] * x + 2 * x * prism_x;
  j0(0, 1) = 2 * x * y * rt.df_dr2 + 2 * c[kP1] * x + 2 * c[kP2] * y + 2 * y * prism_x;
  j0(1, 0) = 2 * x * y * rt.df_dr2 + 2 * c[kP1] * x + 2 * c[kP2] * y + 2 * x * prism_y;
  j0(1, 1) = rt.f + 2 * y * y * rt.df_dr2 + 6 * c[kP1] * y + 2 * c[kP2] * x + 2 * y * prism_y;

  Eigen::Vector2d d = d0;
  Eigen::Matrix2d j = j0;
  if (tilted_) {
    const Eigen::Vector3d v = tilt_ * Eigen::Vector3d(d0.x(), d0.y(), 1);
    if (!(v.z() > 0)) return false;
    d = v.head<2>() / v.z();
    Eigen::Matrix<double, 2, 3> dproj;
    dproj << 1 / v.z(), 0, -v.x() / (v.z() * v.z()), 0, 1 / v.z(), -v.y() / (v.z() * v.z());
    j = dproj * tilt_.leftCols<2>() * j0;
  }
  const Eigen::Matrix3d& k = intrinsics_.K;
  Eigen::Matrix2d kk;
  kk << k(0, 0), k(0, 1), 0, k(1, 1);
  *pixel = kk * d + Eigen::Vector2d(k(0, 2), k(1, 2));
  if (jacobian != nullptr) *jacobian = kk * j;
  return AllFinite(*pixel);
}

Eigen::Vector2d CameraModel::Distort(const Eigen::Vector2d& xy_normalized) const {
  Eigen::Vector2d pixel(std::numeric_limits<double>::quiet_NaN(),
                        std::numeric_limits<double>::quiet_NaN());
  Eigen::Vector2d out;
  if (DistortWithJacobian(xy_normalized, &out, nullptr)) pixel = out;
  return pixel;
}

std::optional<Eigen::Vector2d> CameraModel::Project(const Eigen::Vector3d& p_camera_m) const {
  if (!p_camera_m.allFinite() || !(p_camera_m.z() > kMinDepthM)) return std::nullopt;
  const Eigen::Vector2d xy = p_camera_m.head<2>() / p_camera_m.z();
  if (!InsideFold(xy)) return std::nullopt;
  Eigen::Vector2d pixel;
  if (!DistortWithJacobian(xy, &pixel, nullptr)) return std::nullopt;
  return pixel;
}

std::optional<Eigen::Vector2d> CameraModel::Undistort(const Eigen::Vector2d& pixel_px,
                                                      double tolerance_px) const {
  if (!AllFinite(pixel_px) || !(tolerance_px > 0)) return std::nullopt;
  const Eigen::Matrix3d& k = intrinsics_.K;
  // Start from the distorted normalized coordinates: inside the monotonic radius the distortion
  // is a smooth bijection and Newton converges quadratically from there.
  Eigen::Vector2d xy;
  xy.y() = (pixel_px.y() - k(1, 2)) / k(1, 1);
  xy.x() = (pixel_px.x() - k(0, 2) - k(0, 1) * xy.y()) / k(0, 0);
  // Pulled inside the fold to start: halfway to the radial limit, then halved while past a fold.
  if (xy.norm() > max_radius_) xy *= 0.5 * max_radius_ / xy.norm();
  for (int i = 0; i < 60 && !InsideFold(xy); ++i) xy *= 0.5;

  Eigen::Vector2d projected;
  Eigen::Matrix2d jac;
  if (!DistortWithJacobian(xy, &projected, &jac)) return std::nullopt;
  double err = (projected - pixel_px).norm();
  // Iterate well below the tolerance: the extra Newton steps are nearly free.
  const double target = std::min(tolerance_px, 1e-9 * std::max(1.0, k(0, 0)));
  for (int it = 0; it < kMaxUndistortIterations && err > target; ++it) {
    // Cramer's rule: a 2x2 LU costs more than the distortion itself. Singular as a full-pivot LU
    // would judge it: the determinant below 2 epsilon times the largest entry's square.
    const double det = jac.determinant();
    const double largest = jac.cwiseAbs().maxCoeff();
    if (!(std::abs(det) > 2 * std::numeric_limits<double>::epsilon() * largest * largest)) break;
    const Eigen::Vector2d r = pixel_px - projected;
    const Eigen::Vector2d step = Eigen::Vector2d(jac(1, 1) * r.x() - jac(0, 1) * r.y(),
                                                 jac(0, 0) * r.y() - jac(1, 0) * r.x()) /
                                 det;
    // Damped step: halve until the residual drops and the iterate stays inside the fold, so
    // Newton cannot jump onto the folded-back branch.
    double scale = 1;
    bool improved = false;
    for (int ls = 0; ls < 30; ++ls, scale *= 0.5) {
      const Eigen::Vector2d cand = xy + scale * step;
      Eigen::Vector2d cand_px;
      Eigen::Matrix2d cand_jac;
      if (!InsideFold(cand)) continue;
      if (!DistortWithJacobian(cand, &cand_px, &cand_jac)) continue;
      const double cand_err = (cand_px - pixel_px).norm();
      if (cand_err < err) {
        xy = cand;
        projected = cand_px;
        jac = cand_jac;
        err = cand_err;
        improved = true;
        break;
      }
    }
    if (!improved) break;
  }
  if (!(err <= tolerance_px) || !InsideFold(xy)) return std::nullopt;
  return xy;
}

std::optional<Eigen::Vector3d> CameraModel::Ray(const Eigen::Vector2d& pixel_px) const {
  const std::optional<Eigen::Vector2d> xy = Undistort(pixel_px);
  if (!xy) return std::nullopt;
  return Eigen::Vector3d(xy->x(), xy->y(), 1).normalized();
}

bool PrincipalPointPlausible(const CameraIntrinsics& intrinsics) {
  constexpr double kMaxOutside = 0.5;  // of the image's width or height
  const double w = intrinsics.image_width_px, h = intrinsics.image_height_px;
  const double cx = intrinsics.K(0, 2), cy = intrinsics.K(1, 2);
  return cx >= -kMaxOutside * w && cx <= (1 + kMaxOutside) * w && cy >= -kMaxOutside * h &&
         cy <= (1 + kMaxOutside) * h;
}

bool CameraModel::InImage(const Eigen::Vector2d& pixel_px, double margin_px) const {
  const double lo = -0.5 - margin_px;
  return pixel_px.x() >= lo && pixel_px.x() < intrinsics_.image_width_px - 0.5 + margin_px &&
         pixel_px.y() >= lo && pixel_px.y() < intrinsics_.image_height_px - 0.5 + margin_px;
}

}  // namespace roadcalib
