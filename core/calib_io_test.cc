// OpenCV FileStorage calibration files: OpenCV's own tutorial output (real data, its published
// result) and round trips of the bundle's intrinsics.yaml.
#include "core/calib_io.h"

#include <filesystem>
#include <fstream>
#include <string>
#include <utility>
#include <vector>

#include "gtest/gtest.h"

namespace roadcalib {
namespace {

const char kTutorial[] = "tests/data/opencv-tutorial-calib/out_camera_data.yml";

TEST(CalibIoTest, ReadsOpenCvsTutorialOutput) {
  // The tutorial file names its keys Camera_Matrix, image_Width, ...: accepted as well.
  absl::StatusOr<CameraIntrinsics> k = ReadOpenCvIntrinsics(kTutorial);
  ASSERT_TRUE(k.ok()) << k.status();
  EXPECT_EQ(k->image_width_px, 640);
  EXPECT_EQ(k->image_height_px, 480);
  EXPECT_DOUBLE_EQ(k->K(0, 0), 657.46697810243404);  // published fx
  EXPECT_DOUBLE_EQ(k->K(1, 2), 239.5);
  ASSERT_EQ(k->distortion.size(), 5u);
  EXPECT_DOUBLE_EQ(k->distortion[0], -0.41802327018241026);
  EXPECT_DOUBLE_EQ(k->distortion[4], -0.57843596847939704);

  absl::StatusOr<CornerFile> c = ReadCornersYaml(kTutorial);
  ASSERT_TRUE(c.ok()) << c.status();
  ASSERT_EQ(c->views.size(), 8u);
  EXPECT_EQ(c->views[0].corners_px.size(), 54u);  // 9 x 6 inner corners
  EXPECT_EQ(c->image_width_px, 640);
}

TEST(CalibIoTest, RoundTripsIntrinsics) {
  const std::string path = ::testing::TempDir() + "/rc_intrinsics.yaml";
  CameraIntrinsics in;
  in.image_width_px = 1920;
  in.image_height_px = 1080;
  in.K << 1200, 0, 959.5, 0, 1201, 539.5, 0, 0, 1;
  in.distortion = {-0.32, 0.12, 1.2e-4, -9e-5, -0.02, 0, 0, 0};
  ASSERT_TRUE(WriteOpenCvIntrinsics(path, in).ok());
  absl::StatusOr<CameraIntrinsics> out = ReadOpenCvIntrinsics(path);
  ASSERT_TRUE(out.ok()) << out.status();
  EXPECT_EQ(out->image_height_px, 1080);
  EXPECT_TRUE(out->K.isApprox(in.K));
  EXPECT_EQ(out->distortion, in.distortion);
  std::filesystem::remove(path);
}

TEST(CalibIoTest, ErrorsNameTheFile) {
  EXPECT_TRUE(absl::IsNotFound(ReadOpenCvIntrinsics("/nonexistent/intrinsics.yaml").status()));
  const std::string path = ::testing::TempDir() + "/rc_bad_intrinsics.yaml";
  std::ofstream(path) << "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n";
  absl::StatusOr<CameraIntrinsics> r = ReadOpenCvIntrinsics(path);
  ASSERT_FALSE(r.ok());
  EXPECT_NE(r.status().message().find(path), std::string::npos) << r.status();
  EXPECT_NE(r.status().message().find("camera_matrix"), std::string::npos) << r.status();
  // The format requires the distortion: a file without it is refused, not read as a pinhole.
  std::ofstream(path) << "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
                      << "camera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n"
                      << "  data: [500., 0., 320., 0., 500., 240., 0., 0., 1.]\n";
  r = ReadOpenCvIntrinsics(path);
  EXPECT_TRUE(absl::IsInvalidArgument(r.status())) << r.status();
  EXPECT_NE(r.status().message().find(path + ": distortion_coefficients missing"),
            std::string::npos)
      << r.status();
  // An image size that is no whole number is refused, not rounded (or, as text, read as 0).
  for (const auto& [width, shown] : std::vector<std::pair<std::string, std::string>>{
           {"1920.5", "'1920.5'"}, {"wide", "'wide'"}}) {
    std::ofstream(path) << "%YAML:1.0\n---\nimage_width: " << width << "\nimage_height: 1080\n"
                        << "camera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n"
                        << "  data: [500., 0., 960., 0., 500., 540., 0., 0., 1.]\n"
                        << "distortion_coefficients: !!opencv-matrix\n  rows: 1\n  cols: 4\n"
                        << "  dt: d\n  data: [0., 0., 0., 0.]\n";
    r = ReadOpenCvIntrinsics(path);
    EXPECT_TRUE(absl::IsDataLoss(r.status())) << r.status();
    EXPECT_NE(
        r.status().message().find("image_width: must be a whole number of pixels, got " + shown),
        std::string::npos)
        << r.status();
  }
  // What the writer writes for a lens without distortion reads back.
  CameraIntrinsics pinhole;
  pinhole.image_width_px = 640;
  pinhole.image_height_px = 480;
  pinhole.K << 500, 0, 320, 0, 500, 240, 0, 0, 1;
  ASSERT_TRUE(WriteOpenCvIntrinsics(path, pinhole).ok());
  r = ReadOpenCvIntrinsics(path);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->distortion, std::vector<double>(4, 0.0));
  std::ofstream(path) << "\x01\x02 not yaml [[[";
  r = ReadOpenCvIntrinsics(path);
  EXPECT_TRUE(absl::IsDataLoss(r.status())) << r.status();
  // OpenCV's reason, not its source file and line.
  EXPECT_NE(r.status().message().find("not a valid OpenCV YAML file"), std::string::npos)
      << r.status();
  EXPECT_EQ(r.status().message().find("modules/core"), std::string::npos) << r.status();
  std::filesystem::remove(path);
}

}  // namespace
}  // namespace roadcalib
