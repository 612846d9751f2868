// Real-data test: road fit, reference calibration and pixel -> road-point mapper on a real
// camera-LiDAR frame.
//
// Data: OpenCalib, PJLab-ADG/SensorsCalibration, lidar2camera/manual_calib/data
// (https://github.com/PJLab-ADG/SensorsCalibration), Apache-2.0; see
// tests/data/opencalib-lidar2camera/SOURCE.md and LICENSE there. The scan (0.pcd) and the two
// JSON files are in tests/data/opencalib-lidar2camera/; the 2.6 MB camera image 0.png is not
// copied: only its size is needed, read from its PNG header in ../shared/data/real/ when present.
//
// The mapper is evaluated on held-out real LiDAR road points: the road points of a checkerboard of
// spatial blocks are removed from the scan before the road is fitted, each held-out point is
// projected through the reference calibration to a pixel, and the pixel is located by the mapper.
// The distance between the located point and the LiDAR point is the error.
#include <gtest/gtest.h>
#include <yaml-cpp/yaml.h>

#include <Eigen/SVD>
#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <limits>
#include <memory>
#include <optional>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "core/camera.h"
#include "core/mapper.h"
#include "core/pointcloud_io.h"
#include "core/road.h"
#include "core/types.h"

namespace roadcalib {
namespace {

constexpr double kDeg = M_PI / 180.0;

std::string SourceDir() {
  const char* root = std::getenv("ROADCALIB_SOURCE_DIR");
  return root != nullptr ? root : ".";
}
std::string DataPath(const std::string& name) {
  return SourceDir() + "/tests/data/opencalib-lidar2camera/" + name;
}
std::string ImagePath() {
  return SourceDir() + "/../shared/data/real/opencalib-lidar2camera/0.png";
}

struct ImageSize {
  int width_px = 0;
  int height_px = 0;
};

// Width and height from a PNG's IHDR chunk (big-endian u32 at bytes 16..23), without decoding the
// image. nullopt when the file is missing or is not a PNG.
std::optional<ImageSize> PngSize(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  unsigned char h[24];
  if (!in.read(reinterpret_cast<char*>(h), sizeof(h))) return std::nullopt;
  static constexpr unsigned char kSignature[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};
  if (!std::equal(h, h + 8, kSignature) || !std::equal(h + 12, h + 16, "IHDR")) {
    return std::nullopt;
  }
  auto be32 = [&](int at) {
    return static_cast<int>((uint32_t{h[at]} << 24) | (uint32_t{h[at + 1]} << 16) |
                            (uint32_t{h[at + 2]} << 8) | uint32_t{h[at + 3]});
  };
  return ImageSize{be32(16), be32(20)};
}

// center_camera-intrinsic.json: K (3x3), 4 distortion coefficients (k1 k2 p1 p2), and the image
// size it states (img_dist_w x img_dist_h). yaml-cpp parses JSON.
CameraIntrinsics LoadIntrinsics() {
  const YAML::Node param =
      YAML::LoadFile(DataPath("center_camera-intrinsic.json"))["center_camera-intrinsic"]["param"];
  CameraIntrinsics intr;
  intr.image_width_px = param["img_dist_w"].as<int>();
  intr.image_height_px = param["img_dist_h"].as<int>();
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) intr.K(r, c) = param["cam_K"]["data"][r][c].as<double>();
  }
  for (const YAML::Node& d : param["cam_dist"]["data"][0]) {
    intr.distortion.push_back(d.as<double>());
  }
  return intr;
}

// top_center_lidar-to-center_camera-extrinsic.json: the 4x4 T_camera_lidar (LiDAR -> camera;
// the direction is checked by ExtrinsicMapsLidarIntoCamera below). The published rotation is
// orthonormal only to the 6 digits it is printed with, short of the 1e-6 that poses must meet:
// it is replaced by the nearest rotation (SVD), which moves no entry by more than
// `max_entry_change`.
struct Extrinsic {
  Eigen::Matrix4d published = Eigen::Matrix4d::Identity();
  Eigen::Isometry3d T_camera_lidar = Eigen::Isometry3d::Identity();
  double orthonormality_error = 0;  // |R^T R - I| (Frobenius) of the published rotation
  double max_entry_change = 0;
};
Extrinsic LoadExtrinsic() {
  const YAML::Node data =
      YAML::LoadFile(DataPath("top_center_lidar-to-center_camera-extrinsic.json"))
          ["top_center_lidar-to-center_camera-extrinsic"]["param"]["sensor_calib"]["data"];
  Extrinsic e;
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) e.published(r, c) = data[r][c].as<double>();
  }
  const Eigen::Matrix3d r = e.published.topLeftCorner<3, 3>();
  e.orthonormality_error = (r.transpose() * r - Eigen::Matrix3d::Identity()).norm();
  const Eigen::JacobiSVD<Eigen::Matrix3d> svd(r, Eigen::ComputeFullU | Eigen::ComputeFullV);
  const Eigen::Matrix3d rotation = svd.matrixU() * svd.matrixV().transpose();
  e.max_entry_change = (rotation - r).cwiseAbs().maxCoeff();
  e.T_camera_lidar.linear() = rotation;
  e.T_camera_lidar.translation() = e.published.topRightCorner<3, 1>();
  return e;
}
Eigen::Isometry3d ReferenceExtrinsic() { return LoadExtrinsic().T_camera_lidar; }

// The real scan, fitted once.
struct RealScan {
  PointCloud cloud;
  ReadCloudStats stats;
  RoadModel road;
  double fit_seconds = 0;
};
const RealScan& Scan() {
  static const RealScan* scan = [] {
    auto* s = new RealScan;
    absl::StatusOr<PointCloud> cloud = ReadPcd(DataPath("0.pcd"), &s->stats);
    if (!cloud.ok()) {
      ADD_FAILURE() << cloud.status();
      return s;
    }
    s->cloud = *std::move(cloud);
    const auto t0 = std::chrono::steady_clock::now();
    absl::StatusOr<RoadModel> road = FitRoad(s->cloud, RoadFitOptions{});
    s->fit_seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    if (!road.ok()) {
      ADD_FAILURE() << road.status();
      return s;
    }
    s->road = *std::move(road);
    return s;
  }();
  return *scan;
}

Eigen::Vector3d ToVector(const PointXYZI& p) { return Eigen::Vector3d(p.x, p.y, p.z); }

constexpr double kRoadTolM = 0.03;  // a road point: within 3 cm of the fitted surface

// Scan points within `tolerance_m` of the fitted surface (height along the road normal).
std::vector<Eigen::Vector3d> RoadPoints(const PointCloud& cloud, const RoadSurface& surface,
                                        double tolerance_m) {
  const Eigen::Isometry3d& T_road_lidar = surface.model().T_road_lidar;
  std::vector<Eigen::Vector3d> out;
  for (const PointXYZI& p : cloud) {
    const Eigen::Vector3d q = T_road_lidar * ToVector(p);
    const std::optional<double> z = surface.HeightAt(q.x(), q.y());
    if (z && std::abs(q.z() - *z) < tolerance_m) out.push_back(ToVector(p));
  }
  return out;
}

// The image size used by the calibration tests: the image's own (see IntrinsicsStateFewerRows...).
std::optional<ImageSize> RealImageSize() {
  static const std::optional<ImageSize> size = PngSize(ImagePath());
  return size;
}
std::string MissingImageMessage() {
  return "needs the image size from " + ImagePath() +
         " (OpenCalib's 0.png, not copied into tests/data): it is missing or not a PNG";
}

CameraIntrinsics IntrinsicsAtImageSize() {
  CameraIntrinsics intr = LoadIntrinsics();
  intr.image_width_px = RealImageSize()->width_px;
  intr.image_height_px = RealImageSize()->height_px;
  return intr;
}

TEST(RealDataTest, FitRoadFindsTheStreet) {
  const RealScan& s = Scan();
  ASSERT_EQ(s.cloud.size(), 78238u);
  EXPECT_EQ(s.stats.non_finite_dropped, 0);
  const RoadModel& m = s.road;
  const Eigen::Vector3d normal_lidar = m.T_road_lidar.linear().row(2).transpose();
  const double tilt_deg = std::acos(std::clamp(normal_lidar.z(), -1.0, 1.0)) / kDeg;
  std::printf(
      "FitRoad on the real scan: %lld points in %.2f s; %lld road points (%.1f %%), %zu regions, "
      "rms %.4f m; observed %.1f m2, filled %.1f m2, coverage %.3f; normal (%.4f %.4f %.4f), "
      "%.2f deg from LiDAR z\n",
      static_cast<long long>(m.input_points), s.fit_seconds, static_cast<long long>(m.road_points),
      100.0 * m.road_points / m.input_points, m.regions.size(), m.rms_residual_m,
      m.observed_area_m2, m.filled_area_m2, m.coverage, normal_lidar.x(), normal_lidar.y(),
      normal_lidar.z(), tilt_deg);
  EXPECT_EQ(m.input_points, 78238);
  EXPECT_GT(m.road_points, 15000);
  EXPECT_LT(m.road_points, 60000);
  EXPECT_LT(m.rms_residual_m, 0.05);
  EXPECT_LT(tilt_deg, 3.0);
  EXPECT_GT(m.observed_area_m2, 500);
}

// The same scan written by another tool (its points in another order, an organized cloud's NaN
// padding) fits the same surface: before the fit sorted its points, shuffling this scan moved
// located points by up to 0.17 m and the road points from 23,503 to 23,884.
TEST(RealDataTest, FitRoadDoesNotDependOnThePointsOrder) {
  const RealScan& s = Scan();
  ASSERT_FALSE(s.cloud.empty());
  PointCloud order = s.cloud;
  std::mt19937_64 rng(42);
  std::shuffle(order.begin(), order.end(), rng);
  const float nan = std::numeric_limits<float>::quiet_NaN();
  PointCloud shuffled;
  for (size_t i = 0; i < order.size(); ++i) {
    if (i % 7 == 0) shuffled.push_back(PointXYZI{nan, nan, nan, 0});
    shuffled.push_back(order[i]);
  }
  absl::StatusOr<RoadModel> other = FitRoad(shuffled, RoadFitOptions{});
  ASSERT_TRUE(other.ok()) << other.status();
  EXPECT_EQ(other->road_points, s.road.road_points);
  EXPECT_TRUE(other->T_road_lidar.isApprox(s.road.T_road_lidar, 0));
  EXPECT_EQ(other->cell_state, s.road.cell_state);
  EXPECT_EQ(other->cell_region, s.road.cell_region);
  ASSERT_EQ(other->regions.size(), s.road.regions.size());
  for (size_t i = 0; i < s.road.regions.size(); ++i) {
    EXPECT_EQ(other->regions[i].plane_abc_road, s.road.regions[i].plane_abc_road) << i;
  }
}

// The intrinsics file states 1920 x 1080 while its image is 1920 x 1200: the data fact that the
// service's check exists for (server/service.cc: PutIntrinsics with a reference_image of another
// size is INVALID_ARGUMENT, naming both sizes). Here: the mismatch is detected from the PNG header,
// and the file's K and distortion are valid intrinsics at the image's 1920 x 1200.
//
// Which size the rest of this test uses: the image's, 1920 x 1200, with K as published. The
// reference extrinsic was hand-tuned by projecting this scan onto this very image with this K, so
// K is in 0.png's pixel grid; the stated 1080 is simply wrong, not a hint of a crop. The principal
// point does not settle it (cy = 576.2 is near neither 540 nor 600). The projected points do: the
// road reaches rows 1080..1097 (checked below; a 1080-row camera has no such rows), and no LiDAR
// point reaches row 1100 (the lowest beam meets the road ~7 m ahead), so rows 1100..1199 are real
// road pixels with no LiDAR point. When this test was written the scan was also overlaid on 0.png
// (OpenCV, outside the test): with cy = 576.2 poles, the car ahead and the kerbs line up; with
// cy + 60 (what a centred 1200 -> 1080 crop would need) the car's points fall below the car.
TEST(RealDataTest, IntrinsicsStateFewerRowsThanTheImage) {
  if (!RealImageSize()) GTEST_SKIP() << MissingImageMessage();
  const CameraIntrinsics stated = LoadIntrinsics();
  const ImageSize image = *RealImageSize();
  std::printf(
      "intrinsics file: %d x %d px, fx %.2f fy %.2f cx %.3f cy %.3f, dist %zu coeffs; "
      "image 0.png (PNG header): %d x %d px\n",
      stated.image_width_px, stated.image_height_px, stated.K(0, 0), stated.K(1, 1), stated.K(0, 2),
      stated.K(1, 2), stated.distortion.size(), image.width_px, image.height_px);
  EXPECT_EQ(stated.image_width_px, 1920);
  EXPECT_EQ(stated.image_height_px, 1080);
  EXPECT_EQ(stated.distortion.size(), 4u);
  EXPECT_EQ(image.width_px, 1920);
  EXPECT_EQ(image.height_px, 1200);
  EXPECT_EQ(stated.image_width_px, image.width_px);
  EXPECT_NE(stated.image_height_px, image.height_px)
      << "the intrinsics' stated size must differ from the image's: the mismatch to detect";
  const CameraIntrinsics intr = IntrinsicsAtImageSize();
  const absl::Status valid = ValidateIntrinsics(intr);
  EXPECT_TRUE(valid.ok()) << valid;

  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(Scan().road);
  ASSERT_TRUE(surface.ok()) << surface.status();
  std::vector<Eigen::Vector3d> all;
  for (const PointXYZI& p : Scan().cloud) all.push_back(ToVector(p));
  const Eigen::Isometry3d T = ReferenceExtrinsic();
  for (const bool road_only : {true, false}) {
    absl::StatusOr<std::vector<std::pair<Eigen::Vector2d, Eigen::Vector3d>>> pairs =
        ProjectToPixels(intr, T, road_only ? RoadPoints(Scan().cloud, *surface, kRoadTolM) : all,
                        /*keep_nearest_per_pixel=*/false);
    ASSERT_TRUE(pairs.ok()) << pairs.status();
    int64_t beyond_stated = 0;
    double v_min = intr.image_height_px, v_max = 0;
    for (const auto& [px, p] : *pairs) {
      beyond_stated += px.y() >= stated.image_height_px - 0.5;
      v_min = std::min(v_min, px.y());
      v_max = std::max(v_max, px.y());
    }
    std::printf("%s in the 1920 x 1200 image: %zu, rows %.1f..%.1f, %lld in rows >= 1080\n",
                road_only ? "road points" : "scan points", pairs->size(), v_min, v_max,
                static_cast<long long>(beyond_stated));
    EXPECT_GT(beyond_stated, 20) << "LiDAR points land in rows a 1080-row image does not have";
    EXPECT_LT(v_max, 1100) << "no LiDAR point reaches row 1100 (see above)";
  }
}

// The file's matrix maps LiDAR to camera coordinates: the road ahead lands in the lower half of
// the image. Read the other way round (as camera -> LiDAR) it does not.
TEST(RealDataTest, ExtrinsicMapsLidarIntoCamera) {
  if (!RealImageSize()) GTEST_SKIP() << MissingImageMessage();
  const Extrinsic e = LoadExtrinsic();
  std::printf(
      "published rotation: |R^T R - I| = %.2e; the nearest rotation moves an entry by at "
      "most %.2e; camera centre in the LiDAR frame (%.3f, %.3f, %.3f) m\n",
      e.orthonormality_error, e.max_entry_change, e.T_camera_lidar.inverse().translation().x(),
      e.T_camera_lidar.inverse().translation().y(), e.T_camera_lidar.inverse().translation().z());
  EXPECT_LT(e.orthonormality_error, 1e-3);
  EXPECT_LT(e.max_entry_change, 1e-3);
  const CameraIntrinsics intr = IntrinsicsAtImageSize();
  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(Scan().road);
  ASSERT_TRUE(surface.ok()) << surface.status();
  const std::vector<Eigen::Vector3d> road = RoadPoints(Scan().cloud, *surface, kRoadTolM);
  size_t in_image[2] = {0, 0};
  int64_t lower[2] = {0, 0};
  for (const bool inverse : {false, true}) {
    ProjectionCounts counts;
    absl::StatusOr<std::vector<std::pair<Eigen::Vector2d, Eigen::Vector3d>>> pairs =
        ProjectToPixels(intr, inverse ? e.T_camera_lidar.inverse() : e.T_camera_lidar, road, false,
                        std::numeric_limits<double>::infinity(), &counts);
    ASSERT_TRUE(pairs.ok()) << pairs.status();
    for (const auto& [px, p] : *pairs) lower[inverse] += px.y() > intr.image_height_px / 2.0;
    in_image[inverse] = pairs->size();
    std::printf(
        "T %s: %zu of %zu road points in the image, %lld in its lower half; %lld behind "
        "the camera, %lld outside the image\n",
        inverse ? "read as camera -> LiDAR" : "as LiDAR -> camera", pairs->size(), road.size(),
        static_cast<long long>(lower[inverse]), static_cast<long long>(counts.behind_camera),
        static_cast<long long>(counts.outside_image));
  }
  EXPECT_GT(in_image[0], 2000u);
  EXPECT_GE(lower[0], static_cast<int64_t>(0.99 * in_image[0]));
  EXPECT_LT(in_image[1], in_image[0] / 2);
  EXPECT_LT(lower[1], static_cast<int64_t>(0.6 * in_image[1]));
}

// ---------------------------------------------------------------------------------------------
// Held-out evaluation of the mapper on real LiDAR road points.
//
// The road points of the full scan (within kRoadTolM of its fitted surface) are split by a
// checkerboard of kBlockM x kBlockM blocks of the road frame's xy. The ground points of the "odd"
// blocks (within kRemoveTolM of the surface: road points and the noise around them) are removed
// from the scan; FitRoad on the rest gives the training road, which covers the odd blocks only as
// filled holes. The evaluated points are the odd blocks' road points at least kBlockMarginM from
// their block's edges: no training road point lies within kBlockMarginM of them.
// ---------------------------------------------------------------------------------------------
constexpr double kBlockM = 2.0;
constexpr double kBlockMarginM = 0.5;
constexpr double kRemoveTolM = 0.25;

struct HeldOut {
  PointCloud train_scan;
  std::vector<Eigen::Vector3d> points;  // evaluated held-out road points, LiDAR frame
  int64_t removed = 0;
};

HeldOut SplitByBlocks(const RealScan& s) {
  HeldOut h;
  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(s.road);
  if (!surface.ok()) {
    ADD_FAILURE() << surface.status();
    return h;
  }
  for (const PointXYZI& p : s.cloud) {
    const Eigen::Vector3d q = s.road.T_road_lidar * ToVector(p);
    const std::optional<double> z = surface->HeightAt(q.x(), q.y());
    const int64_t bx = static_cast<int64_t>(std::floor(q.x() / kBlockM));
    const int64_t by = static_cast<int64_t>(std::floor(q.y() / kBlockM));
    const bool held_block = ((bx + by) & 1) != 0;
    if (!held_block || !z || std::abs(q.z() - *z) >= kRemoveTolM) {
      h.train_scan.push_back(p);
      continue;
    }
    ++h.removed;
    const double fx = q.x() - bx * kBlockM, fy = q.y() - by * kBlockM;
    const bool inner = fx >= kBlockMarginM && fx <= kBlockM - kBlockMarginM &&
                       fy >= kBlockMarginM && fy <= kBlockM - kBlockMarginM;
    if (inner && std::abs(q.z() - *z) < kRoadTolM) h.points.push_back(ToVector(p));
  }
  return h;
}

struct Summary {
  size_t n = 0;
  double mean = 0, p95 = 0, max = 0;
};
Summary Summarise(std::vector<double> v) {
  Summary s;
  s.n = v.size();
  if (v.empty()) return s;
  std::sort(v.begin(), v.end());
  for (double x : v) s.mean += x;
  s.mean /= v.size();
  s.p95 = v[static_cast<size_t>(std::ceil(0.95 * v.size())) - 1];
  s.max = v.back();
  return s;
}

// Range bands (distance of the held-out point from the LiDAR), and all points within 40 m.
enum Band { k0To20, k20To40, k40Plus, kWithin40, kBands };
constexpr const char* kBandNames[kBands] = {"0-20 m", "20-40 m", "40+ m", "0-40 m"};
template <typename Fn>
void ForBands(double range_m, Fn fn) {
  fn(range_m < 20 ? k0To20 : range_m < 40 ? k20To40 : k40Plus);
  if (range_m < 40) fn(kWithin40);
}

struct Evaluation {
  int64_t located = 0, extrapolated = 0;
  std::array<int64_t, 6> not_located = {};  // by LocateStatus
  // Per band: 3-D distance, horizontal (road-frame xy) distance, and the horizontal component
  // across the camera's line of sight (lateral). Metres.
  std::array<Summary, kBands> d3, dh, lateral;
};

// Locates each held-out point's pixel (its projection through the reference calibration).
Evaluation Evaluate(const PixelLocator& locator,
                    const std::vector<std::pair<Eigen::Vector2d, Eigen::Vector3d>>& pixels,
                    const Eigen::Isometry3d& T_road_lidar, const Eigen::Vector3d& camera_lidar) {
  Evaluation e;
  std::array<std::vector<double>, kBands> d3, dh, lateral;
  for (const auto& [px, p] : pixels) {
    const PixelLocation loc = locator.Locate(px);
    if (loc.status != LocateStatus::kOk) {
      ++e.not_located[static_cast<int>(loc.status)];
      continue;
    }
    ++e.located;
    e.extrapolated += loc.extrapolated;
    const Eigen::Vector3d d = T_road_lidar.linear() * (loc.p_lidar_m - p);
    const Eigen::Vector2d sight =
        (T_road_lidar.linear() * (p - camera_lidar)).head<2>().normalized();
    ForBands(p.norm(), [&](int b) {
      d3[b].push_back(d.norm());
      dh[b].push_back(d.head<2>().norm());
      lateral[b].push_back(std::abs(sight.x() * d.y() - sight.y() * d.x()));
    });
  }
  for (int b = 0; b < kBands; ++b) {
    e.d3[b] = Summarise(d3[b]);
    e.dh[b] = Summarise(dh[b]);
    e.lateral[b] = Summarise(lateral[b]);
  }
  return e;
}

void Print(const char* name, const Evaluation& e) {
  std::printf("%s: %lld located (%lld over filled cells); not located:", name,
              static_cast<long long>(e.located), static_cast<long long>(e.extrapolated));
  for (size_t s = 1; s < e.not_located.size(); ++s) {
    std::printf(" %s %lld", std::string(LocateStatusName(static_cast<LocateStatus>(s))).c_str(),
                static_cast<long long>(e.not_located[s]));
  }
  std::printf("\n");
  for (int b = 0; b < kBands; ++b) {
    std::printf(
        "  %-7s n %4zu | 3-D mean %.3f p95 %.3f max %.3f | horizontal mean %.3f p95 %.3f "
        "max %.3f | lateral mean %.3f p95 %.3f (m)\n",
        kBandNames[b], e.d3[b].n, e.d3[b].mean, e.d3[b].p95, e.d3[b].max, e.dh[b].mean, e.dh[b].p95,
        e.dh[b].max, e.lateral[b].mean, e.lateral[b].p95);
  }
}

std::unique_ptr<PixelLocator> Locator(const CameraIntrinsics& intr, const Eigen::Isometry3d& T,
                                      const RoadModel& road, const MapperOptions& options,
                                      MapperReport* report = nullptr) {
  absl::StatusOr<MapperModel> model = TrainMapper(intr, T, road, options);
  if (!model.ok()) {
    ADD_FAILURE() << model.status();
    return nullptr;
  }
  if (report != nullptr) *report = model->report;
  absl::StatusOr<std::unique_ptr<PixelLocator>> locator = PixelLocator::Create(*model);
  if (!locator.ok()) {
    ADD_FAILURE() << locator.status();
    return nullptr;
  }
  return *std::move(locator);
}

// Bounds, set from the figures measured when this test was written (in brackets: raycast /
// random forest) with a margin of about 1.5x. The errors are large next to the road's height
// error because this rig is car-mounted: the camera is 1.66 m above the road, so a height error
// dz at horizontal distance r moves the ray's hit by ~dz * r / 1.66 along the line of sight (x12
// at 20 m, x24 at 40 m). The held-out points sit 2.9 cm (0-20 m) and 3.4 cm (20-40 m) rms off the
// training surface (LiDAR noise, and the surface's interpolation over the held-out blocks), which
// implies 0.164 m and 0.358 m along the line of sight: the measured raycast means. The test
// prints these next to the errors. The 40+ m band holds 2-3 points (the LiDAR's road returns in
// view end near 40 m): reported, not bounded. Across the line of sight a ray cast through the
// right calibration is exact (the held-out point is on the pixel's ray), so the lateral bound
// is really the random forest's, and the check that a yawed calibration is caught.
constexpr double kMean0To20M = 0.25;            // [0.170 / 0.214]
constexpr double kMean20To40M = 0.50;           // [0.352 / 0.316]
constexpr double kMeanWithin40M = 0.40;         // [0.257 / 0.265]
constexpr double kP95Within40M = 1.30;          // [0.870 / 0.773]
constexpr double kLateralMeanWithin40M = 0.08;  // [0.000 / 0.039]

void ExpectWithinBounds(const char* name, const Evaluation& e, int64_t pixels) {
  SCOPED_TRACE(name);
  EXPECT_GE(e.located, static_cast<int64_t>(0.9 * pixels));
  EXPECT_GT(e.d3[k0To20].n, 100u);
  EXPECT_GT(e.d3[k20To40].n, 100u);
  EXPECT_LT(e.d3[k0To20].mean, kMean0To20M);
  EXPECT_LT(e.d3[k20To40].mean, kMean20To40M);
  EXPECT_LT(e.d3[kWithin40].mean, kMeanWithin40M);
  EXPECT_LT(e.d3[kWithin40].p95, kP95Within40M);
  EXPECT_LT(e.lateral[kWithin40].mean, kLateralMeanWithin40M);
}

TEST(RealDataTest, MapperErrorOnHeldOutRoadPoints) {
  if (!RealImageSize()) GTEST_SKIP() << MissingImageMessage();
  const CameraIntrinsics intr = IntrinsicsAtImageSize();
  const Eigen::Isometry3d T = ReferenceExtrinsic();
  const Eigen::Vector3d camera_lidar = T.inverse().translation();
  const HeldOut h = SplitByBlocks(Scan());
  const auto t0 = std::chrono::steady_clock::now();
  absl::StatusOr<RoadModel> road = FitRoad(h.train_scan, RoadFitOptions{});
  const double fit_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  ASSERT_TRUE(road.ok()) << road.status();
  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(*road);
  ASSERT_TRUE(surface.ok()) << surface.status();
  ProjectionCounts counts;
  absl::StatusOr<std::vector<std::pair<Eigen::Vector2d, Eigen::Vector3d>>> pixels =
      ProjectToPixels(intr, T, h.points, false, std::numeric_limits<double>::infinity(), &counts);
  ASSERT_TRUE(pixels.ok()) << pixels.status();
  std::printf(
      "held out (%.0f m blocks, %.1f m margin): %lld ground points removed from the scan; "
      "%zu road points evaluated, %zu of them in the image (%lld behind the camera, %lld "
      "outside it); training fit on %zu points: %lld road points, rms %.4f m, coverage "
      "%.3f, %.2f s\n",
      kBlockM, kBlockMarginM, static_cast<long long>(h.removed), h.points.size(), pixels->size(),
      static_cast<long long>(counts.behind_camera), static_cast<long long>(counts.outside_image),
      h.train_scan.size(), static_cast<long long>(road->road_points), road->rms_residual_m,
      road->coverage, fit_s);
  ASSERT_GT(pixels->size(), 300u);

  // The training surface's height error at the held-out points, and the along-sight error it
  // implies for a camera at this height.
  {
    const Eigen::Vector3d c = road->T_road_lidar * camera_lidar;
    std::array<double, kBands> sum_sq = {}, implied = {};
    std::array<int, kBands> n = {};
    double camera_height = 0;
    for (const auto& [px, p] : *pixels) {
      const Eigen::Vector3d q = road->T_road_lidar * p;
      const std::optional<double> z = surface->HeightAt(q.x(), q.y());
      if (!z) continue;
      camera_height = c.z() - surface->HeightAt(c.x(), c.y()).value_or(*z);
      const double dz = q.z() - *z;
      ForBands(p.norm(), [&](int b) {
        sum_sq[b] += dz * dz;
        implied[b] += std::abs(dz) * (q - c).head<2>().norm() / camera_height;
        ++n[b];
      });
    }
    std::printf("camera %.2f m above the road; held-out points vs the training surface:",
                camera_height);
    for (int b = 0; b < kBands; ++b) {
      if (n[b] == 0) continue;
      std::printf(" %s: n %d, height rms %.4f m, implied along-sight error %.3f m;", kBandNames[b],
                  n[b], std::sqrt(sum_sq[b] / n[b]), implied[b] / n[b]);
    }
    std::printf("\n");
    ASSERT_GT(n[kWithin40], 0);
    EXPECT_LT(std::sqrt(sum_sq[kWithin40] / n[kWithin40]), 0.05);
  }

  // Ray cast through the reference calibration.
  MapperOptions raycast_options;
  raycast_options.method = MapperMethod::kRayCast;
  std::unique_ptr<PixelLocator> raycast = Locator(intr, T, *road, raycast_options);
  ASSERT_NE(raycast, nullptr);
  const Evaluation ray = Evaluate(*raycast, *pixels, road->T_road_lidar, camera_lidar);
  Print("raycast, reference calibration", ray);
  ExpectWithinBounds("raycast", ray, pixels->size());

  // Random forest: 5 cm up-sampling instead of 1 cm, to keep the test fast.
  MapperOptions rf_options;
  rf_options.method = MapperMethod::kRandomForest;
  rf_options.upsample_spacing_m = 0.05;
  rf_options.max_training_pairs = 50000;
  rf_options.forest_trees = 5;
  MapperReport report;
  std::unique_ptr<PixelLocator> forest = Locator(intr, T, *road, rf_options, &report);
  ASSERT_NE(forest, nullptr);
  std::printf(
      "random forest (%.2f m spacing, %d trees): %lld pairs (%lld train, %lld holdout), "
      "%.2f s training; its own holdout of surface pairs: mean %.3f p95 %.3f max %.3f m\n",
      rf_options.upsample_spacing_m, rf_options.forest_trees, static_cast<long long>(report.pairs),
      static_cast<long long>(report.train_pairs), static_cast<long long>(report.holdout_pairs),
      report.train_seconds, report.holdout_mean_error_m, report.holdout_p95_error_m,
      report.holdout_max_error_m);
  const Evaluation rf = Evaluate(*forest, *pixels, road->T_road_lidar, camera_lidar);
  Print("random forest, reference calibration", rf);
  ExpectWithinBounds("random forest", rf, pixels->size());

  // The bounds can fail: a ray cast through a calibration rotated by 0.5 deg about the camera's x
  // axis (pitch) breaks the 3-D bounds, and about its y axis (yaw) the lateral bound, by a margin.
  const Eigen::Isometry3d T_pitch =
      Eigen::Isometry3d(Eigen::AngleAxisd(0.5 * kDeg, Eigen::Vector3d::UnitX())) * T;
  const Eigen::Isometry3d T_yaw =
      Eigen::Isometry3d(Eigen::AngleAxisd(0.5 * kDeg, Eigen::Vector3d::UnitY())) * T;
  std::unique_ptr<PixelLocator> pitched = Locator(intr, T_pitch, *road, raycast_options);
  std::unique_ptr<PixelLocator> yawed = Locator(intr, T_yaw, *road, raycast_options);
  ASSERT_NE(pitched, nullptr);
  ASSERT_NE(yawed, nullptr);
  const Evaluation pe = Evaluate(*pitched, *pixels, road->T_road_lidar, camera_lidar);
  const Evaluation ye = Evaluate(*yawed, *pixels, road->T_road_lidar, camera_lidar);
  Print("raycast, extrinsic pitched 0.5 deg", pe);
  Print("raycast, extrinsic yawed 0.5 deg", ye);
  EXPECT_GT(pe.d3[k0To20].mean, 2 * kMean0To20M);
  EXPECT_GT(pe.d3[k20To40].mean, 2 * kMean20To40M);
  EXPECT_GT(pe.d3[kWithin40].mean, 2 * kMeanWithin40M);
  EXPECT_GT(pe.d3[kWithin40].mean, 4 * ray.d3[kWithin40].mean);
  EXPECT_GT(ye.lateral[kWithin40].mean, 1.5 * kLateralMeanWithin40M);
}

}  // namespace
}  // namespace roadcalib
