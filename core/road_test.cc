#include "core/road.h"

#include <gtest/gtest.h>
#include <unistd.h>
#include <yaml-cpp/yaml.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <limits>
#include <optional>
#include <random>
#include <string>
#include <vector>

#include "core/pointcloud_io.h"
#include "core/result_digest.h"
#include "core/simulator.h"

namespace roadcalib {
namespace {

constexpr double kNan = std::numeric_limits<double>::quiet_NaN();
constexpr double kDeg = M_PI / 180.0;

// ---------------------------------------------------------------------------------------------
// Synthetic roadside site, in a world frame W (x along the road, z up). Ground truth is analytic.
//
// Carriageway y in [-9.5, -2.5]: crowned (2 % cross fall from the centre line y = -6) and graded
// (3 % along x). Kerbs of 0.15 m at both edges, sidewalks (1 % cross slope) up to facade walls at
// y = 3 and y = -12.5. A car and a truck on the carriageway, a lamp pole and a bush on the near
// sidewalk. The LiDAR stands 5 m above the crown at (0, 0.5), tilted and yawed, and samples the
// scene as 64 rings of beams with 2 cm isotropic noise; beams without a return give NaN points.
// ---------------------------------------------------------------------------------------------
constexpr double kCentreY = -6.0;
constexpr double kNearKerbY = -2.5;
constexpr double kFarKerbY = -9.5;
constexpr double kNearWallY = 5.0;
constexpr double kFarWallY = -12.5;
constexpr double kRoadHalfLength = 60.0;
constexpr double kGrade = 0.03;
constexpr double kCrossFall = 0.02;
constexpr double kKerb = 0.15;

double CarriagewayZ(double x, double y) { return kGrade * x - kCrossFall * std::abs(y - kCentreY); }

// True ground height (carriageway, kerbs, sidewalks).
double GroundZ(double x, double y) {
  const double edge = kGrade * x - kCrossFall * (kNearKerbY - kCentreY);
  if (y > kNearKerbY) return edge + kKerb + 0.01 * (y - kNearKerbY);
  if (y < kFarKerbY) return edge + kKerb + 0.01 * (kFarKerbY - y);
  return CarriagewayZ(x, y);
}

bool OnCarriageway(double y, double margin) {
  return y > kFarKerbY + margin && y < kNearKerbY - margin;
}

struct Box {
  Eigen::Vector3d lo, hi;
};
// Vehicles: bodies above a ground clearance, flat bottoms (the LiDAR sees some ground under them).
Box CarBox() {
  const double g = CarriagewayZ(12.25, -4.5);
  return {{10.0, -5.4, g + 0.25}, {14.5, -3.6, g + 1.5}};
}
Box TruckBox() {
  const double g = CarriagewayZ(-20.0, -7.55);
  return {{-25.0, -8.8, g + 0.4}, {-15.0, -6.3, g + 3.5}};
}
const Eigen::Vector2d kPoleXY(18.0, 1.5);
constexpr double kPoleRadius = 0.12;
const Eigen::Vector3d kBushCentre(30.0, 1.8, 0.0);  // z set from the ground below
constexpr double kBushRadius = 0.9;

enum class Label { kGround, kVehicle, kPole, kBush, kWall };

struct Scan {
  PointCloud cloud;
  std::vector<Label> labels;  // per point (NaN points: kGround, never used)
  Eigen::Isometry3d T_world_lidar = Eigen::Isometry3d::Identity();
};

std::optional<double> RayBox(const Eigen::Vector3d& o, const Eigen::Vector3d& d, const Box& b) {
  double t0 = 0, t1 = 1e9;
  for (int a = 0; a < 3; ++a) {
    if (std::abs(d[a]) < 1e-12) {
      if (o[a] < b.lo[a] || o[a] > b.hi[a]) return std::nullopt;
      continue;
    }
    double ta = (b.lo[a] - o[a]) / d[a], tb = (b.hi[a] - o[a]) / d[a];
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta);
    t1 = std::min(t1, tb);
  }
  if (t0 > t1 || t0 <= 0) return std::nullopt;
  return t0;
}

std::optional<double> RayGround(const Eigen::Vector3d& o, const Eigen::Vector3d& d, double t_max) {
  // March then bisect; the kerb steps make the crossing land on the kerb face, as a real beam.
  const double dt = 0.05;
  double t = 0;
  if (d.z() < 0) t = std::max(0.0, (o.z() - 2.5) / -d.z() - dt);  // the ground stays below 2.5 m
  auto above = [&](double tt) {
    const Eigen::Vector3d p = o + tt * d;
    return p.z() > GroundZ(p.x(), p.y());
  };
  if (!above(t)) return std::nullopt;
  for (; t < t_max; t += dt) {
    const Eigen::Vector3d p = o + (t + dt) * d;
    if (std::abs(p.x()) > kRoadHalfLength || p.y() > kNearWallY || p.y() < kFarWallY) {
      return std::nullopt;
    }
    if (!above(t + dt)) {
      double lo = t, hi = t + dt;
      for (int i = 0; i < 40; ++i) {
        const double mid = 0.5 * (lo + hi);
        (above(mid) ? lo : hi) = mid;
      }
      return 0.5 * (lo + hi);
    }
  }
  return std::nullopt;
}

Scan MakeScan(int rings = 64, double azimuth_step_deg = 0.2, double noise_m = 0.02,
              uint64_t seed = 7, double yaw_deg = 25, double pitch_deg = 3) {
  Scan scan;
  scan.T_world_lidar.linear() = (Eigen::AngleAxisd(yaw_deg * kDeg, Eigen::Vector3d::UnitZ()) *
                                 Eigen::AngleAxisd(pitch_deg * kDeg, Eigen::Vector3d::UnitY()) *
                                 Eigen::AngleAxisd(-2 * kDeg, Eigen::Vector3d::UnitX()))
                                    .toRotationMatrix();
  scan.T_world_lidar.translation() = Eigen::Vector3d(0, 0.5, CarriagewayZ(0, kCentreY) + 5.0);
  const Eigen::Isometry3d T_lidar_world = scan.T_world_lidar.inverse();
  const Eigen::Vector3d o = scan.T_world_lidar.translation();
  std::mt19937_64 rng(seed);
  std::normal_distribution<double> noise(0, noise_m);
  const Box car = CarBox(), truck = TruckBox();
  const Eigen::Vector3d bush(kBushCentre.x(), kBushCentre.y(),
                             GroundZ(kBushCentre.x(), kBushCentre.y()) + 0.6);
  const double max_range = 90;
  const int azimuths = static_cast<int>(std::round(360 / azimuth_step_deg));
  for (int ring = 0; ring < rings; ++ring) {
    // Rings denser towards the horizon, as on roadside LiDARs; -40 degrees at the bottom.
    const double u = static_cast<double>(ring) / (rings - 1);
    const double elev = (3.0 - 43.0 * std::pow(1 - u, 1.6)) * kDeg;
    for (int a = 0; a < azimuths; ++a) {
      const double az = a * azimuth_step_deg * kDeg;
      const Eigen::Vector3d d_lidar(std::cos(elev) * std::cos(az), std::cos(elev) * std::sin(az),
                                    std::sin(elev));
      const Eigen::Vector3d d = scan.T_world_lidar.linear() * d_lidar;
      double best = max_range;
      Label label = Label::kGround;
      bool any = false;
      auto take = [&](std::optional<double> t, Label l) {
        if (t && *t > 0 && *t < best) {
          best = *t;
          label = l;
          any = true;
        }
      };
      take(RayGround(o, d, best), Label::kGround);
      take(RayBox(o, d, car), Label::kVehicle);
      take(RayBox(o, d, truck), Label::kVehicle);
      // Walls (3 m high fences / low facades along the road).
      for (double wy : {kNearWallY, kFarWallY}) {
        if (std::abs(d.y()) < 1e-12) continue;
        const double t = (wy - o.y()) / d.y();
        const Eigen::Vector3d p = o + t * d;
        if (t > 0 && std::abs(p.x()) <= kRoadHalfLength && p.z() < GroundZ(p.x(), wy) + 3 &&
            p.z() > GroundZ(p.x(), wy)) {
          take(t, Label::kWall);
        }
      }
      {  // Pole: vertical cylinder, 7 m tall.
        const Eigen::Vector2d oc = o.head<2>() - kPoleXY, dc = d.head<2>();
        const double qa = dc.squaredNorm(), qb = 2 * oc.dot(dc),
                     qc = oc.squaredNorm() - kPoleRadius * kPoleRadius;
        const double disc = qb * qb - 4 * qa * qc;
        if (qa > 1e-12 && disc >= 0) {
          const double t = (-qb - std::sqrt(disc)) / (2 * qa);
          const double z = o.z() + t * d.z();
          const double g = GroundZ(kPoleXY.x(), kPoleXY.y());
          if (z >= g && z <= g + 7) take(t, Label::kPole);
        }
      }
      {  // Bush: sphere.
        const Eigen::Vector3d oc = o - bush;
        const double b = oc.dot(d), c = oc.squaredNorm() - kBushRadius * kBushRadius;
        const double disc = b * b - c;
        if (disc >= 0) take(-b - std::sqrt(disc), Label::kBush);
      }
      if (!any) {
        // No return: drivers report NaN (or zeros, which FitRoad must also ignore).
        PointXYZI p;
        if (a % 2 == 0) p.x = p.y = p.z = static_cast<float>(kNan);
        scan.cloud.push_back(p);
        scan.labels.push_back(Label::kGround);
        continue;
      }
      Eigen::Vector3d p_w = o + best * d;
      p_w += Eigen::Vector3d(noise(rng), noise(rng), noise(rng));
      const Eigen::Vector3d p_l = T_lidar_world * p_w;
      scan.cloud.push_back({static_cast<float>(p_l.x()), static_cast<float>(p_l.y()),
                            static_cast<float>(p_l.z()), 1.0f});
      scan.labels.push_back(label);
    }
  }
  return scan;
}

const Scan& SharedScan() {
  static const Scan* scan = new Scan(MakeScan());
  return *scan;
}

const RoadModel& SharedModel() {
  static const RoadModel* model = [] {
    const auto t0 = std::chrono::steady_clock::now();
    absl::StatusOr<RoadModel> m = FitRoad(SharedScan().cloud, RoadFitOptions{});
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    EXPECT_TRUE(m.ok()) << m.status();
    if (m.ok()) {
      std::printf(
          "FitRoad: %zu points in %.2f s, %lld road points, %zu regions, rms %.4f m, "
          "observed %.0f m2, filled %.0f m2, coverage %.3f\n",
          SharedScan().cloud.size(), s, static_cast<long long>(m->road_points), m->regions.size(),
          m->rms_residual_m, m->observed_area_m2, m->filled_area_m2, m->coverage);
    }
    return new RoadModel(m.ok() ? *m : RoadModel{});
  }();
  return *model;
}

// Fitted height minus true height, along the road frame's z, at a world point on the true ground.
std::optional<double> HeightError(const RoadSurface& surface,
                                  const Eigen::Isometry3d& T_world_lidar,
                                  const Eigen::Vector3d& p_world) {
  const Eigen::Vector3d q = surface.model().T_road_lidar * (T_world_lidar.inverse() * p_world);
  const std::optional<double> h = surface.HeightAt(q.x(), q.y());
  if (!h) return std::nullopt;
  return *h - q.z();
}

// Root mean square of height errors; at least min_samples of them are expected.
class RmsOf {
 public:
  void Add(double e) {
    ss_ += e * e;
    ++n_;
  }
  double Value(int min_samples) const {
    EXPECT_GT(n_, min_samples);
    return std::sqrt(ss_ / std::max(n_, 1));
  }
  int Count() const { return n_; }

 private:
  double ss_ = 0;
  int n_ = 0;
};

struct ErrorStats {
  double rms = 0;
  double p95_abs = 0;
  double max_abs = 0;
  double covered = 0;  // fraction of samples with a surface
  int samples = 0;
};

ErrorStats CarriagewayErrors(const RoadSurface& surface, const Eigen::Isometry3d& T_world_lidar,
                             double half_length, double kerb_margin) {
  ErrorStats st;
  double ss = 0;
  int have = 0;
  std::vector<double> abs_errors;
  for (double x = -half_length; x <= half_length; x += 0.37) {
    for (double y = kFarKerbY; y <= kNearKerbY; y += 0.23) {
      if (!OnCarriageway(y, kerb_margin)) continue;
      ++st.samples;
      const std::optional<double> e =
          HeightError(surface, T_world_lidar, Eigen::Vector3d(x, y, GroundZ(x, y)));
      if (!e) continue;
      ++have;
      ss += *e * *e;
      abs_errors.push_back(std::abs(*e));
      st.max_abs = std::max(st.max_abs, std::abs(*e));
    }
  }
  st.rms = have > 0 ? std::sqrt(ss / have) : kNan;
  if (!abs_errors.empty()) {
    std::sort(abs_errors.begin(), abs_errors.end());
    st.p95_abs = abs_errors[static_cast<size_t>(0.95 * (abs_errors.size() - 1))];
  }
  st.covered = st.samples > 0 ? static_cast<double>(have) / st.samples : 0;
  return st;
}

TEST(FitRoadTest, SurfaceMatchesTruthOnCarriageway) {
  const RoadModel& model = SharedModel();
  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(model);
  ASSERT_TRUE(surface.ok()) << surface.status();
  ASSERT_TRUE(ValidateRoadModel(model).ok());
  // The road frame's z is the true up direction to within the grade (3 % = 1.7 degrees).
  const Eigen::Vector3d up_lidar =
      SharedScan().T_world_lidar.linear().transpose() * Eigen::Vector3d::UnitZ();
  const Eigen::Vector3d road_z_lidar = model.T_road_lidar.linear().transpose().col(2);
  EXPECT_LT(std::acos(up_lidar.dot(road_z_lidar)) / kDeg, 2.5);

  const ErrorStats near = CarriagewayErrors(*surface, SharedScan().T_world_lidar, 35, 0.5);
  std::printf(
      "carriageway |x| <= 35 m (0.5 m from kerbs): rms %.4f m, p95 %.4f m, max %.4f m, "
      "covered %.3f\n",
      near.rms, near.p95_abs, near.max_abs, near.covered);
  EXPECT_LT(near.rms, 0.03);
  // The tail is the far lane behind and under the truck, extrapolated from the near lane across
  // the crown (2 x 2 % cross fall over up to 3.5 m).
  EXPECT_LT(near.p95_abs, 0.06);
  EXPECT_LT(near.max_abs, 0.2);
  EXPECT_GT(near.covered, 0.97);
  const ErrorStats full = CarriagewayErrors(*surface, SharedScan().T_world_lidar, 35, 0.0);
  std::printf("carriageway |x| <= 35 m (kerb to kerb): rms %.4f m, max %.4f m\n", full.rms,
              full.max_abs);
  EXPECT_LT(full.rms, 0.05);

  EXPECT_EQ(model.input_points, static_cast<int64_t>(SharedScan().cloud.size()));
  EXPECT_GT(model.road_points, 10000);
  EXPECT_LT(model.rms_residual_m, 0.03);  // 2 cm noise
  // Observed: sampled at the scan's own resolution (returns in the cell, or between two rings at
  // the regular ring gap); filled: real holes (under the sensor, behind vehicles, beyond the last
  // ring), a large share of this small scene.
  EXPECT_GT(model.coverage, 0.3);
  EXPECT_LE(model.coverage, 1.0);
  EXPECT_NEAR(model.coverage,
              model.observed_area_m2 / (model.observed_area_m2 + model.filled_area_m2), 1e-12);
}

// Whether cell k lies on the same plane in two fits of one scan (region indices are not
// comparable: a fit numbers the neighbourhood planes it creates in the order it first uses them).
bool SamePlane(const RoadModel& a, const RoadModel& b, size_t k) {
  const int32_t ra = a.cell_region[k], rb = b.cell_region[k];
  if (ra < 0 || rb < 0) return ra == rb;
  return a.regions[ra].plane_abc_road == b.regions[rb].plane_abc_road;
}

// Far rings lie metres apart; a tile seen by one ring takes its plane from a neighbourhood that
// may cross the crown or a kerb, and tilts. The ring interpolation makes the surface follow the
// returns that bracket each cell along its bearing instead, which the truth measures: the same
// scan fitted both ways.
TEST(FitRoadTest, RingInterpolationFollowsTheReturnsBetweenFarRings) {
  const Scan& scan = SharedScan();
  RoadFitOptions planes_only;
  planes_only.ring_interpolation = false;
  absl::StatusOr<RoadModel> off = FitRoad(scan.cloud, planes_only);
  ASSERT_TRUE(off.ok()) << off.status();
  const RoadModel& on = SharedModel();
  EXPECT_TRUE(off->cell_offset_mm.empty());
  ASSERT_EQ(on.cell_offset_mm.size(), on.cell_state.size());
  // Cells holding returns keep their plane; only cells between returns move.
  int moved = 0;
  for (size_t k = 0; k < on.cell_offset_mm.size(); ++k) {
    if (on.cell_residual_rms_mm[k] != kNoResidualMm) {
      EXPECT_EQ(on.cell_offset_mm[k], 0) << k;
    }
    moved += on.cell_offset_mm[k] != 0;
  }
  EXPECT_GT(moved, 1000);
  // Everything but the offsets is the same fit, outside the blind disc (6 m here), whose chords
  // may also pick another region (BlindDiscChordsOnASimulatedCorner); beyond the road's last ring
  // of a bearing, where the grazing ground's brackets pick the level when they lie on one; and
  // where a bearing's two brackets lie on two levels, where the kerb's line picks it.
  EXPECT_EQ(off->cell_state, on.cell_state);
  ASSERT_EQ(off->cell_region.size(), on.cell_region.size());
  absl::StatusOr<RoadSurface> with = RoadSurface::Create(on);
  absl::StatusOr<RoadSurface> without = RoadSurface::Create(*off);
  ASSERT_TRUE(with.ok() && without.ok());
  // The cells whose plane the grazing brackets or the kerb lines changed, against the truth at
  // their centres.
  RmsOf moved_with, moved_without;
  const Eigen::Isometry3d T_world_road = scan.T_world_lidar * on.T_road_lidar.inverse();
  for (int r = 0; r < on.grid_rows; ++r) {
    for (int c = 0; c < on.grid_cols; ++c) {
      const size_t k = static_cast<size_t>(r) * on.grid_cols + c;
      const double x = on.grid_origin_xy_road_m.x() + (c + 0.5) * on.cell_size_m;
      const double y = on.grid_origin_xy_road_m.y() + (r + 0.5) * on.cell_size_m;
      if (std::hypot(x, y) <= 8 || SamePlane(*off, on, k)) continue;
      const std::optional<double> z = with->HeightAt(x, y);
      if (!z) continue;
      const Eigen::Vector3d p = T_world_road * Eigen::Vector3d(x, y, *z);
      const Eigen::Vector3d truth(p.x(), p.y(), GroundZ(p.x(), p.y()));
      const std::optional<double> e_with = HeightError(*with, scan.T_world_lidar, truth);
      const std::optional<double> e_without = HeightError(*without, scan.T_world_lidar, truth);
      if (!e_with || !e_without) continue;
      moved_with.Add(*e_with);
      moved_without.Add(*e_without);
    }
  }
  const double moved_rms_with = moved_with.Value(20), moved_rms_without = moved_without.Value(20);
  std::printf("cells on another plane: height rms %.4f m with, %.4f m without\n", moved_rms_with,
              moved_rms_without);
  // 0.0467 against 0.0614 m: the kerbs run along the far bearings, and their lines put the cells
  // between two rings on the right side (KerbLinesPickTheLevelBetweenFarRings). Before the kerb
  // lines only the grazing brackets moved cells here: 0.0055 against 0.0052 m, no harm.
  EXPECT_LT(moved_rms_with, 0.9 * moved_rms_without);
  // The carriageway 35-60 m out, where the rings are 2-5 m apart (half a metre from the kerbs).
  auto far_errors = [&](const RoadSurface& surface) {
    RmsOf rms;
    for (double x : {-1.0, 1.0}) {
      for (double d = 35; d <= 60; d += 0.37) {
        for (double y = kFarKerbY + 0.5; y <= kNearKerbY - 0.5; y += 0.23) {
          const std::optional<double> e = HeightError(surface, scan.T_world_lidar,
                                                      Eigen::Vector3d(x * d, y, GroundZ(x * d, y)));
          if (!e) continue;
          rms.Add(*e);
        }
      }
    }
    return rms.Value(1000);
  };
  // Next to the kerbs (the metre of carriageway and of sidewalk either side of each, 10-60 m
  // out) the interpolation must do no harm.
  auto kerb_errors = [&](const RoadSurface& surface) {
    RmsOf rms;
    for (double x : {-1.0, 1.0}) {
      for (double d = 10; d <= 60; d += 0.37) {
        for (double kerb : {kNearKerbY, kFarKerbY}) {
          for (double dy = -1.0; dy <= 1.0; dy += 0.13) {
            if (std::abs(dy) < 0.3) continue;  // the step itself: which side is the grid's call
            const double y = kerb + dy;
            const std::optional<double> e = HeightError(
                surface, scan.T_world_lidar, Eigen::Vector3d(x * d, y, GroundZ(x * d, y)));
            if (!e) continue;
            rms.Add(*e);
          }
        }
      }
    }
    return rms.Value(1000);
  };
  const double kerb_with = kerb_errors(*with), kerb_without = kerb_errors(*without);
  std::printf("kerb bands 10-60 m: height rms %.4f m with the ring interpolation, %.4f m without\n",
              kerb_with, kerb_without);
  EXPECT_LT(kerb_with, 1.02 * kerb_without);  // 0.0427 against 0.0462 m
  const double rms_with = far_errors(*with), rms_without = far_errors(*without);
  std::printf(
      "carriageway 35-60 m: height rms %.4f m with the ring interpolation, %.4f m without\n",
      rms_with, rms_without);
  // 0.0231 against 0.0258 m here (2 cm isotropic noise on every return, which the brackets'
  // means carry and the planes average out). On the simulated sites (range noise) the surface's
  // own horizontal error falls from 0.080 to 0.072 m (docs/accuracy.md).
  EXPECT_LT(rms_with, 0.95 * rms_without);
}

// The LiDAR stands on the near sidewalk; its blind disc (6 m) reaches across the near kerb onto
// the carriageway's gutter, 3.5 m short of the crown. No ring brackets a cell there. Few chords
// through the gutter lie on one facet (the kerb on one side, the crown's cross fall on the other),
// so the chords must do no harm by the kerb and help elsewhere in the disc. (On a simulated corner,
// BlindDiscChordsOnASimulatedCorner, they help by the kerbs too.)
TEST(FitRoadTest, BlindDiscChordsDoNoHarmByAGutter) {
  const Scan& scan = SharedScan();
  RoadFitOptions planes_only;
  planes_only.ring_interpolation = false;
  absl::StatusOr<RoadModel> off = FitRoad(scan.cloud, planes_only);
  ASSERT_TRUE(off.ok()) << off.status();
  absl::StatusOr<RoadSurface> with = RoadSurface::Create(SharedModel());
  absl::StatusOr<RoadSurface> without = RoadSurface::Create(*off);
  ASSERT_TRUE(with.ok() && without.ok());
  const Eigen::Vector3d lidar = scan.T_world_lidar.translation();
  // Within 5 m of the pole's foot, 0.3-1.5 m either side of the kerb, and the rest of the disc.
  auto disc_errors = [&](const RoadSurface& surface, bool kerb_band) {
    RmsOf rms;
    for (double x = lidar.x() - 5; x <= lidar.x() + 5; x += 0.17) {
      for (double y = lidar.y() - 5; y <= lidar.y() + 5; y += 0.13) {
        if (std::hypot(x - lidar.x(), y - lidar.y()) > 5) continue;
        const double from_kerb = std::abs(y - kNearKerbY);
        if (from_kerb < 0.3 || (from_kerb <= 1.5) != kerb_band) continue;
        const std::optional<double> e =
            HeightError(surface, scan.T_world_lidar, Eigen::Vector3d(x, y, GroundZ(x, y)));
        if (!e) continue;
        rms.Add(*e);
      }
    }
    return rms.Value(300);
  };
  const double kerb_with = disc_errors(*with, true), kerb_without = disc_errors(*without, true);
  const double rest_with = disc_errors(*with, false), rest_without = disc_errors(*without, false);
  std::printf(
      "blind disc: height rms %.4f m with chords, %.4f m without, by the kerb; %.4f and %.4f m "
      "elsewhere\n",
      kerb_with, kerb_without, rest_with, rest_without);
  // 0.0562 against 0.0599 m by the kerb, 0.0089 against 0.0095 m elsewhere.
  EXPECT_LT(kerb_with, kerb_without);
  EXPECT_LT(rest_with, rest_without);
}

// A simulated site's LiDAR scan and its true pose, written to a per-process temp dir (removed).
void ReadSimulatedScan(const SimulatorOptions& sim, const std::string& tag, PointCloud* cloud,
                       Eigen::Isometry3d* T_enu_lidar) {
  const char* env = std::getenv("TEST_TMPDIR");
  const std::filesystem::path dir =
      (env != nullptr ? std::filesystem::path(env) : std::filesystem::temp_directory_path()) /
      ("roadcalib_road_test_" + tag + "_" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  ASSERT_TRUE(WriteSimulatedSite(sim, dir.string()).ok());
  const YAML::Node truth = YAML::LoadFile((dir / "ground_truth/truth.yaml").string());
  Eigen::Matrix4d T;
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) T(r, c) = truth["T_enu_lidar"][r][c].as<double>();
  }
  *T_enu_lidar = Eigen::Isometry3d(T);
  absl::StatusOr<PointCloud> read = ReadCloud((dir / "lidars/lidar-1/road.pcd").string());
  std::filesystem::remove_all(dir);
  ASSERT_TRUE(read.ok()) << read.status();
  *cloud = *std::move(read);
}

// Height errors (ENU up, metres) of each surface against the simulator's true ground, at points
// every 0.37 m within half_extent_m of the LiDAR's nadir (road frame) whose cell `keep` accepts
// (keep(x, y, k): road frame metres, row-major cell index in `model`'s grid); away from the kerbs'
// steps (a point whose 0.3 m neighbourhood spans two surface classes) and off-road ground. The
// road frame's z is within a few degrees of up, so the surface's point and the ground below it
// share their horizontal position.
template <typename Keep>
std::vector<std::vector<double>> CellHeightErrors(const SimulatorOptions& sim,
                                                  const Eigen::Isometry3d& T_enu_lidar,
                                                  const RoadModel& model, double half_extent_m,
                                                  const Keep& keep,
                                                  const std::vector<const RoadSurface*>& surfaces) {
  std::vector<Eigen::Vector2d> samples;  // road frame, metres
  std::vector<Eigen::Vector2d> en;
  const Eigen::Isometry3d T_enu_road = T_enu_lidar * model.T_road_lidar.inverse();
  for (double x = -half_extent_m; x <= half_extent_m; x += 0.37) {
    for (double y = -half_extent_m; y <= half_extent_m; y += 0.37) {
      const int c =
          static_cast<int>(std::floor((x - model.grid_origin_xy_road_m.x()) / model.cell_size_m));
      const int r =
          static_cast<int>(std::floor((y - model.grid_origin_xy_road_m.y()) / model.cell_size_m));
      if (c < 0 || r < 0 || c >= model.grid_cols || r >= model.grid_rows ||
          !keep(x, y, static_cast<size_t>(r) * model.grid_cols + c)) {
        continue;
      }
      const Eigen::Vector3d p = T_enu_road * Eigen::Vector3d(x, y, 0);
      samples.emplace_back(x, y);
      for (const Eigen::Vector2d& d :
           {Eigen::Vector2d(0, 0), Eigen::Vector2d(0.3, 0), Eigen::Vector2d(-0.3, 0),
            Eigen::Vector2d(0, 0.3), Eigen::Vector2d(0, -0.3)}) {
        en.push_back(p.head<2>() + d);
      }
    }
  }
  std::vector<std::vector<double>> errors(surfaces.size());
  absl::StatusOr<std::vector<SimulatedGroundPoint>> ground = SimulatedGround(sim, en);
  EXPECT_TRUE(ground.ok()) << ground.status();
  if (!ground.ok()) return errors;
  for (size_t i = 0; i < samples.size(); ++i) {
    const SimulatedGroundPoint* g = &(*ground)[5 * i];
    bool step = false;
    for (int j = 1; j < 5; ++j) step |= g[j].surface != g[0].surface;
    if (step || g[0].surface == "off_road") continue;
    for (size_t q = 0; q < surfaces.size(); ++q) {
      const std::optional<double> h = surfaces[q]->HeightAt(samples[i].x(), samples[i].y());
      if (!h) continue;
      const Eigen::Vector3d p = T_enu_road * Eigen::Vector3d(samples[i].x(), samples[i].y(), *h);
      errors[q].push_back(p.z() - g[0].up_m);
    }
  }
  return errors;
}

// One simulated site's scan fitted with `base` (on, with; the defaults unless given) and with
// `other` (off, without): the same grid, so cells compare by index.
struct FitsOfOneScan {
  Eigen::Isometry3d T_enu_lidar = Eigen::Isometry3d::Identity();
  std::optional<RoadModel> on, off;
  std::optional<RoadSurface> with, without;
};
void FitBothWays(const SimulatorOptions& sim, const std::string& tag, const RoadFitOptions& other,
                 FitsOfOneScan* out, const RoadFitOptions& base = RoadFitOptions()) {
  PointCloud cloud;
  ASSERT_NO_FATAL_FAILURE(ReadSimulatedScan(sim, tag, &cloud, &out->T_enu_lidar));
  absl::StatusOr<RoadModel> on = FitRoad(cloud, base);
  absl::StatusOr<RoadModel> off = FitRoad(cloud, other);
  ASSERT_TRUE(on.ok() && off.ok());
  ASSERT_EQ(on->cell_state.size(), off->cell_state.size());
  absl::StatusOr<RoadSurface> with = RoadSurface::Create(*on);
  absl::StatusOr<RoadSurface> without = RoadSurface::Create(*off);
  ASSERT_TRUE(with.ok() && without.ok());
  out->on = *std::move(on);
  out->off = *std::move(off);
  out->with = *std::move(with);
  out->without = *std::move(without);
}

// One simulated site's scan fitted with the default options.
struct FitOfOneScan {
  Eigen::Isometry3d T_enu_lidar = Eigen::Isometry3d::Identity();
  std::optional<RoadModel> model;
  std::optional<RoadSurface> surface;
};
void FitOneScan(const SimulatorOptions& sim, const std::string& tag, FitOfOneScan* out) {
  PointCloud cloud;
  ASSERT_NO_FATAL_FAILURE(ReadSimulatedScan(sim, tag, &cloud, &out->T_enu_lidar));
  absl::StatusOr<RoadModel> model = FitRoad(cloud, RoadFitOptions());
  ASSERT_TRUE(model.ok()) << model.status();
  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(*model);
  ASSERT_TRUE(surface.ok()) << surface.status();
  out->model = *std::move(model);
  out->surface = *std::move(surface);
}

// Height RMS and the count more than 5 cm off of the two fits' errors (CellHeightErrors with the
// surfaces {with, without}); fails unless the first has more than min_samples.
struct WithAndWithout {
  int samples = 0;  // of the first fit
  int counted[2] = {0, 0};  // samples each fit's figures are over
  double rms_m[2] = {0, 0};
  int over_5cm[2] = {0, 0};
};
WithAndWithout Summarize(const std::vector<std::vector<double>>& errors, int min_samples) {
  WithAndWithout out;
  RmsOf rms[2];
  for (int q = 0; q < 2 && q < static_cast<int>(errors.size()); ++q) {
    for (double e : errors[q]) {
      rms[q].Add(e);
      out.over_5cm[q] += std::abs(e) > 0.05;
    }
  }
  out.samples = rms[0].Count();
  out.counted[0] = rms[0].Count();
  out.counted[1] = rms[1].Count();
  out.rms_m[0] = rms[0].Value(min_samples);
  out.rms_m[1] = rms[1].Value(min_samples);
  return out;
}

// Summarize's figures over the samples where the two fits' surfaces differ by more than 5 mm
// (within 100 m; at least min_samples samples expected).
WithAndWithout WhereTheFitsDiffer(const SimulatorOptions& sim, const FitsOfOneScan& fits,
                                  int min_samples = 100) {
  const std::vector<std::vector<double>> errors =
      CellHeightErrors(sim, fits.T_enu_lidar, *fits.on, 100,
                       [&](double x, double y, size_t) {
                         const std::optional<double> a = fits.with->HeightAt(x, y);
                         const std::optional<double> b = fits.without->HeightAt(x, y);
                         return a && b && std::abs(*a - *b) > 0.005;
                       },
                       {&*fits.with, &*fits.without});
  return Summarize(errors, min_samples);
}

bool Filled(const RoadModel& model, size_t k) {
  return model.cell_state[k] == static_cast<uint8_t>(CellState::kFilled);
}

// A simulated corner (seed 2): the LiDAR's pole stands where two crowned roads meet, and its blind
// disc (~15 m) holds both roads' kerbs, sidewalks and crown lines. Against the simulator's ground,
// over the disc's filled cells, away from the kerbs' steps. The fit's consensus samples are a draw,
// and the fallback without chords is the luckier or unluckier for it, so three sampling seeds
// are pooled: 0.0481 against 0.0613 m (each seed 0.70-0.84x, with the chords 0.047-0.049 m).
TEST(FitRoadTest, BlindDiscChordsOnASimulatedCorner) {
  SimulatorOptions sim;
  sim.seed = 2;
  sim.num_queries = 10;
  RmsOf pooled_with, pooled_without;
  for (uint64_t sampling_seed : {0, 1, 2}) {
    RoadFitOptions base;
    base.sampling_seed = sampling_seed;
    RoadFitOptions planes_only = base;
    planes_only.ring_interpolation = false;
    FitsOfOneScan fits;
    ASSERT_NO_FATAL_FAILURE(FitBothWays(sim, "corner", planes_only, &fits, base));
    const auto& [T_enu_lidar, on, off, with, without] = fits;
    // The chords choose other planes in the disc (outside it, the grazing brackets beyond the
    // road's last rings and the kerb lines between far rings change cells' regions too:
    // RingInterpolationFollowsTheReturnsBetweenFarRings).
    int moved = 0;
    for (int r = 0; r < on->grid_rows; ++r) {
      for (int c = 0; c < on->grid_cols; ++c) {
        const size_t k = static_cast<size_t>(r) * on->grid_cols + c;
        const double x = on->grid_origin_xy_road_m.x() + (c + 0.5) * on->cell_size_m;
        const double y = on->grid_origin_xy_road_m.y() + (r + 0.5) * on->cell_size_m;
        if (std::hypot(x, y) <= 14 && !SamePlane(*on, *off, k)) ++moved;
      }
    }
    // Points within 14 m of the pole's foot on filled cells, against the true ground there.
    const std::vector<std::vector<double>> errors = CellHeightErrors(
        sim, T_enu_lidar, *on, 14,
        [&](double x, double y, size_t k) { return Filled(*on, k) && std::hypot(x, y) <= 14; },
        {&*with, &*without});
    RmsOf rms_with, rms_without;
    for (double e : errors[0]) {
      rms_with.Add(e);
      pooled_with.Add(e);
    }
    for (double e : errors[1]) {
      rms_without.Add(e);
      pooled_without.Add(e);
    }
    std::printf(
        "simulated corner, sampling seed %d: %d cells within 14 m on another region with the "
        "chords; blind disc height rms %.4f m with chords, %.4f m without\n",
        static_cast<int>(sampling_seed), moved, rms_with.Value(1500), rms_without.Value(1500));
    EXPECT_GT(moved, 4000);  // 4468-4693
    EXPECT_LT(rms_with.Value(1500), 0.95 * rms_without.Value(1500));
  }
  const double with_m = pooled_with.Value(4500), without_m = pooled_without.Value(4500);
  std::printf(
      "simulated corner, blind disc, 3 sampling seeds: height rms %.4f m with chords, "
      "%.4f m without\n",
      with_m, without_m);
  EXPECT_LT(with_m, 0.85 * without_m);
}

// Beyond the road's last ring of a bearing, far rings metres apart on the grazing ground bracket
// the filled cells. Where both brackets lie on one level their interpolation picks the plane
// (seed 3, 72-95 m out: a kerb running nearly along the bearings, where the nearest observed
// cell's plane was a tilted compromise of carriageway and sidewalk, 7-28 cm off).
TEST(FitRoadTest, GrazingBracketsPickTheLevelOnASimulatedSite) {
  SimulatorOptions sim;
  sim.seed = 3;
  sim.num_queries = 10;
  FitOfOneScan fit;
  ASSERT_NO_FATAL_FAILURE(FitOneScan(sim, "grazing", &fit));
  const auto& [T_enu_lidar, model, surface] = fit;
  // Filled cells 72-95 m out at bearings 10-25 degrees (the kerb).
  const std::vector<std::vector<double>> errors =
      CellHeightErrors(sim, T_enu_lidar, *model, 95,
                       [&](double x, double y, size_t k) {
                         if (!Filled(*model, k)) return false;
                         const double rho = std::hypot(x, y);
                         const double bearing_deg = std::atan2(y, x) * 180 / M_PI;
                         return rho >= 72 && rho <= 95 && bearing_deg >= 10 && bearing_deg <= 25;
                       },
                       {&*surface});
  RmsOf rms;
  int over_10cm = 0;
  for (double e : errors[0]) {
    rms.Add(e);
    over_10cm += std::abs(e) > 0.1;
  }
  const double value = rms.Value(300);
  std::printf(
      "seed 3, filled cells 72-95 m out at bearings 10-25 deg: height rms %.4f m, %d of %d "
      "samples more than 10 cm off\n",
      value, over_10cm, rms.Count());
  // Without the grazing brackets' pick: 0.0623 m, 92 samples.
  EXPECT_LT(value, 0.055);   // 0.0475 m
  EXPECT_LT(over_10cm, 75);  // 59
}

// Far out a kerb that runs at a few degrees to the bearings lies between the two rings that
// bracket a cell along its bearing over metres of its length; blending the brackets splits the
// gap half way and puts a band of carriageway at the sidewalk's level (or the reverse). The kerb's
// line through the places where it crosses the two rings picks the side instead. Measured on the
// cells whose plane the kerb lines change, against the simulator's ground, both fits of one scan
// (seed 2; on seeds 1, 3, 4, 6, 7, 11 and 12 the samples more than 5 cm off fell 1.7-8.5 fold,
// measured before the minor levels, which gave 0.0339 against 0.0590 m and 79 against 429 here).
TEST(FitRoadTest, KerbLinesPickTheLevelBetweenFarRings) {
  SimulatorOptions sim;
  sim.seed = 2;
  sim.num_queries = 10;
  RoadFitOptions blend;
  blend.kerb_lines = false;
  FitsOfOneScan fits;
  ASSERT_NO_FATAL_FAILURE(FitBothWays(sim, "kerb_lines", blend, &fits));
  const auto& [T_enu_lidar, on, off, with, without] = fits;
  const auto road = [](const RoadModel& m, size_t k) {
    return m.cell_state[k] != static_cast<uint8_t>(CellState::kNone);
  };
  const std::vector<std::vector<double>> errors =
      CellHeightErrors(sim, T_enu_lidar, *on, 100,
                       [&](double, double, size_t k) {
                         return road(*on, k) && road(*off, k) && !SamePlane(*on, *off, k);
                       },
                       {&*with, &*without});
  const WithAndWithout h = Summarize(errors, 800);
  std::printf(
      "seed 2, %d samples on cells the kerb lines move: height rms %.4f m with, %.4f m without; "
      "%d against %d more than 5 cm off\n",
      h.samples, h.rms_m[0], h.rms_m[1], h.over_5cm[0], h.over_5cm[1]);
  EXPECT_LT(h.rms_m[0], 0.75 * h.rms_m[1]);       // 0.0407 against 0.0622 m
  EXPECT_LT(h.over_5cm[0], 0.4 * h.over_5cm[1]);  // 101 against 445 of 1122
}

// Far out a tile holds a few rings; its dominant plane can lean across a kerb (the sidewalk and
// the carriageway beyond the gutter joined by a tilt) and leave the gutter's ring, too few returns
// for a plane of its own, as noise. The ring then brackets nothing and the carriageway along the
// kerb takes the sidewalk's level. With the minor levels that ring is a level of its own. Measured
// where the two fits' surfaces differ by more than 5 mm, against the simulator's ground, both fits
// of one scan (seed 6: a band of carriageway along a kerb at 70-90 m). On seeds 9, 2 and 3 the
// samples more than 5 cm off fall from 227 to 138, 126 to 101 and 109 to 59; on seed 1 they stay
// at 31, with the rms 0.0404 m against 0.0368 m without.
TEST(FitRoadTest, MinorLevelsKeepTheGutterAlongAFarKerb) {
  SimulatorOptions sim;
  sim.seed = 6;
  sim.num_queries = 10;
  RoadFitOptions dominant_only;
  dominant_only.minor_levels = false;
  RoadFitOptions own_tiles_only;  // the sparse tiles' minor levels have a test of their own
  own_tiles_only.minor_levels_in_neighbourhood_tiles = false;
  FitsOfOneScan fits;
  ASSERT_NO_FATAL_FAILURE(FitBothWays(sim, "minor_levels", dominant_only, &fits, own_tiles_only));
  const WithAndWithout h = WhereTheFitsDiffer(sim, fits);
  std::printf(
      "seed 6, %d samples where the minor levels move the surface: height rms %.4f m with, "
      "%.4f m without; %d against %d more than 5 cm off\n",
      h.samples, h.rms_m[0], h.rms_m[1], h.over_5cm[0], h.over_5cm[1]);
  EXPECT_LT(h.rms_m[0], 0.75 * h.rms_m[1]);       // 0.0276 against 0.0444 m
  EXPECT_LT(h.over_5cm[0], 0.5 * h.over_5cm[1]);  // 22 against 66 of 485
}

// A scan without rings (a prism scanner) leaves far tiles a few dozen returns, too few for planes
// of their own; such a tile takes the dominant planes of its neighbourhood, which by a kerb may be
// mostly sidewalk, and drops the carriageway's returns along the kerb, so that a strip of lane
// takes the sidewalk's level. With the minor levels in those tiles too, the dropped returns are a
// level of their own. Measured where the two fits' surfaces differ by more than 5 mm, against the
// simulator's ground, both fits of one scan (seed 4, non-repetitive), pooled over three sampling
// seeds, since which cells the feature moves is the consensus samples' draw (73-124 samples per
// seed). Over seeds 1-9 (one sampling seed, before the fit's canonical point order) the samples
// more than 5 cm off fell 1.6-5 fold (366 against 944 in all) and the rms fell on every seed; on
// the spinning scans of the same seeds, where fewer tiles are that sparse, 212 against 427, the
// rms lower on each of the eight seeds it moves (seeds 3 and 6: 20 against 13 and 86 against 70
// more than 5 cm off).
TEST(FitRoadTest, MinorLevelsInSparseTilesOfAScanWithoutRings) {
  SimulatorOptions sim;
  sim.seed = 4;
  sim.num_queries = 10;
  sim.lidar_pattern = LidarPattern::kNonRepetitive;
  WithAndWithout pooled;
  double ss[2] = {0, 0};  // pooled sums of squares: with, without
  int n[2] = {0, 0};
  for (uint64_t sampling_seed : {0, 1, 2}) {
    RoadFitOptions base;
    base.sampling_seed = sampling_seed;
    RoadFitOptions own_tiles_only = base;
    own_tiles_only.minor_levels_in_neighbourhood_tiles = false;
    FitsOfOneScan fits;
    ASSERT_NO_FATAL_FAILURE(FitBothWays(sim, "sparse_minor_levels", own_tiles_only, &fits, base));
    const WithAndWithout h = WhereTheFitsDiffer(sim, fits, 50);
    std::printf(
        "seed 4 without rings, sampling seed %d, %d samples where the sparse tiles' minor levels "
        "move the surface: height rms %.4f m with, %.4f m without; %d against %d more than 5 cm "
        "off\n",
        static_cast<int>(sampling_seed), h.samples, h.rms_m[0], h.rms_m[1], h.over_5cm[0],
        h.over_5cm[1]);
    pooled.samples += h.samples;
    for (int q = 0; q < 2; ++q) {
      ss[q] += h.rms_m[q] * h.rms_m[q] * h.counted[q];
      n[q] += h.counted[q];
      pooled.over_5cm[q] += h.over_5cm[q];
    }
  }
  ASSERT_GT(pooled.samples, 200);
  for (int q = 0; q < 2; ++q) pooled.rms_m[q] = std::sqrt(ss[q] / std::max(n[q], 1));
  std::printf(
      "seed 4 without rings, 3 sampling seeds, %d samples: height rms %.4f m with, %.4f m "
      "without; %d against %d more than 5 cm off\n",
      pooled.samples, pooled.rms_m[0], pooled.rms_m[1], pooled.over_5cm[0], pooled.over_5cm[1]);
  EXPECT_LT(pooled.rms_m[0], 0.75 * pooled.rms_m[1]);       // 0.0243 against 0.0764 m
  EXPECT_LT(pooled.over_5cm[0], 0.5 * pooled.over_5cm[1]);  // 7 against 63 of 293
}

// Between far rings a kerb that runs along them leaves two rings on two levels with nothing to
// say where it crosses the gap; a plane can join them by a tilt, and the cells between take one
// level where the ground has the other. Those cells carry a level doubt (the hits' step_m, and so
// the bound). Against the simulator's ground, on the cells without returns of their own (seed 23,
// where such a plane puts 87-91 m of carriageway 8-13 cm high): 1009 of 3011 samples on doubted
// cells are more than 5 cm off, 2532 of 28674 on the others.
TEST(FitRoadTest, LevelDoubtMarksCellsBetweenTwoLevels) {
  SimulatorOptions sim;
  sim.seed = 23;
  sim.num_queries = 10;
  FitOfOneScan fit;
  ASSERT_NO_FATAL_FAILURE(FitOneScan(sim, "level_doubt", &fit));
  const auto& [T_enu_lidar, model, surface] = fit;
  ASSERT_EQ(model->cell_level_doubt_cm.size(), model->cell_state.size());
  int n[2] = {0, 0}, off[2] = {0, 0};  // samples on cells without returns: [doubted]
  for (int doubted = 0; doubted < 2; ++doubted) {
    const std::vector<std::vector<double>> errors =
        CellHeightErrors(sim, T_enu_lidar, *model, 100,
                         [&](double, double, size_t k) {
                           return model->cell_state[k] != static_cast<uint8_t>(CellState::kNone) &&
                                  model->cell_residual_rms_mm[k] == kNoResidualMm &&
                                  (model->cell_level_doubt_cm[k] > 0) == (doubted == 1);
                         },
                         {&*surface});
    for (double e : errors[0]) {
      ++n[doubted];
      off[doubted] += std::abs(e) > 0.05;
    }
  }
  std::printf(
      "seed 23, samples on cells without returns: %d of %d on doubted cells more than 5 cm off, "
      "%d of %d on the others\n",
      off[1], n[1], off[0], n[0]);
  ASSERT_GT(n[1], 1000);
  ASSERT_GT(n[0], 10000);
  // Doubted cells are a level off far more often than the others...
  EXPECT_GT(static_cast<double>(off[1]) / n[1], 3.0 * off[0] / n[0]);
  // ... hold a good share of such errors, and are a minority of the cells between rings.
  EXPECT_GT(off[1], 0.2 * (off[0] + off[1]));
  EXPECT_LT(n[1], 0.25 * (n[0] + n[1]));
}

TEST(FitRoadTest, VehiclesPoleAndBushAreNotRoad) {
  const RoadModel& model = SharedModel();
  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(model);
  ASSERT_TRUE(surface.ok()) << surface.status();
  const Eigen::Isometry3d& T_wl = SharedScan().T_world_lidar;
  const Eigen::Isometry3d T_road_world = model.T_road_lidar * T_wl.inverse();
  auto cell_state_at = [&](const Eigen::Vector3d& p_world) {
    const Eigen::Vector3d q = T_road_world * p_world;
    const int c =
        static_cast<int>(std::floor((q.x() - model.grid_origin_xy_road_m.x()) / model.cell_size_m));
    const int r =
        static_cast<int>(std::floor((q.y() - model.grid_origin_xy_road_m.y()) / model.cell_size_m));
    return static_cast<CellState>(model.cell_state[static_cast<size_t>(r) * model.grid_cols + c]);
  };
  // Under the vehicles the LiDAR saw their roofs only: the surface there is filled at ground
  // height, not at roof height.
  for (const Box& b : {CarBox(), TruckBox()}) {
    const Eigen::Vector2d c = 0.5 * (b.lo + b.hi).head<2>();
    const Eigen::Vector3d ground(c.x(), c.y(), GroundZ(c.x(), c.y()));
    const std::optional<double> e = HeightError(*surface, T_wl, ground);
    ASSERT_TRUE(e.has_value()) << "no surface under the vehicle at x " << c.x();
    // Roofs are 1.5 and 3.5 m up; the truck's centre lies 1.55 m across the crown from the lane
    // the fill comes from (6 cm of cross fall).
    EXPECT_LT(std::abs(*e), 0.08) << "vehicle at x " << c.x();
    EXPECT_EQ(cell_state_at(ground), CellState::kFilled) << "vehicle at x " << c.x();
  }
  // No object point above 0.2 m of the true ground lies on the fitted surface.
  int64_t on_surface = 0, objects = 0;
  for (size_t i = 0; i < SharedScan().cloud.size(); ++i) {
    if (SharedScan().labels[i] == Label::kGround) continue;
    const PointXYZI& p = SharedScan().cloud[i];
    const Eigen::Vector3d p_w = T_wl * Eigen::Vector3d(p.x, p.y, p.z);
    if (p_w.z() < GroundZ(p_w.x(), p_w.y()) + 0.2) continue;
    ++objects;
    const Eigen::Vector3d q = model.T_road_lidar * Eigen::Vector3d(p.x, p.y, p.z);
    const std::optional<double> h = surface->HeightAt(q.x(), q.y());
    if (h && std::abs(q.z() - *h) < 0.1) ++on_surface;
  }
  EXPECT_GT(objects, 1000);
  EXPECT_EQ(on_surface, 0);
  // The pole's and the bush's footprints: surface (if any) at the sidewalk's height.
  for (const Eigen::Vector2d& xy : {kPoleXY, kBushCentre.head<2>().eval()}) {
    const std::optional<double> e =
        HeightError(*surface, T_wl, Eigen::Vector3d(xy.x(), xy.y(), GroundZ(xy.x(), xy.y())));
    if (e) {
      EXPECT_LT(std::abs(*e), 0.1) << "at " << xy.transpose();
    }
  }
}

TEST(FitRoadTest, ObservedMeansSampledAtTheScansResolution) {
  const RoadModel& model = SharedModel();
  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(model);
  ASSERT_TRUE(surface.ok()) << surface.status();
  const Eigen::Isometry3d& T_wl = SharedScan().T_world_lidar;
  const Eigen::Isometry3d T_road_world = model.T_road_lidar * T_wl.inverse();
  auto state_at = [&](double x, double y) {
    const Eigen::Vector3d q = T_road_world * Eigen::Vector3d(x, y, GroundZ(x, y));
    const int c =
        static_cast<int>(std::floor((q.x() - model.grid_origin_xy_road_m.x()) / model.cell_size_m));
    const int r =
        static_cast<int>(std::floor((q.y() - model.grid_origin_xy_road_m.y()) / model.cell_size_m));
    if (c < 0 || r < 0 || c >= model.grid_cols || r >= model.grid_rows) return CellState::kNone;
    return static_cast<CellState>(model.cell_state[static_cast<size_t>(r) * model.grid_cols + c]);
  };
  // Clear carriageway beyond the blind disc, away from the vehicles and their shadows: the rings
  // (up to ~2 m apart at 35 m) sample it, so it is observed although most 0.25 m cells hold no
  // return.
  int samples = 0, observed = 0, with_returns = 0;
  std::vector<uint8_t> has_return(model.cell_state.size(), 0);
  for (const PointXYZI& p : SharedScan().cloud) {
    if (!std::isfinite(p.x)) continue;
    const Eigen::Vector3d q = model.T_road_lidar * Eigen::Vector3d(p.x, p.y, p.z);
    const int c =
        static_cast<int>(std::floor((q.x() - model.grid_origin_xy_road_m.x()) / model.cell_size_m));
    const int r =
        static_cast<int>(std::floor((q.y() - model.grid_origin_xy_road_m.y()) / model.cell_size_m));
    if (c >= 0 && r >= 0 && c < model.grid_cols && r < model.grid_rows) {
      has_return[static_cast<size_t>(r) * model.grid_cols + c] = 1;
    }
  }
  for (double x = -35; x <= 35; x += 0.37) {
    if (std::abs(x) < 10 || (x > 5 && x < 20) || (x > -30 && x < -10)) continue;
    for (double y = kFarKerbY + 0.5; y <= kNearKerbY - 0.5; y += 0.23) {
      ++samples;
      observed += state_at(x, y) == CellState::kObserved;
      const Eigen::Vector3d q = T_road_world * Eigen::Vector3d(x, y, GroundZ(x, y));
      const int c = static_cast<int>(
          std::floor((q.x() - model.grid_origin_xy_road_m.x()) / model.cell_size_m));
      const int r = static_cast<int>(
          std::floor((q.y() - model.grid_origin_xy_road_m.y()) / model.cell_size_m));
      with_returns += has_return[static_cast<size_t>(r) * model.grid_cols + c];
    }
  }
  std::printf("clear carriageway: %d samples, observed %.3f, cells with returns %.3f\n", samples,
              static_cast<double>(observed) / samples, static_cast<double>(with_returns) / samples);
  EXPECT_GT(observed, 0.9 * samples);
  EXPECT_LT(with_returns, 0.7 * samples);  // the test means something: most cells hold no return
  // Under the sensor its lowest beam (-40 degrees at 5 m) sees nothing: a filled hole, at the
  // surrounding ground's height (the near sidewalk and lane, a kerb apart).
  for (const Eigen::Vector2d& xy :
       {Eigen::Vector2d(0, 0.5), Eigen::Vector2d(2, -1), Eigen::Vector2d(-2, -4)}) {
    EXPECT_EQ(state_at(xy.x(), xy.y()), CellState::kFilled) << xy.transpose();
    const std::optional<double> e =
        HeightError(*surface, T_wl, Eigen::Vector3d(xy.x(), xy.y(), GroundZ(xy.x(), xy.y())));
    ASSERT_TRUE(e.has_value()) << xy.transpose();
    EXPECT_LT(std::abs(*e), 0.1) << xy.transpose();
  }
}

TEST(FitRoadTest, RayIntersectionMatchesAnalyticHit) {
  const RoadModel& model = SharedModel();
  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(model);
  ASSERT_TRUE(surface.ok()) << surface.status();
  const Eigen::Isometry3d& T_wl = SharedScan().T_world_lidar;
  const Eigen::Isometry3d T_lw = T_wl.inverse();
  // A camera 7.5 m above the road looking at points of the true carriageway: the analytic hit is
  // the target. Height errors grow along the ray by 1 / sin(grazing angle); compare those.
  const Eigen::Vector3d cam_w(3.0, 1.0, CarriagewayZ(3, kCentreY) + 7.5);
  double ss = 0, worst = 0;
  int n = 0;
  for (double x = -35; x <= 35; x += 1.3) {
    for (double y = kFarKerbY + 0.5; y <= kNearKerbY - 0.5; y += 0.7) {
      const Eigen::Vector3d target(x, y, GroundZ(x, y));
      const Eigen::Vector3d dir_w = (target - cam_w).normalized();
      const RayHit hit = surface->Intersect(T_lw * cam_w, T_lw.linear() * dir_w);
      ASSERT_EQ(hit.status, RayHitStatus::kHit) << "target " << target.transpose();
      const Eigen::Vector3d err = T_wl * hit.p_lidar_m - target;
      // The hit lies on the ray (to rounding).
      EXPECT_LT(err.cross(dir_w).norm(), 1e-6);
      const double normal_err = err.norm() * std::abs(dir_w.z());
      ss += normal_err * normal_err;
      worst = std::max(worst, err.norm());
      ++n;
    }
  }
  const double rms = std::sqrt(ss / n);
  std::printf(
      "ray hits vs analytic (%d rays, |x| <= 35 m): height-equivalent rms %.4f m, "
      "worst 3-D %.3f m\n",
      n, rms, worst);
  EXPECT_LT(rms, 0.03);
  // Upward ray: above the horizon; ray away from the road grid: miss.
  EXPECT_EQ(surface->Intersect(T_lw * cam_w, T_lw.linear() * Eigen::Vector3d(1, 0, 0.1)).status,
            RayHitStatus::kAboveHorizon);
  EXPECT_EQ(surface->Intersect(T_lw * cam_w, T_lw.linear() * Eigen::Vector3d(0, 1, -0.01)).status,
            RayHitStatus::kMiss);
  EXPECT_EQ(surface->Intersect(T_lw * cam_w, Eigen::Vector3d(kNan, 0, -1)).status,
            RayHitStatus::kMiss);
}

// The ray cast steps over blocks of cells the ray passes high above; walking every cell is the
// reference. Rays from a mast over a fitted simulated site, at every bearing and from grazing to
// steep, some upward: the same status, hit, cell and terms, kerb faces included.
TEST(RoadSurfaceTest, BlockStepsGiveTheCellWalksHits) {
  SimulatorOptions sim;
  sim.seed = 2;
  sim.num_queries = 10;
  FitOfOneScan fit;
  ASSERT_NO_FATAL_FAILURE(FitOneScan(sim, "blocks", &fit));
  const RoadSurface& stepping = *fit.surface;
  RoadSurface walking = stepping;
  walking.WalkEveryCellForTesting();
  const Eigen::Isometry3d T_lidar_road = fit.model->T_road_lidar.inverse();
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> unit(0, 1);
  int hits = 0, faces = 0, misses = 0, above = 0;
  double worst_m = 0;
  for (int i = 0; i < 20000; ++i) {
    const Eigen::Vector3d origin_road(-3 + 6 * unit(rng), -3 + 6 * unit(rng), 4 + 4 * unit(rng));
    const double bearing = 2 * M_PI * unit(rng);
    // Mostly down, from 0.3 to 60 degrees; one ray in 20 upward.
    const double elevation = i % 20 == 0 ? 0.05 : -(0.005 + 1.04 * std::pow(unit(rng), 2));
    const Eigen::Vector3d dir_road(std::cos(bearing) * std::cos(elevation),
                                   std::sin(bearing) * std::cos(elevation), std::sin(elevation));
    const Eigen::Vector3d o = T_lidar_road * origin_road, d = T_lidar_road.linear() * dir_road;
    const RayHit a = stepping.Intersect(o, d), b = walking.Intersect(o, d);
    ASSERT_EQ(a.status, b.status) << i;
    if (b.status == RayHitStatus::kMiss) ++misses;
    if (b.status == RayHitStatus::kAboveHorizon) ++above;
    if (b.status != RayHitStatus::kHit) continue;
    ++hits;
    const bool face = (b.dp_dlevel_lidar - b.dp_dheight_lidar).norm() > 1e-9;
    faces += face;
    worst_m = std::max(worst_m, (a.p_lidar_m - b.p_lidar_m).norm());
    ASSERT_LT((a.p_lidar_m - b.p_lidar_m).norm(), 1e-7) << i;
    ASSERT_EQ(a.region, b.region) << i;
    ASSERT_EQ(a.extrapolated, b.extrapolated) << i;
    ASSERT_EQ(a.step_m, b.step_m) << i;
    ASSERT_EQ(a.return_distance_m, b.return_distance_m) << i;
    ASSERT_LT((a.normal_lidar - b.normal_lidar).norm(), 1e-9) << i;
    ASSERT_LT((a.dp_dlevel_lidar - b.dp_dlevel_lidar).norm(), 1e-6 * (1 + b.dp_dlevel_lidar.norm()))
        << i;
  }
  // Near-ties: along the grid's axes, and at 45 degrees from a block's corner through the others'
  // (the ray cast's blocks are 16 cells; the block step missed hits here by 0.35 m when it chose
  // the cell after a corner itself).
  const RoadModel& m = *fit.model;
  const double block_m = 16 * m.cell_size_m;
  for (int i = 0; i < 2000; ++i) {
    const int bx = 1 + i % 7, by = 1 + (i / 7) % 7;
    const Eigen::Vector3d corner_road(m.grid_origin_xy_road_m.x() + bx * block_m,
                                      m.grid_origin_xy_road_m.y() + by * block_m, 3 + i % 5);
    const double sx = (i / 49) % 2 ? 1 : -1, sy = (i / 98) % 2 ? 1 : -1;
    const double down = 0.02 + 0.01 * (i % 13);
    for (const Eigen::Vector3d& dir_road :
         {Eigen::Vector3d(sx, sy, -down), Eigen::Vector3d(sx, 0, -down),
          Eigen::Vector3d(0, sy, -down)}) {
      const Eigen::Vector3d o = T_lidar_road * corner_road, d = T_lidar_road.linear() * dir_road;
      const RayHit a = stepping.Intersect(o, d), b = walking.Intersect(o, d);
      ASSERT_EQ(a.status, b.status) << i;
      if (b.status != RayHitStatus::kHit) continue;
      ++hits;
      ASSERT_LT((a.p_lidar_m - b.p_lidar_m).norm(), 1e-7) << i;
      ASSERT_EQ(a.region, b.region) << i;
      ASSERT_EQ(a.step_m, b.step_m) << i;
    }
  }
  std::printf("%d hits (%d on a kerb's face), %d misses, %d above the horizon; worst %.2g m\n",
              hits, faces, misses, above, worst_m);
  EXPECT_GT(hits, 10000);
  EXPECT_GT(faces, 10);
  EXPECT_GT(misses, 100);
}

TEST(FitRoadTest, UserPolygonsPerLane) {
  const Scan& scan = SharedScan();
  const Eigen::Isometry3d T_lw = scan.T_world_lidar.inverse();
  // The paper's mode: near-planar regions drawn by hand, here one per lane (the crown splits them)
  // and per 30 m, given in the LiDAR frame's x, y.
  RoadFitOptions options;
  auto lidar_xy = [&](double x, double y) {
    return (T_lw * Eigen::Vector3d(x, y, GroundZ(x, y))).head<2>().eval();
  };
  for (double x0 = -45; x0 < 45; x0 += 30) {
    for (const auto& [y0, y1] : {std::pair(kFarKerbY, kCentreY), std::pair(kCentreY, kNearKerbY)}) {
      options.user_regions_xy_lidar_m.push_back(
          {lidar_xy(x0, y0), lidar_xy(x0 + 30, y0), lidar_xy(x0 + 30, y1), lidar_xy(x0, y1)});
    }
  }
  absl::StatusOr<RoadModel> model = FitRoad(scan.cloud, options);
  ASSERT_TRUE(model.ok()) << model.status();
  ASSERT_EQ(model->regions.size(), options.user_regions_xy_lidar_m.size());
  for (const RoadRegion& r : model->regions) {
    EXPECT_TRUE(r.has_plane);
    EXPECT_GT(r.point_count, 100);
    EXPECT_EQ(r.polygon_xy_road_m.size(), 4u);
  }
  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(*model);
  ASSERT_TRUE(surface.ok()) << surface.status();
  // Lanes are exactly planar in truth: the per-lane planes fit them closely.
  const ErrorStats st = CarriagewayErrors(*surface, scan.T_world_lidar, 35, 0.3);
  std::printf("user polygons: %zu regions, carriageway rms %.4f m, max %.4f m, covered %.3f\n",
              model->regions.size(), st.rms, st.max_abs, st.covered);
  EXPECT_LT(st.rms, 0.02);
  EXPECT_GT(st.covered, 0.97);
  // Outside the polygons (the sidewalks) there is no surface.
  for (double x = -30; x <= 30; x += 5) {
    const Eigen::Vector3d q = model->T_road_lidar * (T_lw * Eigen::Vector3d(x, 1.0, GroundZ(x, 1)));
    EXPECT_FALSE(surface->HeightAt(q.x(), q.y()).has_value()) << "sidewalk at x " << x;
  }
  // Regions are the polygons in order: region k holds the polygon-k lane point.
  for (size_t k = 0; k < options.user_regions_xy_lidar_m.size(); ++k) {
    Eigen::Vector2d c = Eigen::Vector2d::Zero();
    for (const auto& v : options.user_regions_xy_lidar_m[k]) c += v / 4;
    const Eigen::Vector3d p_w = scan.T_world_lidar * Eigen::Vector3d(c.x(), c.y(), 0);
    const Eigen::Vector3d q =
        model->T_road_lidar * (T_lw * Eigen::Vector3d(p_w.x(), p_w.y(), GroundZ(p_w.x(), p_w.y())));
    const int col =
        static_cast<int>((q.x() - model->grid_origin_xy_road_m.x()) / model->cell_size_m);
    const int row =
        static_cast<int>((q.y() - model->grid_origin_xy_road_m.y()) / model->cell_size_m);
    EXPECT_EQ(model->cell_region[static_cast<size_t>(row) * model->grid_cols + col],
              static_cast<int>(k));
  }
}

// Other mounts and noise levels: nothing above is tuned to one pose.
TEST(FitRoadTest, OtherMountsAndNoise) {
  struct Variant {
    uint64_t seed;
    double yaw_deg, pitch_deg, noise_m;
  };
  for (const Variant& v :
       {Variant{1, 0, 0, 0.02}, Variant{2, 60, 8, 0.02}, Variant{4, 90, -5, 0.01}}) {
    const Scan scan = MakeScan(64, 0.2, v.noise_m, v.seed, v.yaw_deg, v.pitch_deg);
    absl::StatusOr<RoadModel> m = FitRoad(scan.cloud, RoadFitOptions{});
    ASSERT_TRUE(m.ok()) << m.status();
    absl::StatusOr<RoadSurface> surface = RoadSurface::Create(*m);
    ASSERT_TRUE(surface.ok()) << surface.status();
    const ErrorStats st = CarriagewayErrors(*surface, scan.T_world_lidar, 35, 0.5);
    std::printf(
        "yaw %.0f pitch %.0f noise %.2f: carriageway rms %.4f m, p95 %.4f m, covered %.3f\n",
        v.yaw_deg, v.pitch_deg, v.noise_m, st.rms, st.p95_abs, st.covered);
    EXPECT_LT(st.rms, 0.03) << "yaw " << v.yaw_deg;
    EXPECT_LT(st.p95_abs, 0.06) << "yaw " << v.yaw_deg;
    EXPECT_GT(st.covered, 0.97) << "yaw " << v.yaw_deg;
  }
}

// Manual benchmark: a 5 M point scan (the shared scan, repeated with fresh noise).
TEST(FitRoadTest, DISABLED_FiveMillionPoints) {
  PointCloud big;
  big.reserve(5'000'000);
  std::mt19937 rng(3);
  std::normal_distribution<float> noise(0, 0.02f);
  while (big.size() < 5'000'000) {
    for (const PointXYZI& p : SharedScan().cloud) {
      big.push_back({p.x + noise(rng), p.y + noise(rng), p.z + noise(rng), p.intensity});
    }
  }
  const auto t0 = std::chrono::steady_clock::now();
  absl::StatusOr<RoadModel> m = FitRoad(big, RoadFitOptions{});
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  ASSERT_TRUE(m.ok()) << m.status();
  std::printf("5 M points: %.2f s, %lld road points, %zu regions\n", s,
              static_cast<long long>(m->road_points), m->regions.size());
}

TEST(FitRoadTest, Deterministic) {
  const Scan small = MakeScan(24, 0.5, 0.02, 3);
  absl::StatusOr<RoadModel> a = FitRoad(small.cloud, RoadFitOptions{});
  absl::StatusOr<RoadModel> b = FitRoad(small.cloud, RoadFitOptions{});
  ASSERT_TRUE(a.ok()) << a.status();
  ASSERT_TRUE(b.ok()) << b.status();
  EXPECT_TRUE(a->T_road_lidar.isApprox(b->T_road_lidar, 0));
  EXPECT_EQ(a->cell_state, b->cell_state);
  EXPECT_EQ(a->cell_region, b->cell_region);
  ASSERT_EQ(a->regions.size(), b->regions.size());
  for (size_t i = 0; i < a->regions.size(); ++i) {
    EXPECT_EQ(a->regions[i].plane_abc_road, b->regions[i].plane_abc_road);
  }
  // Another sampling seed draws other consensus samples. Most of the surface does not move; where
  // a few returns of this 24-ring scan hold two levels or a far tile's tilt, the samples decide
  // (p99 0.13 m, max 0.20 m at 25 m out).
  RoadFitOptions reseeded;
  reseeded.sampling_seed = 7;
  absl::StatusOr<RoadModel> c = FitRoad(small.cloud, reseeded);
  absl::StatusOr<RoadModel> c_again = FitRoad(small.cloud, reseeded);
  ASSERT_TRUE(c.ok() && c_again.ok()) << c.status();
  EXPECT_EQ(c->cell_region, c_again->cell_region);  // deterministic for that seed too
  absl::StatusOr<RoadSurface> sa = RoadSurface::Create(*a), sc = RoadSurface::Create(*c);
  ASSERT_TRUE(sa.ok() && sc.ok());
  std::vector<double> apart_m;
  for (double x = -40; x <= 40; x += 0.5) {
    for (double y = -40; y <= 40; y += 0.5) {
      const std::optional<double> za = sa->HeightAt(x, y), zc = sc->HeightAt(x, y);
      if (za && zc) apart_m.push_back(std::abs(*za - *zc));
    }
  }
  ASSERT_GT(apart_m.size(), 1000u);
  std::sort(apart_m.begin(), apart_m.end());
  std::printf(
      "sampling seed 7 against the default, %zu samples: median %.4f, p99 %.4f, max %.4f m\n",
      apart_m.size(), apart_m[apart_m.size() / 2], apart_m[apart_m.size() * 99 / 100],
      apart_m.back());
  EXPECT_LT(apart_m[apart_m.size() / 2], 0.001);  // 0
  EXPECT_GT(apart_m.back(), 0);                   // the seed takes effect (0.20 m)
}

// A change that moves FitRoad's result must bump kRoadFitAlgorithm, or servers keep calling road
// models of the old algorithm current and `roadcalib batch` never refits them. The digest of a
// fixed scan's surface (heights to the millimetre on a 0.5 m grid, and the cells' states) is
// recorded with the version: when it changes, bump the version and record the new digest.
TEST(FitRoadTest, ItsResultIsPinnedToItsAlgorithmVersion) {
  const Scan small = MakeScan(24, 0.5, 0.02, 3);
  absl::StatusOr<RoadModel> model = FitRoad(small.cloud, RoadFitOptions{});
  ASSERT_TRUE(model.ok()) << model.status();
  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(*model);
  ASSERT_TRUE(surface.ok()) << surface.status();
  ResultDigest digest;
  int heights = 0;
  for (double x = -40; x <= 40; x += 0.5) {
    for (double y = -40; y <= 40; y += 0.5) {
      const std::optional<double> z = surface->HeightAt(x, y);
      digest.Add(z ? *z : std::numeric_limits<double>::quiet_NaN(), 1e-3);
      heights += z.has_value();
    }
  }
  for (uint8_t s : model->cell_state) digest.Add(int64_t{s});
  ASSERT_GT(heights, 1000);
  std::printf("FitRoad/%d on the 24-ring scan: %d heights, digest %s\n", kRoadFitAlgorithm, heights,
              digest.Hex().c_str());
  EXPECT_EQ(kRoadFitAlgorithm, 2);
  EXPECT_EQ(digest.Hex(), "5fe12905b8072612")
      << "FitRoad's result for the same scan and options changed: bump kRoadFitAlgorithm "
         "(core/road.h), so that road models of the old algorithm are reported outdated, and "
         "record the new version and digest here";
}

TEST(FitRoadTest, Errors) {
  RoadFitOptions options;
  absl::StatusOr<RoadModel> m = FitRoad({}, options);
  EXPECT_EQ(m.status().code(), absl::StatusCode::kInvalidArgument);

  PointCloud nans(1000);
  for (auto& p : nans) p.x = p.y = p.z = static_cast<float>(kNan);
  m = FitRoad(nans, options);
  EXPECT_EQ(m.status().code(), absl::StatusCode::kInvalidArgument) << m.status();

  // Everything beyond max_range_m.
  PointCloud far(1000, PointXYZI{500, 0, -5, 0});
  m = FitRoad(far, options);
  EXPECT_EQ(m.status().code(), absl::StatusCode::kInvalidArgument) << m.status();

  // No ground below the sensor: a wall only (any plane near +z meets it in a band), or a
  // ceiling only (its normal towards the sensor points down).
  std::mt19937 rng(1);
  std::uniform_real_distribution<float> u(-10, 10);
  PointCloud wall, ceiling;
  for (int i = 0; i < 10000; ++i) {
    wall.push_back({5.0f, u(rng), u(rng), 0});
    ceiling.push_back({u(rng), u(rng), 3.0f, 0});
  }
  for (const PointCloud* cloud : {&wall, &ceiling}) {
    m = FitRoad(*cloud, options);
    EXPECT_EQ(m.status().code(), absl::StatusCode::kInvalidArgument) << m.status();
    EXPECT_NE(m.status().message().find("no road surface found"), std::string::npos) << m.status();
  }

  // Too few ground points.
  PointCloud few;
  for (int i = 0; i < 10; ++i)
    few.push_back({static_cast<float>(i), static_cast<float>(i % 3), -5, 0});
  m = FitRoad(few, options);
  EXPECT_EQ(m.status().code(), absl::StatusCode::kInvalidArgument) << m.status();

  // Options name the field.
  struct Case {
    void (*set)(RoadFitOptions*);
    const char* field;
  };
  for (const Case& c : std::vector<Case>{
           {[](RoadFitOptions* o) { o->max_range_m = -1; }, "max_range_m"},
           {[](RoadFitOptions* o) { o->ground_cell_m = kNan; }, "ground_cell_m"},
           {[](RoadFitOptions* o) { o->grid_cell_m = 0; }, "grid_cell_m"},
           {[](RoadFitOptions* o) { o->hole_fill_m = -1; }, "hole_fill_m"},
           {[](RoadFitOptions* o) { o->min_points_per_region = 2; }, "min_points_per_region"},
           {[](RoadFitOptions* o) { o->min_tile_size_m = 10; }, "min_tile_size_m"},
           {[](RoadFitOptions* o) { o->ground_cell_m = 0.01; }, "ground_cell_m"},
           {[](RoadFitOptions* o) {
              o->user_regions_xy_lidar_m = {{{0, 0}, {1, 1}}};
            },
            "user_regions_xy_lidar_m[0]"},
           {[](RoadFitOptions* o) {
              o->user_regions_xy_lidar_m = {{{0, 0}, {10, 0}, {10, 10}},
                                            {{0, 0}, {1e12, 0}, {0, 10}}};
            },
            "user_regions_xy_lidar_m[1]: vertex (1e+12, 0) m is farther than"},
           // An acceptance test's 200k-vertex polygon held a worker for 3 minutes past its
           // client's deadline.
           {[](RoadFitOptions* o) {
              std::vector<Eigen::Vector2d> circle;
              for (int i = 0; i < 1025; ++i) {
                circle.emplace_back(10 * std::cos(i * 2 * M_PI / 1025),
                                    10 * std::sin(i * 2 * M_PI / 1025));
              }
              o->user_regions_xy_lidar_m = {circle};
            },
            "user_regions_xy_lidar_m[0]: 1025 vertices, at most 1024"},
           {[](RoadFitOptions* o) {
              o->user_regions_xy_lidar_m.assign(4097, {{0, 0}, {1, 0}, {0, 1}});
            },
            "user_regions_xy_lidar_m: 4097 polygons, at most 4096"},
           {[](RoadFitOptions* o) {
              o->user_regions_xy_lidar_m.assign(17, std::vector<Eigen::Vector2d>(1000, {1, 1}));
            },
            "user_regions_xy_lidar_m: 17000 vertices in all, at most 16384"},
       }) {
    RoadFitOptions o;
    c.set(&o);
    const absl::Status s = ValidateRoadFitOptions(o);
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << c.field;
    EXPECT_NE(s.message().find(c.field), std::string::npos) << s;
  }
  // A grid too fine for the scan's extent is refused, not allocated.
  RoadFitOptions fine;
  fine.grid_cell_m = 0.001;
  m = FitRoad(SharedScan().cloud, fine);
  EXPECT_EQ(m.status().code(), absl::StatusCode::kInvalidArgument) << m.status();
  EXPECT_NE(m.status().message().find("grid_cell_m"), std::string::npos);
}

// A hand-built model with exactly known planes: exactness of Intersect, HeightAt and up-sampling.
RoadModel StepModel() {
  RoadModel m;
  m.T_road_lidar.linear() =
      Eigen::AngleAxisd(0.1, Eigen::Vector3d(0.3, -0.2, 1).normalized()).toRotationMatrix();
  m.T_road_lidar.translation() = Eigen::Vector3d(0.5, -1, 4);
  m.grid_origin_xy_road_m = Eigen::Vector2d(-10, -5);
  m.cell_size_m = 0.5;
  m.grid_cols = 80;  // x in [-10, 30)
  m.grid_rows = 20;  // y in [-5, 5)
  RoadRegion low, high;
  low.plane_abc_road = Eigen::Vector3d(0.02, -0.01, 0.0);
  high.plane_abc_road = Eigen::Vector3d(0.02, -0.01, 0.15);  // a kerb along y = 0
  m.regions = {low, high};
  m.cell_region.resize(80 * 20);
  m.cell_state.resize(80 * 20);
  for (int r = 0; r < 20; ++r) {
    for (int c = 0; c < 80; ++c) {
      m.cell_region[r * 80 + c] = r < 10 ? 0 : 1;
      m.cell_state[r * 80 + c] = static_cast<uint8_t>(
          c >= 40 && c < 44 ? CellState::kFilled
                            : (c >= 70 ? CellState::kNone : CellState::kObserved));
    }
  }
  return m;
}

// The distance a filled cell's surface is extrapolated over: to the nearest observed cell's
// centre (StepModel's filled band is columns 40-43, 0.5 m cells).
TEST(RoadSurfaceTest, HitsInAFilledBandKnowTheirDistanceFromTheData) {
  const RoadModel m = StepModel();
  absl::StatusOr<RoadSurface> s = RoadSurface::Create(m);
  ASSERT_TRUE(s.ok()) << s.status();
  const Eigen::Isometry3d T_lidar_road = m.T_road_lidar.inverse();
  for (int c : {38, 39, 40, 41, 42, 43, 44}) {
    const double x = m.grid_origin_xy_road_m.x() + (c + 0.5) * m.cell_size_m;
    const Eigen::Vector3d origin = T_lidar_road * Eigen::Vector3d(x, -2.25, 10);
    const RayHit hit = s->Intersect(origin, T_lidar_road.linear() * Eigen::Vector3d(0, 0, -1));
    ASSERT_EQ(hit.status, RayHitStatus::kHit) << c;
    const bool filled = c >= 40 && c <= 43;
    EXPECT_EQ(hit.extrapolated, filled) << c;
    const double truth = filled ? m.cell_size_m * std::min(c - 39, 44 - c) : 0;
    EXPECT_NEAR(hit.fill_distance_m, truth, 0.05 + 1e-9) << c;
  }
}

// Between far rings an observed cell can lie metres from any return: the hit says how far. Here
// the returns are rings at columns 30 and 38 (0.5 m cells) and everything from column 44 on, so
// the observed cells between the rings are up to 2 m from one, the filled band (40-43) 0.5-1.5 m.
TEST(RoadSurfaceTest, HitsKnowTheirDistanceFromTheNearestReturn) {
  RoadModel m = StepModel();
  {
    absl::StatusOr<RoadSurface> no_map = RoadSurface::Create(m);
    ASSERT_TRUE(no_map.ok()) << no_map.status();
    const Eigen::Isometry3d T = m.T_road_lidar.inverse();
    const RayHit hit = no_map->Intersect(T * Eigen::Vector3d(0.25, -2.25, 10),
                                         T.linear() * Eigen::Vector3d(0, 0, -1));
    ASSERT_EQ(hit.status, RayHitStatus::kHit);
    EXPECT_EQ(hit.return_distance_m, -1);  // no residual map: unknown
  }
  m.cell_residual_rms_mm.assign(m.cell_state.size(), kNoResidualMm);
  for (int r = 0; r < m.grid_rows; ++r) {
    for (int c = 0; c < m.grid_cols; ++c) {
      if (c == 30 || c == 38 || (c >= 44 && c < 70))
        m.cell_residual_rms_mm[r * m.grid_cols + c] = 5;
    }
  }
  absl::StatusOr<RoadSurface> s = RoadSurface::Create(m);
  ASSERT_TRUE(s.ok()) << s.status();
  const Eigen::Isometry3d T_lidar_road = m.T_road_lidar.inverse();
  for (int c = 28; c <= 45; ++c) {
    const double x = m.grid_origin_xy_road_m.x() + (c + 0.5) * m.cell_size_m;
    const RayHit hit = s->Intersect(T_lidar_road * Eigen::Vector3d(x, -2.25, 10),
                                    T_lidar_road.linear() * Eigen::Vector3d(0, 0, -1));
    ASSERT_EQ(hit.status, RayHitStatus::kHit) << c;
    int cells = std::min(std::abs(c - 30), std::abs(c - 38));
    if (c >= 38) cells = std::min(c - 38, std::max(0, 44 - c));
    EXPECT_NEAR(hit.return_distance_m, m.cell_size_m * cells, 0.05 + 1e-9) << c;
  }
}

// StepModel's kerb along y = 0 (0.15 m) is a corner line of rows 9 and 10: hits in those rows and
// two rows on either side (7-12, 0.5 m cells) know the step, the others see none.
TEST(RoadSurfaceTest, HitsNextToAKerbKnowItsHeight) {
  const RoadModel m = StepModel();
  absl::StatusOr<RoadSurface> s = RoadSurface::Create(m);
  ASSERT_TRUE(s.ok()) << s.status();
  const Eigen::Isometry3d T_lidar_road = m.T_road_lidar.inverse();
  for (int r = 0; r < m.grid_rows; ++r) {
    const double y = m.grid_origin_xy_road_m.y() + (r + 0.5) * m.cell_size_m;
    const RayHit hit = s->Intersect(T_lidar_road * Eigen::Vector3d(5.25, y, 10),
                                    T_lidar_road.linear() * Eigen::Vector3d(0, 0, -1));
    ASSERT_EQ(hit.status, RayHitStatus::kHit) << r;
    const bool near_kerb = r >= 7 && r <= 12;
    EXPECT_NEAR(hit.step_m, near_kerb ? 0.15 : 0.0, 0.0005 + 1e-9) << "row " << r;
  }
}

// Far from the returns a kerb's line is known only as well as the distance to them: with returns
// only in column 5, a hit lies on an uncertain side of StepModel's kerb (rows 9 and 10) when the
// kerb is within two cells or within the distance to column 5, whichever is larger.
TEST(RoadSurfaceTest, AKerbsReachGrowsWithTheDistanceToTheReturns) {
  RoadModel m = StepModel();
  m.cell_residual_rms_mm.assign(m.cell_state.size(), kNoResidualMm);
  for (int r = 0; r < m.grid_rows; ++r) m.cell_residual_rms_mm[r * m.grid_cols + 5] = 3;
  absl::StatusOr<RoadSurface> s = RoadSurface::Create(m);
  ASSERT_TRUE(s.ok()) << s.status();
  const Eigen::Isometry3d T_lidar_road = m.T_road_lidar.inverse();
  int near_kerb = 0, clear = 0;
  for (int c : {5, 8, 12, 20}) {
    for (int r = 0; r < m.grid_rows; ++r) {
      const double x = m.grid_origin_xy_road_m.x() + (c + 0.5) * m.cell_size_m;
      const double y = m.grid_origin_xy_road_m.y() + (r + 0.5) * m.cell_size_m;
      const RayHit hit = s->Intersect(T_lidar_road * Eigen::Vector3d(x, y, 10),
                                      T_lidar_road.linear() * Eigen::Vector3d(0, 0, -1));
      ASSERT_EQ(hit.status, RayHitStatus::kHit);
      const int rows_to_kerb = r < 10 ? 9 - r : r - 10;
      const double reach_cells = std::max(2, std::abs(c - 5));
      const bool within = rows_to_kerb <= reach_cells;
      EXPECT_NEAR(hit.step_m, within ? 0.15 : 0.0, 0.0005 + 1e-9) << "row " << r << " col " << c;
      (within ? near_kerb : clear) += 1;
    }
  }
  EXPECT_GT(near_kerb, 30);
  EXPECT_GT(clear, 10);
}

// A cell between two levels that no kerb line separates may lie on either: its level doubt is
// the step its hits report, where it exceeds the kerb's own (StepModel's 0.15 m along y = 0).
TEST(RoadSurfaceTest, ALevelDoubtIsTheStepAHitMayLieOnTheWrongSideOf) {
  RoadModel m = StepModel();
  m.cell_level_doubt_cm.assign(m.cell_state.size(), 0);
  for (int r = 0; r < m.grid_rows; ++r) {
    m.cell_level_doubt_cm[r * m.grid_cols + 25] = 9;   // under the kerb's own near it
    m.cell_level_doubt_cm[r * m.grid_cols + 30] = 22;  // above it
  }
  absl::StatusOr<RoadSurface> s = RoadSurface::Create(m);
  ASSERT_TRUE(s.ok()) << s.status();
  EXPECT_TRUE(s->model().cell_level_doubt_cm.empty());  // folded into the steps
  const Eigen::Isometry3d T_lidar_road = m.T_road_lidar.inverse();
  for (int c : {20, 25, 30}) {
    for (int r = 0; r < m.grid_rows; ++r) {
      const double x = m.grid_origin_xy_road_m.x() + (c + 0.5) * m.cell_size_m;
      const double y = m.grid_origin_xy_road_m.y() + (r + 0.5) * m.cell_size_m;
      const RayHit hit = s->Intersect(T_lidar_road * Eigen::Vector3d(x, y, 10),
                                      T_lidar_road.linear() * Eigen::Vector3d(0, 0, -1));
      ASSERT_EQ(hit.status, RayHitStatus::kHit);
      const double kerb = r >= 7 && r <= 12 ? 0.15 : 0.0;
      const double doubt = c == 25 ? 0.09 : (c == 30 ? 0.22 : 0.0);
      EXPECT_NEAR(hit.step_m, std::max(kerb, doubt), 0.0005 + 1e-9) << "row " << r << " col " << c;
    }
  }
  m.cell_level_doubt_cm.pop_back();
  const absl::Status bad = RoadSurface::Create(m).status();
  EXPECT_EQ(bad.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(bad.message().find("cell_level_doubt_cm"), std::string::npos) << bad;
}

// A region's gradient, against central differences of its height (a second implementation),
// inside a quadric's extent and beyond it, where the clamped bend stops growing.
TEST(RoadSurfaceTest, RegionSlopesAreTheHeightsGradient) {
  RoadRegion r;
  r.plane_abc_road = Eigen::Vector3d(0.03, -0.02, 1.5);
  r.has_quadric = true;
  r.quadric_xx_xy_yy = Eigen::Vector3d(0.004, -0.003, 0.002);
  r.quadric_centre_xy_road_m = Eigen::Vector2d(5, -3);
  r.quadric_half_extent_m = Eigen::Vector2d(10, 6);
  for (const Eigen::Vector2d& q :
       {Eigen::Vector2d(5, -3), Eigen::Vector2d(12, 1), Eigen::Vector2d(-3, -8),
        Eigen::Vector2d(20, 0), Eigen::Vector2d(8, 9), Eigen::Vector2d(-9, -12)}) {
    const double h = 1e-4;
    const Eigen::Vector2d numeric(
        (RegionHeight(r, q.x() + h, q.y()) - RegionHeight(r, q.x() - h, q.y())) / (2 * h),
        (RegionHeight(r, q.x(), q.y() + h) - RegionHeight(r, q.x(), q.y() - h)) / (2 * h));
    EXPECT_LT((RegionSlopes(r, q.x(), q.y()) - numeric).norm(), 1e-8) << q.transpose();
  }
  r.has_quadric = false;
  EXPECT_EQ(RegionSlopes(r, 100, -100), Eigen::Vector2d(0.03, -0.02));
}

// A height error moves a grazing ray's hit by h / den, with den the ray's incidence on the true
// ground. Where the surface's patch tilts against its region's plane (a ring's offsets ramping
// along x here), either may be the ground's: the hit's sensitivity takes the more grazing one, at
// most 4 times the patch's (a region rising along the ray as fast as it descends, or faster, has
// no bound of its own).
TEST(RoadSurfaceTest, AHeightErrorMovesTheHitAlongTheMoreGrazingIncidence) {
  enum class Takes { kRegion, kPatch, kCap, kCapRegionRises };
  struct Case {
    double plane_slope_x;  // the regions' planes along x
    int ramp_mm;           // the ring offsets' ramp, a cell (0.5 m)
    double origin_z_m;
    Takes takes;
  };
  for (const Case& k :
       {Case{0.02, 40, 3, Takes::kRegion}, Case{0.02, -40, 3, Takes::kPatch},
        Case{-0.05, 40, 0.9, Takes::kCap}, Case{-0.08, 40, 0.9, Takes::kCapRegionRises}}) {
    SCOPED_TRACE(::testing::Message() << "plane " << k.plane_slope_x << ", ramp " << k.ramp_mm);
    RoadModel m = StepModel();
    for (RoadRegion& r : m.regions) r.plane_abc_road.x() = k.plane_slope_x;
    m.cell_offset_mm.assign(m.cell_region.size(), 0);
    for (int r = 0; r < m.grid_rows; ++r) {
      for (int c = 20; c <= 30; ++c) m.cell_offset_mm[r * m.grid_cols + c] = k.ramp_mm * (c - 20);
    }
    absl::StatusOr<RoadSurface> s = RoadSurface::Create(m);
    ASSERT_TRUE(s.ok()) << s.status();
    const Eigen::Isometry3d T_lr = m.T_road_lidar.inverse();
    // Column 25 (x in [2.5, 3)), row 5 (y in [-2.5, -2)): the ramp's corners rise linearly there.
    const Eigen::Vector3d o(-10, -2.25, k.origin_z_m);
    const double x = 2.75, y = -2.25;
    const Eigen::Vector3d target(x, y, k.plane_slope_x * x - 0.01 * y + 0.001 * k.ramp_mm * 5);
    const RayHit hit = s->Intersect(T_lr * o, T_lr.linear() * (target - o));
    ASSERT_EQ(hit.status, RayHitStatus::kHit);
    ASSERT_LT((m.T_road_lidar * hit.p_lidar_m - target).norm(), 1e-6);
    const Eigen::Vector3d d = (target - o).normalized();
    const double patch_slope_x = k.plane_slope_x + 0.002 * k.ramp_mm;
    const double den_patch = d.z() - patch_slope_x * d.x() + 0.01 * d.y();
    const double den_region = d.z() - k.plane_slope_x * d.x() + 0.01 * d.y();
    ASSERT_LT(den_patch, 0);
    double den = den_patch;  // both < 0 below: the nearer zero grazes more
    switch (k.takes) {
      case Takes::kRegion:
        ASSERT_GT(den_region, 1.2 * den_patch);   // more grazing, so that the test can tell
        ASSERT_LT(den_region, 0.25 * den_patch);  // within the cap
        den = den_region;
        break;
      case Takes::kPatch:
        ASSERT_GT(den_patch, 1.2 * den_region);
        break;
      case Takes::kCap:
        ASSERT_LT(den_region, 0);
        ASSERT_GT(den_region, 0.25 * den_patch);
        den = 0.25 * den_patch;
        break;
      case Takes::kCapRegionRises:
        ASSERT_GE(den_region, 0);
        den = 0.25 * den_patch;
        break;
    }
    // (The patch's corners are stored as float offsets from its plane: 1e-6, not 1e-9.)
    EXPECT_LT((m.T_road_lidar.linear() * hit.dp_dheight_lidar - d / den).norm(),
              1e-6 * (1 + 1 / std::abs(den)));
    EXPECT_EQ(hit.dp_dlevel_lidar, hit.dp_dheight_lidar);
    // The normal stays the patch's: the pose's term slides the hit along the surface it meets.
    const Eigen::Vector3d n = Eigen::Vector3d(-patch_slope_x, 0.01, 1).normalized();
    EXPECT_LT((m.T_road_lidar.linear() * hit.normal_lidar - n).norm(), 1e-6);
  }
}

TEST(RoadSurfaceTest, ExactIntersectionOnKnownPlanes) {
  const RoadModel m = StepModel();
  absl::StatusOr<RoadSurface> s = RoadSurface::Create(m);
  ASSERT_TRUE(s.ok()) << s.status();
  const Eigen::Isometry3d T_lr = m.T_road_lidar.inverse();
  const Eigen::Vector3d o_road(-2, -3, 6);
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> ux(-9.9, 24.9), uy(-4.9, -0.1);
  for (int i = 0; i < 500; ++i) {
    const double x = ux(rng), y = uy(rng);
    const Eigen::Vector3d target(x, y, 0.02 * x - 0.01 * y);
    const RayHit hit = s->Intersect(T_lr * o_road, T_lr.linear() * (target - o_road));
    ASSERT_EQ(hit.status, RayHitStatus::kHit);
    EXPECT_LT((m.T_road_lidar * hit.p_lidar_m - target).norm(), 1e-9);
    EXPECT_EQ(hit.extrapolated, x >= 10 && x < 12);
  }
  // Across the kerb from the low side: a ray aimed under the high plane's edge meets the kerb
  // face at y = 0.
  const Eigen::Vector3d face_target(5, 0.0, 0.07 + 0.02 * 5);  // between the planes at y = 0
  const Eigen::Vector3d o2(5, -6, 1.0);
  const RayHit face = s->Intersect(T_lr * o2, T_lr.linear() * (face_target - o2));
  ASSERT_EQ(face.status, RayHitStatus::kHit);
  EXPECT_LT((m.T_road_lidar * face.p_lidar_m - face_target).norm(), 1e-9);
  // Raising the planes does not move a hit on the face, but the level at the face's foot does:
  // without the kerb the ray would go on to the low plane, h / den farther per metre h it sinks,
  // with den from the low plane's slopes. (The high plane tilts across y here so that the two
  // planes' den differ: the face's height at y = 0 is unchanged.)
  EXPECT_EQ(face.dp_dheight_lidar, Eigen::Vector3d::Zero());
  {
    RoadModel tilted = m;
    tilted.regions[1].plane_abc_road = Eigen::Vector3d(0.02, 0.04, 0.15);
    absl::StatusOr<RoadSurface> st = RoadSurface::Create(tilted);
    ASSERT_TRUE(st.ok()) << st.status();
    const RayHit on_face = st->Intersect(T_lr * o2, T_lr.linear() * (face_target - o2));
    ASSERT_EQ(on_face.status, RayHitStatus::kHit);
    EXPECT_LT((m.T_road_lidar * on_face.p_lidar_m - face_target).norm(), 1e-9);
    const Eigen::Vector3d d = (face_target - o2).normalized();
    const double den_low = d.z() - 0.02 * d.x() + 0.01 * d.y();
    const double den_high = d.z() - 0.02 * d.x() - 0.04 * d.y();
    ASSERT_GT(std::abs(den_low - den_high), 0.2 * std::abs(den_low));  // the test can tell
    EXPECT_LT((m.T_road_lidar.linear() * on_face.dp_dlevel_lidar - d / den_low).norm(), 1e-9);
  }
  // Beyond the grid's last road column (kNone) there is nothing to hit.
  const Eigen::Vector3d off_target(27, -2, 0.02 * 27 + 0.02);
  EXPECT_EQ(s->Intersect(T_lr * o_road, T_lr.linear() * (off_target - o_road)).status,
            RayHitStatus::kMiss);
  // Straight down, and from outside the grid.
  const RayHit down =
      s->Intersect(T_lr * Eigen::Vector3d(1, 2, 3), T_lr.linear() * Eigen::Vector3d(0, 0, -1));
  ASSERT_EQ(down.status, RayHitStatus::kHit);
  EXPECT_LT((m.T_road_lidar * down.p_lidar_m - Eigen::Vector3d(1, 2, 0.02 - 0.02 + 0.15)).norm(),
            1e-9);
  const Eigen::Vector3d outside(-30, 0, 10), tgt(0, 3, 0.02 * 0 - 0.03 + 0.15);
  const RayHit from_out = s->Intersect(T_lr * outside, T_lr.linear() * (tgt - outside));
  ASSERT_EQ(from_out.status, RayHitStatus::kHit);
  EXPECT_LT((m.T_road_lidar * from_out.p_lidar_m - tgt).norm(), 1e-9);
  // max_range_m cuts the walk.
  EXPECT_EQ(s->Intersect(T_lr * outside, T_lr.linear() * (tgt - outside), 10).status,
            RayHitStatus::kMiss);
  // Height queries.
  EXPECT_NEAR(*s->HeightAt(3, -2), 0.06 + 0.02, 1e-12);
  EXPECT_NEAR(*s->HeightAt(3, 2), 0.06 - 0.02 + 0.15, 1e-12);
  EXPECT_FALSE(s->HeightAt(28, 0).has_value());
  EXPECT_FALSE(s->HeightAt(-11, 0).has_value());
}

TEST(RoadSurfaceTest, SeamsBetweenRegionsCloseAndKerbsStay) {
  // Three regions along x: 0 for x < 0, 1 (2 cm higher: a seam between two fits) for x >= 0,
  // and a 15 cm kerb up to region 2 at y >= 0.
  RoadModel m = StepModel();
  RoadRegion seam = m.regions[0];
  seam.plane_abc_road.z() += 0.02;
  m.regions = {m.regions[0], seam, m.regions[1]};
  for (int r = 0; r < 20; ++r) {
    for (int c = 0; c < 80; ++c) m.cell_region[r * 80 + c] = r >= 10 ? 2 : (c < 20 ? 0 : 1);
  }
  absl::StatusOr<RoadSurface> s = RoadSurface::Create(m);
  ASSERT_TRUE(s.ok()) << s.status();
  // Across the seam at x = 0 the surface is continuous (it jumped 2 cm before).
  for (double y : {-4.2, -2.6, -0.8}) {
    EXPECT_NEAR(*s->HeightAt(-1e-9, y), *s->HeightAt(1e-9, y), 1e-6) << y;
  }
  // Away from the seam (more than one cell) each region keeps its own plane.
  EXPECT_NEAR(*s->HeightAt(-3, -2), 0.02 * -3 + 0.02, 1e-6);
  EXPECT_NEAR(*s->HeightAt(3, -2), 0.02 * 3 + 0.02 + 0.02, 1e-6);
  // Across the kerb at y = 0 the step (15 cm above region 0, 13 cm above region 1) stays.
  EXPECT_NEAR(*s->HeightAt(5, 1e-9) - *s->HeightAt(5, -1e-9), 0.13, 1e-6);
  // Rays hit the continuous surface where HeightAt says.
  const Eigen::Isometry3d T_lr = m.T_road_lidar.inverse();
  const Eigen::Vector3d o(-6, -3, 6);
  for (double x = -1.2; x <= 1.2; x += 0.1) {
    const Eigen::Vector3d aim(x, -2.3, *s->HeightAt(x, -2.3));
    const RayHit hit = s->Intersect(T_lr * o, T_lr.linear() * (aim - o));
    ASSERT_EQ(hit.status, RayHitStatus::kHit);
    EXPECT_LT((m.T_road_lidar * hit.p_lidar_m - aim).norm(), 1e-6) << x;
  }
}

// The ring interpolation's offsets move the surface: a block of cells 3 cm up is 3 cm up inside
// (every corner's cells agree) and blends into its neighbours at its edge; rays hit it there.
// Offsets of another size, or of more than a metre, are refused.
TEST(RoadSurfaceTest, RingOffsetsMoveTheSurface) {
  RoadModel m = StepModel();
  m.cell_offset_mm.assign(m.cell_state.size(), 0);
  for (int r = 2; r < 6; ++r) {
    for (int c = 10; c < 16; ++c) m.cell_offset_mm[r * 80 + c] = 30;  // x in [-5, -2), y [-4, -2)
  }
  absl::StatusOr<RoadSurface> moved = RoadSurface::Create(m);
  ASSERT_TRUE(moved.ok()) << moved.status();
  EXPECT_TRUE(moved->model().cell_offset_mm.empty());  // folded into the corners, not kept twice
  m.cell_offset_mm.clear();
  absl::StatusOr<RoadSurface> plain = RoadSurface::Create(m);
  ASSERT_TRUE(moved.ok() && plain.ok()) << moved.status();
  EXPECT_NEAR(*moved->HeightAt(-3.6, -3.1) - *plain->HeightAt(-3.6, -3.1), 0.030, 1e-6);
  EXPECT_NEAR(*moved->HeightAt(-6.2, -3.1) - *plain->HeightAt(-6.2, -3.1), 0.0, 1e-6);
  // At the block's edge the corner is the mean of two cells in, two out.
  EXPECT_NEAR(*moved->HeightAt(-5.0, -3.1) - *plain->HeightAt(-5.0, -3.1), 0.015, 1e-6);
  const Eigen::Isometry3d T_lr = m.T_road_lidar.inverse();
  const Eigen::Vector3d o(-3.6, -3.1, 6), aim(-3.6, -3.1, *moved->HeightAt(-3.6, -3.1));
  const RayHit hit = moved->Intersect(T_lr * o, T_lr.linear() * (aim - o));
  ASSERT_EQ(hit.status, RayHitStatus::kHit);
  EXPECT_LT((m.T_road_lidar * hit.p_lidar_m - aim).norm(), 1e-6);
  // An offset beyond the blend step moves the block to another level: its edge stays a step.
  m.cell_offset_mm.assign(m.cell_state.size(), 0);
  for (int r = 2; r < 6; ++r) {
    for (int c = 10; c < 16; ++c) m.cell_offset_mm[r * 80 + c] = 80;
  }
  absl::StatusOr<RoadSurface> level = RoadSurface::Create(m);
  ASSERT_TRUE(level.ok()) << level.status();
  EXPECT_NEAR(*level->HeightAt(-5.0 + 1e-9, -3.1) - *level->HeightAt(-5.0 - 1e-9, -3.1), 0.080,
              1e-6);
  EXPECT_NEAR(*level->HeightAt(-3.6, -3.1) - *plain->HeightAt(-3.6, -3.1), 0.080, 1e-6);
  m.cell_offset_mm.assign(m.cell_state.size() - 1, 0);
  EXPECT_EQ(RoadSurface::Create(m).status().code(), absl::StatusCode::kInvalidArgument);
  m.cell_offset_mm.assign(m.cell_state.size(), 0);
  m.cell_offset_mm[5] = -1001;
  absl::Status big = ValidateRoadModel(m);
  EXPECT_EQ(big.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(big.message().find("cell_offset_mm[5]"), std::string::npos) << big;
}

TEST(RoadSurfaceTest, UpsamplingStreamsTheLattice) {
  const RoadModel m = StepModel();
  absl::StatusOr<RoadSurface> s = RoadSurface::Create(m);
  ASSERT_TRUE(s.ok());
  int64_t count = 0;
  double worst = 0;
  const double spacing = 0.1;
  s->ForEachUpsampledPoint(spacing, [&](const Eigen::Vector3d& p) {
    ++count;
    const Eigen::Vector3d q = m.T_road_lidar * p;
    const std::optional<double> h = s->HeightAt(q.x(), q.y());
    worst = std::max(worst, h ? std::abs(*h - q.z()) : 1e9);
  });
  // 70 road columns of 0.5 m over 10 m: 35 m x 10 m at 0.1 m.
  EXPECT_EQ(count, 350 * 100);
  EXPECT_LT(worst, 1e-9);
  // The cell-filtered form visits cells and can skip them.
  int64_t kept = 0, cells = 0, announced = 0;
  s->ForEachUpsampledPoint(
      spacing,
      [&](const RoadSurface::UpsampleCell& c) {
        ++cells;
        announced += c.point_count;
        return c.state == CellState::kFilled;
      },
      [&](const Eigen::Vector3d&) { ++kept; });
  EXPECT_EQ(cells, 70 * 20);
  EXPECT_EQ(announced, 350 * 100);
  EXPECT_EQ(kept, 4 * 20 * 25);
}

TEST(RoadSurfaceTest, RejectsInconsistentModels) {
  RoadModel m = StepModel();
  m.cell_state.pop_back();
  EXPECT_EQ(RoadSurface::Create(m).status().code(), absl::StatusCode::kInvalidArgument);
  m = StepModel();
  m.cell_region[5] = 7;
  EXPECT_EQ(ValidateRoadModel(m).code(), absl::StatusCode::kInvalidArgument);
  m = StepModel();
  m.regions[1].plane_abc_road.x() = kNan;
  EXPECT_EQ(ValidateRoadModel(m).code(), absl::StatusCode::kInvalidArgument);
  m = StepModel();
  m.T_road_lidar.linear()(0, 0) = 2;
  EXPECT_EQ(ValidateRoadModel(m).code(), absl::StatusCode::kInvalidArgument);
  m = StepModel();
  m.cell_state[0] = 9;
  EXPECT_EQ(ValidateRoadModel(m).code(), absl::StatusCode::kInvalidArgument);
}

// The residual map against the noise put into a flat scan: 1 cm vertical noise everywhere except
// a 6 m x 6 m patch with 3 cm; each cell's RMS is that of its points from their plane.
TEST(FitRoadTest, ResidualMapShowsTheNoiseWhereItIs) {
  std::mt19937 rng(11);
  std::uniform_real_distribution<float> xy(-15.f, 15.f);
  std::normal_distribution<float> n1(0, 0.01f), n3(0, 0.03f);
  PointCloud cloud;
  auto in_patch = [](double x, double y) { return x > 4 && x < 10 && y > 4 && y < 10; };
  for (int i = 0; i < 500'000; ++i) {
    const float x = xy(rng), y = xy(rng);
    if (std::hypot(x, y) < 2) continue;  // the sensor's own blind disc
    cloud.push_back({x, y, -5.f + (in_patch(x, y) ? n3(rng) : n1(rng)), 1.f});
  }
  absl::StatusOr<RoadModel> m = FitRoad(cloud, RoadFitOptions{});
  ASSERT_TRUE(m.ok()) << m.status();
  ASSERT_EQ(m->cell_residual_rms_mm.size(), m->cell_state.size());
  const Eigen::Isometry3d T_lidar_road = m->T_road_lidar.inverse();
  std::vector<double> inside, outside;
  for (int r = 0; r < m->grid_rows; ++r) {
    for (int c = 0; c < m->grid_cols; ++c) {
      const size_t k = static_cast<size_t>(r) * m->grid_cols + c;
      if (m->cell_residual_rms_mm[k] == kNoResidualMm) continue;
      const Eigen::Vector3d centre_road(m->grid_origin_xy_road_m.x() + (c + 0.5) * m->cell_size_m,
                                        m->grid_origin_xy_road_m.y() + (r + 0.5) * m->cell_size_m,
                                        -5);
      const Eigen::Vector3d p = T_lidar_road * centre_road;
      // Cells straddling the patch border mix both noises.
      if (in_patch(p.x(), p.y()) && in_patch(p.x() - 0.5, p.y() - 0.5) &&
          in_patch(p.x() + 0.5, p.y() + 0.5)) {
        inside.push_back(m->cell_residual_rms_mm[k]);
      } else if (!in_patch(p.x() - 0.5, p.y() - 0.5) && !in_patch(p.x() + 0.5, p.y() + 0.5) &&
                 !in_patch(p.x() - 0.5, p.y() + 0.5) && !in_patch(p.x() + 0.5, p.y() - 0.5)) {
        outside.push_back(m->cell_residual_rms_mm[k]);
      }
    }
  }
  ASSERT_GT(inside.size(), 300u);
  ASSERT_GT(outside.size(), 5000u);
  auto median = [](std::vector<double> v) {
    std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
    return v[v.size() / 2];
  };
  const double in_mm = median(inside), out_mm = median(outside);
  std::printf(
      "residual map: median cell RMS %.1f mm in the 3 cm patch (%zu cells), %.1f mm "
      "elsewhere (%zu cells)\n",
      in_mm, inside.size(), out_mm, outside.size());
  // Per-cell RMS of ~35 points: within 15% of the noise. In the patch, points beyond
  // max_ground_offset_m (8 cm, 2.7 sigma) are not road: a Gaussian truncated there has an RMS of
  // 0.93 sigma = 27.9 mm.
  EXPECT_NEAR(out_mm, 10, 1.5);
  EXPECT_NEAR(in_mm, 27.9, 3);
}

// Quadric patches on a curved road: a crest curve (radius 1000 m along x, 2% cross-fall) in two
// user polygons of 30 m x 8 m. A plane per polygon misses the bend by up to L^2 / 8R ~ 11 cm; a
// quadric follows it. Truth: the analytic surface.
TEST(FitRoadTest, QuadricPatchesFollowACrestCurve) {
  auto truth = [](double x, double y) { return -6.0 - x * x / 2000.0 + 0.02 * y; };
  std::mt19937 rng(21);
  std::uniform_real_distribution<double> ux(-30, 30), uy(-4, 4);
  std::normal_distribution<double> noise(0, 0.01);
  PointCloud cloud;
  for (int i = 0; i < 200'000; ++i) {
    const double x = ux(rng), y = uy(rng);
    cloud.push_back({static_cast<float>(x), static_cast<float>(y),
                     static_cast<float>(truth(x, y) + noise(rng)), 1.f});
  }
  RoadFitOptions options;
  options.user_regions_xy_lidar_m = {{{-30, -4}, {0, -4}, {0, 4}, {-30, 4}},
                                     {{0, -4}, {30, -4}, {30, 4}, {0, 4}}};
  options.max_ground_offset_m = 0.3;  // the bend is ground, not an object on it
  double rms[2];
  int quadrics[2];
  for (int quadric = 0; quadric < 2; ++quadric) {
    options.quadric_patches = quadric == 1;
    absl::StatusOr<RoadModel> m = FitRoad(cloud, options);
    ASSERT_TRUE(m.ok()) << m.status();
    absl::StatusOr<RoadSurface> surface = RoadSurface::Create(*m);
    ASSERT_TRUE(surface.ok()) << surface.status();
    quadrics[quadric] = 0;
    for (const RoadRegion& r : m->regions) quadrics[quadric] += r.has_quadric;
    double sum_sq = 0;
    int n = 0;
    for (double x = -28; x <= 28; x += 0.5) {
      for (double y = -3.5; y <= 3.5; y += 0.5) {
        const Eigen::Vector3d q = m->T_road_lidar * Eigen::Vector3d(x, y, truth(x, y));
        const std::optional<double> h = surface->HeightAt(q.x(), q.y());
        ASSERT_TRUE(h.has_value()) << x << " " << y;
        sum_sq += (*h - q.z()) * (*h - q.z());
        ++n;
      }
    }
    rms[quadric] = std::sqrt(sum_sq / n);
  }
  std::printf(
      "crest curve: surface height RMS %.4f m with planes, %.4f m with quadric patches "
      "(%d of 2 regions)\n",
      rms[0], rms[1], quadrics[1]);
  EXPECT_EQ(quadrics[0], 0);
  EXPECT_EQ(quadrics[1], 2);
  EXPECT_GT(rms[0], 0.02);
  EXPECT_LT(rms[1], 0.003);
}

}  // namespace
}  // namespace roadcalib
