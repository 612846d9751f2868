#include "core/georeference.h"

#include <gtest/gtest.h>
#include <yaml-cpp/yaml.h>

#include <GeographicLib/LocalCartesian.hpp>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <random>
#include <string>
#include <vector>

#include "absl/strings/match.h"
#include "core/result_digest.h"

namespace roadcalib {
namespace {

constexpr double kDeg = M_PI / 180.0;
constexpr double kNan = std::numeric_limits<double>::quiet_NaN();
using Transform = Eigen::Matrix<double, 3, 4>;

std::string DataPath(const std::string& relative) {
  const char* root = std::getenv("ROADCALIB_SOURCE_DIR");
  return std::string(root != nullptr ? root : ".") + "/tests/data/" + relative;
}

// Site origin used by the synthetic surveys: station s040's published gps_position on the A9 test
// field (tests/data/tumtraf-calib/s040_camera_basler_north_16mm.json).
const GeodeticPoint kSite{48.237806, 11.637463, 542.864};

Transform MakeTransform(double yaw_deg, double pitch_deg, double roll_deg,
                        const Eigen::Vector3d& t) {
  const Eigen::Matrix3d r = (Eigen::AngleAxisd(yaw_deg * kDeg, Eigen::Vector3d::UnitZ()) *
                             Eigen::AngleAxisd(pitch_deg * kDeg, Eigen::Vector3d::UnitY()) *
                             Eigen::AngleAxisd(roll_deg * kDeg, Eigen::Vector3d::UnitX()))
                                .toRotationMatrix();
  Transform out;
  out << r, t;
  return out;
}

Eigen::Vector3d Apply(const Transform& t, const Eigen::Vector3d& p) {
  return t.leftCols<3>() * p + t.col(3);
}

// A roadside layout in the LiDAR frame (sensor ~7 m above the road at an intersection): road
// marks 60-75 m out on the four arms and two pole marks a few metres up. The rotation is what
// limits accuracy far out, and it is only as good as the lever arms of the survey: on a narrow
// layout along one road, 1 cm of survey noise costs ~5 cm of height 100 m to the side.
std::vector<Eigen::Vector3d> RoadsideLayout(double ground_z = -7.0) {
  return {{70, 3, ground_z},   {-60, -4, ground_z}, {5, 65, ground_z},
          {-3, -75, ground_z}, {35, 30, -2.5},      {-40, 45, -3.0}};
}

// Control points from a known T_enu_lidar: the surveyed ENU (plus survey noise) is turned into
// WGS84 with GeographicLib::LocalCartesian directly, not with the code under test.
std::vector<ControlPoint> MakeControlPoints(const Transform& t_true,
                                            const std::vector<Eigen::Vector3d>& lidar,
                                            double noise_m, uint32_t seed, double sigma_m = 0.01,
                                            const GeodeticPoint& site = kSite) {
  const GeographicLib::LocalCartesian lc(site.lat_deg, site.lon_deg, site.alt_m);
  std::mt19937 rng(seed);
  std::normal_distribution<double> noise(0, noise_m);
  std::vector<ControlPoint> out;
  for (size_t i = 0; i < lidar.size(); ++i) {
    const Eigen::Vector3d enu =
        Apply(t_true, lidar[i]) + (noise_m > 0 ? Eigen::Vector3d(noise(rng), noise(rng), noise(rng))
                                               : Eigen::Vector3d::Zero());
    ControlPoint cp;
    cp.id = "cp" + std::to_string(i);
    cp.p_lidar_m = lidar[i];
    lc.Reverse(enu.x(), enu.y(), enu.z(), cp.wgs84.lat_deg, cp.wgs84.lon_deg, cp.wgs84.alt_m);
    cp.sigma_h_m = sigma_m;
    cp.sigma_v_m = sigma_m;
    out.push_back(cp);
  }
  return out;
}

// Gives a control point the survey of an ENU position (metres, about kSite), through
// GeographicLib::LocalCartesian directly, not the code under test.
void SetSurveyedEnu(const Eigen::Vector3d& enu, ControlPoint* cp) {
  const GeographicLib::LocalCartesian lc(kSite.lat_deg, kSite.lon_deg, kSite.alt_m);
  lc.Reverse(enu.x(), enu.y(), enu.z(), cp->wgs84.lat_deg, cp->wgs84.lon_deg, cp->wgs84.alt_m);
}

// Road points 100 m from the LiDAR, every 10 degrees around it.
std::vector<Eigen::Vector3d> RingAt100m(double ground_z) {
  std::vector<Eigen::Vector3d> ring;
  for (int deg = 0; deg < 360; deg += 10) {
    ring.emplace_back(100 * std::cos(deg * kDeg), 100 * std::sin(deg * kDeg), ground_z);
  }
  return ring;
}

// The largest distance between where the fit and the truth put road points 100 m from the LiDAR.
double ErrorAt100m(const Transform& fit, const Transform& truth, double ground_z = -7.0) {
  double worst = 0;
  for (const Eigen::Vector3d& p : RingAt100m(ground_z)) {
    worst = std::max(worst, (Apply(fit, p) - Apply(truth, p)).norm());
  }
  return worst;
}

// Monte Carlo over noisy surveys: the error at 100 m as the RMS over trials at each point of the
// ring, in the worst direction (a 1-sigma figure), and the single worst error seen.
struct MonteCarloError {
  double rms_m = 0;
  double worst_m = 0;
};
template <typename FitFn>
MonteCarloError ErrorAt100mOverTrials(const Transform& truth, double ground_z, int trials,
                                      FitFn fit) {
  const std::vector<Eigen::Vector3d> ring = RingAt100m(ground_z);
  std::vector<double> sum_sq(ring.size(), 0);
  MonteCarloError out;
  for (int trial = 1; trial <= trials; ++trial) {
    const Transform t = fit(static_cast<uint32_t>(trial));
    for (size_t i = 0; i < ring.size(); ++i) {
      const double e = (Apply(t, ring[i]) - Apply(truth, ring[i])).norm();
      sum_sq[i] += e * e;
      out.worst_m = std::max(out.worst_m, e);
    }
  }
  for (double s : sum_sq) out.rms_m = std::max(out.rms_m, std::sqrt(s / trials));
  return out;
}

const Transform kTruth = MakeTransform(37, 1.5, -2.0, {14.2, -63.7, 4.1});

GeoreferenceResult MustFit(const std::vector<ControlPoint>& cps,
                           const std::optional<GeodeticPoint>& origin,
                           const GeoreferenceOptions& options) {
  absl::StatusOr<GeoreferenceResult> r = Georeference(cps, origin, options);
  EXPECT_TRUE(r.ok()) << r.status();
  return r.ok() ? *r : GeoreferenceResult{};
}

TEST(GeoreferenceTest, RigidRecoversExactTransformWithoutNoise) {
  const std::vector<ControlPoint> cps = MakeControlPoints(kTruth, RoadsideLayout(), 0, 1);
  const GeoreferenceResult r = MustFit(cps, kSite, {});
  EXPECT_EQ(r.method, GeoreferenceMethod::kRigid);
  EXPECT_LT((r.T_enu_lidar - kTruth).norm(), 1e-7);
  EXPECT_NEAR(r.T_enu_lidar.leftCols<3>().determinant(), 1.0, 1e-12);
  EXPECT_LT(r.rms_horizontal_m, 1e-7);
  EXPECT_LT(r.rms_vertical_m, 1e-7);
  ASSERT_EQ(r.residuals.size(), cps.size());
  EXPECT_EQ(r.residuals[3].id, "cp3");
}

// A change that moves Georeference's result must bump kGeoreferenceAlgorithm (see
// ItsResultIsPinnedToItsAlgorithmVersion in road_test): both methods' transforms on a noisy survey,
// to 1e-7 (rotation entries; metres), and their residual RMS.
TEST(GeoreferenceTest, ItsResultIsPinnedToItsAlgorithmVersion) {
  ResultDigest digest;
  for (GeoreferenceMethod method : {GeoreferenceMethod::kRigid, GeoreferenceMethod::kAffine12}) {
    GeoreferenceOptions options;
    options.method = method;
    const GeoreferenceResult r =
        MustFit(MakeControlPoints(kTruth, RoadsideLayout(), 0.01, 3), kSite, options);
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 4; ++j) digest.Add(r.T_enu_lidar(i, j), 1e-7);
    }
    digest.Add(r.rms_horizontal_m, 1e-7);
    digest.Add(r.rms_vertical_m, 1e-7);
  }
  std::printf("Georeference/%d: digest %s\n", kGeoreferenceAlgorithm, digest.Hex().c_str());
  EXPECT_EQ(kGeoreferenceAlgorithm, 1);
  EXPECT_EQ(digest.Hex(), "761ad56d1dd7aa26")
      << "the result for the same inputs and options changed: bump kGeoreferenceAlgorithm "
         "(core/georeference.h), so that "
         "artifacts of the old algorithm are reported outdated, and record the new version and "
         "digest here";
}

TEST(GeoreferenceTest, RigidWithCentimetreNoiseIsWithinTwoCentimetresAt100m) {
  constexpr int kTrials = 200;
  double rms_h_sum = 0;
  const MonteCarloError e = ErrorAt100mOverTrials(kTruth, -7.0, kTrials, [&](uint32_t seed) {
    const std::vector<ControlPoint> cps = MakeControlPoints(kTruth, RoadsideLayout(), 0.01, seed);
    const GeoreferenceResult r = MustFit(cps, kSite, {});
    rms_h_sum += r.rms_horizontal_m;
    // Residuals are what a 1 cm survey leaves after fitting 6 parameters to 18 numbers.
    EXPECT_LT(r.max_horizontal_m, 0.05);
    for (const ControlResidual& res : r.residuals) {
      EXPECT_NEAR(res.horizontal_m, res.residual_enu_m.head<2>().norm(), 1e-12);
      EXPECT_EQ(res.vertical_m, res.residual_enu_m.z());
    }
    return r.T_enu_lidar;
  });
  std::printf(
      "rigid, 6 points, 1 cm noise, %d trials: error at 100 m rms %.1f mm (worst "
      "direction), worst single %.1f mm; mean rms horizontal residual %.1f mm\n",
      kTrials, e.rms_m * 1e3, e.worst_m * 1e3, rms_h_sum / kTrials * 1e3);
  EXPECT_LT(e.rms_m, 0.02);
  EXPECT_LT(e.worst_m, 0.05);
  // sqrt((18 - 6) / 18) * 1 cm * sqrt(2) horizontal: the expected rms residual of a correct fit.
  EXPECT_NEAR(rms_h_sum / kTrials, 0.0115, 0.002);
}

// Residuals are fitted minus surveyed, in ENU: moving one survey point 0.3 m north (and giving it
// a tiny weight) leaves a residual of -0.3 m north on it.
TEST(GeoreferenceTest, ResidualSignIsFittedMinusSurveyed) {
  std::vector<ControlPoint> cps = MakeControlPoints(kTruth, RoadsideLayout(), 0, 1);
  const Eigen::Vector3d moved = Apply(kTruth, cps[2].p_lidar_m) + Eigen::Vector3d(0, 0.3, 0);
  SetSurveyedEnu(moved, &cps[2]);
  cps[2].sigma_h_m = 100;
  const GeoreferenceResult r = MustFit(cps, kSite, {});
  EXPECT_NEAR(r.residuals[2].residual_enu_m.y(), -0.3, 1e-4);
  EXPECT_NEAR(r.residuals[2].horizontal_m, 0.3, 1e-4);
  EXPECT_NEAR(r.max_horizontal_m, 0.3, 1e-4);
}

TEST(GeoreferenceTest, LargeSigmaDownWeightsABadPoint) {
  std::vector<ControlPoint> cps = MakeControlPoints(kTruth, RoadsideLayout(), 0.01, 3);
  // Point 2 (65 m out) was surveyed badly: 0.5 m off, and the survey says so.
  const Eigen::Vector3d bad = Apply(kTruth, cps[2].p_lidar_m) + Eigen::Vector3d(0.3, -0.4, 0);
  SetSurveyedEnu(bad, &cps[2]);
  cps[2].sigma_h_m = 0.5;
  cps[2].sigma_v_m = 0.5;

  const GeoreferenceResult weighted = MustFit(cps, kSite, {});
  GeoreferenceOptions unweighted_options;
  unweighted_options.use_survey_sigmas = false;
  const GeoreferenceResult unweighted = MustFit(cps, kSite, unweighted_options);
  const double err_w = ErrorAt100m(weighted.T_enu_lidar, kTruth);
  const double err_u = ErrorAt100m(unweighted.T_enu_lidar, kTruth);
  std::printf(
      "bad point (0.5 m, sigma 0.5 m): error at 100 m weighted %.1f mm, unweighted %.1f "
      "mm; its residual weighted %.3f m, unweighted %.3f m\n",
      err_w * 1e3, err_u * 1e3, weighted.residuals[2].horizontal_m,
      unweighted.residuals[2].horizontal_m);
  EXPECT_LT(err_w, 0.03);
  EXPECT_GT(err_u, 3 * err_w);
  // Down-weighted, the bad point keeps its error in its residual instead of bending the fit.
  EXPECT_NEAR(weighted.residuals[2].horizontal_m, 0.5, 0.03);
  EXPECT_LT(unweighted.residuals[2].horizontal_m, weighted.residuals[2].horizontal_m - 0.05);
}

// The vertical sigma weighs the heights alone (site-bundle.md: sigma_h and sigma_v weight the fit):
// a point whose height is 2 m off and says so (sigma_v 1000 m) leaves the fit where the others put
// it, while its position still counts; with a centimetre sigma_v the same height tilts the fit.
TEST(GeoreferenceTest, VerticalSigmaWeighsTheHeightsAlone) {
  std::vector<ControlPoint> cps = MakeControlPoints(kTruth, RoadsideLayout(), 0, 1);
  const Eigen::Vector3d high = Apply(kTruth, cps[2].p_lidar_m) + Eigen::Vector3d(0, 0, 2.0);
  SetSurveyedEnu(high, &cps[2]);
  const GeoreferenceResult trusted = MustFit(cps, kSite, {});
  cps[2].sigma_v_m = 1000;
  const GeoreferenceResult doubted = MustFit(cps, kSite, {});
  const double err_trusted = ErrorAt100m(trusted.T_enu_lidar, kTruth);
  const double err_doubted = ErrorAt100m(doubted.T_enu_lidar, kTruth);
  std::printf(
      "a 2 m height blunder: error at 100 m %.1f mm with sigma_v 0.01 m, %.3f mm with 1000 m\n",
      err_trusted * 1e3, err_doubted * 1e3);
  EXPECT_GT(err_trusted, 0.5);
  EXPECT_LT(err_doubted, 1e-3);
  EXPECT_NEAR(doubted.residuals[2].residual_enu_m.z(), -2.0, 1e-3);
  EXPECT_LT(doubted.residuals[2].horizontal_m, 1e-3);
  EXPECT_NEAR(doubted.T_enu_lidar.leftCols<3>().determinant(), 1.0, 1e-12);
  // Its horizontal position still counts: moved 0.5 m east as well, with sigma_h 0.01 m, it pulls
  // the fit, where a doubted position (sigma_h 1000 m) would not.
  const Eigen::Vector3d moved = high + Eigen::Vector3d(0.5, 0, 0);
  SetSurveyedEnu(moved, &cps[2]);
  EXPECT_GT(ErrorAt100m(MustFit(cps, kSite, {}).T_enu_lidar, kTruth), 0.05);
  cps[2].sigma_h_m = 1000;
  EXPECT_LT(ErrorAt100m(MustFit(cps, kSite, {}).T_enu_lidar, kTruth), 1e-3);
}

// With the vertical sigmas alone known (sigma_h 0 everywhere), the heights are still weighted by
// them and the positions by their typical value: a doubted height drops out, its position stays.
TEST(GeoreferenceTest, VerticalSigmasAloneWeighTheHeightsAndKeepThePositions) {
  std::vector<ControlPoint> cps = MakeControlPoints(kTruth, RoadsideLayout(), 0, 1);
  for (ControlPoint& cp : cps) cp.sigma_h_m = 0;
  const Eigen::Vector3d high = Apply(kTruth, cps[4].p_lidar_m) + Eigen::Vector3d(0, 0, 2.0);
  SetSurveyedEnu(high, &cps[4]);
  cps[4].sigma_v_m = 1000;
  EXPECT_LT(ErrorAt100m(MustFit(cps, kSite, {}).T_enu_lidar, kTruth), 1e-3);
  const Eigen::Vector3d moved = high + Eigen::Vector3d(0, 0.5, 0);
  SetSurveyedEnu(moved, &cps[4]);
  EXPECT_GT(ErrorAt100m(MustFit(cps, kSite, {}).T_enu_lidar, kTruth), 0.05);
}

// A second check of the per-axis fit, by its definition: with every point's own horizontal and
// vertical sigma, no small rotation or translation lowers the weighted cost it minimises.
TEST(GeoreferenceTest, PerAxisRigidFitIsAMinimumOfItsWeightedCost) {
  std::vector<ControlPoint> cps = MakeControlPoints(kTruth, RoadsideLayout(), 0.03, 4);
  const double sigma_h[] = {0.01, 0.02, 0.01, 0.05, 0.015, 0.01};
  const double sigma_v[] = {0.03, 0.01, 0.2, 0.02, 0.015, 0.06};
  for (size_t i = 0; i < cps.size(); ++i) {
    cps[i].sigma_h_m = sigma_h[i];
    cps[i].sigma_v_m = sigma_v[i];
  }
  const GeoreferenceResult r = MustFit(cps, kSite, {});
  const GeographicLib::LocalCartesian lc(kSite.lat_deg, kSite.lon_deg, kSite.alt_m);
  std::vector<Eigen::Vector3d> q;
  for (const ControlPoint& cp : cps) {
    Eigen::Vector3d e;
    lc.Forward(cp.wgs84.lat_deg, cp.wgs84.lon_deg, cp.wgs84.alt_m, e.x(), e.y(), e.z());
    q.push_back(e);
  }
  const auto cost = [&](const Transform& t) {
    double c = 0;
    for (size_t i = 0; i < cps.size(); ++i) {
      const Eigen::Vector3d res = Apply(t, cps[i].p_lidar_m) - q[i];
      c += res.head<2>().squaredNorm() / (sigma_h[i] * sigma_h[i]) +
           res.z() * res.z() / (sigma_v[i] * sigma_v[i]);
    }
    return c;
  };
  const double best = cost(r.T_enu_lidar);
  for (int k = 0; k < 6; ++k) {
    for (double sign : {-1.0, 1.0}) {
      Transform t = r.T_enu_lidar;
      if (k < 3) {
        const double angle = sign * 1e-5;  // rad
        t.leftCols<3>() = Eigen::AngleAxisd(angle, Eigen::Vector3d::Unit(k)).toRotationMatrix() *
                          r.T_enu_lidar.leftCols<3>();
      } else {
        t(k - 3, 3) += sign * 1e-4;  // m
      }
      EXPECT_GE(cost(t), best * (1 - 1e-9)) << "direction " << k << " sign " << sign;
    }
  }
  // The unweighted fit is not at that minimum: the weights matter.
  GeoreferenceOptions unweighted;
  unweighted.use_survey_sigmas = false;
  EXPECT_GT(cost(MustFit(cps, kSite, unweighted).T_enu_lidar), best * 1.01);
}

// With one sigma for every axis of every point, the per-axis refinement has nothing to change:
// the weighted fit is the unweighted closed form.
TEST(GeoreferenceTest, EqualSigmasEverywhereGiveTheUnweightedFit) {
  const std::vector<ControlPoint> cps = MakeControlPoints(kTruth, RoadsideLayout(), 0.02, 9, 0.03);
  GeoreferenceOptions unweighted;
  unweighted.use_survey_sigmas = false;
  EXPECT_LT(
      (MustFit(cps, kSite, {}).T_enu_lidar - MustFit(cps, kSite, unweighted).T_enu_lidar).norm(),
      1e-9);
}

// An unknown sigma (0) among known ones counts as a typical point, not as a 1 m sigma.
TEST(GeoreferenceTest, UnknownSigmaAmongKnownOnesCountsAsTypical) {
  std::vector<ControlPoint> cps = MakeControlPoints(kTruth, RoadsideLayout(), 0.01, 5);
  const GeoreferenceResult all_known = MustFit(cps, kSite, {});
  cps[1].sigma_h_m = 0;
  cps[1].sigma_v_m = 0;
  const GeoreferenceResult one_unknown = MustFit(cps, kSite, {});
  EXPECT_LT((all_known.T_enu_lidar - one_unknown.T_enu_lidar).norm(), 1e-9);
}

TEST(GeoreferenceTest, DefaultOriginIsTheMeanOfTheControlPoints) {
  const std::vector<ControlPoint> cps = MakeControlPoints(kTruth, RoadsideLayout(), 0, 1);
  const GeoreferenceResult r = MustFit(cps, std::nullopt, {});
  double lat = 0, lon = 0, alt = 0;
  for (const ControlPoint& cp : cps) {
    lat += cp.wgs84.lat_deg / cps.size();
    lon += cp.wgs84.lon_deg / cps.size();
    alt += cp.wgs84.alt_m / cps.size();
  }
  EXPECT_NEAR(r.origin.lat_deg, lat, 1e-12);
  EXPECT_NEAR(r.origin.lon_deg, lon, 1e-12);
  EXPECT_NEAR(r.origin.alt_m, alt, 1e-9);
  EXPECT_LT(r.rms_horizontal_m, 1e-7);

  // Whatever the origin, WGS84 out of the applied georeference is the truth's WGS84.
  absl::StatusOr<LidarGeoreference> geo = LidarGeoreference::Create(r);
  ASSERT_TRUE(geo.ok()) << geo.status();
  const GeographicLib::LocalCartesian lc(kSite.lat_deg, kSite.lon_deg, kSite.alt_m);
  for (const Eigen::Vector3d& p : {Eigen::Vector3d(100, 0, -7), Eigen::Vector3d(-20, 90, -6)}) {
    const GeodeticPoint g = geo->ToWgs84(p);
    double x, y, z;
    lc.Forward(g.lat_deg, g.lon_deg, g.alt_m, x, y, z);
    EXPECT_LT((Eigen::Vector3d(x, y, z) - Apply(kTruth, p)).norm(), 1e-6);
  }
}

TEST(GeoreferenceTest, DefaultOriginAveragesAcrossTheAntimeridian) {
  const GeodeticPoint dateline{-16.5, 179.9995, 20};
  const std::vector<ControlPoint> cps = MakeControlPoints(
      MakeTransform(0, 0, 0, {0, 0, 0}),
      {{-80, 0, 0}, {-70, 10, 0}, {80, 0, 0}, {70, -10, 0}, {0, 30, 5}}, 0, 1, 0.01, dateline);
  ASSERT_GT(cps[0].wgs84.lon_deg, 179);
  ASSERT_LT(cps[2].wgs84.lon_deg, -179);
  const GeoreferenceResult r = MustFit(cps, std::nullopt, {});
  EXPECT_GT(std::abs(r.origin.lon_deg), 179.99);
  EXPECT_LT(r.rms_horizontal_m, 1e-6);
}

TEST(GeoreferenceTest, Affine12RecoversRigidAndAffineMaps) {
  // Noise-free: exact for the rigid truth and for a genuinely affine one (0.2% scale, shear).
  Transform affine = kTruth;
  affine.leftCols<3>() *= Eigen::Vector3d(1.002, 0.999, 1.0).asDiagonal();
  affine(0, 1) += 0.003;
  GeoreferenceOptions options;
  options.method = GeoreferenceMethod::kAffine12;
  for (const Transform& truth : {kTruth, affine}) {
    const std::vector<ControlPoint> cps = MakeControlPoints(truth, RoadsideLayout(), 0, 1);
    const GeoreferenceResult r = MustFit(cps, kSite, options);
    EXPECT_EQ(r.method, GeoreferenceMethod::kAffine12);
    EXPECT_LT((r.T_enu_lidar - truth).norm(), 1e-6);
    EXPECT_LT(r.rms_horizontal_m, 1e-6);
  }
  // The rigid model cannot absorb the scale: its residuals show it.
  const GeoreferenceResult rigid =
      MustFit(MakeControlPoints(affine, RoadsideLayout(), 0, 1), kSite, {});
  EXPECT_GT(rigid.max_horizontal_m, 0.02);

  // With 1 cm noise: 12 parameters from 18 numbers extrapolate worse than 6 do.
  const MonteCarloError e = ErrorAt100mOverTrials(kTruth, -7.0, 200, [&](uint32_t seed) {
    return MustFit(MakeControlPoints(kTruth, RoadsideLayout(), 0.01, seed), kSite, options)
        .T_enu_lidar;
  });
  std::printf("affine12, 6 points, 1 cm noise: error at 100 m rms %.1f mm, worst %.1f mm\n",
              e.rms_m * 1e3, e.worst_m * 1e3);
  EXPECT_LT(e.rms_m, 0.1);
}

TEST(GeoreferenceTest, Affine12OnCoplanarPointsFitsInTheirPlane) {
  // Points surveyed on a road are coplanar: the 12 parameters are undetermined off that plane,
  // so the affine part is fitted in the plane and the normal comes from the rigid fit.
  std::vector<Eigen::Vector3d> flat = RoadsideLayout();
  for (Eigen::Vector3d& p : flat) p.z() = -7.0 + 0.002 * p.x();  // a gently sloping road
  const std::vector<ControlPoint> cps = MakeControlPoints(kTruth, flat, 0.01, 1);
  GeoreferenceOptions options;
  options.method = GeoreferenceMethod::kAffine12;
  absl::StatusOr<GeoreferenceResult> r = Georeference(cps, kSite, options);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_TRUE(absl::StrContains(r->note, "coplanar")) << r->note;
  // Road-level points 100 m out map close to the truth (the plane is what the map is used on).
  EXPECT_LT(ErrorAt100m(r->T_enu_lidar, kTruth), 0.15);
  const GeoreferenceResult rigid = MustFit(cps, kSite, {});
  EXPECT_LT(ErrorAt100m(rigid.T_enu_lidar, kTruth), 0.03);
  EXPECT_TRUE(rigid.note.empty());
}

// Georeference's refusal of `cps`: INVALID_ARGUMENT with `message` in it.
absl::Status ExpectRefused(const std::vector<ControlPoint>& cps,
                           const std::optional<GeodeticPoint>& origin,
                           const GeoreferenceOptions& options, const std::string& message) {
  absl::StatusOr<GeoreferenceResult> r = Georeference(cps, origin, options);
  EXPECT_FALSE(r.ok()) << message;
  EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_TRUE(absl::StrContains(r.status().message(), message)) << r.status();
  return r.status();
}

TEST(GeoreferenceTest, RejectsBadInputs) {
  const std::vector<ControlPoint> good = MakeControlPoints(kTruth, RoadsideLayout(), 0, 1);
  auto expect_invalid = [](const std::vector<ControlPoint>& cps,
                           const std::optional<GeodeticPoint>& origin,
                           const GeoreferenceOptions& options, const std::string& message) {
    const absl::Status s = ExpectRefused(cps, origin, options, message);
    // A client's check before it publishes anything says the same.
    EXPECT_EQ(ValidateGeoreferenceInputs(cps, origin, options), s);
  };
  EXPECT_TRUE(ValidateGeoreferenceInputs(good, kSite, {}).ok());
  expect_invalid({good.begin(), good.begin() + 3}, kSite, {}, "points: 3 control points");

  std::vector<ControlPoint> cps = good;
  cps[2].wgs84.lat_deg = kNan;
  expect_invalid(cps, kSite, {}, "points[2].wgs84.lat_deg: not finite");
  cps = good;
  cps[4].p_lidar_m.y() = std::numeric_limits<double>::infinity();
  expect_invalid(cps, kSite, {}, "points[4].p_lidar_m: not finite");
  cps = good;
  cps[1].wgs84.lat_deg = 91;
  expect_invalid(cps, kSite, {}, "points[1].wgs84.lat_deg: 91 outside");
  cps = good;
  cps[0].sigma_h_m = -0.01;
  expect_invalid(cps, kSite, {}, "points[0].sigma_h_m: -0.01 must be 0 (unknown) or within");
  cps = good;
  cps[2].sigma_v_m = 1e-9;  // its weight 1e18 would swamp every other point
  expect_invalid(cps, kSite, {}, "points[2].sigma_v_m: 1e-09 must be 0 (unknown) or within");
  cps = good;
  cps[3].sigma_h_m = 1e7;
  expect_invalid(cps, kSite, {}, "points[3].sigma_h_m: 1e+07 must be");

  // Collinear: marks along one lane line, with centimetre jitter.
  const std::vector<ControlPoint> line = MakeControlPoints(
      kTruth, {{5, 2, -7}, {20, 2.01, -7}, {40, 1.99, -7.01}, {70, 2, -6.99}}, 0, 1);
  expect_invalid(line, kSite, {}, "collinear");

  expect_invalid(good, GeodeticPoint{kNan, 11, 500}, {}, "origin.lat_deg: not finite");
  // An origin with lat and lon swapped (site.yaml's), thousands of km from the site: its ENU
  // frame would lean tens of degrees there.
  expect_invalid(good, GeodeticPoint{kSite.lon_deg, kSite.lat_deg, kSite.alt_m}, {},
                 "km from the nearest surveyed point; an ENU origin belongs at the site (within "
                 "100 km). Lat and lon swapped");
  GeoreferenceOptions bad_options;
  bad_options.method = static_cast<GeoreferenceMethod>(9);
  expect_invalid(good, kSite, bad_options, "method:");
  EXPECT_FALSE(ValidateGeoreferenceOptions(bad_options).ok());
  EXPECT_TRUE(ValidateGeoreferenceOptions({}).ok());
}

// A fit that no survey explains is refused, naming the point and the likely cause: lat and lon
// swapped, LiDAR coordinates in millimetres (the 12-parameter map would absorb the factor), a
// mislabelled point. A point whose survey says it is that coarse is kept.
TEST(GeoreferenceTest, RefusesAFitNoSurveyExplains) {
  const std::vector<ControlPoint> good = MakeControlPoints(kTruth, RoadsideLayout(), 0.01, 1);
  GeoreferenceOptions affine;
  affine.method = GeoreferenceMethod::kAffine12;
  std::vector<ControlPoint> swapped = good;
  for (ControlPoint& c : swapped) std::swap(c.wgs84.lat_deg, c.wgs84.lon_deg);
  ExpectRefused(swapped, std::nullopt, {}, "m off the fitted georeference horizontally");
  std::vector<ControlPoint> mm = good;
  for (ControlPoint& c : mm) c.p_lidar_m *= 1000;
  ExpectRefused(mm, kSite, {}, "the furthest beyond what its survey allows");
  ExpectRefused(mm, kSite, affine, "the fitted map scales LiDAR coordinates by 0.001");
  std::vector<ControlPoint> mislabelled = good;
  std::swap(mislabelled[1].id, mislabelled[4].id);
  std::swap(mislabelled[1].p_lidar_m, mislabelled[4].p_lidar_m);
  ExpectRefused(mislabelled, kSite, {}, "A mislabelled or mis-surveyed point");
  // One point 4 m off: the fit spreads its error over the others, and that point is the one named.
  std::vector<ControlPoint> one_off = good;
  const Eigen::Vector3d off = Apply(kTruth, one_off[3].p_lidar_m) + Eigen::Vector3d(0, 4, 0);
  SetSurveyedEnu(off, &one_off[3]);
  ExpectRefused(one_off, kSite, {}, absl::StrCat("points[3] (id '", one_off[3].id, "')"));
  // The same fault, with the survey saying those two points are known to 100 m only: kept.
  mislabelled[1].sigma_h_m = mislabelled[4].sigma_h_m = 100;
  EXPECT_TRUE(Georeference(mislabelled, kSite, {}).ok())
      << Georeference(mislabelled, kSite, {}).status();
  GeoreferenceOptions lenient;
  lenient.max_residual_m = 1e6;
  EXPECT_TRUE(Georeference(swapped, std::nullopt, lenient).ok());
  lenient.max_residual_m = 0;
  EXPECT_FALSE(ValidateGeoreferenceOptions(lenient).ok());
}

// One point's lat and lon swapped puts it ~4000 km off, and beside it the others look like one
// line: that point is named, not the layout. The whole survey swapped keeps its distances roughly
// and is left to the fit's check (RefusesAFitNoSurveyExplains).
TEST(GeoreferenceTest, NamesTheOnePointFarFromTheOthers) {
  std::vector<ControlPoint> cps = MakeControlPoints(kTruth, RoadsideLayout(), 0.01, 1);
  std::swap(cps[2].wgs84.lat_deg, cps[2].wgs84.lon_deg);
  for (const std::optional<GeodeticPoint>& origin :
       {std::optional<GeodeticPoint>(kSite), std::optional<GeodeticPoint>()}) {
    const absl::Status s = ValidateGeoreferenceInputs(cps, origin, {});
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
    EXPECT_TRUE(absl::StrContains(s.message(), absl::StrCat("points[2] (id '", cps[2].id, "')")))
        << s;
    EXPECT_TRUE(absl::StrContains(s.message(), "lat and lon swapped")) << s;
  }
}

// A LiDAR layout that is fine with a survey along one line: the surveyed side is checked too.
TEST(GeoreferenceTest, InputCheckSeesACollinearSurvey) {
  std::vector<ControlPoint> cps = MakeControlPoints(kTruth, RoadsideLayout(), 0, 1);
  for (size_t i = 0; i < cps.size(); ++i) {
    cps[i].wgs84 = {kSite.lat_deg + 1e-4 * static_cast<double>(i), kSite.lon_deg, kSite.alt_m};
  }
  const absl::Status s = ValidateGeoreferenceInputs(cps, kSite, {});
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_TRUE(absl::StrContains(s.message(), "points: the surveyed points are (nearly) collinear"))
      << s;
  EXPECT_EQ(Georeference(cps, kSite, {}).status(), s);
}

TEST(LidarGeoreferenceTest, RoundTripsAndRejectsBadResults) {
  const GeoreferenceResult r =
      MustFit(MakeControlPoints(kTruth, RoadsideLayout(), 0.01, 2), kSite, {});
  absl::StatusOr<LidarGeoreference> geo = LidarGeoreference::Create(r);
  ASSERT_TRUE(geo.ok()) << geo.status();
  for (const Eigen::Vector3d& p :
       {Eigen::Vector3d(0, 0, 0), Eigen::Vector3d(120, -30, -7), Eigen::Vector3d(-60, 80, 3)}) {
    EXPECT_LT((geo->ToEnu(p) - Apply(r.T_enu_lidar, p)).norm(), 1e-12);
    EXPECT_LT((geo->ToLidar(geo->ToWgs84(p)) - p).norm(), 1e-6);
  }

  GeoreferenceResult bad = r;
  bad.T_enu_lidar(0, 0) += 0.01;  // no longer a rotation
  EXPECT_EQ(LidarGeoreference::Create(bad).status().code(), absl::StatusCode::kInvalidArgument);
  bad.method = GeoreferenceMethod::kAffine12;  // ... which is fine for an affine map
  EXPECT_TRUE(LidarGeoreference::Create(bad).ok());
  bad.T_enu_lidar.col(2) = bad.T_enu_lidar.col(1);  // singular
  EXPECT_TRUE(absl::StrContains(LidarGeoreference::Create(bad).status().message(), "singular"));
  bad = r;
  bad.T_enu_lidar(1, 3) = kNan;
  EXPECT_EQ(LidarGeoreference::Create(bad).status().code(), absl::StatusCode::kInvalidArgument);
  bad = r;
  bad.origin.lat_deg = 95;
  EXPECT_EQ(LidarGeoreference::Create(bad).status().code(), absl::StatusCode::kInvalidArgument);
}

// A real roadside LiDAR pose: TUM Traffic's s110 south Ouster to its station base (about 7.5 m
// above the base). Taking the base frame as the site's ENU, a survey of road marks seen by that
// LiDAR must give the published transform back.
TEST(GeoreferenceTest, RecoversTumTrafS110LidarPose) {
  const YAML::Node root = YAML::LoadFile(DataPath("tumtraf-calib/s110_lidar_ouster_south.json"));
  const YAML::Node m = root["transformation_matrix_s110_lidar_ouster_south_to_s110_base"];
  ASSERT_TRUE(m.IsSequence());
  Transform t_base_lidar;
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 4; ++c) t_base_lidar(r, c) = m[r][c].as<double>();
  }
  EXPECT_NEAR(t_base_lidar(2, 3), 7.48077521, 1e-9);  // the published height, read right
  // The file's rotation is given to 8 digits: orthonormal to ~1e-7, which bounds the agreement.
  const double ortho_err = (t_base_lidar.leftCols<3>().transpose() * t_base_lidar.leftCols<3>() -
                            Eigen::Matrix3d::Identity())
                               .norm();
  ASSERT_LT(ortho_err, 1e-6);

  // Road marks 7.5 m below the LiDAR on the arms of the intersection, and two on gantry legs.
  const std::vector<Eigen::Vector3d> lidar = {{65, 4, -7.4},   {-55, -6, -7.6}, {8, 70, -7.8},
                                              {-5, -72, -7.3}, {30, 25, -1.5},  {-35, 40, -2.0}};
  const GeoreferenceResult exact = MustFit(MakeControlPoints(t_base_lidar, lidar, 0, 1), kSite, {});
  EXPECT_LT((exact.T_enu_lidar - t_base_lidar).cwiseAbs().maxCoeff(), 1e-5);
  EXPECT_LT(ErrorAt100m(exact.T_enu_lidar, t_base_lidar, -7.5), 1e-4);

  double worst_deg = 0;
  const MonteCarloError e = ErrorAt100mOverTrials(t_base_lidar, -7.5, 200, [&](uint32_t seed) {
    const GeoreferenceResult r =
        MustFit(MakeControlPoints(t_base_lidar, lidar, 0.01, seed), kSite, {});
    const Eigen::Matrix3d dr = r.T_enu_lidar.leftCols<3>() * t_base_lidar.leftCols<3>().transpose();
    worst_deg = std::max(worst_deg, Eigen::AngleAxisd(dr).angle() / kDeg);
    return r.T_enu_lidar;
  });
  std::printf(
      "TUM Traffic s110 south LiDAR pose, 1 cm survey: error at 100 m rms %.1f mm, worst "
      "%.1f mm; worst rotation error %.4f deg\n",
      e.rms_m * 1e3, e.worst_m * 1e3, worst_deg);
  EXPECT_LT(e.rms_m, 0.02);
  EXPECT_LT(e.worst_m, 0.05);
}

// P(X^2 + k Y^2 <= r^2) by another route than the implementation's: over x = r sin(theta), of
// phi(x) P(|Y| <= sqrt((r^2 - x^2) / k)), Simpson's rule on a smooth integrand.
double CartesianCdf(double r, double k) {
  constexpr int kSteps = 20000;  // even
  const double h = M_PI / kSteps;
  double sum = 0;
  for (int i = 0; i <= kSteps; ++i) {
    const double t = -M_PI / 2 + i * h;
    const double x = r * std::sin(t), w = r * std::cos(t);
    const double f =
        std::exp(-0.5 * x * x) / std::sqrt(2 * M_PI) * std::erf(w / std::sqrt(2 * k)) * w;
    sum += f * (i == 0 || i == kSteps ? 1 : (i % 2 == 1 ? 4 : 2));
  }
  return sum * h / 3;
}

// The 95% radius: its ends are the normal's 1.960 sigma and chi2_2's sqrt(5.991) sigma; in
// between it matches the second quadrature to 1e-4; and for ellipses from a line to a circle, in
// any orientation, 95% of Gaussian draws fall within it.
TEST(LidarGeoreferenceTest, HorizontalCovarianceIsTheLidarCovarianceTurnedIntoEnu) {
  // LiDAR x points north, y west, and the LiDAR is rolled 30 degrees about its x axis: east =
  // -(cos30 y - sin30 z) and north = x, so var(east) = cos^2 30 var(y) + sin^2 30 var(z).
  GeoreferenceResult r;
  r.origin = kSite;
  r.rms_horizontal_m = 0.02;
  const double c = std::cos(M_PI / 6), s = std::sin(M_PI / 6);
  const Eigen::Matrix3d yaw = Eigen::AngleAxisd(M_PI / 2, Eigen::Vector3d::UnitZ()).matrix();
  const Eigen::Matrix3d roll = Eigen::AngleAxisd(M_PI / 6, Eigen::Vector3d::UnitX()).matrix();
  r.T_enu_lidar.leftCols<3>() = yaw * roll;
  r.T_enu_lidar.col(3) = Eigen::Vector3d(5, -3, 1);
  absl::StatusOr<LidarGeoreference> geo = LidarGeoreference::Create(r);
  ASSERT_TRUE(geo.ok()) << geo.status();
  const Eigen::Matrix3d cov_lidar = Eigen::Vector3d(4, 1, 9).asDiagonal();
  const Eigen::Matrix2d h = geo->HorizontalCovarianceEnuM2(cov_lidar);
  const double georef = 0.02 * 0.02;
  EXPECT_NEAR(h(0, 0), c * c * 1 + s * s * 9 + georef, 1e-12);
  EXPECT_NEAR(h(1, 1), 4 + georef, 1e-12);
  EXPECT_NEAR(h(0, 1), 0, 1e-12);
  EXPECT_NEAR(h(1, 0), 0, 1e-12);
  EXPECT_DOUBLE_EQ(geo->HorizontalBound95M(cov_lidar), RadialError95(h));
  // A correlated covariance: the map applied to samples' outer products agrees with the closed
  // form on a second route (ToEnu of perturbed points).
  Eigen::Matrix3d full;
  full << 2, 0.5, -0.3, 0.5, 1, 0.2, -0.3, 0.2, 0.5;
  const Eigen::Matrix3d l = full.llt().matrixL();
  Eigen::Matrix2d from_points = Eigen::Matrix2d::Zero();
  const Eigen::Vector3d p(40, -7, -6);
  for (int k = 0; k < 3; ++k) {
    const Eigen::Vector2d d = (geo->ToEnu(p + l.col(k)) - geo->ToEnu(p)).head<2>();
    from_points += d * d.transpose();
  }
  from_points.diagonal().array() += georef;
  EXPECT_LT((geo->HorizontalCovarianceEnuM2(full) - from_points).norm(), 1e-9);
  Eigen::Matrix3d bad = cov_lidar;
  bad(2, 2) = kNan;
  EXPECT_FALSE(geo->HorizontalCovarianceEnuM2(bad).allFinite());
  EXPECT_TRUE(std::isinf(geo->HorizontalBound95M(bad)));
}

TEST(RadialError95Test, HoldsNinetyFivePercentOfAGaussian) {
  EXPECT_NEAR(RadialError95(Eigen::Vector2d(4, 0).asDiagonal()), 2 * 1.959964, 1e-4 * 2 * 1.96);
  EXPECT_NEAR(RadialError95(Eigen::Vector2d(1, 1).asDiagonal()), std::sqrt(5.991465), 1e-4 * 2.45);
  EXPECT_EQ(RadialError95(Eigen::Matrix2d::Zero()), 0);
  EXPECT_TRUE(std::isinf(RadialError95(Eigen::Vector2d(1, NAN).asDiagonal())));
  EXPECT_TRUE(std::isinf(RadialError95(Eigen::Vector2d(1e308, 1e308).asDiagonal())));
  for (const double k : {0.003, 0.01, 0.0237, 0.1, 0.3, 0.61, 0.9}) {
    const double r = RadialError95(Eigen::Vector2d(1, k).asDiagonal());
    EXPECT_NEAR(CartesianCdf(r, k), 0.95, 2e-5) << "k " << k << ", r " << r;
    // The radius itself, to 1e-4 relative (the cdf's slope there is ~0.1-0.3 per sigma).
    double lo = 1.9, hi = 2.5;
    for (int it = 0; it < 50; ++it)
      ((CartesianCdf(0.5 * (lo + hi), k) < 0.95) ? lo : hi) = 0.5 * (lo + hi);
    EXPECT_NEAR(r, 0.5 * (lo + hi), 1e-4 * r) << "k " << k;
  }
  std::mt19937_64 rng(11);
  std::normal_distribution<double> normal;
  for (const double ratio : {0.0, 0.02, 0.3, 1.0}) {
    const double angle = 0.7 + ratio;  // a rotated ellipse
    const Eigen::Matrix2d rot = Eigen::Rotation2Dd(angle).toRotationMatrix();
    const Eigen::Vector2d sigma(0.8, 0.8 * std::sqrt(ratio));
    const Eigen::Matrix2d cov = rot * sigma.cwiseAbs2().asDiagonal() * rot.transpose();
    const double r = RadialError95(cov);
    constexpr int kDraws = 400000;  // standard error of the share: 0.034%
    int within = 0;
    for (int i = 0; i < kDraws; ++i) {
      const Eigen::Vector2d e = rot * sigma.cwiseProduct(Eigen::Vector2d(normal(rng), normal(rng)));
      within += e.norm() <= r;
    }
    EXPECT_NEAR(static_cast<double>(within) / kDraws, 0.95, 0.0015) << "minor/major " << ratio;
  }
}

}  // namespace
}  // namespace roadcalib
