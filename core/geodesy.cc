#include "core/geodesy.h"

#include <GeographicLib/Geocentric.hpp>
#include <GeographicLib/Math.hpp>
#include <algorithm>
#include <cmath>
#include <exception>
#include <limits>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace roadcalib {
namespace {

using GeographicLib::Math;

// The paper's sphere (formula 13). Not the WGS84 mean radius to more digits on purpose: the
// comparison is with what the paper computed.
constexpr double kSphereRadiusM = 6371000.0;
constexpr double kDegToRad = M_PI / 180.0;
// The spherical formula divides by cos(lat0); near a pole it is meaningless, so refuse it there
// rather than return huge longitudes.
constexpr double kSphereMaxAbsLatDeg = 89.0;

GeodeticPoint NanPoint() {
  constexpr double kNan = std::numeric_limits<double>::quiet_NaN();
  return {kNan, kNan, kNan};
}

}  // namespace

absl::StatusOr<EnuConverter> EnuConverter::Create(const GeodeticPoint& origin, EnuModel model) {
  if (model != EnuModel::kEllipsoid && model != EnuModel::kSphere) {
    return absl::InvalidArgumentError(
        absl::StrCat("model: unknown EnuModel value ", static_cast<int>(model)));
  }
  if (!std::isfinite(origin.lat_deg)) {
    return absl::InvalidArgumentError("origin.lat_deg: not finite");
  }
  if (!std::isfinite(origin.lon_deg)) {
    return absl::InvalidArgumentError("origin.lon_deg: not finite");
  }
  if (!std::isfinite(origin.alt_m)) {
    return absl::InvalidArgumentError("origin.alt_m: not finite");
  }
  if (std::abs(origin.lat_deg) > 90.0) {
    return absl::InvalidArgumentError(
        absl::StrCat("origin.lat_deg: ", origin.lat_deg, " outside [-90, 90]"));
  }
  if (model == EnuModel::kSphere && std::abs(origin.lat_deg) > kSphereMaxAbsLatDeg) {
    return absl::InvalidArgumentError(absl::StrCat(
        "origin.lat_deg: ", origin.lat_deg,
        " too close to a pole for kSphere (|lat| <= ", kSphereMaxAbsLatDeg, "); use kEllipsoid"));
  }

  EnuConverter c;
  c.origin_ = origin;
  c.model_ = model;
  if (model == EnuModel::kEllipsoid) {
    // Same construction as GeographicLib::LocalCartesian (Geocentric origin + the ENU rotation
    // from sincosd, which is exact at multiples of 90 degrees), held as plain values so that the
    // class stays trivially copyable and const methods share no mutable state.
    try {
      double x = 0, y = 0, z = 0;
      GeographicLib::Geocentric::WGS84().Forward(origin.lat_deg, origin.lon_deg, origin.alt_m, x, y,
                                                 z);
      c.origin_ecef_m_ = {x, y, z};
    } catch (const std::exception& e) {
      return absl::InvalidArgumentError(absl::StrCat("origin: GeographicLib: ", e.what()));
    }
    double sphi = 0, cphi = 0, slam = 0, clam = 0;
    Math::sincosd(origin.lat_deg, sphi, cphi);
    Math::sincosd(origin.lon_deg, slam, clam);
    // Rows: east, north, up unit vectors in ECEF.
    c.R_enu_ecef_ << -slam, clam, 0,       //
        -clam * sphi, -slam * sphi, cphi,  //
        clam * cphi, slam * cphi, sphi;
  }
  return c;
}

Eigen::Vector3d EnuConverter::ToEnu(const GeodeticPoint& p) const {
  if (model_ == EnuModel::kSphere) {
    // AngDiff keeps the longitude difference in [-180, 180] across the antimeridian.
    const double dlon_deg = Math::AngDiff(origin_.lon_deg, p.lon_deg);
    const double dlat_deg = p.lat_deg - origin_.lat_deg;
    return {kSphereRadiusM * std::cos(origin_.lat_deg * kDegToRad) * dlon_deg * kDegToRad,
            kSphereRadiusM * dlat_deg * kDegToRad, p.alt_m - origin_.alt_m};
  }
  // ToEcef gives NaN for what GeographicLib refuses: the caller gets NaN for unusable input.
  return R_enu_ecef_ * (ToEcef(p) - origin_ecef_m_);
}

GeodeticPoint EnuConverter::ToWgs84(const Eigen::Vector3d& p_enu_m) const {
  if (model_ == EnuModel::kSphere) {
    const double lat_deg = origin_.lat_deg + p_enu_m.y() / kSphereRadiusM / kDegToRad;
    const double lon_deg =
        origin_.lon_deg +
        p_enu_m.x() / (kSphereRadiusM * std::cos(origin_.lat_deg * kDegToRad)) / kDegToRad;
    return {lat_deg, Math::AngNormalize(lon_deg), origin_.alt_m + p_enu_m.z()};
  }
  try {
    const Eigen::Vector3d ecef = origin_ecef_m_ + R_enu_ecef_.transpose() * p_enu_m;
    GeodeticPoint out;
    GeographicLib::Geocentric::WGS84().Reverse(ecef.x(), ecef.y(), ecef.z(), out.lat_deg,
                                               out.lon_deg, out.alt_m);
    return out;
  } catch (const std::exception&) {
    return NanPoint();
  }
}

Eigen::Vector3d ToEcef(const GeodeticPoint& p) {
  try {
    Eigen::Vector3d ecef;
    GeographicLib::Geocentric::WGS84().Forward(p.lat_deg, p.lon_deg, p.alt_m, ecef.x(), ecef.y(),
                                               ecef.z());
    return ecef;
  } catch (const std::exception&) {
    // No exception may leave core/; NaN is what the caller gets for unusable input.
    return Eigen::Vector3d::Constant(std::numeric_limits<double>::quiet_NaN());
  }
}

bool HiddenByTheEarth(const GeodeticPoint& from, const GeodeticPoint& to) {
  return HiddenByTheEarthFromEcef(ToEcef(from), to);
}

bool HiddenByTheEarthFromEcef(const Eigen::Vector3d& a, const GeodeticPoint& to) {
  constexpr double kMarginM = 1000;
  const Eigen::Vector3d b = ToEcef(to);
  const Eigen::Vector3d d = b - a;
  const double length2 = d.squaredNorm();
  const double t = length2 > 0 ? std::clamp(-a.dot(d) / length2, 0.0, 1.0) : 0.0;
  return (a + t * d).norm() < std::min(a.norm(), b.norm()) - kMarginM;
}

}  // namespace roadcalib
