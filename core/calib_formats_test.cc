// Calibration import/export in external formats: round trips of every format, real files
// (OpenCalib, OpenCV's tutorial output, TUM Traffic's dev-kit calibrations) against the numbers
// they publish or an independent reading of them, and the validation each import performs.
//
// Data: tests/data/opencalib-lidar2camera (Apache-2.0), tests/data/opencv-tutorial-calib
// (Apache-2.0), tests/data/tumtraf-calib (MIT); see SOURCE.md in each folder. The TUM Traffic
// dev-kit's src/utils/vis_utils.py (MIT) states the camera matrix and LiDAR -> camera pose it built
// s110 south2's projection_from_s110_lidar_ouster_north from; those numbers are the independent
// truth of RealTumSouth2FromNorthLidarMatchesDevKitsStatedPose.
#include "core/calib_formats.h"

#include <gtest/gtest.h>
#include <yaml-cpp/yaml.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <limits>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <sstream>
#include <string>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"

namespace roadcalib {
namespace {

using Matrix34d = Eigen::Matrix<double, 3, 4>;
constexpr double kDeg = M_PI / 180.0;

std::string SourceDir() {
  const char* root = std::getenv("ROADCALIB_SOURCE_DIR");
  return root != nullptr ? root : ".";
}
std::string Data(const std::string& relative) { return SourceDir() + "/tests/data/" + relative; }
std::string Tum(const std::string& name) { return Data("tumtraf-calib/" + name + ".json"); }
const char kSouth1[] = "s110_camera_basler_south1_8mm";
const char kSouth2[] = "s110_camera_basler_south2_8mm";
const char kLidarSouth[] = "s110_lidar_ouster_south";
const char kLidarNorth[] = "s110_lidar_ouster_north";

// A fresh, empty directory under this process's own temporary directory, which is removed at
// exit (a fixed name would collide between two runs at once, and stay behind).
std::string FreshDir(const std::string& name) {
  static const std::string* base = [] {
    std::string tmpl = ::testing::TempDir() + "/rc_calib_formats_XXXXXX";
    auto* made = new std::string(::mkdtemp(tmpl.data()) != nullptr ? tmpl : "");
    std::atexit([] {
      std::error_code ignored;
      if (!base->empty()) std::filesystem::remove_all(*base, ignored);
    });
    return made;
  }();
  EXPECT_FALSE(base->empty()) << "mkdtemp under " << ::testing::TempDir();
  const std::string dir = *base + "/" + name;
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  return dir;
}

void WriteFile(const std::string& path, const std::string& text) {
  std::ofstream(path, std::ios::binary | std::ios::trunc) << text;
}
std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}
std::string Replace(std::string text, const std::string& from, const std::string& to) {
  const size_t at = text.find(from);
  EXPECT_NE(at, std::string::npos) << from;
  if (at != std::string::npos) text.replace(at, from.size(), to);
  return text;
}

bool Contains(const absl::Status& s, const std::string& part) {
  return std::string(s.message()).find(part) != std::string::npos;
}

// The number printed after `label` in a message, NaN when absent.
double FigureAfter(const absl::Status& s, const std::string& label) {
  const std::string m(s.message());
  const size_t at = m.find(label);
  if (at == std::string::npos) return std::numeric_limits<double>::quiet_NaN();
  return std::strtod(m.c_str() + at + label.size(), nullptr);
}

std::string Num(double v) {
  char buf[40];
  std::snprintf(buf, sizeof(buf), "%.17g", v);
  return buf;
}

double MaxAbsDiff(const Eigen::MatrixXd& a, const Eigen::MatrixXd& b) {
  return (a - b).cwiseAbs().maxCoeff();
}
double Orthonormality(const Eigen::Matrix3d& r) {
  return (r.transpose() * r - Eigen::Matrix3d::Identity()).norm();
}

// A camera on a 7 m pole looking down a road, 30 degrees off the LiDAR's x axis.
CameraCalibration MakeCalibration(int num_distortion) {
  CameraCalibration c;
  c.camera_name = "cam_south";
  c.lidar_name = "lidar_top";
  c.intrinsics.image_width_px = 1920;
  c.intrinsics.image_height_px = 1200;
  c.intrinsics.K << 1402.5, 0, 961.25, 0, 1398.75, 597.5, 0, 0, 1;
  c.intrinsics.distortion = {-0.21, 0.113, 1.1e-3, -4.7e-4, -0.031};
  if (num_distortion == 8) {
    c.intrinsics.distortion.insert(c.intrinsics.distortion.end(), {0.012, -2.5e-3, 6e-4});
  }
  Eigen::Matrix3d camera_from_lidar_axes;  // LiDAR x forward, y left, z up -> OpenCV camera axes
  camera_from_lidar_axes << 0, -1, 0, 0, 0, -1, 1, 0, 0;
  c.has_extrinsics = true;
  c.T_camera_lidar.linear() = Eigen::AngleAxisd(20 * kDeg, Eigen::Vector3d::UnitX()) *
                              camera_from_lidar_axes *
                              Eigen::AngleAxisd(-30 * kDeg, Eigen::Vector3d::UnitZ()) *
                              Eigen::AngleAxisd(1.5 * kDeg, Eigen::Vector3d::UnitX());
  c.T_camera_lidar.translation() = Eigen::Vector3d(0.35, -1.2, 2.7);
  return c;
}

void ExpectSameIntrinsics(const CameraIntrinsics& a, const CameraIntrinsics& b, double tol) {
  EXPECT_EQ(a.image_width_px, b.image_width_px);
  EXPECT_EQ(a.image_height_px, b.image_height_px);
  EXPECT_LE(MaxAbsDiff(a.K, b.K), tol);
  ASSERT_EQ(a.distortion.size(), b.distortion.size());
  for (size_t i = 0; i < a.distortion.size(); ++i) {
    EXPECT_NEAR(a.distortion[i], b.distortion[i], tol) << i;
  }
}

void ExpectSamePose(const Eigen::Isometry3d& a, const Eigen::Isometry3d& b, double tol) {
  EXPECT_LE(MaxAbsDiff(a.matrix(), b.matrix()), tol) << a.matrix() << "\nvs\n" << b.matrix();
}

absl::StatusOr<CameraCalibration> Import(CalibFormat format, const std::vector<std::string>& paths,
                                         const ImportOptions& options = {}) {
  return ImportCalibration(format, paths, options);
}

// Exports `in` as `format` into a fresh folder `name`, checks that it wrote exactly `files` (in
// that order), and imports them back; the written paths go to *paths.
absl::StatusOr<CameraCalibration> RoundTrip(CalibFormat format, const CameraCalibration& in,
                                            const std::string& name,
                                            const std::vector<std::string>& files,
                                            std::vector<std::string>* paths) {
  const std::string dir = FreshDir(name);
  absl::StatusOr<std::vector<std::string>> written = ExportCalibration(format, in, dir, {});
  if (!written.ok()) return written.status();
  std::vector<std::string> expected;
  for (const std::string& f : files) expected.push_back(dir + "/" + f);
  if (*written != expected) {
    return absl::InternalError(absl::StrCat("wrote ", absl::StrJoin(*written, ", "),
                                            "; expected ", absl::StrJoin(expected, ", ")));
  }
  *paths = *written;
  return Import(format, *written);
}

// What came back equals what went out: intrinsics, names, and the pose where the format has one.
void ExpectSameCalibration(const CameraCalibration& out, const CameraCalibration& in,
                           bool format_has_extrinsics) {
  ExpectSameIntrinsics(out.intrinsics, in.intrinsics, 1e-9);
  EXPECT_EQ(out.camera_name, in.camera_name);
  ASSERT_EQ(out.has_extrinsics, format_has_extrinsics);
  if (!format_has_extrinsics) return;
  ExpectSamePose(out.T_camera_lidar, in.T_camera_lidar, 1e-9);
  EXPECT_EQ(out.lidar_name, in.lidar_name);
}

std::string Png(int width, int height, const char* ext = ".png") {
  std::vector<uchar> buf;
  EXPECT_TRUE(cv::imencode(ext, cv::Mat(height, width, CV_8UC3, cv::Scalar(40, 80, 120)), buf));
  return std::string(buf.begin(), buf.end());
}

// A TUM Traffic matrix read directly with yaml-cpp (an independent reading of the file).
Eigen::MatrixXd TumMatrix(const std::string& path, const std::string& key) {
  const YAML::Node n = YAML::LoadFile(path)[key];
  Eigen::MatrixXd m(n.size(), n[0].size());
  for (size_t r = 0; r < n.size(); ++r) {
    for (size_t c = 0; c < n[r].size(); ++c) m(r, c) = n[r][c].as<double>();
  }
  return m;
}

// ---------------------------------------------------------------------------------------------
// Names.

TEST(CalibFormatsTest, FormatNamesRoundTripAndUnknownNamesAreListed) {
  for (CalibFormat f :
       {CalibFormat::kOpenCvYaml, CalibFormat::kRosCameraInfo, CalibFormat::kKittiCalib,
        CalibFormat::kOpenCalibJson, CalibFormat::kTumTrafficJson}) {
    absl::StatusOr<CalibFormat> back = CalibFormatFromName(CalibFormatName(f));
    ASSERT_TRUE(back.ok()) << back.status();
    EXPECT_EQ(*back, f);
  }
  EXPECT_EQ(*CalibFormatFromName("TumTraf"), CalibFormat::kTumTrafficJson);
  const absl::Status s = CalibFormatFromName("matlab").status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  for (const char* name : {"matlab", "opencv", "ros", "kitti", "opencalib", "tumtraf"}) {
    EXPECT_TRUE(Contains(s, name)) << s;
  }
}

// ---------------------------------------------------------------------------------------------
// Round trips.

TEST(CalibFormatsTest, OpenCvYamlRoundTripsWith5And8Coefficients) {
  for (int n : {5, 8}) {
    const CameraCalibration in = MakeCalibration(n);
    std::vector<std::string> paths;
    absl::StatusOr<CameraCalibration> out = RoundTrip(
        CalibFormat::kOpenCvYaml, in, absl::StrCat("opencv", n), {"cam_south.yaml"}, &paths);
    ASSERT_TRUE(out.ok()) << out.status();
    ExpectSameCalibration(*out, in, /*format_has_extrinsics=*/true);
  }
}

// A calibration without distortion (KITTI's, TUMTraf's) is written with four zeros, which the
// format requires and the bundle reader insists on: it reads back as a lens without distortion.
TEST(CalibFormatsTest, OpenCvYamlOfNoDistortionReadsBack) {
  CameraCalibration in = MakeCalibration(5);
  in.intrinsics.distortion.clear();
  std::vector<std::string> paths;
  absl::StatusOr<CameraCalibration> out =
      RoundTrip(CalibFormat::kOpenCvYaml, in, "opencv0", {"cam_south.yaml"}, &paths);
  ASSERT_TRUE(out.ok()) << out.status();
  EXPECT_EQ(out->intrinsics.distortion, std::vector<double>(4, 0.0));
  EXPECT_LE(MaxAbsDiff(out->intrinsics.K, in.intrinsics.K), 1e-9);
}

TEST(CalibFormatsTest, RosCameraInfoRoundTripsWith5And8Coefficients) {
  for (int n : {5, 8}) {
    const CameraCalibration in = MakeCalibration(n);
    std::vector<std::string> paths;
    absl::StatusOr<CameraCalibration> out =
        RoundTrip(CalibFormat::kRosCameraInfo, in, absl::StrCat("ros", n),
                  {"cam_south_camera_info.yaml"}, &paths);
    ASSERT_TRUE(out.ok()) << out.status();
    const std::string text = ReadFile(paths[0]);
    EXPECT_NE(text.find(n == 5 ? "distortion_model: plumb_bob"
                               : "distortion_model: rational_polynomial"),
              std::string::npos)
        << text;
    ExpectSameCalibration(*out, in, /*format_has_extrinsics=*/false);  // camera_info holds none
  }
}

TEST(CalibFormatsTest, RosWritesOtherCoefficientCountsCorrectlyOrRefuses) {
  // 4 coefficients are plumb_bob with k3 = 0; 14 with non-zero tilt terms have no ROS model.
  CameraCalibration in = MakeCalibration(5);
  in.intrinsics.distortion.resize(4);
  const std::string dir = FreshDir("ros4");
  absl::StatusOr<std::vector<std::string>> paths =
      ExportCalibration(CalibFormat::kRosCameraInfo, in, dir, {});
  ASSERT_TRUE(paths.ok()) << paths.status();
  absl::StatusOr<CameraCalibration> out = Import(CalibFormat::kRosCameraInfo, *paths);
  ASSERT_TRUE(out.ok()) << out.status();
  ASSERT_EQ(out->intrinsics.distortion.size(), 5u);
  EXPECT_EQ(out->intrinsics.distortion[4], 0.0);
  for (int i = 0; i < 4; ++i) EXPECT_EQ(out->intrinsics.distortion[i], in.intrinsics.distortion[i]);

  in.intrinsics.distortion.assign(14, 1e-3);
  const absl::Status s = ExportCalibration(CalibFormat::kRosCameraInfo, in, dir, {}).status();
  EXPECT_TRUE(absl::IsFailedPrecondition(s)) << s;
  EXPECT_TRUE(Contains(s, "14")) << s;
}

TEST(CalibFormatsTest, KittiRoundTripsKAndPoseAndRefusesDistortionUnlessDropped) {
  const CameraCalibration in = MakeCalibration(5);
  const std::string dir = FreshDir("kitti");
  const absl::Status refused = ExportCalibration(CalibFormat::kKittiCalib, in, dir, {}).status();
  EXPECT_TRUE(absl::IsFailedPrecondition(refused)) << refused;
  EXPECT_TRUE(Contains(refused, "no distortion model")) << refused;
  EXPECT_TRUE(Contains(refused, "drop_distortion")) << refused;

  ExportOptions drop;
  drop.drop_distortion = true;
  absl::StatusOr<std::vector<std::string>> paths =
      ExportCalibration(CalibFormat::kKittiCalib, in, dir, drop);
  ASSERT_TRUE(paths.ok()) << paths.status();
  ASSERT_EQ(*paths, std::vector<std::string>{dir + "/calib.txt"});
  // KITTI carries no image size: it must come from the options (or an image).
  const absl::Status no_size = Import(CalibFormat::kKittiCalib, *paths).status();
  EXPECT_TRUE(absl::IsInvalidArgument(no_size)) << no_size;
  EXPECT_TRUE(Contains(no_size, "image size")) << no_size;

  ImportOptions options;
  options.image_width_px = 1920;
  options.image_height_px = 1200;
  absl::StatusOr<CameraCalibration> out = Import(CalibFormat::kKittiCalib, *paths, options);
  ASSERT_TRUE(out.ok()) << out.status();
  EXPECT_LE(MaxAbsDiff(out->intrinsics.K, in.intrinsics.K), 1e-9);
  EXPECT_TRUE(out->intrinsics.distortion.empty());
  ASSERT_TRUE(out->has_extrinsics);
  ExpectSamePose(out->T_camera_lidar, in.T_camera_lidar, 1e-9);

  // The same image size from an image.
  options = {};
  options.image_bytes = Png(1920, 1200);
  out = Import(CalibFormat::kKittiCalib, *paths, options);
  ASSERT_TRUE(out.ok()) << out.status();
  EXPECT_EQ(out->intrinsics.image_height_px, 1200);
}

TEST(CalibFormatsTest, OpenCalibRoundTripsInOpenCalibsOwnStructure) {
  const CameraCalibration in = MakeCalibration(5);
  std::vector<std::string> paths;
  absl::StatusOr<CameraCalibration> out =
      RoundTrip(CalibFormat::kOpenCalibJson, in, "opencalib",
                {"cam_south-intrinsic.json", "lidar_top-to-cam_south-extrinsic.json"}, &paths);
  ASSERT_TRUE(out.ok()) << out.status();
  ExpectSameCalibration(*out, in, /*format_has_extrinsics=*/true);

  // Read back the way core/real_data_test.cc reads OpenCalib's own files.
  const YAML::Node param = YAML::LoadFile(paths[0])["cam_south-intrinsic"]["param"];
  EXPECT_EQ(param["img_dist_w"].as<int>(), 1920);
  EXPECT_EQ(param["cam_K"]["type"].as<int>(), 6);
  EXPECT_TRUE(param["cam_K"]["continuous"].as<bool>());
  EXPECT_EQ(param["cam_K"]["data"][0][0].as<double>(), 1402.5);
  EXPECT_EQ(param["cam_dist"]["cols"].as<int>(), 5);
  EXPECT_EQ(param["cam_dist"]["data"][0][4].as<double>(), -0.031);
  const YAML::Node ext = YAML::LoadFile(paths[1])["lidar_top-to-cam_south-extrinsic"];
  EXPECT_EQ(ext["sensor_name"].as<std::string>(), "lidar_top");
  EXPECT_EQ(ext["target_sensor_name"].as<std::string>(), "cam_south");
  EXPECT_EQ(ext["param"]["sensor_calib"]["data"][3][3].as<double>(), 1.0);
  EXPECT_EQ(ext["param"]["sensor_calib"]["data"][1][3].as<double>(), -1.2);
}

TEST(CalibFormatsTest, TumTrafficRoundTripsThroughProjectionFromLidar) {
  const CameraCalibration in = MakeCalibration(5);
  std::vector<std::string> paths;
  absl::StatusOr<CameraCalibration> out =
      RoundTrip(CalibFormat::kTumTrafficJson, in, "tumtraf", {"cam_south.json"}, &paths);
  ASSERT_TRUE(out.ok()) << out.status();
  ExpectSameCalibration(*out, in, /*format_has_extrinsics=*/true);

  // The keys the dev-kit reads: intrinsic_camera_matrix as 3x4 [K | 0], projection_from_<lidar>
  // = K [R | t] (checked here against K * T computed from the input).
  const Eigen::MatrixXd k = TumMatrix(paths[0], "intrinsic_camera_matrix");
  ASSERT_EQ(k.cols(), 4);
  EXPECT_EQ(k.col(3).cwiseAbs().maxCoeff(), 0.0);
  const Eigen::MatrixXd p = TumMatrix(paths[0], "projection_from_lidar_top");
  const Matrix34d expected = in.intrinsics.K * in.T_camera_lidar.matrix().topRows<3>();
  EXPECT_LE(MaxAbsDiff(p, expected), 1e-9);
}

// ---------------------------------------------------------------------------------------------
// Real files.

TEST(CalibFormatsTest, RealOpenCalibFilesImportAsPublished) {
  const std::string intrinsic = Data("opencalib-lidar2camera/center_camera-intrinsic.json");
  const std::string extrinsic =
      Data("opencalib-lidar2camera/top_center_lidar-to-center_camera-extrinsic.json");
  absl::StatusOr<CameraCalibration> c = Import(CalibFormat::kOpenCalibJson, {intrinsic, extrinsic});
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_EQ(c->camera_name, "center_camera");
  EXPECT_EQ(c->lidar_name, "top_center_lidar");
  EXPECT_EQ(c->intrinsics.image_width_px, 1920);
  EXPECT_EQ(c->intrinsics.image_height_px, 1080);  // as stated (the image has 1200 rows)
  EXPECT_EQ(c->intrinsics.K(0, 0), 2109.75);
  EXPECT_EQ(c->intrinsics.K(1, 1), 2071.72);
  EXPECT_EQ(c->intrinsics.K(0, 2), 949.828);
  EXPECT_EQ(c->intrinsics.K(1, 2), 576.237);
  EXPECT_EQ(c->intrinsics.distortion,
            (std::vector<double>{-0.10814499855041504, 0.1386680006980896, -0.0037975700106471777,
                                 -0.004841269925236702}));
  ASSERT_TRUE(c->has_extrinsics);
  // The published 4x4 (as core/real_data_test.cc reads it): its rotation is orthonormal to its 6
  // printed digits only; the import keeps the translation and the nearest rotation.
  Eigen::Matrix4d published;
  published << 0.0125908, -0.999895, -0.00713773, -0.0322306, 0.0119283, 0.00728786, -0.999902,
      -0.352079, 0.99985, 0.0125045, 0.0120187, -0.574468, 0, 0, 0, 1;
  const double published_error = Orthonormality(published.topLeftCorner<3, 3>());
  const double entry_change =
      MaxAbsDiff(c->T_camera_lidar.linear(), published.topLeftCorner<3, 3>());
  std::printf(
      "OpenCalib sensor_calib: ||R^T R - I|| = %.3g as published; nearest rotation moves "
      "entries by <= %.3g\n",
      published_error, entry_change);
  EXPECT_GT(published_error, 1e-7);
  EXPECT_LT(published_error, 1e-5);
  EXPECT_LT(entry_change, 1e-5);
  EXPECT_LT(Orthonormality(c->T_camera_lidar.linear()), 1e-12);
  EXPECT_EQ(c->T_camera_lidar.translation(), Eigen::Vector3d(-0.0322306, -0.352079, -0.574468));
  // LiDAR -> camera: a point 20 m ahead of the LiDAR (its x axis) lies in front of the camera.
  EXPECT_GT((c->T_camera_lidar * Eigen::Vector3d(20, 0, 0)).z(), 19);
}

TEST(CalibFormatsTest, RealOpenCalibIntrinsicsDisagreeWithTheirImageSize) {
  const std::string image = SourceDir() + "/../shared/data/real/opencalib-lidar2camera/0.png";
  if (!std::filesystem::exists(image)) GTEST_SKIP() << image << " not present";
  ImportOptions options;
  options.image_bytes = ReadFile(image);
  options.image_name = "0.png";
  const absl::Status s =
      Import(CalibFormat::kOpenCalibJson,
             {Data("opencalib-lidar2camera/center_camera-intrinsic.json")}, options)
          .status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, "1920x1080")) << s;
  EXPECT_TRUE(Contains(s, "1920x1200")) << s;
  EXPECT_TRUE(Contains(s, "0.png")) << s;
}

TEST(CalibFormatsTest, RealOpenCvTutorialOutputImportsAsOpenCvFormat) {
  absl::StatusOr<CameraCalibration> c =
      Import(CalibFormat::kOpenCvYaml, {Data("opencv-tutorial-calib/out_camera_data.yml")});
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_EQ(c->intrinsics.image_width_px, 640);
  EXPECT_EQ(c->intrinsics.image_height_px, 480);
  EXPECT_DOUBLE_EQ(c->intrinsics.K(0, 0), 657.46697810243404);
  EXPECT_DOUBLE_EQ(c->intrinsics.K(1, 1), 657.46697810243404);
  EXPECT_DOUBLE_EQ(c->intrinsics.K(0, 2), 319.5);
  ASSERT_EQ(c->intrinsics.distortion.size(), 5u);
  EXPECT_DOUBLE_EQ(c->intrinsics.distortion[0], -0.41802327018241026);
  EXPECT_DOUBLE_EQ(c->intrinsics.distortion[4], -0.57843596847939704);
  EXPECT_FALSE(c->has_extrinsics);
  EXPECT_EQ(c->camera_name, "out_camera_data");
}

TEST(CalibFormatsTest, RealTumS040CameraImports) {
  absl::StatusOr<CameraCalibration> c =
      Import(CalibFormat::kTumTrafficJson, {Tum("s040_camera_basler_north_16mm")});
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_EQ(c->camera_name, "s040_camera_basler_north_16mm");
  EXPECT_EQ(c->intrinsics.image_width_px, 1920);
  EXPECT_EQ(c->intrinsics.image_height_px, 1200);
  EXPECT_EQ(c->intrinsics.K(0, 0), 2788.86072);
  EXPECT_EQ(c->intrinsics.K(1, 1), 2783.31261);
  EXPECT_EQ(c->intrinsics.K(0, 2), 907.839058);
  EXPECT_EQ(c->intrinsics.K(1, 2), 589.071478);
  EXPECT_EQ(c->intrinsics.distortion,
            (std::vector<double>{-0.21675155648951847, 0.052494576884161384, -0.0017914057577082473,
                                 -0.0004466871752013924, 1.3218846850012242}));
  EXPECT_FALSE(c->has_extrinsics);  // s040 files carry no LiDAR projection

  // The other A9 cameras, against a direct reading of each file.
  for (const char* name : {"s040_camera_basler_north_50mm", "s050_camera_basler_south_16mm",
                           "s050_camera_basler_south_50mm"}) {
    absl::StatusOr<CameraCalibration> other = Import(CalibFormat::kTumTrafficJson, {Tum(name)});
    ASSERT_TRUE(other.ok()) << other.status();
    EXPECT_EQ(MaxAbsDiff(other->intrinsics.K,
                         TumMatrix(Tum(name), "intrinsic_camera_matrix").leftCols(3)),
              0.0)
        << name;
    EXPECT_EQ(other->intrinsics.distortion,
              YAML::LoadFile(Tum(name))["dist_coefficients"].as<std::vector<double>>())
        << name;
  }
}

// K^-1 P of a TUM file, scaled to det 1: how far from a rotation it is (computed here, not by the
// importer).
double ScaledOrthonormality(const Eigen::Matrix3d& k, const Matrix34d& p) {
  Eigen::Matrix3d m = k.inverse() * p.leftCols<3>();
  m /= std::cbrt(m.determinant());
  return Orthonormality(m);
}

TEST(CalibFormatsTest, RealTumS110ProjectionsWereNotMadeWithTheFilesCameraMatrix) {
  // Decomposed with intrinsic_camera_matrix (the default), s110 south1's P from the south LiDAR is
  // far from K [R | t]: refused with the figure, which matches an independent computation.
  absl::StatusOr<CameraCalibration> c =
      Import(CalibFormat::kTumTrafficJson, {Tum(kSouth1), Tum(kLidarSouth)});
  ASSERT_FALSE(c.ok());
  const absl::Status& s = c.status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, "projection_from_s110_lidar_ouster_south")) << s;
  // What to set, for the CLI's users and for library callers.
  EXPECT_TRUE(Contains(s, "--tumtraf_camera projection")) << s;
  EXPECT_TRUE(Contains(s, "--tumtraf_camera projection imports P's own pinhole camera")) << s;
  const double reported = FigureAfter(s, "||R^T R - I|| = ");
  const double expected =
      ScaledOrthonormality(TumMatrix(Tum(kSouth1), "intrinsic_camera_matrix"),
                           TumMatrix(Tum(kSouth1), "projection_from_s110_lidar_ouster_south"));
  std::printf(
      "TUM s110 south1 <- south LiDAR, with intrinsic_camera_matrix: ||R^T R - I|| = %.6g "
      "(importer reports %.6g)\n",
      expected, reported);
  EXPECT_NEAR(reported, expected, 1e-5 * expected);
  EXPECT_GT(expected, 0.1);
  std::printf("  message: %s\n", std::string(s.message()).c_str());
  // The same for the other three s110 pairs: none is within the 1e-3 tolerance.
  const std::pair<const char*, const char*> pairs[] = {
      {kSouth1, kLidarNorth}, {kSouth2, kLidarSouth}, {kSouth2, kLidarNorth}};
  for (const auto& [camera, lidar] : pairs) {
    const double e =
        ScaledOrthonormality(TumMatrix(Tum(camera), "intrinsic_camera_matrix").leftCols(3),
                             TumMatrix(Tum(camera), absl::StrCat("projection_from_", lidar)));
    std::printf("TUM %s <- %s, with intrinsic_camera_matrix: ||R^T R - I|| = %.4g\n", camera, lidar,
                e);
    EXPECT_GT(e, 0.05);
  }
}

TEST(CalibFormatsTest, RealTumS110South1FromSouthLidarWithTheProjectionsOwnCamera) {
  ImportOptions options;
  options.tumtraf_camera = TumProjectionCamera::kFromProjection;
  absl::StatusOr<CameraCalibration> c =
      Import(CalibFormat::kTumTrafficJson, {Tum(kSouth1), Tum(kLidarSouth)}, options);
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_EQ(c->camera_name, kSouth1);
  EXPECT_EQ(c->lidar_name, kLidarSouth);
  ASSERT_TRUE(c->has_extrinsics);
  EXPECT_TRUE(c->intrinsics.distortion.empty());
  const double ortho = Orthonormality(c->T_camera_lidar.linear());
  std::printf(
      "TUM s110 south1 <- south LiDAR (RQ): K fx %.4f fy %.4f cx %.4f cy %.4f, "
      "||R^T R - I|| = %.2g\n",
      c->intrinsics.K(0, 0), c->intrinsics.K(1, 1), c->intrinsics.K(0, 2), c->intrinsics.K(1, 2),
      ortho);
  EXPECT_LT(ortho, 1e-12);
  EXPECT_NEAR(c->T_camera_lidar.linear().determinant(), 1.0, 1e-12);

  // Second source: the camera file's projection_from_<lidar> and the LiDAR file's
  // projection_matrix_into_<camera>, read here directly. They are the same numbers.
  const Eigen::MatrixXd p_camera_file =
      TumMatrix(Tum(kSouth1), "projection_from_s110_lidar_ouster_south");
  const Eigen::MatrixXd p_lidar_file =
      TumMatrix(Tum(kLidarSouth), "projection_matrix_into_s110_camera_basler_south1_8mm");
  const double source_difference = MaxAbsDiff(p_camera_file, p_lidar_file);
  std::printf(
      "TUM s110 south1 <- south LiDAR: camera file vs LiDAR file P, max entry difference "
      "%.3g\n",
      source_difference);
  EXPECT_EQ(source_difference, 0.0);

  // LiDAR points on the road (~7.5 m below the LiDAR) that the camera sees: K T X of the imported
  // calibration against P X of the file. The dropped skew (K(0,1) ~ -6e-4 px) moves u only.
  const Matrix34d p = p_camera_file;
  const Matrix34d krt = c->intrinsics.K * c->T_camera_lidar.matrix().topRows<3>();
  int seen = 0;
  double max_du = 0, max_dv = 0;
  for (double x = -60; x <= 60; x += 10) {
    for (double y = -60; y <= 60; y += 10) {
      const Eigen::Vector4d lidar_point(x, y, -7.5, 1);
      const Eigen::Vector3d a = p * lidar_point;
      if (a.z() <= 0) continue;
      const Eigen::Vector2d pa = a.hnormalized();
      if (pa.x() < 0 || pa.x() >= 1920 || pa.y() < 0 || pa.y() >= 1200) continue;
      const Eigen::Vector2d pb = (krt * lidar_point).hnormalized();
      max_du = std::max(max_du, std::abs(pa.x() - pb.x()));
      max_dv = std::max(max_dv, std::abs(pa.y() - pb.y()));
      ++seen;
    }
  }
  std::printf("TUM s110 south1: %d road points, |K T X - P X|: u %.3g px, v %.3g px\n", seen,
              max_du, max_dv);
  EXPECT_GE(seen, 5);
  EXPECT_LT(max_dv, 1e-6);
  EXPECT_LT(max_du, 1e-3);
}

TEST(CalibFormatsTest, RealTumSouth2FromNorthLidarMatchesDevKitsStatedPose) {
  // vis_utils.py builds this P as K * extrinsic with (6 printed digits):
  const Eigen::Vector4d dev_kit_k(1282.35, 1334.48, 957.578, 563.157);  // fx fy cx cy
  Matrix34d dev_kit_pose;
  dev_kit_pose << 0.37383, -0.927155, 0.0251845, 14.2181, -0.302544, -0.147564, -0.941643, 3.50648,
      0.876766, 0.344395, -0.335669, -7.26891;
  ImportOptions options;
  options.tumtraf_camera = TumProjectionCamera::kFromProjection;
  options.lidar_name = kLidarNorth;
  absl::StatusOr<CameraCalibration> c =
      Import(CalibFormat::kTumTrafficJson, {Tum(kSouth2)}, options);
  ASSERT_TRUE(c.ok()) << c.status();
  const Eigen::Vector4d k(c->intrinsics.K(0, 0), c->intrinsics.K(1, 1), c->intrinsics.K(0, 2),
                          c->intrinsics.K(1, 2));
  const double dk = (k - dev_kit_k).cwiseAbs().maxCoeff();
  const double dr = MaxAbsDiff(c->T_camera_lidar.linear(), dev_kit_pose.leftCols<3>());
  const double dt = MaxAbsDiff(c->T_camera_lidar.translation(), dev_kit_pose.col(3));
  std::printf("TUM s110 south2 <- north LiDAR vs dev-kit: K %.3g px, R %.3g, t %.3g m\n", dk, dr,
              dt);
  EXPECT_LT(dk, 5e-3);
  EXPECT_LT(dr, 1e-5);
  EXPECT_LT(dt, 1e-4);
}

TEST(CalibFormatsTest, RealTumSouth2NorthLidarFilesDisagree) {
  // The north LiDAR file's P into south2 is another calibration than the south2 camera file's
  // projection_from_s110_lidar_ouster_north: refused, naming both files and the figure.
  ImportOptions options;
  options.tumtraf_camera = TumProjectionCamera::kFromProjection;
  const absl::Status s =
      Import(CalibFormat::kTumTrafficJson, {Tum(kSouth2), Tum(kLidarNorth)}, options).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, Tum(kSouth2))) << s;
  EXPECT_TRUE(Contains(s, Tum(kLidarNorth))) << s;
  const double px = FigureAfter(s, "disagree by ");
  std::printf("TUM s110 south2 <- north LiDAR: %s\n", std::string(s.message()).c_str());
  EXPECT_GT(px, 10.0);
  EXPECT_TRUE(std::isfinite(px)) << s;
  // The other pairs the two kinds of file share are identical copies: accepted.
  const std::pair<const char*, const char*> pairs[] = {{kSouth1, kLidarNorth},
                                                       {kSouth2, kLidarSouth}};
  for (const auto& [camera, lidar] : pairs) {
    absl::StatusOr<CameraCalibration> c =
        Import(CalibFormat::kTumTrafficJson, {Tum(camera), Tum(lidar)}, options);
    EXPECT_TRUE(c.ok()) << camera << " " << lidar << ": " << c.status();
  }
}

TEST(CalibFormatsTest, RealTumStationPoseIsCheckedWithTheCameraMatrixItWasBuiltWith) {
  // rotation_matrix / translation_matrix map s110_base into the camera and projection_matrix is
  // K [R | t] of them: with intrinsic_camera_matrix for south1, with
  // calibrated_intrinsic_camera_matrix for south2 (its intrinsic_camera_matrix is another).
  for (const char* camera : {kSouth1, kSouth2}) {
    Matrix34d rt;
    const std::vector<double> t =
        YAML::LoadFile(Tum(camera))["translation_matrix"].as<std::vector<double>>();
    rt.leftCols<3>() = TumMatrix(Tum(camera), "rotation_matrix");
    rt.col(3) = Eigen::Vector3d(t[0], t[1], t[2]);
    const Eigen::MatrixXd p = TumMatrix(Tum(camera), "projection_matrix");
    const double with_intrinsic =
        MaxAbsDiff(TumMatrix(Tum(camera), "intrinsic_camera_matrix").leftCols(3) * rt, p);
    const double with_calibrated = MaxAbsDiff(
        TumMatrix(Tum(camera), "calibrated_intrinsic_camera_matrix").leftCols(3) * rt, p);
    std::printf(
        "TUM %s: projection_matrix - K [R | t], max entry: %.3g (intrinsic), %.3g "
        "(calibrated)\n",
        camera, with_intrinsic, with_calibrated);
    EXPECT_LT(with_calibrated, 1e-9);
    ImportOptions options;
    options.tumtraf_camera = TumProjectionCamera::kFromProjection;
    options.lidar_name = kLidarSouth;
    absl::StatusOr<CameraCalibration> c =
        Import(CalibFormat::kTumTrafficJson, {Tum(camera)}, options);
    EXPECT_TRUE(c.ok()) << c.status();
  }
}

TEST(CalibFormatsTest, RealTumSelectionListsTheChoices) {
  // south1 holds projections from two LiDARs: none chosen -> both listed.
  absl::Status s = Import(CalibFormat::kTumTrafficJson, {Tum(kSouth1)}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, kLidarSouth)) << s;
  EXPECT_TRUE(Contains(s, kLidarNorth)) << s;
  // The south LiDAR file projects into two cameras: an unknown one -> both listed.
  ImportOptions options;
  options.camera_name = "s110_camera_basler_east_8mm";
  s = Import(CalibFormat::kTumTrafficJson, {Tum(kSouth1), Tum(kLidarSouth)}, options).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, kSouth1)) << s;
  EXPECT_TRUE(Contains(s, kSouth2)) << s;
}

// ---------------------------------------------------------------------------------------------
// Validation.

void WriteOpenCvWithPose(const std::string& path, const CameraCalibration& c,
                         const Eigen::Matrix4d& t) {
  cv::FileStorage fs(path, cv::FileStorage::WRITE);
  cv::Mat k(3, 3, CV_64F), d(1, 5, CV_64F), tm(4, 4, CV_64F);
  for (int r = 0; r < 3; ++r) {
    for (int col = 0; col < 3; ++col) k.at<double>(r, col) = c.intrinsics.K(r, col);
  }
  for (int i = 0; i < 5; ++i) d.at<double>(0, i) = c.intrinsics.distortion[i];
  for (int r = 0; r < 4; ++r) {
    for (int col = 0; col < 4; ++col) tm.at<double>(r, col) = t(r, col);
  }
  fs << "image_width" << 1920 << "image_height" << 1200 << "camera_matrix" << k
     << "distortion_coefficients" << d << "T_camera_lidar" << tm;
}

TEST(CalibFormatsTest, PerturbedRotationIsRefusedWithTheFigure) {
  const CameraCalibration c = MakeCalibration(5);
  const std::string dir = FreshDir("perturbed");
  Eigen::Matrix4d t = c.T_camera_lidar.matrix();
  t(0, 0) += 0.01;
  const double expected = Orthonormality(t.topLeftCorner<3, 3>());
  WriteOpenCvWithPose(dir + "/bad.yaml", c, t);
  absl::Status s = Import(CalibFormat::kOpenCvYaml, {dir + "/bad.yaml"}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, "T_camera_lidar")) << s;
  EXPECT_NEAR(FigureAfter(s, "||R^T R - I|| = "), expected, 1e-5 * expected) << s;

  // Within tolerance: accepted and replaced by the nearest rotation.
  t = c.T_camera_lidar.matrix();
  t(0, 0) += 1e-5;
  WriteOpenCvWithPose(dir + "/slightly.yaml", c, t);
  absl::StatusOr<CameraCalibration> ok = Import(CalibFormat::kOpenCvYaml, {dir + "/slightly.yaml"});
  ASSERT_TRUE(ok.ok()) << ok.status();
  EXPECT_LT(Orthonormality(ok->T_camera_lidar.linear()), 1e-12);
  EXPECT_LT(MaxAbsDiff(ok->T_camera_lidar.linear(), c.T_camera_lidar.linear()), 2e-5);

  // KITTI's Tr_velo_to_cam and OpenCalib's sensor_calib likewise.
  ExportOptions drop;
  drop.drop_distortion = true;
  ASSERT_TRUE(ExportCalibration(CalibFormat::kKittiCalib, c, dir, drop).ok());
  // Tr_velo_to_cam's first entry grows by 0.5.
  const std::string tr_line = "Tr_velo_to_cam: " + Num(c.T_camera_lidar.matrix()(0, 0)) + " ";
  WriteFile(dir + "/calib.txt",
            Replace(ReadFile(dir + "/calib.txt"), tr_line,
                    "Tr_velo_to_cam: " + Num(c.T_camera_lidar.matrix()(0, 0) + 0.5) + " "));
  ImportOptions size;
  size.image_width_px = 1920;
  size.image_height_px = 1200;
  s = Import(CalibFormat::kKittiCalib, {dir + "/calib.txt"}, size).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, "Tr_velo_to_cam")) << s;
  EXPECT_GT(FigureAfter(s, "||R^T R - I|| = "), 0.1) << s;

  absl::StatusOr<std::vector<std::string>> oc =
      ExportCalibration(CalibFormat::kOpenCalibJson, c, dir, {});
  ASSERT_TRUE(oc.ok()) << oc.status();
  const Eigen::Matrix3d r = c.T_camera_lidar.linear();
  WriteFile((*oc)[1], Replace(ReadFile((*oc)[1]), absl::StrCat(Num(r(1, 1))), "0.5"));
  s = Import(CalibFormat::kOpenCalibJson, *oc).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, "sensor_calib")) << s;
}

// A TUM Traffic camera file with a station pose (R, t, projection_matrix) and a LiDAR projection.
std::string TumCameraJson(const Eigen::Matrix3d& k, const Matrix34d& station_p,
                          const Eigen::Matrix3d& r, const Eigen::Vector3d& t,
                          const Matrix34d& from_lidar) {
  auto rows = [](const Eigen::MatrixXd& m) {
    std::string out = "[";
    for (int i = 0; i < m.rows(); ++i) {
      out += i ? ", [" : "[";
      for (int j = 0; j < m.cols(); ++j) out += (j ? ", " : "") + Num(m(i, j));
      out += "]";
    }
    return out + "]";
  };
  return absl::StrCat(
      "{\"image_width\": 1920, \"image_height\": 1200, \"intrinsic_camera_matrix\": ", rows(k),
      ", \"dist_coefficients\": [-0.17, 0.12, -1e-4, -2e-3, -0.03], ",
      "\"rotation_matrix\": ", rows(r), ", \"translation_matrix\": [", Num(t(0)), ", ", Num(t(1)),
      ", ", Num(t(2)), "], \"projection_matrix\": ", rows(station_p),
      ", \"projection_from_lidar_a\": ", rows(from_lidar), "}");
}

TEST(CalibFormatsTest, ProjectionInconsistentWithKRtIsRefusedWithTheFigure) {
  const CameraCalibration c = MakeCalibration(5);
  const Eigen::Matrix3d& k = c.intrinsics.K;
  const Eigen::Matrix3d r = c.T_camera_lidar.linear();
  const Eigen::Vector3d t = c.T_camera_lidar.translation();
  Matrix34d rt;
  rt << r, t;
  const Matrix34d good = k * rt;
  const std::string dir = FreshDir("inconsistent");
  const std::string path = dir + "/cam.json";

  WriteFile(path, TumCameraJson(k, good, r, t, good));
  absl::StatusOr<CameraCalibration> ok = Import(CalibFormat::kTumTrafficJson, {path});
  ASSERT_TRUE(ok.ok()) << ok.status();
  ExpectSamePose(ok->T_camera_lidar, c.T_camera_lidar, 1e-9);

  // projection_matrix shifted by 10 in its u offset: at the nearest check depth (5 m) that is
  // 10 / 5 = 2 px.
  Matrix34d shifted = good;
  shifted(0, 3) += 10;
  WriteFile(path, TumCameraJson(k, shifted, r, t, good));
  absl::Status s = Import(CalibFormat::kTumTrafficJson, {path}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, "projection_matrix")) << s;
  EXPECT_NEAR(FigureAfter(s, "disagrees with K [rotation_matrix | translation_matrix] by "), 2.0,
              1e-6)
      << s;

  // A LiDAR projection whose K^-1 P is stretched by 1% along x: not a rotation.
  Eigen::Matrix3d stretched = Eigen::Vector3d(1.01, 1, 1).asDiagonal() * r;
  const double expected = Orthonormality(stretched / std::cbrt(stretched.determinant()));
  Matrix34d rt_bad;
  rt_bad << stretched, t;
  WriteFile(path, TumCameraJson(k, good, r, t, k * rt_bad));
  s = Import(CalibFormat::kTumTrafficJson, {path}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, "projection_from_lidar_a")) << s;
  EXPECT_NEAR(FigureAfter(s, "||R^T R - I|| = "), expected, 1e-5 * expected) << s;

  // Stretched by 3e-4: within the rotation tolerance, but the orthonormalised K [R | t] then moves
  // pixels by ~0.3 px, more than a 0.1 px limit.
  stretched = Eigen::Vector3d(1 + 3e-4, 1, 1).asDiagonal() * r;
  rt_bad << stretched, t;
  WriteFile(path, TumCameraJson(k, good, r, t, k * rt_bad));
  ImportOptions tight;
  tight.max_projection_error_px = 0.1;
  s = Import(CalibFormat::kTumTrafficJson, {path}, tight).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  const double px = FigureAfter(s, "P disagrees with K [R | t] by ");
  EXPECT_GT(px, 0.1) << s;
  EXPECT_LT(px, 1.0) << s;
}

TEST(CalibFormatsTest, CameraMatrixNeedsPositiveFocalLengthsAndAPrincipalPointInTheImage) {
  const std::string dir = FreshDir("camera_matrix");
  const std::string path = dir + "/cam.json";
  const std::string good = ReadFile(Tum("s040_camera_basler_north_16mm"));
  WriteFile(path, Replace(good, "907.839058", "2500"));
  absl::Status s = Import(CalibFormat::kTumTrafficJson, {path}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, "principal point (2500, 589.071)") && Contains(s, "1920x1200")) << s;
  WriteFile(path, Replace(good, "589.071478", "-3"));
  s = Import(CalibFormat::kTumTrafficJson, {path}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s) && Contains(s, "principal point")) << s;
  WriteFile(path, Replace(good, "2783.31261", "-2783.31261"));
  s = Import(CalibFormat::kTumTrafficJson, {path}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s) && Contains(s, "fx and fy must be positive")) << s;
}

TEST(CalibFormatsTest, ImageSizeMismatchNamesBothSizes) {
  const CameraCalibration c = MakeCalibration(5);
  const std::string dir = FreshDir("size");
  absl::StatusOr<std::vector<std::string>> paths =
      ExportCalibration(CalibFormat::kOpenCvYaml, c, dir, {});
  ASSERT_TRUE(paths.ok()) << paths.status();
  for (const char* ext : {".png", ".jpg"}) {
    ImportOptions options;
    options.image_bytes = Png(64, 48, ext);
    options.image_name = absl::StrCat("tiny", ext);
    const absl::Status s = Import(CalibFormat::kOpenCvYaml, *paths, options).status();
    EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
    EXPECT_TRUE(Contains(s, "1920x1200")) << s;
    EXPECT_TRUE(Contains(s, "64x48")) << s;
    EXPECT_TRUE(Contains(s, options.image_name)) << s;
  }
  ImportOptions matching;
  matching.image_bytes = Png(1920, 1200);
  EXPECT_TRUE(Import(CalibFormat::kOpenCvYaml, *paths, matching).ok());
  ImportOptions not_an_image;
  not_an_image.image_bytes = "not an image";
  EXPECT_TRUE(
      absl::IsInvalidArgument(Import(CalibFormat::kOpenCvYaml, *paths, not_an_image).status()));
}

TEST(CalibFormatsTest, NonFiniteValuesAreRefusedNamingFileAndKey) {
  const CameraCalibration c = MakeCalibration(5);
  const std::string dir = FreshDir("nan");
  // OpenCV YAML
  ASSERT_TRUE(ExportCalibration(CalibFormat::kOpenCvYaml, c, dir, {}).ok());
  const std::string yaml = dir + "/cam_south.yaml";
  WriteFile(yaml, Replace(ReadFile(yaml), "1.4025000000000000e+03", ".Nan"));
  absl::Status s = Import(CalibFormat::kOpenCvYaml, {yaml}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, yaml) && Contains(s, "camera_matrix")) << s;
  // ROS
  ASSERT_TRUE(ExportCalibration(CalibFormat::kRosCameraInfo, c, dir, {}).ok());
  const std::string ros = dir + "/cam_south_camera_info.yaml";
  WriteFile(ros, Replace(ReadFile(ros), Num(-0.21), ".inf"));
  s = Import(CalibFormat::kRosCameraInfo, {ros}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, ros) && Contains(s, "distortion_coefficients")) << s;
  // KITTI
  const std::string kitti = dir + "/calib.txt";
  WriteFile(kitti, "P2: 700 0 600 0 0 700 180 0 0 0 nan 0\n");
  s = Import(CalibFormat::kKittiCalib, {kitti}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, kitti) && Contains(s, "P2")) << s;
  // OpenCalib (Python's json writes NaN)
  const std::string oc = dir + "/center_camera-intrinsic.json";
  WriteFile(oc, Replace(ReadFile(Data("opencalib-lidar2camera/center_camera-intrinsic.json")),
                        "2109.75", "NaN"));
  s = Import(CalibFormat::kOpenCalibJson, {oc}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, oc) && Contains(s, "cam_K")) << s;
  // TUM Traffic
  const std::string tum = dir + "/s040.json";
  WriteFile(tum, Replace(ReadFile(Tum("s040_camera_basler_north_16mm")), "1.3218846850012242",
                         "Infinity"));
  s = Import(CalibFormat::kTumTrafficJson, {tum}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, tum) && Contains(s, "dist_coefficients[4]")) << s;
}

TEST(CalibFormatsTest, MissingKeysAndWrongShapesAreDataLossNamingTheKey) {
  const CameraCalibration c = MakeCalibration(5);
  const std::string dir = FreshDir("missing");
  // TUM Traffic without dist_coefficients.
  const std::string tum = dir + "/s040.json";
  WriteFile(tum, Replace(ReadFile(Tum("s040_camera_basler_north_16mm")), "\"dist_coefficients\"",
                         "\"renamed\""));
  absl::Status s = Import(CalibFormat::kTumTrafficJson, {tum}).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_TRUE(Contains(s, tum) && Contains(s, "dist_coefficients")) << s;
  // ROS without projection_matrix; then a camera_matrix of the wrong shape.
  ASSERT_TRUE(ExportCalibration(CalibFormat::kRosCameraInfo, c, dir, {}).ok());
  const std::string ros = dir + "/cam_south_camera_info.yaml";
  const std::string ros_text = ReadFile(ros);
  WriteFile(ros, Replace(ros_text, "projection_matrix:", "projection:"));
  s = Import(CalibFormat::kRosCameraInfo, {ros}).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_TRUE(Contains(s, "projection_matrix")) << s;
  WriteFile(ros, Replace(ros_text, "camera_matrix:\n  rows: 3", "camera_matrix:\n  rows: 2"));
  s = Import(CalibFormat::kRosCameraInfo, {ros}).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_TRUE(Contains(s, "camera_matrix")) << s;
  // KITTI without P2.
  WriteFile(dir + "/calib.txt", "P0: 700 0 600 0 0 700 180 0 0 0 1 0\n");
  ImportOptions size;
  size.image_width_px = 1920;
  size.image_height_px = 1200;
  s = Import(CalibFormat::kKittiCalib, {dir + "/calib.txt"}, size).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_TRUE(Contains(s, "P2")) << s;
  // OpenCalib without cam_K.
  const std::string oc = dir + "/center_camera-intrinsic.json";
  WriteFile(oc, Replace(ReadFile(Data("opencalib-lidar2camera/center_camera-intrinsic.json")),
                        "\"cam_K\"", "\"cam_k\""));
  s = Import(CalibFormat::kOpenCalibJson, {oc}).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_TRUE(Contains(s, "cam_K")) << s;
  // OpenCV without camera_matrix (calib_io's message).
  WriteFile(dir + "/k.yaml", "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n");
  s = Import(CalibFormat::kOpenCvYaml, {dir + "/k.yaml"}).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_TRUE(Contains(s, "camera_matrix")) << s;
  // A file that does not parse.
  WriteFile(tum, "{ \"image_width\": 1920, [[[");
  s = Import(CalibFormat::kTumTrafficJson, {tum}).status();
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_TRUE(Contains(s, tum)) << s;
}

TEST(CalibFormatsTest, MissingFilesAreNotFoundAndGarbageNeverThrows) {
  const std::string missing = "/nonexistent/dir/calib";
  for (CalibFormat f :
       {CalibFormat::kOpenCvYaml, CalibFormat::kRosCameraInfo, CalibFormat::kKittiCalib,
        CalibFormat::kOpenCalibJson, CalibFormat::kTumTrafficJson}) {
    const absl::Status s = Import(f, {missing}).status();
    EXPECT_TRUE(absl::IsNotFound(s)) << CalibFormatName(f) << ": " << s;
    EXPECT_TRUE(Contains(s, missing)) << s;
  }
  EXPECT_TRUE(absl::IsNotFound(
      Import(CalibFormat::kOpenCalibJson,
             {Data("opencalib-lidar2camera/center_camera-intrinsic.json"), missing})
          .status()));
  const std::string dir = FreshDir("garbage");
  // A directory where a file should be: the path, not the contents, is wrong.
  for (CalibFormat f :
       {CalibFormat::kOpenCvYaml, CalibFormat::kRosCameraInfo, CalibFormat::kKittiCalib,
        CalibFormat::kOpenCalibJson, CalibFormat::kTumTrafficJson}) {
    const absl::Status s = Import(f, {dir}).status();
    EXPECT_TRUE(absl::IsInvalidArgument(s)) << CalibFormatName(f) << ": " << s;
    EXPECT_TRUE(Contains(s, "is a directory")) << s;
  }
  const std::string garbage = dir + "/garbage";
  const char kGarbage[] = "\x01\x02\xff{[ \"a\": %YAML \x00 P2: x";
  WriteFile(garbage, std::string(kGarbage, sizeof(kGarbage) - 1));
  for (CalibFormat f :
       {CalibFormat::kOpenCvYaml, CalibFormat::kRosCameraInfo, CalibFormat::kKittiCalib,
        CalibFormat::kOpenCalibJson, CalibFormat::kTumTrafficJson}) {
    absl::StatusOr<CameraCalibration> c;
    EXPECT_NO_THROW(c = Import(f, {garbage}));
    EXPECT_FALSE(c.ok()) << CalibFormatName(f);
  }
  // Wrong number of files, bad options.
  EXPECT_TRUE(absl::IsInvalidArgument(Import(CalibFormat::kOpenCvYaml, {}).status()));
  EXPECT_TRUE(
      absl::IsInvalidArgument(Import(CalibFormat::kRosCameraInfo, {garbage, garbage}).status()));
  ImportOptions bad;
  bad.max_rotation_error = 0;
  EXPECT_TRUE(absl::IsInvalidArgument(bad.Validate()));
  EXPECT_TRUE(absl::IsInvalidArgument(Import(CalibFormat::kOpenCvYaml, {garbage}, bad).status()));
  bad = {};
  bad.image_width_px = 640;
  EXPECT_TRUE(absl::IsInvalidArgument(bad.Validate()));
  EXPECT_TRUE(ImportOptions{}.Validate().ok());
  EXPECT_TRUE(ExportOptions{}.Validate().ok());
}

TEST(CalibFormatsTest, KittiFoldsP2sBaselineIntoThePose) {
  // KITTI-style numbers: P2 = K [I | b] with camera 2 offset from the rectified camera 0, a small
  // R0_rect. Truth: KITTI's own projection P2 * R0_rect * Tr_velo_to_cam * X.
  Eigen::Matrix3d k;
  k << 721.5377, 0, 609.5593, 0, 721.5377, 172.854, 0, 0, 1;
  const Eigen::Vector3d b(0.0597, -3.6e-4, 2.75e-3);
  Matrix34d p2;
  p2 << k, k * b;
  const Eigen::Matrix3d r0 =
      (Eigen::AngleAxisd(0.3 * kDeg, Eigen::Vector3d(0.2, 1, -0.4).normalized()))
          .toRotationMatrix();
  Eigen::Matrix4d tr = Eigen::Matrix4d::Identity();
  tr.topLeftCorner<3, 3>() << 0, -1, 0, 0, 0, -1, 1, 0, 0;
  tr.topLeftCorner<3, 3>() =
      tr.topLeftCorner<3, 3>() *
      Eigen::AngleAxisd(0.8 * kDeg, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  tr.topRightCorner<3, 1>() = Eigen::Vector3d(-4.07e-3, -7.63e-2, -2.72e-1);
  auto line = [](const char* key, const Eigen::MatrixXd& m) {
    std::string out = absl::StrCat(key, ":");
    for (int r = 0; r < m.rows(); ++r) {
      for (int c = 0; c < m.cols(); ++c) out += " " + Num(m(r, c));
    }
    return out + "\n";
  };
  const std::string dir = FreshDir("kitti_baseline");
  Matrix34d p0;
  p0 << k, Eigen::Vector3d::Zero();
  WriteFile(dir + "/000000.txt", line("P0", p0) + line("P1", p0) + line("P2", p2) + line("P3", p2) +
                                     line("R0_rect", r0) + line("Tr_velo_to_cam", tr.topRows<3>()) +
                                     line("Tr_imu_to_velo", Matrix34d::Identity()) + "\n");
  ImportOptions size;
  size.image_width_px = 1242;
  size.image_height_px = 375;
  absl::StatusOr<CameraCalibration> c =
      Import(CalibFormat::kKittiCalib, {dir + "/000000.txt"}, size);
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_LE(MaxAbsDiff(c->intrinsics.K, k), 1e-12);
  Eigen::Matrix4d r0h = Eigen::Matrix4d::Identity();
  r0h.topLeftCorner<3, 3>() = r0;
  double worst = 0;
  for (const Eigen::Vector3d& x :
       {Eigen::Vector3d(8, 1, -1.6), Eigen::Vector3d(25, -6, -1.7), Eigen::Vector3d(60, 12, 0.5)}) {
    const Eigen::Vector2d kitti = (p2 * r0h * tr * x.homogeneous()).hnormalized();
    const Eigen::Vector2d ours = (c->intrinsics.K * (c->T_camera_lidar * x)).hnormalized();
    worst = std::max(worst, (kitti - ours).norm());
  }
  EXPECT_LT(worst, 1e-9);
  // Without the baseline the pose would be off by b: check it is there.
  EXPECT_LE(MaxAbsDiff(c->T_camera_lidar.translation(), r0 * tr.topRightCorner<3, 1>() + b), 1e-12);
}

TEST(CalibFormatsTest, RosCameraInfoAsCameraCalibrationParsersWritesIt) {
  const std::string dir = FreshDir("ros_file");
  const std::string path = dir + "/narrow_stereo.yaml";
  const std::string text =
      "image_width: 640\nimage_height: 480\ncamera_name: narrow_stereo\ncamera_matrix:\n"
      "  rows: 3\n  cols: 3\n  data: [635.7, 0, 324.4, 0, 634.2, 237.7, 0, 0, 1]\n"
      "distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n"
      "  data: [-0.3, 0.1, 0.001, -0.0005, 0]\nrectification_matrix:\n  rows: 3\n  cols: 3\n"
      "  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nprojection_matrix:\n  rows: 3\n  cols: 4\n"
      "  data: [620.1, 0, 322.3, 0, 0, 625.5, 236.9, 0, 0, 0, 1, 0]\n";
  WriteFile(path, text);
  absl::StatusOr<CameraCalibration> c = Import(CalibFormat::kRosCameraInfo, {path});
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_EQ(c->camera_name, "narrow_stereo");
  EXPECT_EQ(c->intrinsics.K(0, 0), 635.7);
  EXPECT_EQ(c->intrinsics.K(1, 2), 237.7);
  EXPECT_EQ(c->intrinsics.distortion, (std::vector<double>{-0.3, 0.1, 0.001, -0.0005, 0}));
  // A stereo pair's right camera (Tx != 0) is not monocular.
  WriteFile(path, Replace(text, "322.3, 0,", "322.3, -37.2,"));
  absl::Status s = Import(CalibFormat::kRosCameraInfo, {path}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, "monocular")) << s;
  // A fisheye model is not OpenCV's pinhole model.
  WriteFile(path, Replace(text, "plumb_bob", "equidistant"));
  s = Import(CalibFormat::kRosCameraInfo, {path}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, "equidistant")) << s;
  // A rectification that is not a rotation, with the figure.
  WriteFile(path, Replace(text, "data: [1, 0, 0, 0, 1, 0, 0, 0, 1]",
                          "data: [1, 0, 0, 0, 1.1, 0, 0, 0, 1]"));
  s = Import(CalibFormat::kRosCameraInfo, {path}).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, "rectification_matrix")) << s;
  EXPECT_NEAR(FigureAfter(s, "||R^T R - I|| = "), 0.21, 1e-9) << s;
  // Asked for another camera than the file's.
  WriteFile(path, text);
  ImportOptions other;
  other.camera_name = "wide";
  s = Import(CalibFormat::kRosCameraInfo, {path}, other).status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
}

TEST(CalibFormatsTest, OpenCalibFilesOfDifferentCamerasAreNotPaired) {
  const std::string dir = FreshDir("pair");
  const std::string intrinsic = dir + "/left_camera-intrinsic.json";
  WriteFile(intrinsic,
            Replace(ReadFile(Data("opencalib-lidar2camera/center_camera-intrinsic.json")),
                    "\"sensor_name\": \"center_camera\"", "\"sensor_name\": \"left_camera\""));
  const absl::Status s =
      Import(CalibFormat::kOpenCalibJson,
             {intrinsic,
              Data("opencalib-lidar2camera/top_center_lidar-to-center_camera-extrinsic.json")})
          .status();
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_TRUE(Contains(s, "left_camera") && Contains(s, "center_camera")) << s;
}

TEST(CalibFormatsTest, ExportRefusesInvalidCalibrationsAndNames) {
  CameraCalibration c = MakeCalibration(5);
  const std::string dir = FreshDir("export_checks");
  c.camera_name = "../escape";
  EXPECT_TRUE(
      absl::IsInvalidArgument(ExportCalibration(CalibFormat::kOpenCvYaml, c, dir, {}).status()));
  c = MakeCalibration(5);
  c.intrinsics.K(0, 0) = -1;
  EXPECT_TRUE(absl::IsInvalidArgument(
      ExportCalibration(CalibFormat::kTumTrafficJson, c, dir, {}).status()));
  c = MakeCalibration(5);
  c.T_camera_lidar.linear()(0, 0) += 0.1;
  EXPECT_TRUE(
      absl::IsInvalidArgument(ExportCalibration(CalibFormat::kOpenCalibJson, c, dir, {}).status()));
  c = MakeCalibration(5);
  c.camera_name.clear();
  c.has_extrinsics = false;
  absl::StatusOr<std::vector<std::string>> paths =
      ExportCalibration(CalibFormat::kOpenCvYaml, c, dir + "/new/sub", {});
  ASSERT_TRUE(paths.ok()) << paths.status();
  EXPECT_EQ(*paths, std::vector<std::string>{dir + "/new/sub/camera.yaml"});
  absl::StatusOr<CameraCalibration> back = Import(CalibFormat::kOpenCvYaml, *paths);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_FALSE(back->has_extrinsics);
}

}  // namespace
}  // namespace roadcalib
