#include "core/mapper.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <optional>
#include <random>
#include <thread>
#include <vector>

#include "core/camera.h"
#include "core/result_digest.h"

namespace roadcalib {
namespace {

constexpr double kNan = std::numeric_limits<double>::quiet_NaN();
constexpr double kDeg = M_PI / 180.0;

// ---------------------------------------------------------------------------------------------
// A known road, built directly as a RoadModel whose road frame is the world frame W (x along the
// road, z up): a crowned carriageway y in [-7, 0) (2 % cross fall each side of y = -3.5, 1 % grade
// along x), kerbs of 0.15 m and sidewalks beyond, road cells for x in [-10, 100), none beyond. A
// patch of cells is "filled" (a hole of the scan). The true surface is these planes exactly, so
// the analytic ray hit below is the ground truth.
// ---------------------------------------------------------------------------------------------
constexpr double kGrade = 0.01;
constexpr double kRoadEndX = 100;

struct Piece {
  double y0, y1;        // y range
  Eigen::Vector3d abc;  // z = a x + b y + c
};
const Piece kPieces[] = {
    {-1e9, -7.0, {kGrade, 0, 0.08}},      // far sidewalk
    {-7.0, -3.5, {kGrade, 0.02, 0.07}},   // far lane
    {-3.5, 0.0, {kGrade, -0.02, -0.07}},  // near lane
    {0.0, 1e9, {kGrade, 0, 0.08}},        // near sidewalk
};

double TrueZ(double x, double y) {
  for (const Piece& p : kPieces) {
    if (y >= p.y0 && y < p.y1) return p.abc.x() * x + p.abc.y() * y + p.abc.z();
  }
  return kNan;
}

bool InFilledPatch(double x, double y) { return x >= 30 && x < 34 && y >= -5 && y < -2; }

RoadModel KnownRoad(const Eigen::Isometry3d& T_world_lidar) {
  RoadModel m;
  m.T_road_lidar = T_world_lidar;  // road frame = world frame
  m.grid_origin_xy_road_m = Eigen::Vector2d(-10, -10);
  m.cell_size_m = 0.25;
  m.grid_cols = 480;  // x in [-10, 110)
  m.grid_rows = 56;   // y in [-10, 4)
  for (const Piece& p : kPieces) {
    RoadRegion r;
    r.plane_abc_road = p.abc;
    m.regions.push_back(r);
  }
  m.cell_region.assign(m.grid_cols * m.grid_rows, -1);
  m.cell_state.assign(m.grid_cols * m.grid_rows, 0);
  for (int r = 0; r < m.grid_rows; ++r) {
    for (int c = 0; c < m.grid_cols; ++c) {
      const double x = -10 + (c + 0.5) * 0.25, y = -10 + (r + 0.5) * 0.25;
      if (x >= kRoadEndX) continue;
      int region = 0;
      while (!(y >= kPieces[region].y0 && y < kPieces[region].y1)) ++region;
      m.cell_region[r * m.grid_cols + c] = region;
      m.cell_state[r * m.grid_cols + c] =
          static_cast<uint8_t>(InFilledPatch(x, y) ? CellState::kFilled : CellState::kObserved);
    }
  }
  return m;
}

// First hit of a world-frame ray with the true surface (planes within their strips and x range,
// plus the kerb faces), or nullopt.
std::optional<Eigen::Vector3d> TrueHit(const Eigen::Vector3d& o, const Eigen::Vector3d& d) {
  double best = std::numeric_limits<double>::infinity();
  for (const Piece& p : kPieces) {
    const double den = d.z() - p.abc.x() * d.x() - p.abc.y() * d.y();
    if (std::abs(den) < 1e-15) continue;
    const double t = (p.abc.x() * o.x() + p.abc.y() * o.y() + p.abc.z() - o.z()) / den;
    const Eigen::Vector3d q = o + t * d;
    if (t > 0 && q.y() >= std::max(p.y0, -10.0) && q.y() < std::min(p.y1, 4.0) && q.x() >= -10 &&
        q.x() < kRoadEndX) {
      best = std::min(best, t);
    }
  }
  for (double ky : {0.0, -7.0}) {  // kerb faces
    if (std::abs(d.y()) < 1e-15) continue;
    const double t = (ky - o.y()) / d.y();
    const Eigen::Vector3d q = o + t * d;
    const double lo = TrueZ(q.x(), ky - 1e-9), hi = TrueZ(q.x(), ky + 1e-9);
    if (t > 0 && q.z() >= std::min(lo, hi) && q.z() <= std::max(lo, hi) && q.x() >= -10 &&
        q.x() < kRoadEndX) {
      best = std::min(best, t);
    }
  }
  if (!std::isfinite(best)) return std::nullopt;
  return o + best * d;
}

// Camera 7 m above the road on the near sidewalk, looking down the road (12 degrees down, a
// little yaw and roll); the LiDAR 5 m up nearby, yawed and tilted.
struct Rig {
  CameraIntrinsics intrinsics;
  Eigen::Isometry3d T_world_lidar = Eigen::Isometry3d::Identity();
  Eigen::Isometry3d T_world_camera = Eigen::Isometry3d::Identity();
  Eigen::Isometry3d T_camera_lidar() const { return T_world_camera.inverse() * T_world_lidar; }
};

Rig MakeRig(std::vector<double> distortion = {-0.3, 0.1, 0.0005, -0.0003, 0}) {
  Rig rig;
  rig.intrinsics.image_width_px = 1920;
  rig.intrinsics.image_height_px = 1080;
  rig.intrinsics.K << 1000, 0, 960.5, 0, 1002, 541.2, 0, 0, 1;
  rig.intrinsics.distortion = std::move(distortion);
  rig.T_world_lidar.linear() = (Eigen::AngleAxisd(20 * kDeg, Eigen::Vector3d::UnitZ()) *
                                Eigen::AngleAxisd(2 * kDeg, Eigen::Vector3d::UnitY()))
                                   .toRotationMatrix();
  rig.T_world_lidar.translation() = Eigen::Vector3d(0, 0.5, 5.08);
  // Camera axes in W: z forward (down the road, pitched down), x right, y down.
  const Eigen::Matrix3d base = (Eigen::Matrix3d() << 0, 0, 1, -1, 0, 0, 0, -1, 0).finished();
  rig.T_world_camera.linear() = (Eigen::AngleAxisd(3 * kDeg, Eigen::Vector3d::UnitZ()) *
                                 Eigen::AngleAxisd(12 * kDeg, Eigen::Vector3d::UnitY()) *
                                 Eigen::AngleAxisd(1 * kDeg, Eigen::Vector3d::UnitX()))
                                    .toRotationMatrix() *
                                base;
  rig.T_world_camera.translation() = Eigen::Vector3d(-2, 1.0, 7.08);
  return rig;
}

// True world point seen through a pixel, via the camera model's (separately tested) ray.
std::optional<Eigen::Vector3d> TruthAtPixel(const Rig& rig, const CameraModel& camera,
                                            const Eigen::Vector2d& px) {
  const std::optional<Eigen::Vector3d> ray = camera.Ray(px);
  if (!ray) return std::nullopt;
  return TrueHit(rig.T_world_camera.translation(), rig.T_world_camera.linear() * *ray);
}

TEST(MapperTest, RayCastLocatesProjectedRoadPoints) {
  const Rig rig = MakeRig();
  const RoadModel road = KnownRoad(rig.T_world_lidar);
  absl::StatusOr<MapperModel> model = TrainMapper(rig.intrinsics, rig.T_camera_lidar(), road, {});
  ASSERT_TRUE(model.ok()) << model.status();
  absl::StatusOr<std::unique_ptr<PixelLocator>> locator = PixelLocator::Create(*model);
  ASSERT_TRUE(locator.ok()) << locator.status();
  absl::StatusOr<CameraModel> camera = CameraModel::Create(rig.intrinsics);
  ASSERT_TRUE(camera.ok());
  const Eigen::Isometry3d T_lw = rig.T_world_lidar.inverse();
  const Eigen::Isometry3d T_cw = rig.T_world_camera.inverse();
  int n = 0, extrapolated = 0;
  double worst = 0;
  for (double x = -5; x < kRoadEndX; x += 0.71) {
    for (double y = -9.9; y < 4; y += 0.37) {
      if (std::abs(y) < 0.3 || std::abs(y + 7) < 0.3) continue;  // kerb edges may be occluded
      const Eigen::Vector3d p_w(x, y, TrueZ(x, y));
      const std::optional<Eigen::Vector2d> px = camera->Project(T_cw * p_w);
      if (!px || !camera->InImage(*px)) continue;
      // Skip points hidden behind a kerb from the camera.
      const std::optional<Eigen::Vector3d> first = TrueHit(
          rig.T_world_camera.translation(), (p_w - rig.T_world_camera.translation()).normalized());
      if (!first || (*first - p_w).norm() > 1e-6) continue;
      const PixelLocation loc = (*locator)->Locate(*px);
      ASSERT_EQ(loc.status, LocateStatus::kOk) << "point " << p_w.transpose();
      const Eigen::Vector3d p_l = T_lw * p_w;
      const double err = (loc.p_lidar_m - p_l).norm();
      worst = std::max(worst, err);
      EXPECT_LT(err, 0.01) << "point " << p_w.transpose() << " pixel " << px->transpose();
      EXPECT_NEAR(loc.range_m, p_l.norm(), 0.01);
      EXPECT_EQ(loc.extrapolated, InFilledPatch(x, y)) << "point " << p_w.transpose();
      extrapolated += loc.extrapolated;
      ++n;
    }
  }
  std::printf("raycast: %d projected road points, worst 3-D error %.2e m\n", n, worst);
  EXPECT_GT(n, 2000);
  EXPECT_GT(extrapolated, 10);
}

// The covariance of a hit against Monte Carlo (an independent estimate): draw poses from the
// extrinsics' covariance (left rotation vector, translation), or lift the planes by the surface's
// sigma, ray-cast each sample and compare the scatter with the propagated covariance.
TEST(MapperTest, RayCastCovarianceMatchesMonteCarlo) {
  const Rig rig = MakeRig();
  RoadModel road = KnownRoad(rig.T_world_lidar);
  absl::StatusOr<MapperModel> base = TrainMapper(rig.intrinsics, rig.T_camera_lidar(), road, {});
  ASSERT_TRUE(base.ok());
  Eigen::Matrix<double, 6, 1> sigma;
  sigma << 0.05, 0.03, 0.04, 0, 0, 0;  // degrees, converted below
  sigma.head<3>() *= M_PI / 180;
  sigma.tail<3>() << 0.02, 0.01, 0.03;  // metres
  MapperModel with_pose = *base;
  with_pose.extrinsics_covariance = sigma.array().square().matrix().asDiagonal();
  MapperModel with_surface = *base;
  for (RoadRegion& r : with_surface.road.regions) r.rms_residual_m = 0.02;
  auto pose_locator = PixelLocator::Create(with_pose);
  auto surface_locator = PixelLocator::Create(with_surface);
  ASSERT_TRUE(pose_locator.ok() && surface_locator.ok());

  absl::StatusOr<CameraModel> camera = CameraModel::Create(rig.intrinsics);
  const Eigen::Isometry3d T_cw = rig.T_world_camera.inverse();
  std::mt19937 rng(4);
  std::normal_distribution<double> g(0, 1);
  int checked = 0;
  for (double x : {8.0, 20.0, 35.0, 50.0, 70.0}) {
    for (double y : {-5.0, -2.0, 2.0}) {
      const std::optional<Eigen::Vector2d> px =
          camera->Project(T_cw * Eigen::Vector3d(x, y, TrueZ(x, y)));
      if (!px || !camera->InImage(*px)) continue;
      const PixelLocation lp = (*pose_locator)->Locate(*px);
      const PixelLocation ls = (*surface_locator)->Locate(*px);
      if (lp.status != LocateStatus::kOk || ls.status != LocateStatus::kOk || lp.extrapolated)
        continue;
      for (int kind = 0; kind < 2; ++kind) {
        Eigen::Matrix3d scatter = Eigen::Matrix3d::Zero();
        const int draws = 400;
        int used = 0;
        for (int k = 0; k < draws; ++k) {
          MapperModel m = *base;
          if (kind == 0) {
            Eigen::Vector3d w, dt;
            for (int i = 0; i < 3; ++i) w[i] = sigma[i] * g(rng);
            for (int i = 0; i < 3; ++i) dt[i] = sigma[3 + i] * g(rng);
            Eigen::Isometry3d T = m.T_camera_lidar;
            T.linear() =
                Eigen::AngleAxisd(w.norm(), w.normalized()).toRotationMatrix() * T.linear();
            T.translation() += dt;
            m.T_camera_lidar = T;
          } else {
            const double lift = 0.02 * g(rng);
            for (RoadRegion& r : m.road.regions) r.plane_abc_road.z() += lift;
          }
          auto loc = PixelLocator::Create(m);
          ASSERT_TRUE(loc.ok());
          const PixelLocation l = (*loc)->Locate(*px);
          if (l.status != LocateStatus::kOk) continue;
          const Eigen::Vector3d d = l.p_lidar_m - (kind == 0 ? lp.p_lidar_m : ls.p_lidar_m);
          scatter += d * d.transpose();
          ++used;
        }
        ASSERT_GT(used, draws * 0.9);
        scatter /= used;
        const Eigen::Matrix3d predicted =
            kind == 0 ? lp.covariance_lidar_m2 : ls.covariance_lidar_m2;
        const double ratio = std::sqrt(scatter.trace() / predicted.trace());
        EXPECT_NEAR(ratio, 1.0, 0.15)
            << (kind == 0 ? "pose" : "surface") << " at x=" << x << " y=" << y
            << ": Monte Carlo rms " << std::sqrt(scatter.trace()) << " m, predicted "
            << std::sqrt(predicted.trace()) << " m";
        ++checked;
      }
    }
  }
  EXPECT_GE(checked, 16);
}

// Between sparse rings the surface's height sigma grows by filled_slope_sigma per metre to the
// nearest return: with returns only on rings 8 m apart, an observed hit 3.5 m from them carries the
// covariance of a surface whose RMS is 0.01 x 3.5 m, and a hit on a ring keeps its plane's own.
// A kerb (the near lane's edge at y = 0, 0.15 m below the sidewalk) within two cells, or within
// the distance to the returns, adds its height in quadrature: which side of it the point lies
// on is not known. In the filled patch (x 30-34) the sigma is hypot(0.05, 0.01 x 3 m to the ring
// at x = 28), not the 1.25 m to the nearest observed cell, and the kerb 2.75 m away is within
// those 3 m.
TEST(MapperTest, SurfaceSigmaGrowsAwayFromTheReturnsAndNextToAKerb) {
  const Rig rig = MakeRig();
  RoadModel road = KnownRoad(rig.T_world_lidar);
  road.cell_residual_rms_mm.assign(road.cell_state.size(), kNoResidualMm);
  const auto column = [&](double x) {
    return static_cast<int>((x - road.grid_origin_xy_road_m.x()) / road.cell_size_m);
  };
  for (int r = 0; r < road.grid_rows; ++r) {
    for (double x : {20.0, 28.0, 36.0}) {
      road.cell_residual_rms_mm[r * road.grid_cols + column(x)] = 2;
    }
  }
  for (RoadRegion& region : road.regions) region.rms_residual_m = 0.002;
  MapperOptions options;
  absl::StatusOr<MapperModel> rings =
      TrainMapper(rig.intrinsics, rig.T_camera_lidar(), road, options);
  ASSERT_TRUE(rings.ok()) << rings.status();
  absl::StatusOr<CameraModel> camera = CameraModel::Create(rig.intrinsics);
  ASSERT_TRUE(camera.ok());
  const Eigen::Isometry3d T_cw = rig.T_world_camera.inverse();
  struct Case {
    double x, y, sigma_m;  // hypot(max(plane RMS, 0.01 x distance to a return), the step)
  };
  const double kerb_sigma = 0.15;  // the whole kerb's height
  for (const Case& t :
       std::vector<Case>{{20.125, -2.0, 0.002},       // kerb 1.75 m off, reach 0.5 m
                         {22.125, -3.5, 0.01 * 2.0},  // kerbs 3.25 m off, reach 2 m
                         {23.625, -2.0, std::hypot(0.01 * 3.5, kerb_sigma)},
                         {25.125, -2.0, std::hypot(0.01 * 3.0, kerb_sigma)},
                         {36.125, -2.0, 0.002},
                         {20.125, -0.125, std::hypot(0.002, kerb_sigma)},
                         {31.125, -3.0, std::hypot(std::hypot(0.05, 0.01 * 3.0), kerb_sigma)}}) {
    const double x = t.x;
    const std::optional<Eigen::Vector2d> px =
        camera->Project(T_cw * Eigen::Vector3d(x, t.y, TrueZ(x, t.y)));
    ASSERT_TRUE(px && camera->InImage(*px)) << x;
    MapperModel same_rms = *rings;  // no returns known: the plane's RMS alone
    same_rms.road.cell_residual_rms_mm.clear();
    for (RoadRegion& region : same_rms.road.regions) region.rms_residual_m = t.sigma_m;
    auto a = PixelLocator::Create(*rings);
    auto b = PixelLocator::Create(same_rms);
    ASSERT_TRUE(a.ok() && b.ok());
    const PixelLocation la = (*a)->Locate(*px), lb = (*b)->Locate(*px);
    ASSERT_EQ(la.status, LocateStatus::kOk) << x;
    ASSERT_EQ(lb.status, LocateStatus::kOk) << x;
    EXPECT_EQ(la.extrapolated, InFilledPatch(t.x, t.y)) << x;
    EXPECT_NEAR(std::sqrt(la.covariance_lidar_m2.trace()),
                std::sqrt(lb.covariance_lidar_m2.trace()),
                1e-3 * std::sqrt(lb.covariance_lidar_m2.trace()))
        << "x " << x;
  }
  // On the far kerb's face (y = -7) a raised or lowered plane does not move the hit, but the ray
  // may belong to the lane below it: the kerb's height along the ray, h / den per metre h
  // with den from the far lane's plane (z = 0.01 x + 0.02 y + 0.07) that the face rises from.
  const Eigen::Vector3d face(20.125, -7.0, 0.01 * 20.125 + 0.005);
  const std::optional<Eigen::Vector2d> px = camera->Project(T_cw * face);
  ASSERT_TRUE(px && camera->InImage(*px));
  auto locator = PixelLocator::Create(*rings);
  ASSERT_TRUE(locator.ok());
  const PixelLocation on_face = (*locator)->Locate(*px);
  ASSERT_EQ(on_face.status, LocateStatus::kOk);
  EXPECT_LT((rig.T_world_lidar * on_face.p_lidar_m - face).norm(), 1e-6);
  const Eigen::Vector3d d = (face - rig.T_world_camera.translation()).normalized();
  const double den = d.z() - 0.01 * d.x() - 0.02 * d.y();
  EXPECT_NEAR(std::sqrt(on_face.covariance_lidar_m2.trace()), kerb_sigma / std::abs(den), 1e-3);
}

TEST(MapperTest, RayCastStatuses) {
  const Rig rig = MakeRig();
  absl::StatusOr<MapperModel> model =
      TrainMapper(rig.intrinsics, rig.T_camera_lidar(), KnownRoad(rig.T_world_lidar), {});
  ASSERT_TRUE(model.ok()) << model.status();
  absl::StatusOr<std::unique_ptr<PixelLocator>> locator = PixelLocator::Create(*model);
  ASSERT_TRUE(locator.ok()) << locator.status();
  const PixelLocator& loc = **locator;
  EXPECT_EQ(loc.Locate({960, 40}).status, LocateStatus::kAboveHorizon);  // sky
  EXPECT_EQ(loc.Locate({-1, 500}).status, LocateStatus::kOutsideImage);
  EXPECT_EQ(loc.Locate({1919.5, 500}).status, LocateStatus::kOutsideImage);
  EXPECT_EQ(loc.Locate({500, 1080}).status, LocateStatus::kOutsideImage);
  EXPECT_EQ(loc.Locate({kNan, 500}).status, LocateStatus::kInvalidPixel);
  EXPECT_EQ(loc.Locate({500, std::numeric_limits<double>::infinity()}).status,
            LocateStatus::kInvalidPixel);
  // Pixels on the image's edges, located, project back inside (a hair off is still the edge).
  std::vector<Eigen::Vector2d> edge_pixels;
  for (double v = 500; v < 1080; v += 60) {
    edge_pixels.push_back({-0.5, v});
    edge_pixels.push_back({1919.4999, v});
  }
  for (double u = -0.5; u < 1920; u += 240) edge_pixels.push_back({u, 1079.4999});
  int edges = 0;
  for (const Eigen::Vector2d& edge : edge_pixels) {
    const PixelLocation at = loc.Locate(edge);
    if (at.status != LocateStatus::kOk) continue;
    ++edges;
    const PointProjection back = loc.Project(at.p_lidar_m);
    EXPECT_EQ(back.status, ProjectStatus::kOk) << edge.transpose();
    EXPECT_LT((back.pixel_px - edge).norm(), 1e-3) << edge.transpose();
  }
  EXPECT_GE(edges, 5);
  // Just below the horizon: the road model ends at x = 100 m, the ray meets no road.
  absl::StatusOr<CameraModel> camera = CameraModel::Create(rig.intrinsics);
  const std::optional<Eigen::Vector2d> far =
      camera->Project(rig.T_world_camera.inverse() * Eigen::Vector3d(160, -3.5, TrueZ(160, -3.5)));
  ASSERT_TRUE(far.has_value());
  EXPECT_EQ(loc.Locate(*far).status, LocateStatus::kOffRoad);
  EXPECT_EQ(LocateStatusName(LocateStatus::kOk), "ok");
  EXPECT_EQ(LocateStatusName(LocateStatus::kAboveHorizon), "above_horizon");
  EXPECT_EQ(LocateStatusName(LocateStatus::kOffRoad), "off_road");
  EXPECT_EQ(LocateStatusName(LocateStatus::kOutsideImage), "outside_image");
  EXPECT_EQ(LocateStatusName(LocateStatus::kInvalidPixel), "invalid_pixel");
  EXPECT_EQ(LocateStatusName(LocateStatus::kUndistortFailed), "undistort_failed");
}

struct LearnedErrors {
  double mean = 0;
  double p95 = 0;
  int pixels = 0;
  int off_road = 0;  // truth exists, but the learned model has no coverage there
};

// Errors of a locator against the analytic truth at pixels on a grid, up to max_range from the
// camera.
LearnedErrors EvaluateLocator(const Rig& rig, const PixelLocator& locator, double max_range,
                              int step_px = 9) {
  absl::StatusOr<CameraModel> camera = CameraModel::Create(rig.intrinsics);
  const Eigen::Isometry3d T_lw = rig.T_world_lidar.inverse();
  std::vector<double> err;
  LearnedErrors out;
  for (int v = 0; v < rig.intrinsics.image_height_px; v += step_px) {
    for (int u = 0; u < rig.intrinsics.image_width_px; u += step_px) {
      const Eigen::Vector2d px(u, v);
      const std::optional<Eigen::Vector3d> truth = TruthAtPixel(rig, *camera, px);
      if (!truth || (*truth - rig.T_world_camera.translation()).norm() > max_range) continue;
      const PixelLocation loc = locator.Locate(px);
      if (loc.status != LocateStatus::kOk) {
        ++out.off_road;
        continue;
      }
      err.push_back((loc.p_lidar_m - T_lw * *truth).norm());
    }
  }
  out.pixels = static_cast<int>(err.size());
  if (!err.empty()) {
    double sum = 0;
    for (double e : err) sum += e;
    out.mean = sum / err.size();
    std::sort(err.begin(), err.end());
    out.p95 = err[static_cast<size_t>(0.95 * (err.size() - 1))];
  }
  return out;
}

// A learner's options in these tests: a coarse up-sampling, to keep them fast.
MapperOptions LearnerOptions(MapperMethod method) {
  MapperOptions options;
  options.method = method;
  options.upsample_spacing_m = 0.05;
  return options;
}

void CheckLearned(MapperMethod method) {
  const Rig rig = MakeRig();
  const MapperOptions options = LearnerOptions(method);
  const auto t0 = std::chrono::steady_clock::now();
  absl::StatusOr<MapperModel> model =
      TrainMapper(rig.intrinsics, rig.T_camera_lidar(), KnownRoad(rig.T_world_lidar), options);
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  ASSERT_TRUE(model.ok()) << model.status();
  const MapperReport& r = model->report;
  const size_t bytes = model->forest_model.size();
  std::printf(
      "%s: %.1f s total (%.1f s training), %lld surface points, %lld pairs (%lld train, "
      "%lld held out), behind %lld, past radius %lld, outside %lld, beyond range %lld; "
      "hold-out mean %.3f p95 %.3f max %.3f m; models %.1f MB\n",
      std::string(MapperMethodName(method)).c_str(), secs, r.train_seconds,
      static_cast<long long>(r.upsampled_points), static_cast<long long>(r.pairs),
      static_cast<long long>(r.train_pairs), static_cast<long long>(r.holdout_pairs),
      static_cast<long long>(r.rejected_behind_camera),
      static_cast<long long>(r.rejected_past_distortion_radius),
      static_cast<long long>(r.rejected_outside_image),
      static_cast<long long>(r.rejected_beyond_range), r.holdout_mean_error_m,
      r.holdout_p95_error_m, r.holdout_max_error_m, bytes / 1e6);
  ASSERT_FALSE(model->forest_model.empty());
  EXPECT_EQ(model->method, method);
  EXPECT_GT(r.pairs, 10000);
  EXPECT_EQ(r.train_pairs + r.holdout_pairs, std::min(r.pairs, options.max_training_pairs));
  EXPECT_NEAR(static_cast<double>(r.holdout_pairs) / (r.train_pairs + r.holdout_pairs),
              options.holdout_fraction, 0.01);
  EXPECT_GT(r.rejected_behind_camera, 0);  // the road behind the camera
  EXPECT_LT(r.holdout_mean_error_m, 0.3);
  EXPECT_EQ(model->coverage.size(),
            static_cast<size_t>(model->coverage_cols) * model->coverage_rows);

  // Round trip: the locator reloads the model from its bytes.
  absl::StatusOr<std::unique_ptr<PixelLocator>> locator = PixelLocator::Create(*model);
  ASSERT_TRUE(locator.ok()) << locator.status();
  const LearnedErrors e = EvaluateLocator(rig, **locator, 40);
  std::printf("%s vs truth within 40 m: %d pixels, mean %.3f m, p95 %.3f m, no coverage %d\n",
              std::string(MapperMethodName(method)).c_str(), e.pixels, e.mean, e.p95, e.off_road);
  EXPECT_GT(e.pixels, 5000);
  EXPECT_LT(e.mean, 0.3);
  EXPECT_LT(e.off_road, e.pixels / 50);
  // Sky and off-image pixels.
  EXPECT_EQ((*locator)->Locate({960, 40}).status, LocateStatus::kOffRoad);
  EXPECT_EQ((*locator)->Locate({-3, 500}).status, LocateStatus::kOutsideImage);
  EXPECT_EQ((*locator)->Locate({kNan, 500}).status, LocateStatus::kInvalidPixel);
}

TEST(MapperTest, RandomForestLearnsTheSurface) { CheckLearned(MapperMethod::kRandomForest); }

TEST(MapperTest, DecisionTreeLearnsTheSurface) { CheckLearned(MapperMethod::kDecisionTree); }

// A change that moves TrainMapper's result must bump kMapperAlgorithm (see
// ItsResultIsPinnedToItsAlgorithmVersion in road_test): a decision tree's answers on a 40 px grid,
// to 0.1 mm, and their statuses. (A pixel table's rule has its own number, kUncertaintyModel.)
TEST(MapperTest, ItsResultIsPinnedToItsAlgorithmVersion) {
  const Rig rig = MakeRig();
  absl::StatusOr<MapperModel> model =
      TrainMapper(rig.intrinsics, rig.T_camera_lidar(), KnownRoad(rig.T_world_lidar),
                  LearnerOptions(MapperMethod::kDecisionTree));
  ASSERT_TRUE(model.ok()) << model.status();
  absl::StatusOr<std::unique_ptr<PixelLocator>> locator = PixelLocator::Create(*model);
  ASSERT_TRUE(locator.ok()) << locator.status();
  ResultDigest digest;
  int located = 0;
  for (double v = 0; v < rig.intrinsics.image_height_px; v += 40) {
    for (double u = 0; u < rig.intrinsics.image_width_px; u += 40) {
      const PixelLocation loc = (*locator)->Locate({u, v});
      digest.Add(static_cast<int64_t>(loc.status));
      if (loc.status != LocateStatus::kOk) continue;
      ++located;
      for (int i = 0; i < 3; ++i) digest.Add(loc.p_lidar_m[i], 1e-4);
    }
  }
  ASSERT_GT(located, 100);
  std::printf("TrainMapper/%d: %d of the grid's pixels located, digest %s\n", kMapperAlgorithm,
              located, digest.Hex().c_str());
  EXPECT_EQ(kMapperAlgorithm, 1);
  EXPECT_EQ(digest.Hex(), "5065958eb15957bc")
      << "the result for the same inputs and options changed: bump kMapperAlgorithm "
         "(core/mapper.h), so that mappers of the old algorithm are reported outdated, and "
         "record the new version and digest here";
}

// A learned model trained once (coarse, decision tree) for the tests that need any model.
const MapperModel& SharedTreeModel() {
  static const MapperModel* model = [] {
    const Rig rig = MakeRig();
    MapperOptions options;
    options.method = MapperMethod::kDecisionTree;
    options.upsample_spacing_m = 0.1;
    absl::StatusOr<MapperModel> m =
        TrainMapper(rig.intrinsics, rig.T_camera_lidar(), KnownRoad(rig.T_world_lidar), options);
    EXPECT_TRUE(m.ok()) << m.status();
    return new MapperModel(m.ok() ? *m : MapperModel{});
  }();
  return *model;
}

TEST(MapperTest, FoldBackOfTheLensGivesNoPoisonedPairs) {
  // k1 = -0.18: the radial polynomial peaks at an undistorted radius of 1.36 (54 degrees off
  // axis), 907 px from the centre, inside the image's half-width. Road points farther off axis
  // (below and beside the camera) would fold back into the image, nearer to the camera than the
  // road really seen there, and win the z-buffer.
  const Rig rig = MakeRig({-0.18, 0, 0, 0, 0});
  absl::StatusOr<CameraModel> camera = CameraModel::Create(rig.intrinsics);
  ASSERT_TRUE(camera.ok()) << camera.status();
  ASSERT_LT(camera->max_undistorted_radius(), 1.4);
  // The trap is real for this rig: without the radius check, road points land inside the image.
  const double k1 = -0.18;
  const Eigen::Isometry3d T_cw = rig.T_world_camera.inverse();
  int folded_inside = 0;
  for (double x = -10; x < 20; x += 0.25) {
    for (double y = -10; y < 4; y += 0.25) {
      const Eigen::Vector3d pc = T_cw * Eigen::Vector3d(x, y, TrueZ(x, y));
      if (pc.z() <= 0) continue;
      const Eigen::Vector2d xy = pc.head<2>() / pc.z();
      if (xy.norm() <= camera->max_undistorted_radius()) continue;
      const Eigen::Vector2d d = xy * (1 + k1 * xy.squaredNorm());
      const Eigen::Vector2d px(1000 * d.x() + 960.5, 1002 * d.y() + 541.2);
      folded_inside += camera->InImage(px);
    }
  }
  EXPECT_GT(folded_inside, 100);

  MapperOptions options;
  options.method = MapperMethod::kDecisionTree;
  options.upsample_spacing_m = 0.05;
  absl::StatusOr<MapperModel> model =
      TrainMapper(rig.intrinsics, rig.T_camera_lidar(), KnownRoad(rig.T_world_lidar), options);
  ASSERT_TRUE(model.ok()) << model.status();
  const MapperReport& r = model->report;
  std::printf(
      "fold-back lens: %lld pairs, past radius %lld, behind %lld; hold-out mean %.3f "
      "p95 %.3f max %.3f m\n",
      static_cast<long long>(r.pairs), static_cast<long long>(r.rejected_past_distortion_radius),
      static_cast<long long>(r.rejected_behind_camera), r.holdout_mean_error_m,
      r.holdout_p95_error_m, r.holdout_max_error_m);
  EXPECT_GT(r.rejected_past_distortion_radius, 1000);
  EXPECT_LT(r.holdout_mean_error_m, 0.3);
  EXPECT_LT(r.holdout_p95_error_m, 1.0);
  absl::StatusOr<std::unique_ptr<PixelLocator>> locator = PixelLocator::Create(*model);
  ASSERT_TRUE(locator.ok()) << locator.status();
  const LearnedErrors e = EvaluateLocator(rig, **locator, 40);
  std::printf("fold-back lens vs truth within 40 m: %d pixels, mean %.3f m, p95 %.3f m\n", e.pixels,
              e.mean, e.p95);
  EXPECT_GT(e.pixels, 3000);
  EXPECT_LT(e.mean, 0.3);
  EXPECT_LT(e.p95, 1.0);
  // Pixels past the peak radius have no ray: the ray cast says so; the learned model saw no pairs.
  absl::StatusOr<MapperModel> raycast =
      TrainMapper(rig.intrinsics, rig.T_camera_lidar(), KnownRoad(rig.T_world_lidar), {});
  ASSERT_TRUE(raycast.ok());
  absl::StatusOr<std::unique_ptr<PixelLocator>> ray_locator = PixelLocator::Create(*raycast);
  ASSERT_TRUE(ray_locator.ok());
  EXPECT_EQ((*ray_locator)->Locate({5, 1075}).status, LocateStatus::kUndistortFailed);
  EXPECT_EQ((*locator)->Locate({5, 1075}).status, LocateStatus::kOffRoad);
}

TEST(MapperTest, ProjectToPixelsAppliesTheRejectionRules) {
  const Rig rig = MakeRig();
  const Eigen::Isometry3d T_camera_lidar = rig.T_camera_lidar();
  const Eigen::Isometry3d T_lidar_camera = T_camera_lidar.inverse();
  absl::StatusOr<CameraModel> camera = CameraModel::Create(rig.intrinsics);
  ASSERT_TRUE(camera.ok());
  // In the camera frame, then into the LiDAR frame.
  const std::vector<Eigen::Vector3d> pc = {
      {0.5, 0.2, 10},   // 0 in view
      {1.0, 0.4, 20},   // 1 same pixel as 0, farther: occluded
      {0, 0, -5},       // 2 behind
      {30, 0, 10},      // 3 71 degrees off axis, but k1 -0.3 k2 0.1 is monotonic: outside image
      {0.1, 0.1, 500},  // 4 beyond range
      {-2, 1, 8},       // 5 in view
  };
  std::vector<Eigen::Vector3d> pl;
  for (const auto& p : pc) pl.push_back(T_lidar_camera * p);
  pl.push_back(Eigen::Vector3d(kNan, 0, 0));  // 6 not finite
  ProjectionCounts counts;
  absl::StatusOr<std::vector<std::pair<Eigen::Vector2d, Eigen::Vector3d>>> pairs = ProjectToPixels(
      rig.intrinsics, T_camera_lidar, pl, /*keep_nearest_per_pixel=*/true, 200, &counts);
  ASSERT_TRUE(pairs.ok()) << pairs.status();
  ASSERT_EQ(pairs->size(), 2u);
  EXPECT_EQ(counts.behind_camera, 1);
  EXPECT_EQ(counts.outside_image, 1);
  EXPECT_EQ(counts.beyond_range, 1);
  EXPECT_EQ(counts.non_finite, 1);
  EXPECT_EQ(counts.occluded, 1);
  EXPECT_EQ(counts.past_distortion_radius, 0);
  // Pixel row-major order: point 0 (v ~ 561) before point 5 (v ~ 666).
  EXPECT_LT(((*pairs)[0].second - pl[0]).norm(), 1e-12);
  EXPECT_LT(((*pairs)[1].second - pl[5]).norm(), 1e-12);
  EXPECT_LT(((*pairs)[0].first - *camera->Project(pc[0])).norm(), 1e-9);
  // Without the z-buffer both points on one pixel come out, in input order.
  pairs = ProjectToPixels(rig.intrinsics, T_camera_lidar, pl, false, 200, &counts);
  ASSERT_TRUE(pairs.ok());
  ASSERT_EQ(pairs->size(), 3u);
  EXPECT_LT(((*pairs)[1].second - pl[1]).norm(), 1e-12);
  // A folding lens: the far off-axis point is past the distortion radius, not "outside".
  const Rig fold = MakeRig({-0.18, 0, 0, 0, 0});
  pairs = ProjectToPixels(fold.intrinsics, T_camera_lidar, pl, true, 200, &counts);
  ASSERT_TRUE(pairs.ok());
  EXPECT_EQ(counts.past_distortion_radius, 1);
  EXPECT_EQ(counts.outside_image, 0);
  // Errors name the field.
  Eigen::Isometry3d bad = T_camera_lidar;
  bad.linear() *= 2;
  EXPECT_EQ(ProjectToPixels(rig.intrinsics, bad, pl, true).status().code(),
            absl::StatusCode::kInvalidArgument);
  CameraIntrinsics no_size = rig.intrinsics;
  no_size.image_width_px = 0;
  EXPECT_EQ(ProjectToPixels(no_size, T_camera_lidar, pl, true).status().code(),
            absl::StatusCode::kInvalidArgument);
}

TEST(MapperTest, OptionsAndNames) {
  EXPECT_TRUE(ValidateMapperOptions({}).ok());
  struct Case {
    void (*set)(MapperOptions*);
    const char* field;
  };
  for (const Case& c : std::vector<Case>{
           {[](MapperOptions* o) { o->upsample_spacing_m = 0; }, "upsample_spacing_m"},
           {[](MapperOptions* o) { o->upsample_spacing_m = kNan; }, "upsample_spacing_m"},
           {[](MapperOptions* o) { o->max_training_pairs = 5; }, "max_training_pairs"},
           {[](MapperOptions* o) { o->holdout_fraction = 0.9; }, "holdout_fraction"},
           {[](MapperOptions* o) { o->holdout_fraction = kNan; }, "holdout_fraction"},
           {[](MapperOptions* o) { o->forest_trees = 0; }, "forest_trees"},
           {[](MapperOptions* o) { o->max_depth = 0; }, "max_depth"},
           {[](MapperOptions* o) { o->min_samples_leaf = 0; }, "min_samples_leaf"},
           {[](MapperOptions* o) { o->max_range_m = -1; }, "max_range_m"},
           {[](MapperOptions* o) { o->method = static_cast<MapperMethod>(7); }, "method"},
       }) {
    MapperOptions o;
    c.set(&o);
    const absl::Status s = ValidateMapperOptions(o);
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << c.field;
    EXPECT_NE(s.message().find(c.field), std::string::npos) << s;
  }
  for (MapperMethod m :
       {MapperMethod::kRayCast, MapperMethod::kRandomForest, MapperMethod::kDecisionTree}) {
    absl::StatusOr<MapperMethod> parsed = ParseMapperMethod(MapperMethodName(m));
    ASSERT_TRUE(parsed.ok());
    EXPECT_EQ(*parsed, m);
  }
  EXPECT_EQ(MapperMethodName(MapperMethod::kRandomForest), "random_forest");
  EXPECT_EQ(*ParseMapperMethod("RayCast"), MapperMethod::kRayCast);
  EXPECT_EQ(ParseMapperMethod("svm").status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(MapperTest, Errors) {
  const Rig rig = MakeRig();
  const RoadModel road = KnownRoad(rig.T_world_lidar);
  Eigen::Isometry3d bad = rig.T_camera_lidar();
  bad.linear()(0, 1) += 0.1;
  absl::StatusOr<MapperModel> m = TrainMapper(rig.intrinsics, bad, road, {});
  EXPECT_EQ(m.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(m.status().message().find("T_camera_lidar"), std::string::npos) << m.status();
  CameraIntrinsics no_size = rig.intrinsics;
  no_size.image_height_px = 0;
  m = TrainMapper(no_size, rig.T_camera_lidar(), road, {});
  EXPECT_EQ(m.status().code(), absl::StatusCode::kInvalidArgument) << m.status();
  RoadModel broken = road;
  broken.cell_state.pop_back();
  m = TrainMapper(rig.intrinsics, rig.T_camera_lidar(), broken, {});
  EXPECT_EQ(m.status().code(), absl::StatusCode::kInvalidArgument) << m.status();
  EXPECT_NE(m.status().message().find("road.cell_state"), std::string::npos) << m.status();
  // A camera that sees no road: nothing to learn from.
  Rig up = rig;
  up.T_world_camera.linear() =
      Eigen::AngleAxisd(-80 * kDeg, Eigen::Vector3d::UnitY()).toRotationMatrix() *
      (Eigen::Matrix3d() << 0, 0, 1, -1, 0, 0, 0, -1, 0).finished();
  MapperOptions learned;
  learned.method = MapperMethod::kDecisionTree;
  learned.upsample_spacing_m = 0.25;
  m = TrainMapper(up.intrinsics, up.T_camera_lidar(), road, learned);
  EXPECT_EQ(m.status().code(), absl::StatusCode::kFailedPrecondition) << m.status();
  // An up-sampling far too fine for the road's extent is refused before streaming.
  learned.upsample_spacing_m = 1e-5;
  m = TrainMapper(rig.intrinsics, rig.T_camera_lidar(), road, learned);
  EXPECT_EQ(m.status().code(), absl::StatusCode::kInvalidArgument) << m.status();

  // Locator creation checks the learned parts.
  const MapperModel& good = SharedTreeModel();
  ASSERT_FALSE(good.forest_model.empty());
  MapperModel none = good;
  none.forest_model.clear();
  absl::StatusOr<std::unique_ptr<PixelLocator>> l = PixelLocator::Create(none);
  EXPECT_EQ(l.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(l.status().message().find("forest_model"), std::string::npos) << l.status();
  MapperModel corrupt = good;
  corrupt.forest_model.resize(corrupt.forest_model.size() - 3);
  l = PixelLocator::Create(corrupt);
  EXPECT_EQ(l.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(l.status().message().find("forest model"), std::string::npos) << l.status();
  corrupt.forest_model = "garbage {{{";
  EXPECT_EQ(PixelLocator::Create(corrupt).status().code(), absl::StatusCode::kInvalidArgument);
  MapperModel no_cov = good;
  no_cov.coverage.resize(10);
  EXPECT_EQ(PixelLocator::Create(no_cov).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(MapperTest, LocateIsThreadSafeAndDeterministic) {
  const MapperModel& model = SharedTreeModel();
  absl::StatusOr<std::unique_ptr<PixelLocator>> a = PixelLocator::Create(model);
  absl::StatusOr<std::unique_ptr<PixelLocator>> b = PixelLocator::Create(model);
  ASSERT_TRUE(a.ok() && b.ok());
  std::vector<Eigen::Vector2d> pixels;
  for (int v = 400; v < 1080; v += 13) {
    for (int u = 0; u < 1920; u += 17) pixels.emplace_back(u, v);
  }
  std::vector<PixelLocation> sequential;
  for (const auto& px : pixels) sequential.push_back((*b)->Locate(px));
  std::vector<PixelLocation> out(pixels.size());
  auto work = [&](size_t begin) {
    for (size_t i = begin; i < pixels.size(); i += 2) out[i] = (*a)->Locate(pixels[i]);
  };
  std::thread t0(work, 0), t1(work, 1);
  t0.join();
  t1.join();
  int ok = 0;
  for (size_t i = 0; i < pixels.size(); ++i) {
    EXPECT_EQ(out[i].status, sequential[i].status);
    EXPECT_EQ(out[i].p_lidar_m, sequential[i].p_lidar_m);
    ok += out[i].status == LocateStatus::kOk;
  }
  EXPECT_GT(ok, 1000);
}

}  // namespace
}  // namespace roadcalib
