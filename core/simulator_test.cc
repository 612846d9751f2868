#include "core/simulator.h"

#include <yaml-cpp/yaml.h>

#include <Eigen/Eigenvalues>
#include <GeographicLib/LocalCartesian.hpp>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <initializer_list>
#include <map>
#include <random>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include "core/pointcloud_io.h"
#include "gtest/gtest.h"
#include "opencv2/calib3d.hpp"
#include "opencv2/core.hpp"

// The checks here are independent of the simulator's own code: projections through OpenCV's
// cv::projectPoints, geodesy through GeographicLib, the scan read back through rc_pointcloud_io
// (PCL), YAML through yaml-cpp and cv::FileStorage.

namespace roadcalib {
namespace {

namespace fs = std::filesystem;

// A fresh folder under the test temp dir.
std::string TempDir(const std::string& name) {
  const char* env = std::getenv("TEST_TMPDIR");
  const fs::path base = env != nullptr ? fs::path(env) : fs::temp_directory_path();
  const fs::path dir = base / ("roadcalib_simulator_test_" + name);
  fs::remove_all(dir);
  return dir.string();
}

std::string ReadAll(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

// Expects each of the files (paths relative to the two site folders) to be the same in both.
void ExpectSameFiles(const std::string& a, const std::string& b,
                     std::initializer_list<const char*> files) {
  for (const char* f : files) EXPECT_EQ(ReadAll(fs::path(a) / f), ReadAll(fs::path(b) / f)) << f;
}

// A quick site (16 beams, 20 queries) written twice, the second time after `change` edited its
// options: for checks that an option moves only what it should. options are the second's.
struct SitePair {
  std::string a, b;
  SimulatorOptions options;
  bool ok = false;
};
SitePair WriteQuickSitePair(const std::string& name,
                            const std::function<void(SimulatorOptions*)>& change) {
  SitePair p;
  p.options.lidar_beams = 16;
  p.options.num_queries = 20;
  p.a = TempDir(name + "_a");
  p.b = TempDir(name + "_b");
  const absl::Status first = WriteSimulatedSite(p.options, p.a);
  change(&p.options);
  const absl::Status second = WriteSimulatedSite(p.options, p.b);
  EXPECT_TRUE(first.ok()) << first;
  EXPECT_TRUE(second.ok()) << second;
  p.ok = first.ok() && second.ok();
  return p;
}

// A CSV as a header and rows of named fields.
struct Csv {
  std::vector<std::string> header;
  std::vector<std::map<std::string, std::string>> rows;
  double Num(size_t row, const std::string& key) const { return std::stod(rows[row].at(key)); }
};

std::vector<std::string> Split(const std::string& line) {
  std::vector<std::string> out;
  std::stringstream ss(line);
  std::string field;
  while (std::getline(ss, field, ',')) out.push_back(field);
  if (!line.empty() && line.back() == ',') out.push_back("");
  return out;
}

Csv ReadCsv(const fs::path& path) {
  Csv csv;
  std::ifstream in(path);
  std::string line;
  if (!std::getline(in, line)) return csv;
  csv.header = Split(line);
  while (std::getline(in, line)) {
    if (line.empty() || line[0] == '#') continue;
    const std::vector<std::string> fields = Split(line);
    std::map<std::string, std::string> row;
    for (size_t i = 0; i < csv.header.size() && i < fields.size(); ++i) {
      row[csv.header[i]] = fields[i];
    }
    csv.rows.push_back(row);
  }
  return csv;
}

Eigen::Matrix4d Matrix(const YAML::Node& node) {
  Eigen::Matrix4d m;
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c) m(r, c) = node[r][c].as<double>();
  }
  return m;
}

// The truth, read back from the files.
struct Truth {
  Eigen::Matrix4d T_camera_lidar, T_enu_lidar, T_enu_camera;
  cv::Matx33d K;
  std::vector<double> distortion;
  int width = 0, height = 0;
  std::vector<std::string> wrong;
  GeodeticPoint origin;
};

Truth ReadTruth(const std::string& dir) {
  const YAML::Node t = YAML::LoadFile(dir + "/ground_truth/truth.yaml");
  Truth truth;
  truth.T_camera_lidar = Matrix(t["T_camera_lidar"]);
  truth.T_enu_lidar = Matrix(t["T_enu_lidar"]);
  truth.T_enu_camera = Matrix(t["T_enu_camera"]);
  for (int i = 0; i < 9; ++i) truth.K.val[i] = t["intrinsics"]["camera_matrix"][i].as<double>();
  for (const YAML::Node& v : t["intrinsics"]["distortion_coefficients"]) {
    truth.distortion.push_back(v.as<double>());
  }
  truth.width = t["intrinsics"]["image_width"].as<int>();
  truth.height = t["intrinsics"]["image_height"].as<int>();
  for (const YAML::Node& v : t["wrong_cone_associations"])
    truth.wrong.push_back(v.as<std::string>());
  truth.origin.lat_deg = t["origin"]["lat"].as<double>();
  truth.origin.lon_deg = t["origin"]["lon"].as<double>();
  truth.origin.alt_m = t["origin"]["h"].as<double>();
  return truth;
}

// OpenCV's projection of LiDAR-frame points through the truth.
std::vector<cv::Point2d> ProjectLidarPoints(const Truth& truth,
                                            const std::vector<Eigen::Vector3d>& p_lidar) {
  std::vector<cv::Point3d> p_camera;
  for (const Eigen::Vector3d& p : p_lidar) {
    const Eigen::Vector3d q = (truth.T_camera_lidar * p.homogeneous()).head<3>();
    p_camera.emplace_back(q.x(), q.y(), q.z());
  }
  std::vector<cv::Point2d> px;
  cv::projectPoints(p_camera, cv::Vec3d(0, 0, 0), cv::Vec3d(0, 0, 0), truth.K, truth.distortion,
                    px);
  return px;
}

bool InsideImage(const Truth& truth, double u, double v) {
  return u >= -0.5 && u < truth.width - 0.5 && v >= -0.5 && v < truth.height - 0.5;
}

// One default site, generated once for the tests that only read it.
class DefaultSiteTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new std::string(TempDir("default"));
    const auto start = std::chrono::steady_clock::now();
    status_ = new absl::Status(WriteSimulatedSite(SimulatorOptions(), *dir_, &summary_));
    seconds_ = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  }
  static void TearDownTestSuite() {
    fs::remove_all(*dir_);
    delete dir_;
    delete status_;
  }
  void SetUp() override { ASSERT_TRUE(status_->ok()) << *status_; }

  static std::string* dir_;
  static absl::Status* status_;
  static SimulatedSiteSummary summary_;
  static double seconds_;
};
std::string* DefaultSiteTest::dir_ = nullptr;
absl::Status* DefaultSiteTest::status_ = nullptr;
SimulatedSiteSummary DefaultSiteTest::summary_;
double DefaultSiteTest::seconds_ = 0;

TEST_F(DefaultSiteTest, IsFastAndPlausible) {
  // About half a second optimised on one free core; the bound leaves room for Debug builds and
  // sanitizers on a loaded machine.
  EXPECT_LT(seconds_, 15.0);
  std::printf("WriteSimulatedSite(defaults): %.2f s, %.2f MB, %lld points\n", seconds_,
              summary_.bytes_written / 1e6, static_cast<long long>(summary_.lidar_points));
  EXPECT_GE(summary_.camera_height_m, 6);
  EXPECT_LE(summary_.camera_height_m, 9);
  EXPECT_GE(summary_.lidar_height_m, 5);
  EXPECT_LE(summary_.lidar_height_m, 8);
  EXPECT_GE(summary_.camera_lidar_distance_m, 5);
  EXPECT_LE(summary_.camera_lidar_distance_m, 16);
  EXPECT_GE(summary_.camera_pitch_deg, 8);
  EXPECT_LE(summary_.camera_pitch_deg, 20);
  EXPECT_EQ(summary_.cones, 24);
  EXPECT_EQ(summary_.wrong_associations, 1);
  EXPECT_EQ(summary_.control_points, 6);
  EXPECT_LT(summary_.bytes_written, 8'000'000);
  EXPECT_GT(summary_.lidar_points, 50'000);
}

TEST_F(DefaultSiteTest, FilesFollowTheBundleFormat) {
  const fs::path d(*dir_);
  for (const char* f :
       {"site.yaml", "cameras/cam-1/intrinsics.yaml", "lidars/lidar-1/road.pcd",
        "lidars/lidar-1/control_points.csv", "pairs/cam-1__lidar-1/cones.csv", "queries/cam-1.csv",
        "ground_truth/queries_truth.csv", "ground_truth/truth.yaml", "ground_truth/cones_truth.csv",
        "ground_truth/control_points_truth.csv"}) {
    EXPECT_TRUE(fs::is_regular_file(d / f)) << f;
  }
  EXPECT_FALSE(fs::exists(d / "cameras/cam-1/checkerboard"));

  const YAML::Node site = YAML::LoadFile((d / "site.yaml").string());
  EXPECT_EQ(site["format"].as<int>(), 1);
  EXPECT_EQ(site["site_id"].as<std::string>(), "sim-0001");
  EXPECT_NEAR(site["origin"]["lat"].as<double>(), 48.2378, 1e-12);
  EXPECT_NEAR(site["origin"]["lon"].as<double>(), 11.6374, 1e-12);
  EXPECT_NEAR(site["origin"]["h"].as<double>(), 540.0, 1e-9);
  ASSERT_EQ(site["cameras"].size(), 1u);
  EXPECT_EQ(site["cameras"][0]["id"].as<std::string>(), "cam-1");
  EXPECT_EQ(site["cameras"][0]["lidar"].as<std::string>(), "lidar-1");
  ASSERT_EQ(site["lidars"].size(), 1u);
  EXPECT_EQ(site["lidars"][0]["id"].as<std::string>(), "lidar-1");

  const Truth truth = ReadTruth(*dir_);
  cv::FileStorage intr((d / "cameras/cam-1/intrinsics.yaml").string(), cv::FileStorage::READ);
  ASSERT_TRUE(intr.isOpened());
  EXPECT_EQ(static_cast<int>(intr["image_width"]), 1920);
  EXPECT_EQ(static_cast<int>(intr["image_height"]), 1080);
  cv::Mat K, D;
  intr["camera_matrix"] >> K;
  intr["distortion_coefficients"] >> D;
  ASSERT_EQ(K.rows, 3);
  ASSERT_EQ(K.cols, 3);
  ASSERT_EQ(D.rows, 1);
  ASSERT_EQ(D.cols, 5);
  for (int i = 0; i < 9; ++i) EXPECT_NEAR(K.at<double>(i / 3, i % 3), truth.K.val[i], 1e-9);
  for (int i = 0; i < 5; ++i) EXPECT_NEAR(D.at<double>(0, i), truth.distortion[i], 1e-12);
  // A wide lens: fx 0.55-0.75 of the width.
  EXPECT_GT(truth.K(0, 0), 0.55 * 1920);
  EXPECT_LT(truth.K(0, 0), 0.75 * 1920);

  EXPECT_EQ(ReadCsv(d / "pairs/cam-1__lidar-1/cones.csv").header,
            (std::vector<std::string>{"id", "x", "y", "z", "u", "v"}));
  EXPECT_EQ(
      ReadCsv(d / "lidars/lidar-1/control_points.csv").header,
      (std::vector<std::string>{"id", "x", "y", "z", "lat", "lon", "alt", "sigma_h", "sigma_v"}));
  EXPECT_EQ(ReadCsv(d / "queries/cam-1.csv").header, (std::vector<std::string>{"id", "u", "v"}));
  const std::vector<std::string> qt = ReadCsv(d / "ground_truth/queries_truth.csv").header;
  ASSERT_GE(qt.size(), 11u);
  EXPECT_EQ(std::vector<std::string>(qt.begin(), qt.begin() + 11),
            (std::vector<std::string>{"id", "u", "v", "lat", "lon", "alt", "x_lidar", "y_lidar",
                                      "z_lidar", "range_m", "surface"}));
  // Latitude and longitude with >= 10 decimals.
  const Csv cps = ReadCsv(d / "lidars/lidar-1/control_points.csv");
  ASSERT_FALSE(cps.rows.empty());
  const std::string lat = cps.rows[0].at("lat");
  EXPECT_GE(lat.size() - lat.find('.') - 1, 10u) << lat;
}

TEST_F(DefaultSiteTest, ScanReadsBackAndLiesOnTheWorld) {
  ReadCloudStats stats;
  absl::StatusOr<PointCloud> cloud = ReadPcd(*dir_ + "/lidars/lidar-1/road.pcd", &stats);
  ASSERT_TRUE(cloud.ok()) << cloud.status();
  EXPECT_TRUE(stats.has_intensity);
  EXPECT_EQ(stats.non_finite_dropped, 0);
  EXPECT_EQ(static_cast<int64_t>(cloud->size()), summary_.lidar_points);
  const Truth truth = ReadTruth(*dir_);

  // Most returns are ground; those must lie on the true surface to within the range noise.
  std::vector<Eigen::Vector2d> en;
  std::vector<double> up;
  double max_range = 0;
  for (size_t i = 0; i < cloud->size(); i += 7) {
    const PointXYZI& p = (*cloud)[i];
    const Eigen::Vector3d q(p.x, p.y, p.z);
    max_range = std::max(max_range, q.norm());
    const Eigen::Vector3d e = (truth.T_enu_lidar * q.homogeneous()).head<3>();
    en.push_back(e.head<2>());
    up.push_back(e.z());
    EXPECT_GE(p.intensity, 0);
    EXPECT_LE(p.intensity, 255);
  }
  EXPECT_LE(max_range, 200.5);
  absl::StatusOr<std::vector<SimulatedGroundPoint>> ground =
      SimulatedGround(SimulatorOptions(), en);
  ASSERT_TRUE(ground.ok()) << ground.status();
  int on_ground = 0, carriageway = 0;
  for (size_t i = 0; i < en.size(); ++i) {
    // Range noise is 2 cm along the ray; kerb faces sit between two levels.
    if (std::abs(up[i] - (*ground)[i].up_m) < 0.1) {
      ++on_ground;
      if ((*ground)[i].surface == "carriageway") ++carriageway;
    }
  }
  EXPECT_GT(on_ground, 0.8 * en.size());
  EXPECT_GT(carriageway, 0.1 * en.size());
}

TEST_F(DefaultSiteTest, ConesReprojectUnderTheTruthWithinTheirNoise) {
  const Truth truth = ReadTruth(*dir_);
  const Csv cones = ReadCsv(*dir_ + "/pairs/cam-1__lidar-1/cones.csv");
  const Csv exact = ReadCsv(*dir_ + "/ground_truth/cones_truth.csv");
  ASSERT_EQ(cones.rows.size(), 24u);
  ASSERT_EQ(exact.rows.size(), 24u);
  std::vector<Eigen::Vector3d> measured, truth_points;
  for (size_t i = 0; i < cones.rows.size(); ++i) {
    measured.emplace_back(cones.Num(i, "x"), cones.Num(i, "y"), cones.Num(i, "z"));
    truth_points.emplace_back(exact.Num(i, "x"), exact.Num(i, "y"), exact.Num(i, "z"));
  }
  const std::vector<cv::Point2d> px_exact = ProjectLidarPoints(truth, truth_points);
  const std::vector<cv::Point2d> px_measured = ProjectLidarPoints(truth, measured);
  double sum_px2 = 0, sum_m2 = 0;
  int clean = 0;
  std::vector<std::string> wrong_found;
  for (size_t i = 0; i < cones.rows.size(); ++i) {
    const std::string& id = cones.rows[i].at("id");
    ASSERT_EQ(exact.rows[i].at("id"), id);
    // The exact point projects onto the exact pixel.
    EXPECT_NEAR(px_exact[i].x, exact.Num(i, "u"), 1e-4) << id;
    EXPECT_NEAR(px_exact[i].y, exact.Num(i, "v"), 1e-4) << id;
    EXPECT_TRUE(InsideImage(truth, px_exact[i].x, px_exact[i].y)) << id;
    const Eigen::Vector3d p_camera =
        (truth.T_camera_lidar * truth_points[i].homogeneous()).head<3>();
    EXPECT_GE(p_camera.norm(), 5) << id;
    EXPECT_LE(p_camera.norm(), 80) << id;
    const double du = cones.Num(i, "u") - px_measured[i].x,
                 dv = cones.Num(i, "v") - px_measured[i].y;
    const double err = std::hypot(du, dv);
    // Expected spread: pixel noise plus the LiDAR noise seen from the camera.
    const double sigma = std::hypot(0.9, truth.K(0, 0) * 0.025 / p_camera.z());
    if (exact.rows[i].at("wrong") == "1") {
      wrong_found.push_back(id);
      EXPECT_GT(err, 40) << id;
      continue;
    }
    EXPECT_LT(err, 5 * sigma) << id;
    ++clean;
    sum_px2 += std::pow(cones.Num(i, "u") - exact.Num(i, "u"), 2) +
               std::pow(cones.Num(i, "v") - exact.Num(i, "v"), 2);
    sum_m2 += (measured[i] - truth_points[i]).squaredNorm();
  }
  EXPECT_EQ(wrong_found, truth.wrong);
  ASSERT_EQ(truth.wrong.size(), 1u);
  // Per-axis RMS of the noise, near the configured sigmas.
  const double rms_px = std::sqrt(sum_px2 / (2 * clean)), rms_m = std::sqrt(sum_m2 / (3 * clean));
  EXPECT_GT(rms_px, 0.5);
  EXPECT_LT(rms_px, 1.4);
  EXPECT_GT(rms_m, 0.015);
  EXPECT_LT(rms_m, 0.035);
}

TEST_F(DefaultSiteTest, QueriesProjectBackAndLieOnTheVisibleSurface) {
  const Truth truth = ReadTruth(*dir_);
  const Csv queries = ReadCsv(*dir_ + "/queries/cam-1.csv");
  const Csv t = ReadCsv(*dir_ + "/ground_truth/queries_truth.csv");
  ASSERT_EQ(queries.rows.size(), t.rows.size());
  EXPECT_GE(t.rows.size(), 0.8 * 400);
  EXPECT_LE(t.rows.size(), 400u);
  const GeographicLib::LocalCartesian local(truth.origin.lat_deg, truth.origin.lon_deg,
                                            truth.origin.alt_m);
  const Eigen::Matrix4d T_lidar_enu = truth.T_enu_lidar.inverse();
  std::vector<Eigen::Vector3d> p_lidar;
  std::vector<Eigen::Vector2d> en;
  int sidewalk = 0, near = 0, far = 0;
  for (size_t i = 0; i < t.rows.size(); ++i) {
    EXPECT_EQ(queries.rows[i].at("id"), t.rows[i].at("id"));
    EXPECT_EQ(queries.rows[i].at("u"), t.rows[i].at("u"));
    EXPECT_EQ(queries.rows[i].at("v"), t.rows[i].at("v"));
    p_lidar.emplace_back(t.Num(i, "x_lidar"), t.Num(i, "y_lidar"), t.Num(i, "z_lidar"));
    const double range = t.Num(i, "range_m");
    EXPECT_NEAR(range, p_lidar.back().norm(), 1e-3);
    EXPECT_GE(range, 5);
    EXPECT_LE(range, 100);
    near += range < 30;
    far += range > 60;
    const std::string& surface = t.rows[i].at("surface");
    EXPECT_TRUE(surface == "carriageway" || surface == "sidewalk") << surface;
    sidewalk += surface == "sidewalk";
    // WGS84 and the LiDAR-frame point are the same point.
    double e, n, u;
    local.Forward(t.Num(i, "lat"), t.Num(i, "lon"), t.Num(i, "alt"), e, n, u);
    const Eigen::Vector3d p_enu(e, n, u);
    const Eigen::Vector3d from_lidar = (truth.T_enu_lidar * p_lidar.back().homogeneous()).head<3>();
    EXPECT_LT((p_enu - from_lidar).norm(), 1e-4) << t.rows[i].at("id");
    EXPECT_LT((p_enu - Eigen::Vector3d(t.Num(i, "e"), t.Num(i, "n"), t.Num(i, "up"))).norm(), 1e-4);
    EXPECT_LT(((T_lidar_enu * p_enu.homogeneous()).head<3>() - p_lidar.back()).norm(), 1e-4);
    en.push_back(p_enu.head<2>());
  }
  EXPECT_GT(sidewalk, 0);
  EXPECT_LT(sidewalk, 0.2 * t.rows.size());
  EXPECT_GT(near, 20);
  EXPECT_GT(far, 20);

  // The truth points project back to their pixels, inside the image.
  const std::vector<cv::Point2d> px = ProjectLidarPoints(truth, p_lidar);
  for (size_t i = 0; i < px.size(); ++i) {
    EXPECT_NEAR(px[i].x, t.Num(i, "u"), 0.01) << t.rows[i].at("id");
    EXPECT_NEAR(px[i].y, t.Num(i, "v"), 0.01) << t.rows[i].at("id");
    EXPECT_TRUE(InsideImage(truth, px[i].x, px[i].y));
  }

  // On the true surface, of the stated class.
  absl::StatusOr<std::vector<SimulatedGroundPoint>> ground =
      SimulatedGround(SimulatorOptions(), en);
  ASSERT_TRUE(ground.ok()) << ground.status();
  for (size_t i = 0; i < en.size(); ++i) {
    EXPECT_NEAR((*ground)[i].up_m, t.Num(i, "up"), 1e-5) << t.rows[i].at("id");
    EXPECT_EQ((*ground)[i].surface, t.rows[i].at("surface")) << t.rows[i].at("id");
  }
}

TEST_F(DefaultSiteTest, ControlPointsRoundTripThroughTheTruthWithinSurveyNoise) {
  const Truth truth = ReadTruth(*dir_);
  const Csv cps = ReadCsv(*dir_ + "/lidars/lidar-1/control_points.csv");
  const Csv exact = ReadCsv(*dir_ + "/ground_truth/control_points_truth.csv");
  ASSERT_EQ(cps.rows.size(), 6u);
  ASSERT_EQ(exact.rows.size(), 6u);
  const GeographicLib::LocalCartesian local(truth.origin.lat_deg, truth.origin.lon_deg,
                                            truth.origin.alt_m);
  std::vector<Eigen::Vector3d> enu;
  for (size_t i = 0; i < cps.rows.size(); ++i) {
    double e, n, u;
    local.Forward(cps.Num(i, "lat"), cps.Num(i, "lon"), cps.Num(i, "alt"), e, n, u);
    const Eigen::Vector3d p_lidar(cps.Num(i, "x"), cps.Num(i, "y"), cps.Num(i, "z"));
    const Eigen::Vector3d from_lidar = (truth.T_enu_lidar * p_lidar.homogeneous()).head<3>();
    const Eigen::Vector3d d = Eigen::Vector3d(e, n, u) - from_lidar;
    // Survey 1 cm (1.5 cm vertical) and the 1.5 cm LiDAR pick: 5 sigma.
    EXPECT_LT(d.head<2>().norm(), 5 * std::hypot(0.01, 0.015) * std::sqrt(2.0)) << i;
    EXPECT_LT(std::abs(d.z()), 5 * std::hypot(0.015, 0.015)) << i;
    EXPECT_GT(d.norm(), 1e-5) << "noise expected";
    EXPECT_NEAR(cps.Num(i, "sigma_h"), 0.01, 1e-9);
    EXPECT_NEAR(cps.Num(i, "sigma_v"), 0.015, 1e-9);
    // The exact truth round-trips exactly.
    local.Forward(exact.Num(i, "lat"), exact.Num(i, "lon"), exact.Num(i, "alt"), e, n, u);
    const Eigen::Vector3d exact_lidar(exact.Num(i, "x"), exact.Num(i, "y"), exact.Num(i, "z"));
    EXPECT_LT((Eigen::Vector3d(e, n, u) - (truth.T_enu_lidar * exact_lidar.homogeneous()).head<3>())
                  .norm(),
              1e-5);
    EXPECT_LE(exact_lidar.norm(), 80);
    enu.emplace_back(e, n, u);
  }
  // Spread around the crossing: far from collinear.
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (const Eigen::Vector3d& p : enu) mean += p / enu.size();
  Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
  for (const Eigen::Vector3d& p : enu) cov += (p - mean) * (p - mean).transpose();
  const Eigen::Vector3d ev = Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d>(cov).eigenvalues();
  EXPECT_GT(std::sqrt(ev(1) / enu.size()), 5.0);  // second axis spread > 5 m
}

TEST_F(DefaultSiteTest, TruthTransformsAreConsistentRigidMotions) {
  const Truth truth = ReadTruth(*dir_);
  const Eigen::Matrix4d T_camera_enu = truth.T_enu_camera.inverse();
  EXPECT_LT((T_camera_enu * truth.T_enu_lidar - truth.T_camera_lidar).norm(), 1e-9);
  for (const Eigen::Matrix4d& T : {truth.T_camera_lidar, truth.T_enu_lidar, truth.T_enu_camera}) {
    const Eigen::Matrix3d R = T.topLeftCorner<3, 3>();
    EXPECT_LT((R.transpose() * R - Eigen::Matrix3d::Identity()).norm(), 1e-9);
    EXPECT_NEAR(R.determinant(), 1, 1e-9);
    EXPECT_EQ(T.row(3), Eigen::RowVector4d(0, 0, 0, 1));
  }
  // The camera looks down (OpenCV z forward): its optical axis dips 8-20 degrees.
  const double dip = -std::asin(truth.T_enu_camera(2, 2)) * 180 / M_PI;
  EXPECT_GE(dip, 8 - 1e-9);
  EXPECT_LE(dip, 20 + 1e-9);
}

TEST(SimulatorTest, SameSeedSameFilesOtherSeedOtherSite) {
  SimulatorOptions options;
  options.lidar_beams = 16;  // keep the three runs quick
  options.num_queries = 60;
  const std::string a = TempDir("seed_a"), b = TempDir("seed_b"), c = TempDir("seed_c");
  ASSERT_TRUE(WriteSimulatedSite(options, a).ok());
  ASSERT_TRUE(WriteSimulatedSite(options, b).ok());
  options.seed = 2;
  ASSERT_TRUE(WriteSimulatedSite(options, c).ok());
  int files = 0;
  for (const fs::directory_entry& entry : fs::recursive_directory_iterator(a)) {
    if (!entry.is_regular_file()) continue;
    const fs::path rel = fs::relative(entry.path(), a);
    ++files;
    EXPECT_EQ(ReadAll(entry.path()), ReadAll(fs::path(b) / rel)) << rel;
  }
  EXPECT_EQ(files, 10);
  for (const char* f : {"lidars/lidar-1/road.pcd", "ground_truth/truth.yaml",
                        "pairs/cam-1__lidar-1/cones.csv", "queries/cam-1.csv"}) {
    EXPECT_NE(ReadAll(fs::path(a) / f), ReadAll(fs::path(c) / f)) << f;
  }
  for (const std::string& d : {a, b, c}) fs::remove_all(d);
}

// A noise-free scan of `options` (16 beams, one frame) in ENU: each return's east-north and its
// height; and the share of them within a millimetre of the simulator's true ground (the rest hit
// vehicles, poles, bushes and kerb faces). The site is written to `dir` and stays there.
struct EnuScan {
  std::vector<Eigen::Vector2d> en;
  std::vector<double> up;
  double on_ground = 0;
  Truth truth;
};
void NoiseFreeScanInEnu(SimulatorOptions options, const std::string& dir, EnuScan* out) {
  options.lidar_beams = 16;
  options.lidar_frames = 1;
  options.lidar_range_noise_m = 0;
  options.num_queries = 10;
  ASSERT_TRUE(WriteSimulatedSite(options, dir).ok());
  absl::StatusOr<PointCloud> cloud = ReadPcd(dir + "/lidars/lidar-1/road.pcd");
  ASSERT_TRUE(cloud.ok()) << cloud.status();
  out->truth = ReadTruth(dir);
  for (const PointXYZI& p : *cloud) {
    const Eigen::Vector3d e =
        (out->truth.T_enu_lidar * Eigen::Vector3d(p.x, p.y, p.z).homogeneous()).head<3>();
    out->en.push_back(e.head<2>());
    out->up.push_back(e.z());
  }
  absl::StatusOr<std::vector<SimulatedGroundPoint>> ground = SimulatedGround(options, out->en);
  ASSERT_TRUE(ground.ok()) << ground.status();
  int exact = 0;
  for (size_t i = 0; i < out->en.size(); ++i) {
    exact += std::abs(out->up[i] - (*ground)[i].up_m) < 1e-3;
  }
  out->on_ground = static_cast<double>(exact) / std::max<size_t>(1, out->en.size());
}

TEST(SimulatorTest, NoiseFreeScanHitsTheSurfaceToAMillimetre) {
  const std::string dir = TempDir("noise_free");
  EnuScan scan;
  ASSERT_NO_FATAL_FAILURE(NoiseFreeScanInEnu(SimulatorOptions(), dir, &scan));
  EXPECT_GT(scan.on_ground, 0.85);
  fs::remove_all(dir);
}

// A non-repetitive LiDAR: as many returns as the spinning one's, on the same ground and over the
// same elevations, but no rings: its returns' elevations take thousands of values, not one a beam.
TEST(SimulatorTest, ANonRepetitiveLidarScansTheSameGroundWithoutRings) {
  SimulatorOptions options;
  options.lidar_pattern = LidarPattern::kNonRepetitive;
  const std::string dir = TempDir("non_repetitive");
  EnuScan scan;
  ASSERT_NO_FATAL_FAILURE(NoiseFreeScanInEnu(options, dir, &scan));
  EXPECT_GT(scan.on_ground, 0.85);
  EXPECT_NE(ReadAll(dir + "/ground_truth/truth.yaml").find("lidar_pattern: non_repetitive"),
            std::string::npos);

  const SitePair p = WriteQuickSitePair(
      "pattern", [](SimulatorOptions* o) { o->lidar_pattern = LidarPattern::kNonRepetitive; });
  ASSERT_TRUE(p.ok);
  // The world, the cones and the control points do not depend on the scan pattern.
  ExpectSameFiles(p.a, p.b,
                  {"pairs/cam-1__lidar-1/cones.csv", "lidars/lidar-1/control_points.csv"});
  absl::StatusOr<PointCloud> spinning = ReadPcd(p.a + "/lidars/lidar-1/road.pcd");
  absl::StatusOr<PointCloud> scattered = ReadPcd(p.b + "/lidars/lidar-1/road.pcd");
  ASSERT_TRUE(spinning.ok() && scattered.ok());
  const auto elevations = [](const PointCloud& cloud, double* lo, double* hi) {
    std::set<int64_t> bins;  // 0.01 degree bins
    *lo = 90, *hi = -90;
    for (const PointXYZI& q : cloud) {
      const double el = std::atan2(q.z, std::hypot(q.x, q.y)) * 180 / M_PI;
      *lo = std::min(*lo, el), *hi = std::max(*hi, el);
      bins.insert(std::llround(el * 100));
    }
    return bins.size();
  };
  double lo_a, hi_a, lo_b, hi_b;
  const size_t rings = elevations(*spinning, &lo_a, &hi_a);
  const size_t bins = elevations(*scattered, &lo_b, &hi_b);
  EXPECT_LE(rings, 2u * 16);  // float rounding may split a beam over two bins
  EXPECT_GT(bins, 1000u);
  // The beams span -25..+15 degrees; the lowest ones all meet the ground by the pole.
  EXPECT_NEAR(lo_a, -25, 0.01);
  EXPECT_GT(lo_b, -25.01);
  EXPECT_LT(lo_b, -24.5);
  EXPECT_LT(hi_b, 15.01);
  EXPECT_NEAR(static_cast<double>(scattered->size()) / spinning->size(), 1.0, 0.15);
  fs::remove_all(dir);
  fs::remove_all(p.a);
  fs::remove_all(p.b);
}

TEST(SimulatorTest, AVerticalCurveBendsTheGroundAndTheScanFollowsIt) {
  // The ground of a crest (R > 0) or a sag (R < 0) is the planar world's minus |p - c|^2 / (2 R):
  // its second difference along any step e is -|e|^2 / R everywhere, classes unchanged.
  std::vector<Eigen::Vector2d> en;
  const Eigen::Vector2d e(7, -4);
  for (const Eigen::Vector2d& p : {Eigen::Vector2d(0, 0), Eigen::Vector2d(35, 12),
                                   Eigen::Vector2d(-60, 48), Eigen::Vector2d(80, -75)}) {
    for (double k : {-1.0, 0.0, 1.0}) en.push_back(p + k * e);
  }
  SimulatorOptions planar;
  absl::StatusOr<std::vector<SimulatedGroundPoint>> flat = SimulatedGround(planar, en);
  ASSERT_TRUE(flat.ok()) << flat.status();
  for (double radius : {1500.0, -1000.0}) {
    SimulatorOptions curved;
    curved.vertical_curve_radius_m = radius;
    absl::StatusOr<std::vector<SimulatedGroundPoint>> bent = SimulatedGround(curved, en);
    ASSERT_TRUE(bent.ok()) << bent.status();
    for (size_t i = 0; i < en.size(); i += 3) {
      double second = 0;
      for (int k = 0; k < 3; ++k) {
        const double d = (*bent)[i + k].up_m - (*flat)[i + k].up_m;
        second += (k == 1 ? -2 : 1) * d;
        EXPECT_EQ((*bent)[i + k].surface, (*flat)[i + k].surface);
      }
      EXPECT_NEAR(second, -e.squaredNorm() / radius, 1e-9) << "R " << radius << " at " << i;
    }
  }
  // The simulator's ray caster keeps to the bent ground: a noise-free scan of the steepest bowl
  // allowed, out to the longest range, lies on it, and every ray's path to its hit stays above the
  // ground (the hit is the ray's first crossing, not one beyond a stretch under the ground).
  SimulatorOptions options;
  options.vertical_curve_radius_m = -1000;
  options.lidar_max_range_m = 500;
  const std::string dir = TempDir("bowl");
  EnuScan scan;
  ASSERT_NO_FATAL_FAILURE(NoiseFreeScanInEnu(options, dir, &scan));
  EXPECT_GT(scan.on_ground, 0.85);
  const std::vector<Eigen::Vector2d>& hit_en = scan.en;
  const std::vector<double>& up = scan.up;
  const Eigen::Vector3d origin = scan.truth.T_enu_lidar.col(3).head<3>();
  std::vector<Eigen::Vector2d> path_en;
  std::vector<double> path_up;
  for (size_t i = 0; i < hit_en.size(); i += 7) {
    const Eigen::Vector3d hit(hit_en[i].x(), hit_en[i].y(), up[i]);
    const double length = (hit - origin).norm();
    for (double s = 0.5; s < length - 0.1; s += 0.5) {
      const Eigen::Vector3d p = origin + (s / length) * (hit - origin);
      path_en.push_back(p.head<2>());
      path_up.push_back(p.z());
    }
  }
  absl::StatusOr<std::vector<SimulatedGroundPoint>> below = SimulatedGround(options, path_en);
  ASSERT_TRUE(below.ok()) << below.status();
  int under = 0;
  for (size_t i = 0; i < path_en.size(); ++i) under += path_up[i] < (*below)[i].up_m - 1e-3;
  EXPECT_EQ(under, 0) << "of " << path_en.size() << " path samples";
  fs::remove_all(dir);
}

TEST(SimulatorTest, TheGroundRisesNoFasterThanTheRayMarchAssumes) {
  // The ray march steps by the slope bound; were the bound too small, a step could skip a crossing
  // and lose a return, which the scan's checks above would not notice. So check the bound against
  // the ground itself: close pairs of points all over where rays reach, on planar, crest and sag
  // worlds of several seeds, must rise by no more than the bound times their run (plus the kerb's
  // step where they lie on both sides of a kerb line). The steepest pair must come close to the
  // bound, or the check would pass for any bound.
  for (double radius : {0.0, 1000.0, -1000.0, 3000.0}) {
    for (uint64_t seed : {1u, 2u, 3u, 7u, 101u}) {
      SimulatorOptions options;
      options.seed = seed;
      options.vertical_curve_radius_m = radius;
      absl::StatusOr<SimulatedGroundBound> bound = SimulatedGroundSlopeBound(options);
      ASSERT_TRUE(bound.ok()) << bound.status();
      ASSERT_GT(bound->slope_bound, 0);
      std::mt19937_64 rng(seed);
      std::uniform_real_distribution<double> unit(0, 1);
      std::vector<Eigen::Vector2d> en;
      for (int i = 0; i < 20000; ++i) {
        const double r = bound->radius_m * std::sqrt(unit(rng)), a = 2 * M_PI * unit(rng);
        const Eigen::Vector2d p =
            bound->centre_en_m + r * Eigen::Vector2d(std::cos(a), std::sin(a));
        const double run = 0.02 + 0.5 * unit(rng), b = 2 * M_PI * unit(rng);
        en.push_back(p);
        en.push_back(p + run * Eigen::Vector2d(std::cos(b), std::sin(b)));
      }
      absl::StatusOr<std::vector<SimulatedGroundPoint>> ground = SimulatedGround(options, en);
      ASSERT_TRUE(ground.ok()) << ground.status();
      double steepest = 0;
      for (size_t i = 0; i < en.size(); i += 2) {
        const SimulatedGroundPoint& g0 = (*ground)[i];
        const SimulatedGroundPoint& g1 = (*ground)[i + 1];
        const bool kerb = (g0.surface == "carriageway") != (g1.surface == "carriageway");
        const double run = (en[i + 1] - en[i]).norm();
        const double rise = std::abs(g1.up_m - g0.up_m) - (kerb ? bound->kerb_m : 0);
        ASSERT_LE(rise, bound->slope_bound * run + 1e-9)
            << "seed " << seed << " R " << radius << " at " << en[i].transpose() << " run " << run;
        if (!kerb) steepest = std::max(steepest, rise / run);
      }
      EXPECT_GT(steepest, 0.25 * bound->slope_bound) << "seed " << seed << " R " << radius;
    }
  }
}

TEST(SimulatorTest, CountsDoNotMoveTheWorld) {
  // Separate random streams: more queries leave the world and the cones as they were.
  const SitePair p =
      WriteQuickSitePair("streams", [](SimulatorOptions* o) { o->num_queries = 80; });
  ASSERT_TRUE(p.ok);
  ExpectSameFiles(p.a, p.b,
                  {"lidars/lidar-1/road.pcd", "pairs/cam-1__lidar-1/cones.csv",
                   "lidars/lidar-1/control_points.csv"});
  fs::remove_all(p.a);
  fs::remove_all(p.b);
}

TEST(SimulatorTest, ConeNoiseSeedRedrawsTheConesNoiseAlone) {
  // Another draw of the cones' noise on the same site: the world, the cones' true places, the
  // wrong associations and the queries stay; the measured cones move, by about their noise.
  const SitePair p =
      WriteQuickSitePair("cone_noise", [](SimulatorOptions* o) { o->cone_noise_seed = 5; });
  ASSERT_TRUE(p.ok);
  const std::string &a = p.a, &b = p.b;
  const SimulatorOptions& options = p.options;
  ExpectSameFiles(a, b,
                  {"lidars/lidar-1/road.pcd", "ground_truth/cones_truth.csv", "queries/cam-1.csv",
                   "lidars/lidar-1/control_points.csv"});
  const Csv cones_a = ReadCsv(fs::path(a) / "pairs/cam-1__lidar-1/cones.csv");
  const Csv cones_b = ReadCsv(fs::path(b) / "pairs/cam-1__lidar-1/cones.csv");
  const Csv exact = ReadCsv(fs::path(a) / "ground_truth/cones_truth.csv");
  ASSERT_EQ(cones_a.rows.size(), 24u);
  ASSERT_EQ(cones_b.rows.size(), 24u);
  ASSERT_EQ(exact.rows.size(), 24u);
  // Per-axis spread of the new draw around the truth, against the options' sigmas; and how far
  // the two draws lie apart (sqrt(2) sigma per axis for independent draws).
  double sum_m2 = 0, sum_px2 = 0, apart_m2 = 0;
  int rows = 0, wrong = 0;
  for (size_t i = 0; i < exact.rows.size(); ++i) {
    ASSERT_EQ(cones_b.rows[i].at("id"), exact.rows[i].at("id"));
    // A wrong association stays: its row carries another cone's click in both draws.
    if (exact.Num(i, "wrong") != 0) {
      ++wrong;
      continue;
    }
    ++rows;
    for (const char* k : {"x", "y", "z"}) {
      sum_m2 += std::pow(cones_b.Num(i, k) - exact.Num(i, k), 2);
      apart_m2 += std::pow(cones_b.Num(i, k) - cones_a.Num(i, k), 2);
    }
    for (const char* k : {"u", "v"}) sum_px2 += std::pow(cones_b.Num(i, k) - exact.Num(i, k), 2);
  }
  EXPECT_EQ(wrong, options.wrong_associations);
  const double sigma_m = std::sqrt(sum_m2 / (3 * rows)), sigma_px = std::sqrt(sum_px2 / (2 * rows));
  const double apart_sigma_m = std::sqrt(apart_m2 / (3 * rows));
  EXPECT_NEAR(sigma_m, options.cone_lidar_noise_m, 0.3 * options.cone_lidar_noise_m);
  EXPECT_NEAR(sigma_px, options.cone_pixel_noise_px, 0.3 * options.cone_pixel_noise_px);
  EXPECT_NEAR(apart_sigma_m, std::sqrt(2.0) * options.cone_lidar_noise_m,
              0.3 * std::sqrt(2.0) * options.cone_lidar_noise_m);
  EXPECT_NE(ReadAll(fs::path(a) / "ground_truth/truth.yaml"),
            ReadAll(fs::path(b) / "ground_truth/truth.yaml"));
  fs::remove_all(a);
  fs::remove_all(b);
}

TEST(SimulatorTest, CheckerboardCornersCalibrateToTheTruth) {
  SimulatorOptions options;
  options.seed = 5;
  options.lidar_beams = 16;
  options.num_queries = 20;
  options.checkerboard_corners = true;
  const std::string dir = TempDir("checkerboard");
  // A stale intrinsics.yaml must go: the bundle holds one of the two.
  fs::create_directories(dir + "/cameras/cam-1");
  std::ofstream(dir + "/cameras/cam-1/intrinsics.yaml") << "stale\n";
  ASSERT_TRUE(WriteSimulatedSite(options, dir).ok());
  EXPECT_FALSE(fs::exists(dir + "/cameras/cam-1/intrinsics.yaml"));

  const YAML::Node board = YAML::LoadFile(dir + "/cameras/cam-1/checkerboard/board.yaml");
  ASSERT_EQ(board["inner_corners"].size(), 2u);
  const int cols = board["inner_corners"][0].as<int>(), rows = board["inner_corners"][1].as<int>();
  EXPECT_EQ(cols, 9);
  EXPECT_EQ(rows, 6);
  const double square = board["square_size_m"].as<double>();
  EXPECT_DOUBLE_EQ(square, 0.1);

  cv::FileStorage corners(dir + "/cameras/cam-1/checkerboard/corners.yaml", cv::FileStorage::READ);
  ASSERT_TRUE(corners.isOpened());
  const int width = corners["image_width"], height = corners["image_height"];
  EXPECT_EQ(width, 1920);
  EXPECT_EQ(height, 1080);
  cv::Mat points;
  corners["image_points"] >> points;
  EXPECT_EQ(points.type(), CV_32FC2);
  ASSERT_EQ(points.rows, 12);
  ASSERT_EQ(points.cols, cols * rows);

  std::vector<std::vector<cv::Point2f>> image_points(points.rows);
  std::vector<std::vector<cv::Point3f>> object_points(points.rows);
  for (int v = 0; v < points.rows; ++v) {
    for (int k = 0; k < points.cols; ++k) {
      const cv::Vec2f p = points.at<cv::Vec2f>(v, k);
      EXPECT_TRUE(p[0] >= -0.5 && p[0] < width - 0.5 && p[1] >= -0.5 && p[1] < height - 0.5);
      image_points[v].emplace_back(p[0], p[1]);
      object_points[v].emplace_back((k % cols) * square, (k / cols) * square, 0);
    }
  }
  cv::Mat K, D;
  std::vector<cv::Mat> rvecs, tvecs;
  const double rms =
      cv::calibrateCamera(object_points, image_points, cv::Size(width, height), K, D, rvecs, tvecs);
  EXPECT_LT(rms, 0.35);  // 0.2 px corner noise
  const Truth truth = ReadTruth(dir);
  EXPECT_NEAR(K.at<double>(0, 0), truth.K(0, 0), 0.01 * truth.K(0, 0));
  EXPECT_NEAR(K.at<double>(1, 1), truth.K(1, 1), 0.01 * truth.K(1, 1));
  EXPECT_NEAR(K.at<double>(0, 2), truth.K(0, 2), 10);
  EXPECT_NEAR(K.at<double>(1, 2), truth.K(1, 2), 10);
  EXPECT_NEAR(D.at<double>(0, 0), truth.distortion[0], 0.03);
  fs::remove_all(dir);
}

TEST(SimulatorTest, ManySeedsGiveValidSites) {
  // The world is random: every seed must still give a complete site.
  for (uint64_t seed = 10; seed < 16; ++seed) {
    SimulatorOptions options;
    options.seed = seed;
    options.lidar_beams = 16;
    options.num_queries = 100;
    options.wrong_associations = 2;
    options.lens = seed % 2 == 0 ? LensPreset::kTumTraf8mm : LensPreset::kWide;
    const std::string dir = TempDir("seeds");
    SimulatedSiteSummary summary;
    const absl::Status s = WriteSimulatedSite(options, dir, &summary);
    ASSERT_TRUE(s.ok()) << "seed " << seed << ": " << s;
    EXPECT_GE(summary.queries, 80) << seed;
    EXPECT_EQ(summary.wrong_associations, 2) << seed;
    EXPECT_GE(summary.query_range_min_m, 5) << seed;
    EXPECT_LE(summary.query_range_max_m, 100) << seed;
    EXPECT_GT(summary.query_range_max_m, 50) << seed;
    fs::remove_all(dir);
  }
}

TEST(SimulatorTest, PoseOverridesAreHonoured) {
  SimulatorOptions options;
  options.lidar_beams = 16;
  options.num_queries = 20;
  options.camera_height_m = 7.5;
  options.camera_pitch_deg = 12;
  options.lidar_height_m = 6;
  const std::string dir = TempDir("overrides");
  SimulatedSiteSummary summary;
  ASSERT_TRUE(WriteSimulatedSite(options, dir, &summary).ok());
  EXPECT_DOUBLE_EQ(summary.camera_height_m, 7.5);
  EXPECT_DOUBLE_EQ(summary.camera_pitch_deg, 12);
  EXPECT_DOUBLE_EQ(summary.lidar_height_m, 6);
  const Truth truth = ReadTruth(dir);
  EXPECT_NEAR(-std::asin(truth.T_enu_camera(2, 2)) * 180 / M_PI, 12, 1e-9);
  fs::remove_all(dir);
}

TEST(SimulatorTest, RejectsBadOptions) {
  const auto rejects = [](const std::function<void(SimulatorOptions&)>& change) {
    SimulatorOptions options;
    change(options);
    return ValidateSimulatorOptions(options).code() == absl::StatusCode::kInvalidArgument;
  };
  EXPECT_TRUE(ValidateSimulatorOptions(SimulatorOptions()).ok());
  EXPECT_TRUE(rejects([](SimulatorOptions& o) { o.site_id = "Bad Id"; }));
  EXPECT_TRUE(rejects([](SimulatorOptions& o) { o.num_cones = 5; }));
  EXPECT_TRUE(rejects([](SimulatorOptions& o) { o.wrong_associations = 13; }));
  EXPECT_TRUE(rejects([](SimulatorOptions& o) { o.num_control_points = 3; }));
  EXPECT_TRUE(rejects([](SimulatorOptions& o) { o.origin.lat_deg = NAN; }));
  EXPECT_TRUE(rejects([](SimulatorOptions& o) { o.lidar_range_noise_m = -1; }));
  EXPECT_TRUE(rejects([](SimulatorOptions& o) { o.image_width_px = 0; }));
  EXPECT_TRUE(rejects([](SimulatorOptions& o) { o.camera_id = o.lidar_id; }));
  EXPECT_TRUE(rejects([](SimulatorOptions& o) { o.camera_pitch_deg = 80; }));
  EXPECT_TRUE(rejects([](SimulatorOptions& o) { o.vertical_curve_radius_m = 999; }));
  EXPECT_TRUE(rejects([](SimulatorOptions& o) { o.vertical_curve_radius_m = -999; }));
  EXPECT_TRUE(rejects([](SimulatorOptions& o) { o.vertical_curve_radius_m = NAN; }));
  const absl::Status s = WriteSimulatedSite(
      [] {
        SimulatorOptions o;
        o.num_cones = 2;
        return o;
      }(),
      TempDir("bad"));
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);

  EXPECT_EQ(*ParseLensPreset("tumtraf8mm"), LensPreset::kTumTraf8mm);
  EXPECT_EQ(LensPresetName(LensPreset::kPinhole), "pinhole");
  EXPECT_FALSE(ParseLensPreset("fisheye").ok());
}

}  // namespace
}  // namespace roadcalib
