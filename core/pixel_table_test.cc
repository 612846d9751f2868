#include "core/pixel_table.h"

#include <gtest/gtest.h>
#include <unistd.h>
#include <yaml-cpp/yaml.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <random>

#include "core/calib_io.h"
#include "core/mapper.h"
#include "core/pointcloud_io.h"
#include "core/road.h"
#include "core/simulator.h"

namespace roadcalib {
namespace {

constexpr double kDeg = M_PI / 180;

// A sloped carriageway, a 15 cm kerb up to a sidewalk at y >= 5 m, a filled hole, and a 1920 x 1080
// wide-lens camera 7 m up looking down the road: status borders, a kerb step and the horizon.
MapperModel Model() {
  RoadModel m;
  m.grid_origin_xy_road_m = Eigen::Vector2d(-10, -12);
  m.cell_size_m = 0.25;
  m.grid_cols = 480;
  m.grid_rows = 96;
  RoadRegion road, walk;
  road.plane_abc_road = Eigen::Vector3d(0.01, -0.02, 0);
  road.rms_residual_m = 0.01;
  walk.plane_abc_road = Eigen::Vector3d(0.01, 0, 0.15);
  walk.rms_residual_m = 0.01;
  m.regions = {road, walk};
  m.cell_region.assign(m.grid_cols * m.grid_rows, -1);
  m.cell_state.assign(m.grid_cols * m.grid_rows, 0);
  for (int r = 0; r < m.grid_rows; ++r) {
    for (int c = 0; c < m.grid_cols; ++c) {
      const double x = -10 + (c + 0.5) * 0.25, y = -12 + (r + 0.5) * 0.25;
      if (y < -9) continue;  // off the road on the far side
      m.cell_region[r * m.grid_cols + c] = y >= 5 ? 1 : 0;
      const bool hole = x >= 20 && x < 25 && y >= -3 && y < 0;
      m.cell_state[r * m.grid_cols + c] =
          static_cast<uint8_t>(hole ? CellState::kFilled : CellState::kObserved);
    }
  }
  MapperModel model;
  model.intrinsics.image_width_px = 1920;
  model.intrinsics.image_height_px = 1080;
  model.intrinsics.K << 1000, 0, 960.5, 0, 1002, 541.2, 0, 0, 1;
  model.intrinsics.distortion = {-0.3, 0.1, 0.0005, -0.0003, 0};
  const Eigen::Matrix3d base = (Eigen::Matrix3d() << 0, 0, 1, -1, 0, 0, 0, -1, 0).finished();
  Eigen::Isometry3d T_world_camera = Eigen::Isometry3d::Identity();
  T_world_camera.linear() = (Eigen::AngleAxisd(3 * kDeg, Eigen::Vector3d::UnitZ()) *
                             Eigen::AngleAxisd(12 * kDeg, Eigen::Vector3d::UnitY()))
                                .toRotationMatrix() *
                            base;
  T_world_camera.translation() = Eigen::Vector3d(-2, 1.0, 7.0);
  model.T_camera_lidar = T_world_camera.inverse();  // LiDAR frame = road frame = world
  model.road = m;
  Eigen::Matrix<double, 6, 1> sigma;
  sigma << 0.03 * kDeg, 0.03 * kDeg, 0.03 * kDeg, 0.01, 0.01, 0.01;
  model.extrinsics_covariance = sigma.array().square().matrix().asDiagonal();
  return model;
}

struct Built {
  std::unique_ptr<PixelLocator> exact;
  std::shared_ptr<std::string> bytes;
  std::unique_ptr<PixelLocator> table;
  PixelTableReport report;
};

Built Build(const PixelTableOptions& options) {
  Built b;
  const MapperModel model = Model();
  auto exact = PixelLocator::Create(model);
  EXPECT_TRUE(exact.ok()) << exact.status();
  b.exact = std::move(*exact);
  absl::StatusOr<std::string> bytes = BuildPixelTable(*b.exact, 1920, 1080, options, &b.report);
  EXPECT_TRUE(bytes.ok()) << bytes.status();
  b.bytes = std::make_shared<std::string>(std::move(*bytes));
  auto table = CreateTableLocator(b.bytes, reinterpret_cast<const uint8_t*>(b.bytes->data()),
                                  b.bytes->size(), *PixelLocator::Create(model), 1920, 1080);
  EXPECT_TRUE(table.ok()) << table.status();
  b.table = std::move(*table);
  return b;
}

TEST(PixelTableTest, AnswersLikeTheExactRayCastWithinTheStatedBound) {
  for (int stride : {2, 4}) {
    PixelTableOptions options;
    options.stride_px = stride;
    const Built b = Build(options);
    ASSERT_NE(b.table, nullptr);
    std::mt19937 rng(stride);
    std::uniform_real_distribution<double> u(-0.5, 1919.5), v(-0.5, 1079.5);
    int same_status = 0, ok = 0;
    double worst = 0, worst_bound_ratio = 0, worst_allowed_ratio = 0;
    const int n = 40000;
    for (int k = 0; k < n; ++k) {
      const Eigen::Vector2d px(u(rng), v(rng));
      const PixelLocation e = b.exact->Locate(px), t = b.table->Locate(px);
      same_status += e.status == t.status;
      if (e.status != LocateStatus::kOk || t.status != LocateStatus::kOk) continue;
      ++ok;
      const double err = (e.p_lidar_m - t.p_lidar_m).norm();
      worst = std::max(worst, err);
      const double allowed =
          std::max(options.max_interpolation_error_m, options.max_interpolation_error_sigma_share *
                                                          std::sqrt(e.covariance_lidar_m2.trace()));
      worst_allowed_ratio = std::max(worst_allowed_ratio, err / allowed);
      EXPECT_EQ(e.extrapolated, t.extrapolated);
      const double ce = std::sqrt(e.covariance_lidar_m2.trace());
      const double ct = std::sqrt(t.covariance_lidar_m2.trace());
      worst_bound_ratio = std::max(worst_bound_ratio, std::abs(ct / ce - 1));
    }
    std::printf(
        "stride %d: %lld of %lld cells interpolated (%.1f%%), %.1f MB, built in %.2f s; "
        "%d/%d same status, worst 3-D difference %.4f m (%.2f of its bound), sigma within "
        "%.1f%%\n",
        stride, static_cast<long long>(b.report.interpolated_cells),
        static_cast<long long>(b.report.cells),
        100.0 * b.report.interpolated_cells / b.report.cells, b.report.bytes / 1e6,
        b.report.build_seconds, same_status, n, worst, worst_allowed_ratio,
        100 * worst_bound_ratio);
    EXPECT_GE(same_status, n - n / 1000);
    EXPECT_GT(ok, n / 3);
    // Between its checked points an interpolated cell may exceed the bound slightly.
    EXPECT_LT(worst_allowed_ratio, 2.0);
    EXPECT_LT(worst_bound_ratio, 0.25);
    EXPECT_GT(b.report.interpolated_cells, b.report.cells / 3);  // the table does the work
  }
}

// On a road fitted to a simulated scan (seed 3, the true pose, a typical pose covariance), kerbs'
// steps, minor levels and a step's sigma switch on and off inside a table's cells, which a check of
// five points per cell missed (0.7 m off, or a bound a tenth of the exact one, at 0.03-0.2% of the
// pixels). At every whole pixel the table holds its bound; between them it comes close. Threads
// build the same bytes as one.
TEST(PixelTableTest, HoldsItsBoundOnAFittedRoadAtEveryWholePixel) {
  const char* env = std::getenv("TEST_TMPDIR");
  const std::filesystem::path dir =
      (env != nullptr ? std::filesystem::path(env) : std::filesystem::temp_directory_path()) /
      ("roadcalib_pixel_table_test_" + std::to_string(::getpid()));
  std::filesystem::remove_all(dir);
  SimulatorOptions sim;
  sim.seed = 3;
  ASSERT_TRUE(WriteSimulatedSite(sim, dir.string()).ok());
  absl::StatusOr<CameraIntrinsics> intrinsics =
      ReadOpenCvIntrinsics((dir / "cameras/cam-1/intrinsics.yaml").string());
  ASSERT_TRUE(intrinsics.ok()) << intrinsics.status();
  absl::StatusOr<PointCloud> scan = ReadCloud((dir / "lidars/lidar-1/road.pcd").string());
  ASSERT_TRUE(scan.ok()) << scan.status();
  const YAML::Node truth = YAML::LoadFile((dir / "ground_truth/truth.yaml").string());
  std::filesystem::remove_all(dir);
  Eigen::Matrix4d T;
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) T(r, c) = truth["T_camera_lidar"][r][c].as<double>();
  }
  absl::StatusOr<RoadModel> road = FitRoad(*scan, RoadFitOptions());
  ASSERT_TRUE(road.ok()) << road.status();
  absl::StatusOr<MapperModel> model =
      TrainMapper(*intrinsics, Eigen::Isometry3d(T), *road, MapperOptions());
  ASSERT_TRUE(model.ok()) << model.status();
  Eigen::Matrix<double, 6, 1> sigma;
  sigma << 0.04 * kDeg, 0.04 * kDeg, 0.04 * kDeg, 0.02, 0.02, 0.02;
  model->extrinsics_covariance = sigma.array().square().matrix().asDiagonal();
  auto exact = PixelLocator::Create(*model);
  ASSERT_TRUE(exact.ok()) << exact.status();
  const int w = intrinsics->image_width_px, h = intrinsics->image_height_px;
  PixelTableOptions options;
  PixelTableReport report;
  absl::StatusOr<std::string> bytes = BuildPixelTable(**exact, w, h, options, &report);
  ASSERT_TRUE(bytes.ok()) << bytes.status();
  options.threads = 1;
  absl::StatusOr<std::string> one_thread = BuildPixelTable(**exact, w, h, options);
  ASSERT_TRUE(one_thread.ok()) << one_thread.status();
  EXPECT_TRUE(*bytes == *one_thread);
  // A build whose caller gave up stops within a row, on any pass: the nodes' (after 100 rows), the
  // edges' (after the nodes' rows and 100 more), the cells' (after all but 100 of the rows).
  const int node_rows = (h - 1 + options.stride_px - 1) / options.stride_px + 1;
  const int all_rows = 4 * node_rows - 2;
  options.threads = 0;
  for (int after : {100, node_rows + 100, all_rows - 100}) {
    std::atomic<int> polls{0};
    options.cancelled = [&polls, after] { return ++polls > after; };
    absl::StatusOr<std::string> given_up = BuildPixelTable(**exact, w, h, options);
    EXPECT_EQ(given_up.status().code(), absl::StatusCode::kCancelled) << after;
    EXPECT_LT(polls.load(), after + 20) << after;
  }
  options.cancelled = nullptr;
  auto keep = std::make_shared<std::string>(std::move(*bytes));
  auto table = CreateTableLocator(keep, reinterpret_cast<const uint8_t*>(keep->data()),
                                  keep->size(), *PixelLocator::Create(*model), w, h);
  ASSERT_TRUE(table.ok()) << table.status();
  std::printf(
      "%lld of %lld cells interpolated (%.1f%%), %lld fine blocks, %.1f%% of the area from the "
      "table, %.1f MB, built in %.2f s\n",
      static_cast<long long>(report.interpolated_cells), static_cast<long long>(report.cells),
      100.0 * report.interpolated_cells / report.cells, static_cast<long long>(report.fine_blocks),
      100 * report.interpolated_area_share, report.bytes / 1e6, report.build_seconds);
  EXPECT_GT(report.interpolated_cells, report.cells / 3);
  // The fine blocks answer some of the rest from the table too. The same table without them is the
  // peer: where it answers by the ray cast (bit for bit), the fine blocks must often interpolate.
  EXPECT_GT(report.fine_blocks, 0);
  EXPECT_GT(report.interpolated_area_share,
            static_cast<double>(report.interpolated_cells) / report.cells + 0.02);
  PixelTableOptions cells_only = options;
  cells_only.fine_blocks = false;
  PixelTableReport cells_report;
  absl::StatusOr<std::string> coarse_bytes =
      BuildPixelTable(**exact, w, h, cells_only, &cells_report);
  ASSERT_TRUE(coarse_bytes.ok()) << coarse_bytes.status();
  auto coarse_keep = std::make_shared<std::string>(std::move(*coarse_bytes));
  auto coarse =
      CreateTableLocator(coarse_keep, reinterpret_cast<const uint8_t*>(coarse_keep->data()),
                         coarse_keep->size(), *PixelLocator::Create(*model), w, h);
  ASSERT_TRUE(coarse.ok()) << coarse.status();
  std::printf("largest checked error kept: %.3f m with fine blocks, %.3f m cells only\n",
              report.max_checked_error_m, cells_report.max_checked_error_m);

  std::mt19937 rng(3);
  std::uniform_int_distribution<int> wu(0, w - 1), wv(0, h - 1);
  std::uniform_real_distribution<double> su(-0.5, w - 0.5), sv(-0.5, h - 0.5);
  for (const bool whole : {true, false}) {
    int ok = 0, over = 0, sigma_off = 0, exact_in_cells_only = 0, fine_answers = 0;
    double worst_ratio = 0, worst_sigma = 0;
    const int n = 200000;
    for (int k = 0; k < n; ++k) {
      const Eigen::Vector2d px =
          whole ? Eigen::Vector2d(wu(rng), wv(rng)) : Eigen::Vector2d(su(rng), sv(rng));
      const PixelLocation e = (*exact)->Locate(px), t = (*table)->Locate(px);
      ASSERT_EQ(e.status, t.status) << px.transpose();
      if (e.status != LocateStatus::kOk) continue;
      ++ok;
      if ((*coarse)->Locate(px).p_lidar_m == e.p_lidar_m) {
        ++exact_in_cells_only;
        fine_answers += t.p_lidar_m != e.p_lidar_m;
      }
      const double se = std::sqrt(e.covariance_lidar_m2.trace());
      const double st = std::sqrt(t.covariance_lidar_m2.trace());
      const double ratio = (e.p_lidar_m - t.p_lidar_m).norm() /
                           std::max(options.max_interpolation_error_m,
                                    options.max_interpolation_error_sigma_share * se);
      worst_ratio = std::max(worst_ratio, ratio);
      worst_sigma = std::max(worst_sigma, std::abs(st / se - 1));
      over += ratio > 1;
      sigma_off += std::abs(st / se - 1) > 0.2;
    }
    std::printf(
        "%s pixels: %d located, %d over the bound (worst %.2f of it), %d with sigma off by "
        "> 20%% (worst %.0f%%); of the %d the cells-only table answers by the ray cast, %d from "
        "fine blocks\n",
        whole ? "whole" : "sub-pixel", ok, over, worst_ratio, sigma_off, 100 * worst_sigma,
        exact_in_cells_only, fine_answers);
    ASSERT_GT(ok, n / 4);
    if (!whole) EXPECT_GT(fine_answers, exact_in_cells_only / 4);
    if (whole) {
      EXPECT_EQ(over, 0);
      EXPECT_EQ(sigma_off, 0);
    } else {
      EXPECT_LT(over, ok / 5000);
      EXPECT_LT(sigma_off, ok / 5000);
      EXPECT_LT(worst_ratio, 3.0);
    }
  }
}

// A pixel on the image's edge that the table locates projects back inside the image: the
// interpolated position is a few hundredths of a pixel off, which must not turn the edge into
// outside_image (WGS84ToPixel promises that a located pixel projects back onto itself).
TEST(PixelTableTest, EdgePixelsProjectBackInside) {
  PixelTableOptions options;
  options.stride_px = 4;
  const Built b = Build(options);
  ASSERT_NE(b.table, nullptr);
  std::vector<Eigen::Vector2d> edge;
  for (double v = 540; v < 1080; v += 3.7) {
    edge.push_back({-0.5, v});
    edge.push_back({1919.4999, v});
  }
  for (double u = -0.5; u < 1920; u += 3.7) edge.push_back({u, 1079.4999});
  int located = 0, inside = 0;
  double worst_px = 0;
  for (const Eigen::Vector2d& px : edge) {
    const PixelLocation at = b.table->Locate(px);
    if (at.status != LocateStatus::kOk) continue;
    ++located;
    const PointProjection back = b.table->Project(at.p_lidar_m);
    inside += back.status == ProjectStatus::kOk;
    worst_px = std::max(worst_px, (back.pixel_px - px).norm());
    // Clamped onto the image: a caller rounding it to an index stays inside.
    EXPECT_TRUE(back.pixel_px.x() >= -0.5 && back.pixel_px.x() < 1919.5 &&
                back.pixel_px.y() >= -0.5 && back.pixel_px.y() < 1079.5)
        << back.pixel_px.transpose();
  }
  std::printf("%d edge pixels located, %d project back inside, worst %.4f px\n", located, inside,
              worst_px);
  EXPECT_GT(located, 300);
  EXPECT_EQ(inside, located);
  EXPECT_LT(worst_px, 0.1);
}

TEST(PixelTableTest, IsFasterThanTheRayCast) {
  const Built b = Build({});
  std::vector<Eigen::Vector2d> px;
  std::mt19937 rng(1);
  std::uniform_real_distribution<double> u(0, 1919), v(600, 1079);  // the road's rows
  for (int k = 0; k < 200000; ++k) px.emplace_back(u(rng), v(rng));
  auto time = [&](const PixelLocator& l) {
    const auto t0 = std::chrono::steady_clock::now();
    double sink = 0;
    for (const Eigen::Vector2d& p : px) sink += l.Locate(p).p_lidar_m.x();
    EXPECT_TRUE(std::isfinite(sink));
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  };
  const double exact_s = time(*b.exact), table_s = time(*b.table);
  std::printf("200k road pixels: ray cast %.3f s, table %.3f s (%.1fx)\n", exact_s, table_s,
              exact_s / table_s);
  // Correctness of the fast path only; the speed figures belong to tests/bench.
  EXPECT_GT(exact_s / table_s, 1.0);
}

TEST(PixelTableTest, RefusesDamagedOrMismatchedBytes) {
  Built b = Build({});
  const MapperModel model = Model();
  const std::string& good = *b.bytes;
  auto create = [&](const std::string& bytes, int w = 1920, int h = 1080) {
    auto keep = std::make_shared<std::string>(bytes);
    return CreateTableLocator(keep, reinterpret_cast<const uint8_t*>(keep->data()), keep->size(),
                              *PixelLocator::Create(model), w, h);
  };
  EXPECT_TRUE(create(good).ok());
  EXPECT_FALSE(create(good.substr(0, good.size() - 1)).ok());
  EXPECT_FALSE(create("RCPT").ok());
  std::string magic = good;
  magic[1] = 'X';
  EXPECT_FALSE(create(magic).ok());
  absl::StatusOr<std::unique_ptr<PixelLocator>> size = create(good, 1280, 720);
  EXPECT_EQ(size.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(size.status().message().find("1920 x 1080"), std::string::npos) << size.status();
  // Every cell marked interpolated, including those over off-road or horizon nodes.
  const size_t cells = static_cast<size_t>(b.report.cells);
  const size_t cells_at = 64 + 40 * static_cast<size_t>(b.report.nodes);
  std::string all = good;
  for (size_t k = 0; k < cells; ++k) {
    const uint32_t one = 1;
    std::memcpy(all.data() + cells_at + 4 * k, &one, 4);
  }
  absl::StatusOr<std::unique_ptr<PixelLocator>> bad = create(all);
  EXPECT_FALSE(bad.ok());
  EXPECT_NE(bad.status().message().find("bad node"), std::string::npos) << bad.status();
  const size_t block_bytes = 40 * 25 + 16;  // stride 4: 25 nodes, 16 sub-cell flags
  // A cell naming a fine block past the last, or one another cell names.
  ASSERT_GT(b.report.fine_blocks, 1);
  size_t first_fine = cells;
  uint32_t flag = 0;
  for (size_t k = 0; k < cells && first_fine == cells; ++k) {
    std::memcpy(&flag, good.data() + cells_at + 4 * k, 4);
    if (flag >= 2) first_fine = k;
  }
  ASSERT_LT(first_fine, cells);
  for (const uint32_t wrong : {static_cast<uint32_t>(2 + b.report.fine_blocks), flag + 1}) {
    std::string damaged = good;
    std::memcpy(damaged.data() + cells_at + 4 * first_fine, &wrong, 4);
    bad = create(damaged);
    EXPECT_FALSE(bad.ok()) << wrong;
    EXPECT_NE(bad.status().message().find("bad flag"), std::string::npos) << bad.status();
  }
  // A block no cell names.
  std::string extra = good + std::string(block_bytes, '\0');
  const uint32_t more = static_cast<uint32_t>(b.report.fine_blocks + 1);
  std::memcpy(extra.data() + 7 * 4, &more, 4);  // the header's fine_blocks
  bad = create(extra);
  EXPECT_FALSE(bad.ok());
  EXPECT_NE(bad.status().message().find("no cell names"), std::string::npos) << bad.status();
  // Every sub-cell of every fine block marked interpolated: some rest on off-road whole pixels.
  std::string subs = good;
  const size_t blocks_at = cells_at + (4 * cells + 7) / 8 * 8;
  ASSERT_EQ(good.size(), blocks_at + block_bytes * b.report.fine_blocks);
  for (int64_t k = 0; k < b.report.fine_blocks; ++k) {
    std::memset(subs.data() + blocks_at + k * block_bytes + 40 * 25, 1, 16);
  }
  bad = create(subs);
  EXPECT_FALSE(bad.ok());
  EXPECT_NE(bad.status().message().find("sub-cell"), std::string::npos) << bad.status();
  PixelTableOptions o;
  o.stride_px = 0;
  EXPECT_FALSE(ValidatePixelTableOptions(o).ok());
  o = PixelTableOptions();
  o.max_interpolation_error_m = -1;
  EXPECT_FALSE(ValidatePixelTableOptions(o).ok());
}

// The table reads the bytes it was given, which the registry maps from a file: a file overwritten
// in place after the load (not through the registry, which writes new files) must not make a
// lookup read outside the table (an acceptance test's random bytes crashed the server). Cell flags
// that name no fine block answer exactly.
TEST(PixelTableTest, CellFlagsOverwrittenAfterTheLoadAnswerExactly) {
  Built b = Build({});
  ASSERT_GT(b.report.fine_blocks, 0);
  const size_t nodes_bytes = 40 * static_cast<size_t>((1920 - 1 + 3) / 4 + 1) *
                             static_cast<size_t>((1080 - 1 + 3) / 4 + 1);
  const size_t cells = static_cast<size_t>((1920 - 1 + 3) / 4) * ((1080 - 1 + 3) / 4);
  ASSERT_GT(b.bytes->size(), 64 + nodes_bytes + 4 * cells);
  std::memset(b.bytes->data() + 64 + nodes_bytes, 0xFF, 4 * cells);
  int compared = 0;
  for (double v = 0; v < 1080; v += 7.3) {
    for (double u = 0; u < 1920; u += 7.3) {
      const PixelLocation t = b.table->Locate({u, v});
      const PixelLocation e = b.exact->Locate({u, v});
      ASSERT_EQ(t.status, e.status) << u << " " << v;
      if (e.status == LocateStatus::kOk) {
        ASSERT_EQ(t.p_lidar_m, e.p_lidar_m) << u << " " << v;
        ++compared;
      }
    }
  }
  EXPECT_GT(compared, 1000);
}

// Tables stored before the fine blocks (format 1: one byte per cell) still load and answer as they
// did: their interpolated cells from the table, the rest by the ray cast.
TEST(PixelTableTest, LoadsFormatOneTables) {
  PixelTableOptions options;
  options.fine_blocks = false;
  const Built b = Build(options);
  const std::string& two = *b.bytes;
  const size_t cells = static_cast<size_t>(b.report.cells);
  const size_t cells_at = 64 + 40 * static_cast<size_t>(b.report.nodes);
  ASSERT_EQ(two.size(), cells_at + (4 * cells + 7) / 8 * 8);  // no fine blocks
  std::string one = two.substr(0, cells_at);
  const uint32_t format = 1;
  std::memcpy(one.data() + 4, &format, 4);
  for (size_t k = 0; k < cells; ++k) {
    uint32_t flag;
    std::memcpy(&flag, two.data() + cells_at + 4 * k, 4);
    ASSERT_LE(flag, 1u);
    one.push_back(static_cast<char>(flag));
  }
  auto keep = std::make_shared<std::string>(one);
  auto table = CreateTableLocator(keep, reinterpret_cast<const uint8_t*>(keep->data()),
                                  keep->size(), *PixelLocator::Create(Model()), 1920, 1080);
  ASSERT_TRUE(table.ok()) << table.status();
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> u(-0.5, 1919.5), v(-0.5, 1079.5);
  int ok = 0;
  for (int k = 0; k < 20000; ++k) {
    const Eigen::Vector2d px(u(rng), v(rng));
    const PixelLocation a = b.table->Locate(px), c = (*table)->Locate(px);
    ASSERT_EQ(a.status, c.status);
    if (a.status != LocateStatus::kOk) continue;
    ++ok;
    EXPECT_EQ(a.p_lidar_m, c.p_lidar_m) << px.transpose();
  }
  EXPECT_GT(ok, 5000);
}

}  // namespace
}  // namespace roadcalib
