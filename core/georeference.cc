#include "core/georeference.h"

#include <Eigen/Dense>
#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <string>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"

namespace roadcalib {
namespace {

constexpr int kMinPoints = 4;
// A point set is degenerate along a principal axis when its RMS extent there is below both an
// absolute floor and a fraction of its largest extent. 0.5 m: with centimetre survey noise a
// narrower set leaves the rotation about its long axis uncertain by tens of milliradians, which is
// metres at the ranges a roadside sensor serves.
constexpr double kMinSpreadM = 0.5;
constexpr double kMinSpreadRatio = 1e-3;
// Tolerances for LidarGeoreference::Create on a result that may come from storage.
constexpr double kMinConditionInverse = 1e-9;
constexpr double kRotationTolerance = 1e-6;

const char* MethodName(GeoreferenceMethod m) {
  return m == GeoreferenceMethod::kRigid ? "kRigid" : "kAffine12";
}

// RMS extents of a point set along its principal axes, largest first.
Eigen::Vector3d PrincipalSpreads(const std::vector<Eigen::Vector3d>& pts) {
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (const Eigen::Vector3d& p : pts) mean += p;
  mean /= static_cast<double>(pts.size());
  Eigen::MatrixXd centred(pts.size(), 3);
  for (size_t i = 0; i < pts.size(); ++i) centred.row(i) = (pts[i] - mean).transpose();
  const Eigen::JacobiSVD<Eigen::MatrixXd> svd(centred);
  // Fewer than 3 points have fewer than 3 singular values: the missing spreads are 0.
  Eigen::Vector3d spreads = Eigen::Vector3d::Zero();
  const Eigen::VectorXd& sv = svd.singularValues();
  spreads.head(sv.size()) = sv / std::sqrt(static_cast<double>(pts.size()));
  return spreads;
}

bool Degenerate(double spread_m, double largest_m) {
  return spread_m < kMinSpreadM || spread_m < kMinSpreadRatio * largest_m;
}

absl::Status CheckGeometry(const std::vector<Eigen::Vector3d>& pts, const std::string& what) {
  const Eigen::Vector3d s = PrincipalSpreads(pts);
  if (Degenerate(s[1], s[0])) {
    return absl::InvalidArgumentError(absl::StrFormat(
        "points: the %s are (nearly) collinear: RMS spread across their line %.3g m, need >= "
        "%.3g m; a rotation about that line is undetermined, add control points off the line",
        what, s[1], std::max(kMinSpreadM, kMinSpreadRatio * s[0])));
  }
  return absl::OkStatus();
}

absl::Status ValidatePoint(const ControlPoint& cp, size_t i) {
  const std::string f = absl::StrCat("points[", i, "]");
  if (!cp.p_lidar_m.allFinite()) {
    return absl::InvalidArgumentError(absl::StrCat(f, ".p_lidar_m: not finite"));
  }
  const std::pair<const char*, double> values[] = {{"wgs84.lat_deg", cp.wgs84.lat_deg},
                                                   {"wgs84.lon_deg", cp.wgs84.lon_deg},
                                                   {"wgs84.alt_m", cp.wgs84.alt_m},
                                                   {"sigma_h_m", cp.sigma_h_m},
                                                   {"sigma_v_m", cp.sigma_v_m}};
  for (const auto& [name, v] : values) {
    if (!std::isfinite(v))
      return absl::InvalidArgumentError(absl::StrCat(f, ".", name, ": not finite"));
  }
  if (std::abs(cp.wgs84.lat_deg) > 90) {
    return absl::InvalidArgumentError(
        absl::StrCat(f, ".wgs84.lat_deg: ", cp.wgs84.lat_deg, " outside [-90, 90]"));
  }
  // 0 is unknown; otherwise a sigma between a micrometre and 1000 km, so that its weight
  // 1/sigma^2 stays a finite, normal number.
  for (const auto& [name, v] :
       {std::pair<const char*, double>{"sigma_h_m", cp.sigma_h_m}, {"sigma_v_m", cp.sigma_v_m}}) {
    if (v != 0 && !(v >= 1e-6 && v <= 1e6)) {
      return absl::InvalidArgumentError(
          absl::StrCat(f, ".", name, ": ", v, " must be 0 (unknown) or within [1e-6, 1e6] m"));
    }
  }
  return absl::OkStatus();
}

// The median of the known (positive) sigmas; 0 when none is known.
double TypicalSigma(std::vector<double> sigmas) {
  std::erase_if(sigmas, [](double s) { return !(s > 0); });
  if (sigmas.empty()) return 0;
  std::nth_element(sigmas.begin(), sigmas.begin() + sigmas.size() / 2, sigmas.end());
  return sigmas[sigmas.size() / 2];
}

// Weights 1/sigma^2. A point with an unknown sigma (0) gets the weight of the median known
// sigma, so that "unknown" means "typical" rather than "1 m" (which next to centimetre sigmas
// would silently discard it). All unknown, or use_survey_sigmas off: unit weights.
std::vector<double> Weights(const std::vector<double>& sigmas, bool use) {
  std::vector<double> w(sigmas.size(), 1.0);
  const double typical = TypicalSigma(sigmas);
  if (!use || typical == 0) return w;
  for (size_t i = 0; i < sigmas.size(); ++i) {
    const double s = sigmas[i] > 0 ? sigmas[i] : typical;
    w[i] = 1.0 / (s * s);
  }
  return w;
}

// The rigid fit with per-axis weights: R, t minimising sum_i r_i^T W_i r_i, r_i = R p_i + t - q_i,
// W_i = diag(w_h_i, w_h_i, w_v_i) in ENU. No closed form: Gauss-Newton on a left rotation
// perturbation from `start` (the isotropic fit, which is already close). The problem is nearly
// linear, so a few steps converge to round-off.
Eigen::Matrix<double, 3, 4> RefineRigidPerAxis(const std::vector<Eigen::Vector3d>& p,
                                               const std::vector<Eigen::Vector3d>& q,
                                               const std::vector<double>& w_h,
                                               const std::vector<double>& w_v,
                                               const Eigen::Matrix<double, 3, 4>& start) {
  const auto cost = [&](const Eigen::Matrix3d& r, const Eigen::Vector3d& t) {
    double c = 0;
    for (size_t i = 0; i < p.size(); ++i) {
      const Eigen::Vector3d res = r * p[i] + t - q[i];
      c += w_h[i] * res.head<2>().squaredNorm() + w_v[i] * res.z() * res.z();
    }
    return c;
  };
  Eigen::Matrix3d r = start.leftCols<3>();
  Eigen::Vector3d t = start.col(3);
  const double start_cost = cost(r, t);
  for (int iteration = 0; iteration < 20; ++iteration) {
    Eigen::Matrix<double, 6, 6> h = Eigen::Matrix<double, 6, 6>::Zero();
    Eigen::Matrix<double, 6, 1> g = Eigen::Matrix<double, 6, 1>::Zero();
    for (size_t i = 0; i < p.size(); ++i) {
      const Eigen::Vector3d rp = r * p[i];
      const Eigen::Vector3d res = rp + t - q[i];
      Eigen::Matrix<double, 3, 6> jac;
      // d(exp([w]x) R p + t) / dw at w = 0 is -[R p]x.
      jac.leftCols<3>() << 0, rp.z(), -rp.y(), -rp.z(), 0, rp.x(), rp.y(), -rp.x(), 0;
      jac.rightCols<3>().setIdentity();
      const Eigen::Vector3d w(w_h[i], w_h[i], w_v[i]);
      h += jac.transpose() * w.asDiagonal() * jac;
      g += jac.transpose() * w.cwiseProduct(res);
    }
    const Eigen::Matrix<double, 6, 1> step = h.ldlt().solve(-g);
    if (!step.allFinite()) break;
    const double angle = step.head<3>().norm();
    if (angle > 0) r = Eigen::AngleAxisd(angle, step.head<3>() / angle).toRotationMatrix() * r;
    t += step.tail<3>();
    if (angle < 1e-13 && step.tail<3>().norm() < 1e-11) break;
  }
  // The points CheckGeometry lets through span a plane, so the normal equations are well posed;
  // should the steps still have gone astray, the closed form is the better answer.
  if (!(cost(r, t) <= start_cost)) return start;
  Eigen::Matrix<double, 3, 4> out;
  out.leftCols<3>() = r;
  out.col(3) = t;
  return out;
}

// Weighted Umeyama/Kabsch without scale: the rotation R (det +1) and t minimising
// sum w_i |R p_i + t - q_i|^2.
Eigen::Matrix<double, 3, 4> FitRigid(const std::vector<Eigen::Vector3d>& p,
                                     const std::vector<Eigen::Vector3d>& q,
                                     const std::vector<double>& w) {
  double w_sum = 0;
  Eigen::Vector3d mp = Eigen::Vector3d::Zero(), mq = Eigen::Vector3d::Zero();
  for (size_t i = 0; i < p.size(); ++i) {
    w_sum += w[i];
    mp += w[i] * p[i];
    mq += w[i] * q[i];
  }
  mp /= w_sum;
  mq /= w_sum;
  Eigen::Matrix3d h = Eigen::Matrix3d::Zero();
  for (size_t i = 0; i < p.size(); ++i) h += w[i] * (q[i] - mq) * (p[i] - mp).transpose();
  const Eigen::JacobiSVD<Eigen::Matrix3d> svd(h, Eigen::ComputeFullU | Eigen::ComputeFullV);
  // The sign flip turns the best orthogonal matrix into the best proper rotation when the best
  // fit would be a reflection (mirrored frames, or noise on a nearly planar set).
  Eigen::Vector3d d(1, 1, (svd.matrixU() * svd.matrixV().transpose()).determinant() < 0 ? -1 : 1);
  const Eigen::Matrix3d r = svd.matrixU() * d.asDiagonal() * svd.matrixV().transpose();
  Eigen::Matrix<double, 3, 4> t;
  t.leftCols<3>() = r;
  t.col(3) = mq - r * mp;
  return t;
}

// Per-axis weights of the survey (1/sigma^2; east and north by sigma_h, up by sigma_v). A kind of
// sigma that no point gives takes the other kind's typical value for every point, so that
// "unknown" means "typical" across kinds too and a doubted height never drops its point's
// position. Neither known, or use_survey_sigmas off: unit weights.
struct AxisWeights {
  std::vector<double> h, v;
};
AxisWeights SurveyWeights(const std::vector<double>& sigma_h, const std::vector<double>& sigma_v,
                          bool use) {
  const double typical_h = TypicalSigma(sigma_h), typical_v = TypicalSigma(sigma_v);
  const auto or_other = [](const std::vector<double>& sigmas, double own, double other) {
    return own > 0 ? sigmas : std::vector<double>(sigmas.size(), other);
  };
  return {Weights(or_other(sigma_h, typical_h, typical_v), use),
          Weights(or_other(sigma_v, typical_v, typical_h), use)};
}

// The rigid fit under per-axis weights: the closed form with the horizontal weights, refined where
// the two kinds differ (with equal weights the closed form is already the optimum).
Eigen::Matrix<double, 3, 4> FitRigidPerAxis(const std::vector<Eigen::Vector3d>& p,
                                            const std::vector<Eigen::Vector3d>& q,
                                            const AxisWeights& w) {
  const Eigen::Matrix<double, 3, 4> closed = FitRigid(p, q, w.h);
  return w.h == w.v ? closed : RefineRigidPerAxis(p, q, w.h, w.v, closed);
}

// The 12-parameter map by weighted linear least squares. The rows of [A | b] decouple, so each
// ENU axis is its own 4-parameter problem with that axis's weights (horizontal or vertical sigma).
Eigen::Matrix<double, 3, 4> FitAffine(const std::vector<Eigen::Vector3d>& p,
                                      const std::vector<Eigen::Vector3d>& q,
                                      const std::vector<double>& w_h,
                                      const std::vector<double>& w_v) {
  // Centring the design matrix keeps it well conditioned when the points sit far from the
  // LiDAR's origin.
  Eigen::Vector3d mp = Eigen::Vector3d::Zero();
  for (const Eigen::Vector3d& x : p) mp += x;
  mp /= static_cast<double>(p.size());
  Eigen::Matrix<double, 3, 4> t;
  for (int axis = 0; axis < 3; ++axis) {
    const std::vector<double>& w = axis < 2 ? w_h : w_v;
    Eigen::MatrixXd m(p.size(), 4);
    Eigen::VectorXd y(p.size());
    for (size_t i = 0; i < p.size(); ++i) {
      const double sw = std::sqrt(w[i]);
      m.row(i) << sw * (p[i] - mp).transpose(), sw;
      y[i] = sw * q[i][axis];
    }
    const Eigen::Vector4d x = m.colPivHouseholderQr().solve(y);
    t.row(axis).head<3>() = x.head<3>().transpose();
    t(axis, 3) = x[3] - x.head<3>().dot(mp);
  }
  return t;
}

// The paper's 12 parameters on control points that all lie on (nearly) one plane, as points
// surveyed on a road do: the map off that plane is undetermined, so the affine part is fitted in
// the plane's own coordinates (9 parameters) and the plane's normal is carried by the rigid fit's
// rotation. Road points, which is what the georeference maps, lie in that plane.
Eigen::Matrix<double, 3, 4> FitAffineInPlane(const std::vector<Eigen::Vector3d>& p,
                                             const std::vector<Eigen::Vector3d>& q,
                                             const std::vector<double>& w_h,
                                             const std::vector<double>& w_v,
                                             const Eigen::Matrix3d& rigid_rotation) {
  Eigen::Vector3d mp = Eigen::Vector3d::Zero();
  for (const Eigen::Vector3d& x : p) mp += x;
  mp /= static_cast<double>(p.size());
  Eigen::MatrixXd centred(p.size(), 3);
  for (size_t i = 0; i < p.size(); ++i) centred.row(i) = (p[i] - mp).transpose();
  const Eigen::JacobiSVD<Eigen::MatrixXd> svd(centred, Eigen::ComputeThinV);
  const Eigen::Matrix3d basis = svd.matrixV();  // columns e1, e2 (in plane), n (normal)
  Eigen::Matrix3d image;                        // A * basis
  Eigen::Vector3d offset;
  for (int axis = 0; axis < 3; ++axis) {
    const std::vector<double>& w = axis < 2 ? w_h : w_v;
    Eigen::MatrixXd m(p.size(), 3);
    Eigen::VectorXd y(p.size());
    for (size_t i = 0; i < p.size(); ++i) {
      const double sw = std::sqrt(w[i]);
      const Eigen::Vector3d d = p[i] - mp;
      m.row(i) << sw * d.dot(basis.col(0)), sw * d.dot(basis.col(1)), sw;
      y[i] = sw * q[i][axis];
    }
    const Eigen::Vector3d x = m.colPivHouseholderQr().solve(y);
    image(axis, 0) = x[0];
    image(axis, 1) = x[1];
    offset[axis] = x[2];
  }
  image.col(2) = rigid_rotation * basis.col(2);
  Eigen::Matrix<double, 3, 4> t;
  t.leftCols<3>() = image * basis.transpose();
  t.col(3) = offset - t.leftCols<3>() * mp;
  return t;
}

bool Coplanar(const std::vector<Eigen::Vector3d>& pts) {
  const Eigen::Vector3d s = PrincipalSpreads(pts);
  return Degenerate(s[2], s[0]);
}

}  // namespace

GeodeticPoint MeanOrigin(const std::vector<ControlPoint>& points) {
  // Longitudes are averaged as offsets from the first point so that a site on the antimeridian
  // does not average to the other side of the Earth.
  const double lon_ref = points[0].wgs84.lon_deg;
  double lat = 0, dlon = 0, alt = 0;
  for (const ControlPoint& cp : points) {
    lat += cp.wgs84.lat_deg;
    dlon += std::remainder(cp.wgs84.lon_deg - lon_ref, 360.0);
    alt += cp.wgs84.alt_m;
  }
  const double n = static_cast<double>(points.size());
  return {lat / n, std::remainder(lon_ref + dlon / n, 360.0), alt / n};
}

namespace {

// A layout refused as collinear may be one point far from where it belongs: a single point's lat
// and lon swapped puts it thousands of kilometres off, and next to it the others look like one
// line. A rigid map keeps distances, so the point whose median distance to the others differs
// most between the two frames is named, when it differs by more than any survey or LiDAR error
// (100 m, and half the distance); otherwise `refusal` stands.
absl::Status NameAFarPoint(const std::vector<Eigen::Vector3d>& p_lidar,
                           const std::vector<Eigen::Vector3d>& q_enu,
                           const std::vector<ControlPoint>& points, const absl::Status& refusal) {
  const size_t n = p_lidar.size();
  auto median_distance = [n](const std::vector<Eigen::Vector3d>& x, size_t i) {
    std::vector<double> d;
    for (size_t j = 0; j < n; ++j) {
      if (j != i) d.push_back((x[i] - x[j]).norm());
    }
    std::nth_element(d.begin(), d.begin() + d.size() / 2, d.end());
    return d[d.size() / 2];
  };
  size_t worst = 0;
  double worst_gap = -1, worst_p = 0, worst_q = 0;
  for (size_t i = 0; i < n; ++i) {
    const double dp = median_distance(p_lidar, i), dq = median_distance(q_enu, i);
    if (std::abs(dq - dp) > worst_gap) {
      worst = i, worst_gap = std::abs(dq - dp), worst_p = dp, worst_q = dq;
    }
  }
  if (!(worst_gap > 100 + 0.5 * std::min(worst_p, worst_q))) return refusal;
  return absl::InvalidArgumentError(absl::StrFormat(
      "points[%d] (id '%s'): %.4g m from the other surveyed points (median) but %.4g m from them "
      "in the LiDAR frame, where a rigid map keeps distances: its lat and lon swapped, a "
      "mislabelled point, or coordinates in other units?",
      worst, points[worst].id, worst_q, worst_p));
}

// The LiDAR and surveyed (ENU) points of valid inputs, with the ENU frame they are in.
struct CheckedInputs {
  GeodeticPoint origin;
  std::vector<Eigen::Vector3d> p_lidar, q_enu;
  std::vector<double> sigma_h, sigma_v;
};

absl::StatusOr<CheckedInputs> CheckInputs(const std::vector<ControlPoint>& points,
                                          const std::optional<GeodeticPoint>& origin,
                                          const GeoreferenceOptions& options) {
  if (absl::Status s = ValidateGeoreferenceOptions(options); !s.ok()) return s;
  if (points.size() < kMinPoints) {
    return absl::InvalidArgumentError(absl::StrCat(
        "points: ", points.size(), " control points given, need at least ", kMinPoints));
  }
  for (size_t i = 0; i < points.size(); ++i) {
    if (absl::Status s = ValidatePoint(points[i], i); !s.ok()) return s;
  }
  CheckedInputs in;
  in.origin = origin.has_value() ? *origin : MeanOrigin(points);
  absl::StatusOr<EnuConverter> enu = EnuConverter::Create(in.origin, options.enu_model);
  if (!enu.ok()) return enu.status();
  for (const ControlPoint& cp : points) {
    in.p_lidar.push_back(cp.p_lidar_m);
    in.q_enu.push_back(enu->ToEnu(cp.wgs84));
    in.sigma_h.push_back(cp.sigma_h_m);
    in.sigma_v.push_back(cp.sigma_v_m);
  }
  for (absl::Status s :
       {CheckGeometry(in.p_lidar, "LiDAR points"), CheckGeometry(in.q_enu, "surveyed points")}) {
    if (!s.ok()) return NameAFarPoint(in.p_lidar, in.q_enu, points, s);
  }
  // ENU is the tangent plane at its origin: 100 km away its "up" leans 0.9 degrees from the
  // site's, and a site's origin that far is a typing error (lat and lon swapped, a sign).
  constexpr double kMaxOriginDistanceM = 100e3;
  double nearest_m = std::numeric_limits<double>::infinity();
  // Straight-line: east and north alone shrink towards the antipode.
  for (const Eigen::Vector3d& q : in.q_enu) nearest_m = std::min(nearest_m, q.norm());
  if (nearest_m > kMaxOriginDistanceM) {
    return absl::InvalidArgumentError(absl::StrFormat(
        "origin (lat %.6f, lon %.6f): %.0f km from the nearest surveyed point; an ENU origin "
        "belongs at the site (within %.0f km). Lat and lon swapped, or a sign lost?",
        in.origin.lat_deg, in.origin.lon_deg, nearest_m / 1e3, kMaxOriginDistanceM / 1e3));
  }
  return in;
}

}  // namespace

absl::Status ValidateGeoreferenceOptions(const GeoreferenceOptions& options) {
  if (options.method != GeoreferenceMethod::kRigid &&
      options.method != GeoreferenceMethod::kAffine12) {
    return absl::InvalidArgumentError(absl::StrCat("method: unknown GeoreferenceMethod value ",
                                                   static_cast<int>(options.method)));
  }
  if (options.enu_model != EnuModel::kEllipsoid && options.enu_model != EnuModel::kSphere) {
    return absl::InvalidArgumentError(
        absl::StrCat("enu_model: unknown EnuModel value ", static_cast<int>(options.enu_model)));
  }
  if (!(options.max_residual_m > 0 && std::isfinite(options.max_residual_m))) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_residual_m: must be positive and finite, got ", options.max_residual_m));
  }
  return absl::OkStatus();
}

absl::Status ValidateGeoreferenceInputs(const std::vector<ControlPoint>& points,
                                        const std::optional<GeodeticPoint>& origin,
                                        const GeoreferenceOptions& options) {
  return CheckInputs(points, origin, options).status();
}

namespace {

// A fit no survey explains: a point off by more than its survey could be (a mislabelled or
// mis-surveyed point, lat and lon swapped, millimetres), or a 12-parameter map that scales the
// LiDAR's metres into something else. Such a georeference would locate every pixel metres or
// kilometres off with a small bound.
absl::Status CheckPlausible(const GeoreferenceResult& result, const std::vector<double>& sigma_h,
                            const GeoreferenceOptions& options) {
  // The point furthest beyond what its survey allows: a least-squares fit spreads one bad
  // point's error over the others, the bad one keeps the most.
  size_t worst = 0;
  double worst_ratio = 0;
  for (size_t i = 0; i < result.residuals.size(); ++i) {
    const double ratio =
        result.residuals[i].horizontal_m / std::max(options.max_residual_m, 5 * sigma_h[i]);
    if (ratio > worst_ratio) worst = i, worst_ratio = ratio;
  }
  if (worst_ratio > 1) {
    const ControlResidual& r = result.residuals[worst];
    return absl::InvalidArgumentError(absl::StrFormat(
        "points[%d] (id '%s'): %.3g m off the fitted georeference horizontally, the furthest "
        "beyond what its survey allows (%.3g m: max(%.3g m, 5 sigma_h)); the fit's RMS is %.3g m. "
        "A mislabelled or mis-surveyed point (remove it, or give it the sigma_h it has), lat and "
        "lon swapped, or coordinates in other units?",
        worst, r.id, r.horizontal_m, std::max(options.max_residual_m, 5 * sigma_h[worst]),
        options.max_residual_m, result.rms_horizontal_m));
  }
  const Eigen::JacobiSVD<Eigen::Matrix3d> svd(result.T_enu_lidar.leftCols<3>());
  const Eigen::Vector3d scale = svd.singularValues();
  if (scale.maxCoeff() > 2 || scale.minCoeff() < 0.5) {
    return absl::InvalidArgumentError(absl::StrFormat(
        "the fitted map scales LiDAR coordinates by %.3g to %.3g (a LiDAR measures metres: 1): "
        "LiDAR or surveyed coordinates in other units?",
        scale.minCoeff(), scale.maxCoeff()));
  }
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<GeoreferenceResult> Georeference(const std::vector<ControlPoint>& points,
                                                const std::optional<GeodeticPoint>& origin,
                                                const GeoreferenceOptions& options) {
  absl::StatusOr<CheckedInputs> in = CheckInputs(points, origin, options);
  if (!in.ok()) return in.status();
  const std::vector<Eigen::Vector3d>& p_lidar = in->p_lidar;
  const std::vector<Eigen::Vector3d>& q_enu = in->q_enu;
  const std::vector<double>& sigma_h = in->sigma_h;
  const std::vector<double>& sigma_v = in->sigma_v;
  GeoreferenceResult result;
  result.origin = in->origin;
  result.enu_model = options.enu_model;
  result.method = options.method;

  // An RTK height is often twice as uncertain as its position, and a bad height must not tilt
  // the fit: both fits weigh the up residuals by the vertical sigma.
  const AxisWeights w = SurveyWeights(sigma_h, sigma_v, options.use_survey_sigmas);
  if (options.method == GeoreferenceMethod::kRigid) {
    result.T_enu_lidar = FitRigidPerAxis(p_lidar, q_enu, w);
  } else if (Coplanar(p_lidar) || Coplanar(q_enu)) {
    result.T_enu_lidar = FitAffineInPlane(p_lidar, q_enu, w.h, w.v,
                                          FitRigidPerAxis(p_lidar, q_enu, w).leftCols<3>());
    result.note =
        "control points are coplanar: the 12-parameter map was fitted in their plane, the "
        "out-of-plane direction taken from the rigid fit";
  } else {
    result.T_enu_lidar = FitAffine(p_lidar, q_enu, w.h, w.v);
  }
  if (!result.T_enu_lidar.allFinite()) {
    return absl::InternalError(absl::StrCat("Georeference: ", MethodName(options.method),
                                            " fit produced a non-finite transform"));
  }

  double sum_h2 = 0, sum_v2 = 0;
  for (size_t i = 0; i < points.size(); ++i) {
    ControlResidual r;
    r.id = points[i].id;
    r.residual_enu_m =
        result.T_enu_lidar.leftCols<3>() * p_lidar[i] + result.T_enu_lidar.col(3) - q_enu[i];
    r.horizontal_m = r.residual_enu_m.head<2>().norm();
    r.vertical_m = r.residual_enu_m.z();
    sum_h2 += r.horizontal_m * r.horizontal_m;
    sum_v2 += r.vertical_m * r.vertical_m;
    result.max_horizontal_m = std::max(result.max_horizontal_m, r.horizontal_m);
    result.residuals.push_back(std::move(r));
  }
  const double n = static_cast<double>(points.size());
  result.rms_horizontal_m = std::sqrt(sum_h2 / n);
  result.rms_vertical_m = std::sqrt(sum_v2 / n);
  if (absl::Status s = CheckPlausible(result, sigma_h, options); !s.ok()) return s;
  return result;
}

absl::StatusOr<LidarGeoreference> LidarGeoreference::Create(const GeoreferenceResult& result) {
  (void)RadialError95(Eigen::Matrix2d::Identity());  // builds its table here, not in a request
  if (result.method != GeoreferenceMethod::kRigid &&
      result.method != GeoreferenceMethod::kAffine12) {
    return absl::InvalidArgumentError(
        absl::StrCat("method: unknown GeoreferenceMethod value ", static_cast<int>(result.method)));
  }
  absl::StatusOr<EnuConverter> enu = EnuConverter::Create(result.origin, result.enu_model);
  if (!enu.ok()) return enu.status();
  if (!result.T_enu_lidar.allFinite()) {
    return absl::InvalidArgumentError("T_enu_lidar: not finite");
  }
  const Eigen::Matrix3d a = result.T_enu_lidar.leftCols<3>();
  const Eigen::Vector3d sv = Eigen::JacobiSVD<Eigen::Matrix3d>(a).singularValues();
  if (!(sv[2] > kMinConditionInverse * sv[0])) {
    return absl::InvalidArgumentError(absl::StrFormat(
        "T_enu_lidar: the 3x3 part is singular (singular values %.3g, %.3g, %.3g); it cannot map "
        "WGS84 back to the LiDAR frame",
        sv[0], sv[1], sv[2]));
  }
  if (result.method == GeoreferenceMethod::kRigid) {
    const double ortho_err = (a.transpose() * a - Eigen::Matrix3d::Identity()).norm();
    if (ortho_err > kRotationTolerance || a.determinant() < 0) {
      return absl::InvalidArgumentError(absl::StrFormat(
          "T_enu_lidar: method is kRigid but the 3x3 part is not a rotation (|A^T A - I| = %.3g, "
          "det = %.6f)",
          ortho_err, a.determinant()));
    }
  }
  if (!std::isfinite(result.rms_horizontal_m) || result.rms_horizontal_m < 0) {
    return absl::InvalidArgumentError("rms_horizontal_m: must be finite and >= 0");
  }
  return LidarGeoreference(*enu, result.T_enu_lidar, a.inverse(), result.rms_horizontal_m);
}

namespace {

// P(X^2 + k Y^2 <= r^2) for independent standard normal X, Y and 0 < k <= 1, in polar
// coordinates: the density integrated over the radius in closed form leaves
// 1 / (2 pi sqrt(k)) * integral over phi of (1 - exp(-r^2 a / 2)) / a, a = cos^2 + sin^2 / k,
// a smooth periodic integrand, so the trapezoidal rule converges fast (its peak at phi = 0, pi
// is sqrt(k) wide: 4096 nodes resolve it down to k = 1e-3 to ~1e-6).
double RadialCdf(double r, double k) {
  constexpr int kNodes = 4096;
  double sum = 0;
  for (int i = 0; i < kNodes; ++i) {
    const double phi = 2 * M_PI * (i + 0.5) / kNodes;
    const double c = std::cos(phi), s = std::sin(phi);
    const double a = c * c + s * s / k;
    sum += -std::expm1(-0.5 * r * r * a) / a;
  }
  return sum / kNodes / std::sqrt(k);
}

// 95% quantile of sqrt(X^2 + k Y^2) on a grid of k in [0, 1] (index i: k = i / kRatioSteps),
// computed once (secant steps from the line between the ends): 1.95996 at k = 0 (one axis),
// sqrt(5.99146) = 2.44775 at k = 1 (a circle).
constexpr int kRatioSteps = 200;
const std::array<double, kRatioSteps + 1>& Quantile95Table() {
  static const std::array<double, kRatioSteps + 1> table = [] {
    std::array<double, kRatioSteps + 1> t{};
    t[0] = 1.959963984540054;  // the normal's two-sided 95% point
    for (int i = 1; i <= kRatioSteps; ++i) {
      const double k = static_cast<double>(i) / kRatioSteps;
      double r0 = 1.96 + 0.49 * k, r1 = r0 + 0.01;
      double f0 = RadialCdf(r0, k) - 0.95, f1 = RadialCdf(r1, k) - 0.95;
      for (int it = 0; it < 20 && std::abs(f1) > 1e-12 && f1 != f0; ++it) {
        const double r2 = r1 - f1 * (r1 - r0) / (f1 - f0);
        r0 = r1;
        f0 = f1;
        r1 = r2;
        f1 = RadialCdf(r1, k) - 0.95;
      }
      t[i] = r1;
    }
    return t;
  }();
  return table;
}

}  // namespace

double RadialError95(const Eigen::Matrix2d& cov_m2) {
  if (!cov_m2.allFinite()) return std::numeric_limits<double>::infinity();
  const Eigen::Vector2d ev =
      Eigen::SelfAdjointEigenSolver<Eigen::Matrix2d>(0.5 * (cov_m2 + cov_m2.transpose()))
          .eigenvalues();
  if (!ev.allFinite()) return std::numeric_limits<double>::infinity();  // overflowed
  const double major = std::max(ev[1], 0.0), minor = std::clamp(ev[0], 0.0, major);
  if (major == 0) return 0;
  const double x = minor / major * kRatioSteps;
  const int i = std::min(static_cast<int>(x), kRatioSteps - 1);
  const std::array<double, kRatioSteps + 1>& t = Quantile95Table();
  return std::sqrt(major) * (t[i] + (x - i) * (t[i + 1] - t[i]));
}

double LidarGeoreference::HorizontalBound95M(const Eigen::Matrix3d& cov_lidar_m2) const {
  return RadialError95(HorizontalCovarianceEnuM2(cov_lidar_m2));  // infinite when it is
}

Eigen::Matrix2d LidarGeoreference::HorizontalCovarianceEnuM2(
    const Eigen::Matrix3d& cov_lidar_m2) const {
  if (!cov_lidar_m2.allFinite()) {
    return Eigen::Matrix2d::Constant(std::numeric_limits<double>::infinity());
  }
  const Eigen::Matrix3d a = T_enu_lidar_.leftCols<3>();
  Eigen::Matrix2d h = (a * cov_lidar_m2 * a.transpose()).topLeftCorner<2, 2>();
  h.diagonal().array() += rms_horizontal_m_ * rms_horizontal_m_;
  return h;
}

Eigen::Vector3d LidarGeoreference::ToEnu(const Eigen::Vector3d& p_lidar_m) const {
  return T_enu_lidar_.leftCols<3>() * p_lidar_m + T_enu_lidar_.col(3);
}

GeodeticPoint LidarGeoreference::ToWgs84(const Eigen::Vector3d& p_lidar_m) const {
  return enu_.ToWgs84(ToEnu(p_lidar_m));
}

Eigen::Vector3d LidarGeoreference::ToLidar(const GeodeticPoint& p) const {
  return A_inv_ * (enu_.ToEnu(p) - T_enu_lidar_.col(3));
}

}  // namespace roadcalib
