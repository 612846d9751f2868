#include "client/report.h"

#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <opencv2/calib3d.hpp>
#include <opencv2/core/eigen.hpp>
#include <opencv2/imgcodecs.hpp>
#include <random>
#include <sstream>

#include "server/convert.h"

namespace roadcalib::client {
namespace {

namespace fs = std::filesystem;

// A camera 6 m up looking down a road along LiDAR x; the LiDAR at the camera's foot, 2 m up.
struct Scene {
  CameraIntrinsics intrinsics;
  Eigen::Isometry3d T_camera_lidar;
};

Scene MakeScene() {
  Scene s;
  s.intrinsics.image_width_px = 1280;
  s.intrinsics.image_height_px = 720;
  s.intrinsics.K << 1000, 0, 640, 0, 1000, 360, 0, 0, 1;
  s.intrinsics.distortion = {-0.2, 0.05, 0.001, -0.0005, 0};
  // Camera axes in the LiDAR frame: z forward (x, pitched 15 deg down), x right (-y), y down.
  const double pitch = 15 * M_PI / 180;
  Eigen::Matrix3d R_lidar_camera;
  R_lidar_camera.col(2) = Eigen::Vector3d(std::cos(pitch), 0, -std::sin(pitch));
  R_lidar_camera.col(0) = Eigen::Vector3d(0, -1, 0);
  R_lidar_camera.col(1) = R_lidar_camera.col(2).cross(R_lidar_camera.col(0));
  Eigen::Isometry3d T_lidar_camera = Eigen::Isometry3d::Identity();
  T_lidar_camera.linear() = R_lidar_camera;
  T_lidar_camera.translation() = Eigen::Vector3d(0.3, 0.1, 4.0);
  s.T_camera_lidar = T_lidar_camera.inverse();
  return s;
}

// OpenCV's projectPoints: a second implementation of the projection.
Eigen::Vector2d CvProject(const Scene& s, const Eigen::Vector3d& p_lidar) {
  cv::Mat K, R, t;
  cv::eigen2cv(s.intrinsics.K, K);
  Eigen::Matrix3d Re = s.T_camera_lidar.linear();
  Eigen::Vector3d te = s.T_camera_lidar.translation();
  cv::eigen2cv(Re, R);
  cv::eigen2cv(te, t);
  cv::Mat rvec;
  cv::Rodrigues(R, rvec);
  std::vector<cv::Point3d> in{{p_lidar.x(), p_lidar.y(), p_lidar.z()}};
  std::vector<cv::Point2d> out;
  cv::projectPoints(in, rvec, t, K, s.intrinsics.distortion, out);
  return {out[0].x, out[0].y};
}

v1::GetCalibrationResponse MakeCalibration(const Scene& s) {
  v1::GetCalibrationResponse g;
  g.set_site_id("site");
  g.set_camera_id("cam");
  g.set_lidar_id("lidar");
  *g.mutable_intrinsics() = server::ToProto(s.intrinsics);
  g.mutable_intrinsics_metadata()->mutable_ref()->set_version(1);
  v1::SolveExtrinsicsResponse* e = g.mutable_extrinsics();
  *e->mutable_t_camera_lidar() = server::ToProto(s.T_camera_lidar);
  e->set_solver("test");
  e->mutable_metadata()->mutable_ref()->set_version(2);
  return g;
}

TEST(ReportTest, RecomputedResidualsMatchOpenCvsProjection) {
  const Scene s = MakeScene();
  v1::GetCalibrationResponse g = MakeCalibration(s);
  // Cones on the road (LiDAR z = -2) with pixels offset from OpenCV's projection by known vectors.
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> x(8, 60), y(-8, 8), off(-3, 3);
  std::vector<double> truth;
  for (int i = 0; i < 20; ++i) {
    const Eigen::Vector3d p(x(rng), y(rng), -2);
    const Eigen::Vector2d px = CvProject(s, p);
    const Eigen::Vector2d d(off(rng), off(rng));
    v1::Correspondence* c = g.add_correspondences();
    c->set_id("c" + std::to_string(i));
    c->mutable_point_lidar()->set_x_m(p.x());
    c->mutable_point_lidar()->set_y_m(p.y());
    c->mutable_point_lidar()->set_z_m(p.z());
    c->set_u_px(px.x() + d.x());
    c->set_v_px(px.y() + d.y());
    truth.push_back(d.norm());
    v1::PointResidual* r = g.mutable_extrinsics()->add_residuals();
    r->set_id(c->id());
    r->set_inlier(i != 3);
  }
  absl::StatusOr<std::vector<ConeResidual>> cones = RecomputeConeResiduals(g);
  ASSERT_TRUE(cones.ok()) << cones.status();
  ASSERT_EQ(cones->size(), truth.size());
  for (size_t i = 0; i < truth.size(); ++i) {
    EXPECT_TRUE((*cones)[i].projected);
    EXPECT_NEAR((*cones)[i].residual_px, truth[i], 1e-6) << i;
    EXPECT_NEAR((*cones)[i].range_m,
                std::hypot(g.correspondences(i).point_lidar().x_m(),
                           g.correspondences(i).point_lidar().y_m(), -2.0),
                1e-12);
    EXPECT_EQ((*cones)[i].inlier, i != 3);
  }
  g.clear_extrinsics();
  EXPECT_EQ(RecomputeConeResiduals(g).status().code(), absl::StatusCode::kFailedPrecondition);
}

TEST(ReportTest, WritesTheFiguresAndThePage) {
  const Scene s = MakeScene();
  CameraReportInputs in;
  in.calibration = MakeCalibration(s);
  // A scan of the road plane; OpenCV counts the points that land in the image.
  std::mt19937 rng(9);
  std::uniform_real_distribution<float> x(-30, 100), y(-20, 20);
  int64_t inside = 0;
  for (int i = 0; i < 50000; ++i) {
    const PointXYZI p{x(rng), y(rng), -2.f, 1.f};
    in.scan_lidar.push_back(p);
    const Eigen::Vector3d pl(p.x, p.y, p.z);
    const Eigen::Vector3d pc = s.T_camera_lidar * pl;
    if (pc.z() <= 0 || pl.norm() > ReportOptions{}.max_range_m) continue;
    const Eigen::Vector2d px = CvProject(s, pl);
    // Well inside the lens model's monotonic radius here, so both models agree.
    inside += px.x() >= -0.5 && px.x() < 1279.5 && px.y() >= -0.5 && px.y() < 719.5;
  }
  for (int i = 0; i < 6; ++i) {
    v1::Correspondence* c = in.calibration.add_correspondences();
    c->set_id("k" + std::to_string(i));
    c->mutable_point_lidar()->set_x_m(10 + 5 * i);
    c->mutable_point_lidar()->set_z_m(-2);
    const Eigen::Vector2d px = CvProject(s, {10.0 + 5 * i, 0, -2});
    c->set_u_px(px.x() + 1);
    c->set_v_px(px.y());
  }
  // A 40 x 30 residual map of 0.5 m cells (drawn in 1 m blocks of 2 x 2 cells): observed cells of
  // 5..45 mm, a filled strip (columns 36-39), no road in the two rows of lowest road-frame y, and
  // observed cells without returns in the corner of highest y and lowest x.
  v1::RoadResidualMap* m = in.calibration.mutable_road_residual_map();
  *m->mutable_t_road_lidar() = server::ToProto(Eigen::Isometry3d(Eigen::Translation3d(0, 0, 2)));
  m->set_grid_origin_x_road_m(-5);
  m->set_grid_origin_y_road_m(-7.5);
  m->set_cell_size_m(0.5);
  m->set_grid_cols(40);
  m->set_grid_rows(30);
  std::string state(1200, '\1'), mm(2400, '\0');
  for (int k = 0; k < 1200; ++k) {
    const int row = k / 40, col = k % 40;
    if (col >= 36) state[k] = 2;
    if (row < 2) state[k] = 0;
    const uint16_t v = row >= 28 && col < 4 ? kNoResidualMm : static_cast<uint16_t>(5 + k % 41);
    std::memcpy(&mm[2 * k], &v, 2);
  }
  m->set_cell_state_u8(state);
  m->set_cell_residual_rms_mm_u16le(mm);
  for (int i = 0; i < 50; ++i) {
    LocatedSample l;
    l.location.set_status(v1::LOCATION_STATUS_OK);
    l.location.set_range_m(5 + i);
    l.location.set_horizontal_error_95_m(0.01 * (5 + i));
    in.located.push_back(l);
  }
  const std::string dir = (fs::temp_directory_path() / "rc_report_test").string();
  fs::remove_all(dir);
  absl::StatusOr<ReportSummary> r = WriteSiteReport("site", {in}, dir, ReportOptions{});
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_EQ(r->cameras.size(), 1u);
  const CameraReportSummary& c = r->cameras[0];
  EXPECT_EQ(c.scan_points_drawn, inside);
  EXPECT_GT(inside, 10000);
  EXPECT_EQ(c.located_ok, 50);
  ASSERT_EQ(c.cones.size(), 6u);
  for (const ConeResidual& k : c.cones) EXPECT_NEAR(k.residual_px, 1, 1e-6);
  ASSERT_EQ(c.figures.size(), 4u);
  for (const std::string& f : c.figures) {
    cv::Mat img = cv::imread(f);
    ASSERT_FALSE(img.empty()) << f;
    if (f.find("lidar_on_image") != std::string::npos ||
        f.find("reprojection") != std::string::npos) {
      EXPECT_EQ(img.cols, 1280) << f;
      EXPECT_EQ(img.rows, 720) << f;
    }
  }
  // The road map: 20 x 15 blocks across road_map_max_px, below the title's 60 px margin (as
  // report.cc lays it out). Road-frame y grows up, so the empty rows are the bottom block row and
  // the corner without returns is at the top left; filled blocks light grey, observed ones
  // without returns dark grey.
  {
    const cv::Mat map = cv::imread(dir + "/cam_road_residuals.png");
    const int block_px = ReportOptions{}.road_map_max_px / 20, top = 60;
    ASSERT_EQ(map.cols, 20 * block_px);
    ASSERT_GE(map.rows, top + 15 * block_px);
    const auto block = [&](int block_row_from_bottom, int block_col) {
      return map.at<cv::Vec3b>(top + (14 - block_row_from_bottom) * block_px + block_px / 2,
                               block_col * block_px + block_px / 2);
    };
    EXPECT_EQ(block(0, 5), cv::Vec3b(25, 25, 25));      // no road
    EXPECT_EQ(block(14, 0), cv::Vec3b(70, 70, 70));     // observed, no return
    EXPECT_EQ(block(7, 19), cv::Vec3b(120, 120, 120));  // filled
    const cv::Vec3b coloured = block(14, 10);
    EXPECT_FALSE(coloured[0] == coloured[1] && coloured[1] == coloured[2]) << coloured;
  }
  std::ifstream html(r->html_path);
  std::stringstream ss;
  ss << html.rdbuf();
  for (const char* name : {"cam_lidar_on_image.png", "cam_reprojection.png",
                           "cam_road_residuals.png", "cam_error_vs_range.png"}) {
    EXPECT_NE(ss.str().find(name), std::string::npos) << name;
  }
  // A scene image of another size is drawn on, with a note.
  cv::Mat small(600, 800, CV_8UC3, cv::Scalar(90, 90, 90));
  std::vector<uint8_t> png;
  cv::imencode(".png", small, png);
  in.image_bytes.assign(png.begin(), png.end());
  in.image_name = "small.png";
  r = WriteSiteReport("site", {in}, dir, ReportOptions{});
  ASSERT_TRUE(r.ok()) << r.status();
  std::ifstream html2(r->html_path);
  std::stringstream ss2;
  ss2 << html2.rdbuf();
  EXPECT_NE(ss2.str().find("800x600 px but the intrinsics are for 1280x720"), std::string::npos);
  in.image_bytes = "not an image";
  EXPECT_EQ(WriteSiteReport("site", {in}, dir, ReportOptions{}).status().code(),
            absl::StatusCode::kInvalidArgument);
  ReportOptions bad;
  bad.arrow_scale = 0;
  EXPECT_EQ(WriteSiteReport("site", {in}, dir, bad).status().code(),
            absl::StatusCode::kInvalidArgument);
  fs::remove_all(dir);
}

}  // namespace
}  // namespace roadcalib::client
