// The site-bundle reader against ../shared/docs/site-bundle.md: column order, comments, extra
// columns, optional files, and errors that name the file at fault.
#include "client/bundle.h"

#include <unistd.h>

#include <array>
#include <filesystem>
#include <fstream>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "client/csv.h"
#include "gtest/gtest.h"
#include "opencv2/core.hpp"
#include "opencv2/imgcodecs.hpp"

namespace roadcalib::client {
namespace {

namespace fs = std::filesystem;

void Write(const fs::path& p, const std::string& text) {
  fs::create_directories(p.parent_path());
  std::ofstream(p) << text;
}

class BundleTest : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/rc_bundle_test_XXXXXX";
    dir_ = mkdtemp(tmpl);
    Write(dir_ / "site.yaml",
          "format: 1\n"
          "site_id: jiading-0042            # a comment\n"
          "name: Boyuan Rd / Moyu Rd\n"
          "origin: {lat: 31.2840, lon: 121.2110, h: 4.5}\n"
          "cameras:\n"
          "  - {id: cam-north, lidar: lidar-1}\n"
          "lidars:\n"
          "  - {id: lidar-1}\n");
    Write(dir_ / "cameras/cam-north/intrinsics.yaml",
          "%YAML:1.0\n---\nimage_width: 1920\nimage_height: 1080\n"
          "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
          "   data: [ 1000., 0., 960., 0., 1000., 540., 0., 0., 1. ]\n"
          "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
          "   data: [ -0.3, 0.1, 0.0001, -0.0002, -0.02 ]\n");
    Write(dir_ / "lidars/lidar-1/road.pcd",
          "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
          "COUNT 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n"
          "1 2 -5 10\n3 4 -5 11\n5 6 -5 12\n");
    Write(dir_ / "lidars/lidar-1/control_points.csv",
          "# RTK survey\nid,lat,lon,alt,x,y,z,sigma_h,note\n"
          "cp1,31.2841,121.2111,4.4,10.0,2.0,-5.0,0.01,kerb\n"
          "cp2,31.2842,121.2112,4.4,20.0,3.0,-5.0,0.01,\n");
    Write(dir_ / "pairs/cam-north__lidar-1/cones.csv",
          "u,v,id,x,y,z\n100.5,200.25,c1,1,2,3\n# skipped\n300,400,c2,4,5,6\n");
  }
  void TearDown() override { fs::remove_all(dir_); }
  fs::path dir_;
};

TEST_F(BundleTest, ReadsTheSpecExample) {
  auto b = ReadBundle(dir_.string());
  ASSERT_TRUE(b.ok()) << b.status();
  EXPECT_EQ(b->site.site_id(), "jiading-0042");
  EXPECT_EQ(b->site.name(), "Boyuan Rd / Moyu Rd");
  ASSERT_TRUE(b->site.has_origin());
  EXPECT_DOUBLE_EQ(b->site.origin().alt_m(), 4.5);
  ASSERT_EQ(b->cameras.size(), 1u);
  const BundleCamera& cam = b->cameras[0];
  EXPECT_EQ(cam.lidar_id, "lidar-1");
  ASSERT_TRUE(cam.intrinsics.has_value());
  EXPECT_EQ(cam.intrinsics->image_height_px(), 1080u);
  EXPECT_EQ(cam.intrinsics->distortion_size(), 5);
  EXPECT_DOUBLE_EQ(cam.intrinsics->distortion(4), -0.02);
  ASSERT_EQ(cam.cones.size(), 2u);  // comment line skipped, columns in another order
  EXPECT_EQ(cam.cones[0].id(), "c1");
  EXPECT_DOUBLE_EQ(cam.cones[0].u_px(), 100.5);
  EXPECT_DOUBLE_EQ(cam.cones[1].point_lidar().z_m(), 6);
  EXPECT_TRUE(cam.queries.empty());  // optional
  ASSERT_EQ(b->lidars.size(), 1u);
  ASSERT_EQ(b->lidars[0].control_points.size(), 2u);
  EXPECT_DOUBLE_EQ(b->lidars[0].control_points[1].wgs84().lon_deg(), 121.2112);
  EXPECT_DOUBLE_EQ(b->lidars[0].control_points[0].sigma_h_m(), 0.01);
  EXPECT_DOUBLE_EQ(b->lidars[0].control_points[0].sigma_v_m(), 0);  // column absent
  uint64_t n = 0;
  auto packed = ReadLidarCloud(b->lidars[0], &n);
  ASSERT_TRUE(packed.ok()) << packed.status();
  EXPECT_EQ(n, 3u);
  EXPECT_EQ(packed->size(), 48u);
}

TEST_F(BundleTest, ErrorsNameTheFile) {
  fs::remove(dir_ / "pairs/cam-north__lidar-1/cones.csv");
  auto b = ReadBundle(dir_.string());
  ASSERT_FALSE(b.ok());
  EXPECT_NE(b.status().message().find("pairs/cam-north__lidar-1/cones.csv"), std::string::npos)
      << b.status();

  Write(dir_ / "pairs/cam-north__lidar-1/cones.csv", "id,x,y,z,u\nc1,1,2,3,4\n");
  b = ReadBundle(dir_.string());
  ASSERT_FALSE(b.ok());
  EXPECT_NE(b.status().message().find("missing column(s) v"), std::string::npos) << b.status();

  Write(dir_ / "pairs/cam-north__lidar-1/cones.csv", "id,x,y,z,u,v\nc1,1,2,abc,4,5\n");
  b = ReadBundle(dir_.string());
  ASSERT_FALSE(b.ok());
  EXPECT_NE(b.status().message().find("cones.csv:2"), std::string::npos) << b.status();

  // A blank id is refused with its line: the solver would name the row by its index, which may
  // be another row's id.
  Write(dir_ / "pairs/cam-north__lidar-1/cones.csv", "id,x,y,z,u,v\nc1,1,2,3,4,5\n,1,2,3,4,5\n");
  b = ReadBundle(dir_.string());
  ASSERT_FALSE(b.ok());
  EXPECT_NE(b.status().message().find("cones.csv:3: column 'id' is empty"), std::string::npos)
      << b.status();

  // An origin without its height names the key, not yaml-cpp's "invalid node".
  const fs::path site_yaml = dir_ / "site.yaml";
  std::string site;
  std::getline(std::ifstream(site_yaml), site, '\0');
  const std::string with_h = "origin: {lat: 31.2840, lon: 121.2110, h: 4.5}";
  ASSERT_NE(site.find(with_h), std::string::npos);
  for (const auto& [origin, error] : std::vector<std::pair<std::string, std::string>>{
           {"origin: {lat: 31.2840, lon: 121.2110}", "site.yaml: origin: missing key 'h'"},
           {"origin: {lat: 31.2840, h: 4.5}", "site.yaml: origin: missing key 'lon'"},
           {"origin: [31.2840, 121.2110, 4.5]", "site.yaml: origin: must be {lat: , lon: , h: }"},
           {"origin: {lat: north, lon: 121.2110, h: 4.5}", "site.yaml: origin: key 'lat': "},
           // A misspelt key would silently take the default (the centroid as the origin).
           {"orign: {lat: 31.2840, lon: 121.2110, h: 4.5}",
            "site.yaml: unknown key 'orign' (the format's keys here: format, site_id, name, "
            "origin, cameras, lidars)"},
           {"origin: {lat: 31.2840, lon: 121.2110, h: 4.5, alt: 4.5}",
            "site.yaml: origin: unknown key 'alt'"},
           {"origin: {lat: 31.2840, lon: 121.2110, h: 4.5}\nlidars:\n  - {id: lidar-2}",
            "site.yaml: key 'lidars' is given twice"},
           {"origin: {lat: 31.2840, lon: 121.2110, h: 4.5, lat: 31.2841}",
            "site.yaml: origin: key 'lat' is given twice"}}) {
    std::string edited = site;
    edited.replace(edited.find(with_h), with_h.size(), origin);
    Write(site_yaml, edited);
    b = ReadBundle(dir_.string());
    ASSERT_FALSE(b.ok()) << origin;
    EXPECT_NE(b.status().message().find(error), std::string::npos) << b.status();
  }

  // Intrinsics given twice (a file and a checkerboard): the format takes one, and which one was
  // meant is not the reader's to guess.
  Write(site_yaml, site);
  Write(dir_ / "cameras/cam-north/checkerboard/board.yaml",
        "{inner_corners: [9, 6], square_size_m: 0.05}\n");
  b = ReadBundle(dir_.string());
  ASSERT_FALSE(b.ok());
  EXPECT_NE(b.status().message().find(
                "cameras/cam-north: both intrinsics.yaml and checkerboard/; the format takes one"),
            std::string::npos)
      << b.status();
  fs::remove_all(dir_ / "cameras/cam-north/checkerboard");

  Write(dir_ / "site.yaml", "format: 2\nsite_id: x\n");
  b = ReadBundle(dir_.string());
  ASSERT_FALSE(b.ok());
  EXPECT_NE(b.status().message().find("site.yaml"), std::string::npos) << b.status();
}

// yaml-cpp reads a blank value, or ~, as the string "null": an id left blank must be refused, not
// calibrated as a site (or a LiDAR) named "null"; a blank name is no name.
TEST_F(BundleTest, ABlankValueIsNoValueNotTheStringNull) {
  const fs::path site_yaml = dir_ / "site.yaml";
  std::string site;
  std::getline(std::ifstream(site_yaml), site, '\0');
  const auto with = [&](const std::string& from, const std::string& to) {
    std::string edited = site;
    const size_t at = edited.find(from);
    EXPECT_NE(at, std::string::npos) << from;
    edited.replace(at, from.size(), to);
    Write(site_yaml, edited);
    return ReadBundle(dir_.string());
  };
  for (const auto& [from, to, error] : std::vector<std::array<std::string, 3>>{
           {"site_id: jiading-0042", "site_id:", "site.yaml: key 'site_id' has no value"},
           {"site_id: jiading-0042", "site_id: ~", "site.yaml: key 'site_id' has no value"},
           {"{id: lidar-1}", "{id: }", "site.yaml: lidars[0]: key 'id' has no value"},
           {"{id: cam-north, lidar: lidar-1}", "{id: cam-north, lidar: }",
            "site.yaml: cameras[0]: key 'lidar' has no value"},
           {"{id: cam-north, lidar: lidar-1}", "{id: ~, lidar: lidar-1}",
            "site.yaml: cameras[0]: key 'id' has no value"}}) {
    absl::StatusOr<Bundle> b = with(from, to);
    ASSERT_FALSE(b.ok()) << to;
    EXPECT_TRUE(absl::IsInvalidArgument(b.status())) << b.status();
    EXPECT_NE(b.status().message().find(error), std::string::npos) << b.status();
  }
  for (const char* blank : {"name:", "name: ~"}) {
    absl::StatusOr<Bundle> b = with("name: Boyuan Rd / Moyu Rd", blank);
    ASSERT_TRUE(b.ok()) << blank << ": " << b.status();
    EXPECT_EQ(b->site.name(), "") << blank;
  }
  absl::StatusOr<Bundle> quoted = with("name: Boyuan Rd / Moyu Rd", "name: \"null\"");
  ASSERT_TRUE(quoted.ok()) << quoted.status();
  EXPECT_EQ(quoted->site.name(), "null");  // quoted, it is the text
}

// The spec example is readable but too small to calibrate (2 cones, 2 control points): the check
// a calibration runs first names the file and the format's minimum, and then what each step's RPC
// would refuse, in the server's words after the file and the step.
TEST_F(BundleTest, CalibrationNeedsWhatTheFormatStates) {
  auto check = [&]() {
    absl::StatusOr<Bundle> b = ReadBundle(dir_.string());
    EXPECT_TRUE(b.ok()) << b.status();
    return b.ok() ? CheckBundleForCalibration(*b) : b.status();
  };
  auto expect_error = [&](const std::string& needle) {
    const absl::Status s = check();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_NE(s.message().find(needle), std::string::npos) << s;
  };
  expect_error("lidars/lidar-1/control_points.csv: 2 point(s); the format needs at least 4");
  const std::string header = "id,lat,lon,alt,x,y,z\n";
  const std::string a = "a,31.2841,121.2111,4,", b = "b,31.2842,121.2111,4,",
                    c = "c,31.2842,121.2113,4,", d = "d,31.2843,121.2111,4,";
  const std::string good = header + a + "0,0,-5\n" + b + "10,0,-5\n" + c + "20,5,-5\n";
  Write(dir_ / "lidars/lidar-1/control_points.csv", good + d + "30,0,-5\n");
  expect_error("pairs/cam-north__lidar-1/cones.csv: 2 row(s); the format needs at least 6");
  std::string cones = "id,x,y,z,u,v\n";
  for (int i = 0; i < 6; ++i)
    cones += absl::StrCat("c", i, ",", i, ",2,3,", 600 + 100 * i, ",500\n");
  Write(dir_ / "pairs/cam-north__lidar-1/cones.csv", cones);
  EXPECT_TRUE(check().ok()) << check();

  // Four points on one line (1 mm off it).
  Write(dir_ / "lidars/lidar-1/control_points.csv",
        header + a + "0,0,-5\n" + b + "10,0,-5\n" + c + "20,0.001,-5\n" + d + "30,0,-5\n");
  expect_error(
      "lidars/lidar-1/control_points.csv: Georeference: control_points: the "
      "LiDAR points are (nearly) collinear");
  // 20 cm off the line is still a line to Georeference (it needs 0.5 m RMS across it).
  Write(dir_ / "lidars/lidar-1/control_points.csv",
        header + a + "0,0,-5\n" + b + "10,0.2,-5\n" + c + "20,0,-5\n" + d + "30,0.2,-5\n");
  expect_error("are (nearly) collinear");
  Write(dir_ / "lidars/lidar-1/control_points.csv", good + "d,31.2843,121.2111,nan,30,0,-5\n");
  // The row is named by its id too (the server numbers them).
  expect_error("Georeference: control_points[3].wgs84.alt_m (id 'd'): not finite");
  Write(dir_ / "lidars/lidar-1/control_points.csv", good + "b,31.2843,121.2111,4,30,0,-5\n");
  expect_error("Georeference: control_points[3].id: 'b' repeats control_points[1]");
  Write(dir_ / "lidars/lidar-1/control_points.csv", good + d + "30,0,-5\n");

  Write(dir_ / "pairs/cam-north__lidar-1/cones.csv", cones + "c9,1,2,3,1919.6,500\n");
  expect_error(
      "pairs/cam-north__lidar-1/cones.csv: SolveExtrinsics: "
      "correspondences[6].u_px/v_px (id 'c9'): (1919.6, 500.0) is outside the 1920x1080 image");
  Write(dir_ / "pairs/cam-north__lidar-1/cones.csv", cones + "c9,1,inf,3,100,500\n");
  expect_error("SolveExtrinsics: correspondences[6].point_lidar (id 'c9'): not finite");
  Write(dir_ / "pairs/cam-north__lidar-1/cones.csv", cones + "c2,1,2,3,700,500\n");
  expect_error("SolveExtrinsics: correspondences[6].id: 'c2' repeats");
  Write(dir_ / "pairs/cam-north__lidar-1/cones.csv", cones);

  // A scan of no points, where FitRoad would refuse it.
  Write(dir_ / "lidars/lidar-1/road.pcd",
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
        "COUNT 1 1 1 1\nWIDTH 0\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 0\nDATA ascii\n");
  expect_error("lidars/lidar-1/road.pcd: FitRoad: points_xyzi: empty (no points to fit)");
  Write(dir_ / "lidars/lidar-1/road.pcd",
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
        "COUNT 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n"
        "1 2 -5 10\n3 4 -5 11\n5 6 -5 12\n");
  EXPECT_TRUE(check().ok()) << check();

  // Corners that do not fit their board, or lie outside their image, are found before anything is
  // published (the server's CalibrateIntrinsics would refuse them after PutSite).
  fs::remove(dir_ / "cameras/cam-north/intrinsics.yaml");
  Write(dir_ / "cameras/cam-north/checkerboard/board.yaml",
        "{inner_corners: [3, 2], square_size_m: 0.05}\n");
  auto corners = [&](const std::string& points) {
    Write(dir_ / "cameras/cam-north/checkerboard/corners.yaml",
          "%YAML:1.0\n---\nimage_width: 1920\nimage_height: 1080\nimage_points: !!opencv-matrix\n"
          "   rows: 1\n   cols: " +
              std::to_string(std::count(points.begin(), points.end(), ',') / 2 + 1) +
              "\n   dt: \"2f\"\n   data: [ " + points + " ]\n");
  };
  corners("100, 100, 200, 100, 300, 100, 100, 200, 200, 200");  // 5 corners, the board has 6
  expect_error(
      "cameras/cam-north/checkerboard/corners.yaml: CalibrateIntrinsics: "
      "corners.views[0].corners_uv_px: 10 values, the board needs 12");
  corners("100, 100, 200, 100, 300, 100, 100, 200, 200, 200, 2000, 200");
  expect_error("corner 5 at (2000, 200) px lies outside the 1920x1080 image");

  // The board, and the images: decoded here, so that a truncated one, one of another size, or
  // cones outside their size are refused before anything is published.
  Write(dir_ / "cameras/cam-north/checkerboard/board.yaml",
        "{inner_corners: [3, 2], square_size_m: 0}\n");
  expect_error(
      "cameras/cam-north/checkerboard/board.yaml: CalibrateIntrinsics: board.square_size_m: must "
      "be positive and finite (metres), got 0");
  Write(dir_ / "cameras/cam-north/checkerboard/board.yaml",
        "{inner_corners: [0, 2], square_size_m: 0.05}\n");
  expect_error("board.inner_corners_cols/rows: must be in 2..100, got 0x2");
  Write(dir_ / "cameras/cam-north/checkerboard/board.yaml",
        "{inner_corners: [3, 2], square_size_m: 0.05}\n");
  fs::remove(dir_ / "cameras/cam-north/checkerboard/corners.yaml");
  const auto png = [](int width, int height) {
    std::vector<uchar> bytes;
    EXPECT_TRUE(cv::imencode(".png", cv::Mat(height, width, CV_8UC1, cv::Scalar(128)), bytes));
    return std::string(bytes.begin(), bytes.end());
  };
  const fs::path views = dir_ / "cameras/cam-north/checkerboard";
  Write(views / "view00.png", png(1920, 1080));
  Write(views / "view01.png", png(1920, 1081));
  expect_error(
      "cameras/cam-north/checkerboard: CalibrateIntrinsics: images[1] (view01.png): size "
      "1920x1081 differs from the first image's 1920x1080");
  Write(views / "view01.png", png(1920, 1080).substr(0, 200));
  expect_error("images[1] (view01.png): cannot be decoded as PNG or JPEG");
  Write(views / "view01.png", png(960, 540));
  Write(views / "view00.png", png(960, 540));
  expect_error(
      "pairs/cam-north__lidar-1/cones.csv: SolveExtrinsics: correspondences[4].u_px/v_px (id "
      "'c4'): (1000.0, 500.0) is outside the 960x540 image");
  Write(views / "view00.png", png(1920, 1080));
  Write(views / "view01.png", png(1920, 1080));
  EXPECT_TRUE(check().ok()) << check();
}

// board.yaml may choose the distortion model beyond the format's two keys (a lens the default 5
// free terms do not suit: the OpenCV tutorial's corners fold back unless its flags are given):
// OpenCV's flag names or their OR, checked in the reader so that a mistake names the file.
TEST_F(BundleTest, BoardYamlMayChooseTheDistortionModel) {
  fs::remove(dir_ / "cameras/cam-north/intrinsics.yaml");
  Write(dir_ / "cameras/cam-north/checkerboard/corners.yaml",
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
        "image_points: !!opencv-matrix\n   rows: 1\n   cols: 4\n   dt: \"2f\"\n"
        "   data: [ 1., 2., 3., 4., 5., 6., 7., 8. ]\n");
  const fs::path board = dir_ / "cameras/cam-north/checkerboard/board.yaml";
  auto options = [&](const std::string& extra) -> absl::StatusOr<v1::IntrinsicsOptions> {
    Write(board, "inner_corners: [2, 2]\nsquare_size_m: 0.025\n" + extra);
    absl::StatusOr<Bundle> b = ReadBundle(dir_.string());
    if (!b.ok()) return b.status();
    EXPECT_TRUE(b->cameras[0].checkerboard.has_value());
    return b->cameras[0].checkerboard->options();
  };
  // Without the keys: the server's defaults (5 terms, no flags).
  absl::StatusOr<v1::IntrinsicsOptions> o = options("");
  ASSERT_TRUE(o.ok()) << o.status();
  EXPECT_EQ(o->num_distortion_coeffs(), 0u);
  EXPECT_EQ(o->opencv_flags(), 0);
  // OpenCV's values: CALIB_FIX_ASPECT_RATIO 0x2, CALIB_FIX_PRINCIPAL_POINT 0x4,
  // CALIB_ZERO_TANGENT_DIST 0x8, CALIB_FIX_K3 0x80.
  o = options(
      "distortion_coeffs: 8\nopencv_flags: [CALIB_FIX_ASPECT_RATIO, cv::CALIB_ZERO_TANGENT_DIST]\n"
      "fixed_aspect_ratio: 1.5\n");
  ASSERT_TRUE(o.ok()) << o.status();
  EXPECT_EQ(o->num_distortion_coeffs(), 8u);
  EXPECT_EQ(o->opencv_flags(), 0x2 | 0x8);
  EXPECT_EQ(o->fixed_aspect_ratio(), 1.5);
  o = options("opencv_flags: 14\n");  // the tutorial's flagValue
  ASSERT_TRUE(o.ok()) << o.status();
  EXPECT_EQ(o->opencv_flags(), 14);
  o = options("opencv_flags: CALIB_FIX_K3\n");
  ASSERT_TRUE(o.ok()) << o.status();
  EXPECT_EQ(o->opencv_flags(), 0x80);

  const std::string where = "cameras/cam-north/checkerboard/board.yaml: ";
  for (const auto& [extra, error] : std::vector<std::pair<std::string, std::string>>{
           {"opencv_flags: [CALIB_FIX_K7]\n",
            "key 'opencv_flags': 'CALIB_FIX_K7' is not an OpenCV calibration flag (CALIB_"},
           {"distortion_coeffs: 6\n", "distortion_coeffs: must be 4, 5, 8, 12 or 14, got 6"},
           {"opencv_flags: [CALIB_RATIONAL_MODEL]\n",
            "opencv_flags: the distortion model flags (rational, thin prism, tilted) follow from "
            "distortion_coeffs = 5"},
           {"opencv_flags: [CALIB_USE_INTRINSIC_GUESS]\n", "need an initial camera matrix"},
           {"opencv_flags: 1073741824\n", "opencv_flags: bits 0x40000000 are no cv::CALIB_* flag"},
           {"opencv_flags: {a: 1}\n", "key 'opencv_flags': a list of cv::CALIB_* names"},
           {"fixed_aspect_ratio: -1\n", "fixed_aspect_ratio: must be positive, got -1"},
           {"fixed_aspect_ratio: 1.5\n",
            "fixed_aspect_ratio: 1.5 is kept only with CALIB_FIX_ASPECT_RATIO in opencv_flags"},
           {"flags: 14\n", "flags"},
       }) {
    o = options(extra);
    ASSERT_FALSE(o.ok()) << extra;
    EXPECT_TRUE(absl::IsInvalidArgument(o.status())) << o.status();
    EXPECT_NE(o.status().message().find(error), std::string::npos) << o.status();
    EXPECT_NE(o.status().message().find(where), std::string::npos) << o.status();
  }
}

// Where the format says "one of these two", a bundle holding both says which one is read (OpenCV's
// sample writes corners beside its images: a common layout); a sensor folder site.yaml does not
// list is a warning, and a listed one that is missing names what is there; an id listed twice is
// refused naming site.yaml.
TEST_F(BundleTest, SaysWhatIsAmbiguousOrNotRead) {
  Write(dir_ / "lidars/lidar-1/road.xyzi", std::string(16, '\0'));
  auto b = ReadBundle(dir_.string());
  ASSERT_TRUE(b.ok()) << b.status();
  EXPECT_EQ(b->lidars[0].cloud_path, (dir_ / "lidars/lidar-1/road.pcd").string());
  ASSERT_EQ(b->warnings.size(), 1u);
  EXPECT_EQ(b->warnings[0],
            "lidars/lidar-1: both road.pcd and road.xyzi; the format takes one of them: road.pcd "
            "is read, road.xyzi is not");
  fs::remove(dir_ / "lidars/lidar-1/road.xyzi");

  fs::rename(dir_ / "cameras/cam-north", dir_ / "cameras/cam-nort");
  b = ReadBundle(dir_.string());
  ASSERT_TRUE(absl::IsNotFound(b.status())) << b.status();
  EXPECT_NE(b.status().message().find("(cameras/ holds: cam-nort)"), std::string::npos)
      << b.status();
  fs::rename(dir_ / "cameras/cam-nort", dir_ / "cameras/cam-north");

  // corners.yaml beside the images it came from: the corners are read.
  fs::remove(dir_ / "cameras/cam-north/intrinsics.yaml");
  Write(dir_ / "cameras/cam-north/checkerboard/board.yaml",
        "inner_corners: [2, 2]\nsquare_size_m: 0.025\n");
  Write(dir_ / "cameras/cam-north/checkerboard/corners.yaml",
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
        "image_points: !!opencv-matrix\n   rows: 1\n   cols: 4\n   dt: \"2f\"\n"
        "   data: [ 1., 2., 3., 4., 5., 6., 7., 8. ]\n");
  Write(dir_ / "cameras/cam-north/checkerboard/view01.png", "not read");
  b = ReadBundle(dir_.string());
  ASSERT_TRUE(b.ok()) << b.status();
  ASSERT_TRUE(b->cameras[0].checkerboard.has_value());
  EXPECT_TRUE(b->cameras[0].checkerboard->has_corners());
  EXPECT_EQ(b->cameras[0].checkerboard->images().images_size(), 0);
  ASSERT_EQ(b->warnings.size(), 1u);
  EXPECT_EQ(
      b->warnings[0],
      "cameras/cam-north/checkerboard: both corners.yaml and 1 image(s); the format takes one "
      "of them: corners.yaml is read, the images are not");
  fs::remove_all(dir_ / "cameras/cam-north/checkerboard");
  // A byte order mark (Windows editors write one) is not a damaged file.
  Write(dir_ / "cameras/cam-north/intrinsics.yaml",
        "\xEF\xBB\xBF%YAML:1.0\n---\nimage_width: 1920\nimage_height: 1080\n"
        "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
        "   data: [ 1000., 0., 960., 0., 1000., 540., 0., 0., 1. ]\n"
        "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 4\n   dt: d\n"
        "   data: [ 0., 0., 0., 0. ]\n");
  Write(dir_ / "cameras/cam-nrth/intrinsics.yaml", "");
  Write(dir_ / "queries/cam-nrth.csv", "id,u,v\n");
  Write(dir_ / "queries/cam-north.txt", "id,u,v\n");
  Write(dir_ / "Queries/cam-north.csv", "id,u,v\n");
  b = ReadBundle(dir_.string());
  ASSERT_TRUE(b.ok()) << b.status();
  EXPECT_EQ(b->cameras[0].intrinsics->distortion_size(), 4);
  EXPECT_EQ(b->warnings, (std::vector<std::string>{
                             "Queries: not read, the format has site.yaml, cameras/, lidars/, "
                             "pairs/ and queries/",
                             "cameras/cam-nrth: not read, site.yaml lists no such camera",
                             "queries/cam-north.txt: not read, the format's queries are "
                             "queries/<camera>.csv",
                             "queries/cam-nrth.csv: not read, site.yaml lists no such camera"}))
      << absl::StrJoin(b->warnings, "\n");
  fs::remove_all(dir_ / "Queries");
  fs::remove(dir_ / "queries/cam-north.txt");

  // A matrix whose rows and cols do not match its data is named.
  Write(dir_ / "cameras/cam-north/intrinsics.yaml",
        "%YAML:1.0\n---\nimage_width: 1920\nimage_height: 1080\n"
        "camera_matrix: !!opencv-matrix\n   rows: 2\n   cols: 3\n   dt: d\n"
        "   data: [ 1000., 0., 960., 0., 1000., 540., 0., 0., 1. ]\n"
        "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 4\n   dt: d\n"
        "   data: [ 0., 0., 0., 0. ]\n");
  b = ReadBundle(dir_.string());
  ASSERT_FALSE(b.ok());
  EXPECT_NE(b.status().message().find("intrinsics.yaml: camera_matrix: not a valid"),
            std::string::npos)
      << b.status();

  Write(dir_ / "site.yaml",
        "format: 1\nsite_id: s\ncameras:\n  - {id: c, lidar: lidar-1}\n"
        "  - {id: c, lidar: lidar-1}\nlidars:\n  - {id: lidar-1}\n");
  b = ReadBundle(dir_.string());
  ASSERT_FALSE(b.ok());
  EXPECT_NE(b.status().message().find("site.yaml: cameras[1].id: 'c' repeats cameras[0]"),
            std::string::npos)
      << b.status();
  // A site.yaml that does not parse is a damaged file (DATA_LOSS), as README's codes say.
  Write(dir_ / "site.yaml", "format: 1\ncameras: [ {id: c, lidar: lidar-1\n");
  EXPECT_TRUE(absl::IsDataLoss(ReadBundle(dir_.string()).status()))
      << ReadBundle(dir_.string()).status();
}

// A site of several LiDARs and no origin in site.yaml takes the format's default, the centroid of
// the control points, over all of them: one ENU frame for every LiDAR's T_enu_lidar.
TEST_F(BundleTest, SeveralLidarsShareTheCentroidOfAllControlPoints) {
  Write(dir_ / "site.yaml",
        "format: 1\nsite_id: s\ncameras:\n  - {id: cam-north, lidar: lidar-1}\n"
        "lidars:\n  - {id: lidar-1}\n  - {id: lidar-2}\n");
  fs::create_directories(dir_ / "lidars/lidar-2");
  fs::copy(dir_ / "lidars/lidar-1/road.pcd", dir_ / "lidars/lidar-2/road.pcd");
  Write(dir_ / "lidars/lidar-2/control_points.csv",
        "id,lat,lon,alt,x,y,z\ncp1,31.2851,121.2121,5.4,1,2,3\ncp2,31.2852,121.2122,5.4,4,5,6\n");
  auto b = ReadBundle(dir_.string());
  ASSERT_TRUE(b.ok()) << b.status();
  ASSERT_TRUE(b->site.has_origin());
  EXPECT_NEAR(b->site.origin().lat_deg(), (31.2841 + 31.2842 + 31.2851 + 31.2852) / 4, 1e-12);
  EXPECT_NEAR(b->site.origin().lon_deg(), (121.2111 + 121.2112 + 121.2121 + 121.2122) / 4, 1e-9);
  EXPECT_NEAR(b->site.origin().alt_m(), (4.4 + 4.4 + 5.4 + 5.4) / 4, 1e-12);
  // One LiDAR: left to the service, which takes the same mean per georeference.
  Write(dir_ / "site.yaml",
        "format: 1\nsite_id: s\ncameras:\n  - {id: cam-north, lidar: lidar-1}\n"
        "lidars:\n  - {id: lidar-1}\n");
  b = ReadBundle(dir_.string());
  ASSERT_TRUE(b.ok()) << b.status();
  EXPECT_FALSE(b->site.has_origin());
  EXPECT_EQ(b->warnings.size(), 1u);  // lidars/lidar-2
}

// Excel's CSV starts with a byte-order mark; it must not glue itself to the first column's name.
TEST(CsvTest, SkipsAByteOrderMark) {
  auto t = CsvTable::Parse("\xEF\xBB\xBFid,u,v\na,1,2\n", "q.csv");
  ASSERT_TRUE(t.ok()) << t.status();
  EXPECT_TRUE(t->Require({"id", "u", "v"}).ok());
  EXPECT_EQ(*t->Str(0, "id"), "a");
}

TEST(CsvTest, ParsesAsTheSpecSays) {
  auto t = CsvTable::Parse("# c\n ID , U,v,extra\n a, 1.5 ,2e2,zz\n\n#x\nb,-3,4,\n", "q.csv");
  ASSERT_TRUE(t.ok()) << t.status();
  EXPECT_EQ(t->rows(), 2u);
  EXPECT_EQ(*t->Str(0, "id"), "a");
  EXPECT_DOUBLE_EQ(*t->Num(0, "u"), 1.5);
  EXPECT_DOUBLE_EQ(*t->Num(0, "v"), 200);
  EXPECT_DOUBLE_EQ(*t->Num(1, "u"), -3);
  EXPECT_FALSE(CsvTable::Parse("a,b\n1,2,3\n", "x.csv").ok());
  // A trailing comma on every row (a spreadsheet's export) is an unnamed extra column: ignored.
  auto trailing = CsvTable::Parse("id,u,v,\na,1,2,\nb,3,4,\n", "q.csv");
  ASSERT_TRUE(trailing.ok()) << trailing.status();
  EXPECT_EQ(trailing->rows(), 2u);
  EXPECT_DOUBLE_EQ(*trailing->Num(1, "v"), 4);
  EXPECT_FALSE(CsvTable::Parse("", "x.csv").ok());
  // Quoted fields as spreadsheets write them (RFC 4180): commas and doubled quotes inside.
  auto quoted =
      CsvTable::Parse("id,u,v,note\n\"a\", 1,2,\"left kerb, near \"\"pole\"\"\"\n", "q.csv");
  ASSERT_TRUE(quoted.ok()) << quoted.status();
  EXPECT_EQ(*quoted->Str(0, "id"), "a");
  EXPECT_DOUBLE_EQ(*quoted->Num(0, "v"), 2);
  EXPECT_EQ(*quoted->Str(0, "note"), "left kerb, near \"pole\"");
  auto open = CsvTable::Parse("id,u,v\n\"a,1,2\n", "q.csv");
  ASSERT_FALSE(open.ok());
  EXPECT_EQ(open.status().message(), "q.csv:2: a quoted field is not closed on its line");
  // Encodings and line ends the format does not read are named, not misread as short rows.
  auto utf16 = CsvTable::Parse(std::string("\xFF\xFEi\0d\0,\0u\0\n\0", 12), "q.csv");
  ASSERT_FALSE(utf16.ok());
  EXPECT_NE(utf16.status().message().find("q.csv: UTF-16 text"), std::string::npos)
      << utf16.status();
  for (const char* text : {"id,u,v\ra,1,2\r", "# made on a Mac\rid,u,v\ra,1,2\r"}) {
    auto cr = CsvTable::Parse(text, "q.csv");
    ASSERT_FALSE(cr.ok());
    EXPECT_NE(cr.status().message().find("carriage return alone"), std::string::npos)
        << cr.status();
  }
  auto after_quote = CsvTable::Parse("id,u,v\n\"c1\"x,1,2\n", "q.csv");
  ASSERT_FALSE(after_quote.ok());
  EXPECT_EQ(after_quote.status().message(), "q.csv:2: text after a quoted field's closing quote");
  auto crlf = CsvTable::Parse("id,u,v\r\na,1,2\r\n", "q.csv");
  ASSERT_TRUE(crlf.ok()) << crlf.status();
  EXPECT_DOUBLE_EQ(*crlf->Num(0, "v"), 2);
}

// Extra columns are ignored, whatever their names: repeated ones, and ones that differ from a
// column of the format by case only (a survey's orthometric "Z" beside z). A column of the format
// that two columns answer to is refused when it is read, naming both.
TEST(CsvTest, ExtraColumnsAreIgnoredEvenWhenTheirNamesRepeat) {
  auto t = CsvTable::Parse("id,x,y,z,Z,note,note,ID\np1,1,2,3,40.5,a,b,P-1\n", "cp.csv");
  ASSERT_TRUE(t.ok()) << t.status();
  EXPECT_TRUE(t->Require({"id", "x", "y", "z"}).ok());
  EXPECT_DOUBLE_EQ(*t->Num(0, "z"), 3);
  EXPECT_EQ(*t->Str(0, "id"), "p1");
  EXPECT_DOUBLE_EQ(*t->Num(0, "Z"), 40.5);
  EXPECT_TRUE(t->Has("note"));
  auto note = t->Str(0, "note");
  ASSERT_FALSE(note.ok());
  EXPECT_EQ(
      note.status().message(),
      "cp.csv:1: column 'note' is named more than once: 'note' (column 6), 'note' (column 7); "
      "rename or remove all but one");

  auto twice = CsvTable::Parse("id,u,v,u\na,1,2,3\n", "q.csv");
  ASSERT_TRUE(twice.ok()) << twice.status();
  const absl::Status u = twice->Require({"id", "u", "v"});
  EXPECT_TRUE(absl::IsInvalidArgument(u)) << u;
  EXPECT_NE(u.message().find("column 'u' is named more than once: 'u' (column 2), 'u' (column 4)"),
            std::string::npos)
      << u;
  // Case alone: "U" answers to u when there is no u, and two such are as ambiguous.
  auto upper = CsvTable::Parse("ID,U,V\na,1,2\n", "q.csv");
  ASSERT_TRUE(upper.ok()) << upper.status();
  EXPECT_DOUBLE_EQ(*upper->Num(0, "u"), 1);
  auto folded = CsvTable::Parse("id,U,Id,v\na,1,b,2\n", "q.csv");
  ASSERT_TRUE(folded.ok()) << folded.status();
  EXPECT_EQ(*folded->Str(0, "id"), "a");  // the exact name wins
  EXPECT_DOUBLE_EQ(*folded->Num(0, "u"), 1);
  auto both = CsvTable::Parse("Id,ID,u,v\na,b,1,2\n", "q.csv");
  ASSERT_TRUE(both.ok()) << both.status();
  EXPECT_NE(both->Str(0, "id").status().message().find("'Id' (column 1), 'ID' (column 2)"),
            std::string::npos)
      << both->Str(0, "id").status();
}

// locate reads its queries a batch at a time: the batches hold what ReadQueries reads whole, in
// order, and a bad row is refused with its line when its batch is read, not before.
TEST(QueryReaderTest, ReadsInBatchesWhatReadQueriesReadsWhole) {
  const fs::path path = fs::temp_directory_path() / ("rc_queries_" + std::to_string(getpid()));
  std::string text = "\xEF\xBB\xBF# pixels\nid,v,u\n";
  for (int i = 0; i < 25; ++i) {
    text += absl::StrCat(i == 11 ? "\n# a gap\n" : "", "q", i, ",", 100 + i, ",", 0.5 * i, "\r\n");
  }
  std::ofstream(path) << text;
  absl::StatusOr<std::vector<QueryPixel>> whole = ReadQueries(path.string());
  ASSERT_TRUE(whole.ok()) << whole.status();
  ASSERT_EQ(whole->size(), 25u);
  EXPECT_EQ((*whole)[24].id, "q24");
  EXPECT_DOUBLE_EQ((*whole)[24].u_px, 12);
  EXPECT_DOUBLE_EQ((*whole)[24].v_px, 124);
  absl::StatusOr<QueryReader> reader = QueryReader::Open(path.string());
  ASSERT_TRUE(reader.ok()) << reader.status();
  std::vector<QueryPixel> batch, all;
  std::vector<size_t> sizes;
  for (;;) {
    ASSERT_TRUE(reader->Next(10, &batch).ok());
    if (batch.empty()) break;
    sizes.push_back(batch.size());
    all.insert(all.end(), batch.begin(), batch.end());
  }
  EXPECT_EQ(sizes, (std::vector<size_t>{10, 10, 5}));
  ASSERT_EQ(all.size(), whole->size());
  for (size_t i = 0; i < all.size(); ++i) {
    EXPECT_EQ(all[i].id, (*whole)[i].id);
    EXPECT_EQ(all[i].u_px, (*whole)[i].u_px);
    EXPECT_EQ(all[i].v_px, (*whole)[i].v_px);
  }

  std::ofstream(path) << "id,u,v\n"
                      << "a,1,2\nb,3,4\nc,nan,6\n";
  reader = QueryReader::Open(path.string());
  ASSERT_TRUE(reader.ok()) << reader.status();
  EXPECT_TRUE(reader->Next(2, &batch).ok());
  EXPECT_EQ(batch.size(), 2u);
  absl::Status bad = reader->Next(2, &batch);
  EXPECT_EQ(bad.message(), absl::StrCat(path.string(), ":4 (id c): u/v not finite")) << bad;
  EXPECT_EQ(ReadQueries(path.string()).status(), bad);
  std::ofstream(path) << "id,u\n"
                      << "a,1\n";
  EXPECT_EQ(QueryReader::Open(path.string()).status().message(),
            absl::StrCat(path.string(), ": missing column(s) v"));
  fs::remove(path);
  EXPECT_TRUE(absl::IsNotFound(QueryReader::Open(path.string()).status()));
}

}  // namespace
}  // namespace roadcalib::client
