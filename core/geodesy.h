#pragma once
// ENU <-> WGS84 about a site origin.
//
// kEllipsoid uses GeographicLib::LocalCartesian (exact). kSphere is the paper's formula (13): a
// sphere of radius 6371 km, kept for comparison; it drifts by ~3 mm per metre from the origin at
// 30 degrees latitude. ENU in metres (east, north, up); WGS84 in degrees, ellipsoidal height in m.
#include "absl/status/statusor.h"
#include "core/types.h"

namespace roadcalib {

enum class EnuModel { kEllipsoid, kSphere };

class EnuConverter {
 public:
  // INVALID_ARGUMENT for a non-finite origin or |lat| > 90, and for kSphere with |lat| > 89
  // (its formula divides by cos(lat0)). Any finite longitude is accepted.
  static absl::StatusOr<EnuConverter> Create(const GeodeticPoint& origin, EnuModel model);

  // Never throw; non-finite input gives non-finite output. ToWgs84 returns longitudes in
  // [-180, 180]. kEllipsoid round-trips to well below a micrometre.
  Eigen::Vector3d ToEnu(const GeodeticPoint& p) const;
  GeodeticPoint ToWgs84(const Eigen::Vector3d& p_enu_m) const;

  const GeodeticPoint& origin() const { return origin_; }
  EnuModel model() const { return model_; }

 private:
  EnuConverter() = default;
  GeodeticPoint origin_;
  EnuModel model_ = EnuModel::kEllipsoid;
  // Cached LocalCartesian rotation (ECEF <-> ENU) and origin, so that the class is copyable and
  // thread-safe to use concurrently.
  Eigen::Matrix3d R_enu_ecef_ = Eigen::Matrix3d::Identity();
  Eigen::Vector3d origin_ecef_m_ = Eigen::Vector3d::Zero();
};

// Whether the Earth hides `to` from `from` (WGS84): the straight line between them passes more
// than 1 km deeper into the Earth than the lower of the two (distances from the Earth's centre).
// A line of sight between points tens of kilometres apart sags by metres, and the kilometre
// covers relief; what it catches is a point beyond the horizon, another region or continent (a
// track at latitude and longitude 0, 0), which a camera's projection would otherwise place in the
// image as if seen through the ground. Heights play no part nearby: a track given at height 0
// beside a site 1500 m up is not hidden.
bool HiddenByTheEarth(const GeodeticPoint& from, const GeodeticPoint& to);
// The same from a viewpoint already in ECEF (metres, ToEcef), for many points seen from one.
bool HiddenByTheEarthFromEcef(const Eigen::Vector3d& from_ecef_m, const GeodeticPoint& to);
Eigen::Vector3d ToEcef(const GeodeticPoint& p);  // WGS84 -> earth-centred, earth-fixed metres

}  // namespace roadcalib
