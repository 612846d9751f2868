#include "core/intrinsics.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <random>
#include <string>
#include <vector>

#include "core/camera.h"
#include "core/result_digest.h"

namespace roadcalib {
namespace {

std::string SourceDir() {
  const char* dir = std::getenv("ROADCALIB_SOURCE_DIR");
  return dir != nullptr ? dir : ".";
}

// The published result of OpenCV's calibration tutorial, with the corners it was computed from.
struct Tutorial {
  CheckerboardSpec board;
  int width = 0, height = 0;
  std::vector<CornerView> views;
  double fx = 0, fy = 0, cx = 0, cy = 0;
  double avg_error = 0;
  std::vector<double> per_view_error;
};

Tutorial LoadTutorial() {
  Tutorial t;
  cv::FileStorage fs(SourceDir() + "/tests/data/opencv-tutorial-calib/out_camera_data.yml",
                     cv::FileStorage::READ);
  EXPECT_TRUE(fs.isOpened());
  if (!fs.isOpened()) return t;
  t.width = static_cast<int>(fs["image_Width"]);
  t.height = static_cast<int>(fs["image_Height"]);
  t.board.inner_corners_cols = static_cast<int>(fs["board_Width"]);
  t.board.inner_corners_rows = static_cast<int>(fs["board_Height"]);
  t.board.square_size_m = static_cast<double>(fs["square_Size"]) / 1000;  // file is in mm
  cv::Mat k, per_view, points;
  fs["Camera_Matrix"] >> k;
  fs["Per_View_Reprojection_Errors"] >> per_view;
  fs["Image_points"] >> points;
  t.avg_error = static_cast<double>(fs["Avg_Reprojection_Error"]);
  t.fx = k.at<double>(0, 0);
  t.fy = k.at<double>(1, 1);
  t.cx = k.at<double>(0, 2);
  t.cy = k.at<double>(1, 2);
  for (int i = 0; i < per_view.rows; ++i) t.per_view_error.push_back(per_view.at<float>(i));
  EXPECT_EQ(points.type(), CV_32FC2);
  for (int v = 0; v < points.rows; ++v) {
    CornerView view;
    view.name = "view" + std::to_string(v);
    for (int i = 0; i < points.cols; ++i) {
      const cv::Vec2f p = points.at<cv::Vec2f>(v, i);
      view.corners_px.emplace_back(p[0], p[1]);
    }
    t.views.push_back(view);
  }
  return t;
}

TEST(IntrinsicsTest, ReproducesOpenCvTutorialResult) {
  const Tutorial t = LoadTutorial();
  ASSERT_EQ(t.views.size(), 8u);
  ASSERT_EQ(t.board.inner_corners_cols, 9);
  ASSERT_EQ(t.board.inner_corners_rows, 6);
  ASSERT_NEAR(t.fx, 657.46697810243404, 1e-9);
  ASSERT_NEAR(t.avg_error, 0.38441346462381665, 1e-12);
  IntrinsicsOptions options;
  options.num_distortion_coeffs = 5;
  options.opencv_flags = 14;  // FIX_ASPECT_RATIO | FIX_PRINCIPAL_POINT | ZERO_TANGENT_DIST
  options.fixed_aspect_ratio = 1.0;
  absl::StatusOr<IntrinsicsResult> r =
      CalibrateFromCorners(t.board, t.width, t.height, t.views, options);
  ASSERT_TRUE(r.ok()) << r.status();
  const Eigen::Matrix3d& k = r->intrinsics.K;
  EXPECT_NEAR(k(0, 0), t.fx, 0.01);
  EXPECT_NEAR(k(1, 1), t.fy, 0.01);
  EXPECT_NEAR(k(0, 0) / k(1, 1), 1.0, 1e-12);  // aspect ratio fixed
  // CALIB_FIX_PRINCIPAL_POINT keeps ((w - 1) / 2, (h - 1) / 2), as published.
  EXPECT_DOUBLE_EQ(k(0, 2), (t.width - 1) / 2.0);
  EXPECT_DOUBLE_EQ(k(1, 2), (t.height - 1) / 2.0);
  EXPECT_DOUBLE_EQ(k(0, 2), t.cx);
  EXPECT_DOUBLE_EQ(k(1, 2), t.cy);
  ASSERT_EQ(r->intrinsics.distortion.size(), 5u);
  EXPECT_NEAR(r->intrinsics.distortion[0], -4.1802327018241026e-01, 1e-3);
  EXPECT_NEAR(r->intrinsics.distortion[1], 5.0715243805833121e-01, 1e-2);
  EXPECT_EQ(r->intrinsics.distortion[2], 0);  // zero tangential distortion
  EXPECT_EQ(r->intrinsics.distortion[3], 0);
  EXPECT_NEAR(r->rms_reprojection_error_px, t.avg_error, 0.001);
  ASSERT_EQ(r->per_view_rms_error_px.size(), t.per_view_error.size());
  for (size_t v = 0; v < t.per_view_error.size(); ++v) {
    EXPECT_NEAR(r->per_view_rms_error_px[v], t.per_view_error[v], 0.001) << "view " << v;
  }
  EXPECT_EQ(r->used_views.size(), 8u);
  EXPECT_TRUE(r->skipped_views.empty());
  double worst_view = 0;
  for (size_t v = 0; v < t.per_view_error.size(); ++v) {
    worst_view = std::max(worst_view, std::abs(r->per_view_rms_error_px[v] - t.per_view_error[v]));
  }
  RecordProperty("fx", std::to_string(k(0, 0)));
  RecordProperty("rms_px", std::to_string(r->rms_reprojection_error_px));
  RecordProperty("worst_per_view_diff_px", testing::PrintToString(worst_view));
}

struct ViewSet {
  double tilt_rad = 0.45;  // about an axis that turns once around the optical axis over the views
  bool same_orientation = false;  // every view tilted about axis_rad, only translated
  double axis_rad = 0;
  double depth_scale = 1;  // board distances 0.5-0.85 m times this
  double noise_px = 0;     // Gaussian, fixed seed
};

// Synthetic views of a board under a known camera, projected by OpenCV.
std::vector<CornerView> ProjectedViews(const CheckerboardSpec& board, const cv::Mat& k,
                                       const cv::Mat& dist, int count, const ViewSet& set = {}) {
  std::vector<cv::Point3f> obj;
  for (int r = 0; r < board.inner_corners_rows; ++r) {
    for (int c = 0; c < board.inner_corners_cols; ++c) {
      obj.emplace_back(static_cast<float>(c * board.square_size_m),
                       static_cast<float>(r * board.square_size_m), 0.0f);
    }
  }
  const double w = (board.inner_corners_cols - 1) * board.square_size_m;
  const double h = (board.inner_corners_rows - 1) * board.square_size_m;
  std::mt19937 rng(7);
  std::normal_distribution<double> noise(0, set.noise_px > 0 ? set.noise_px : 1);
  std::vector<CornerView> views;
  for (int v = 0; v < count; ++v) {
    const double a = 2 * M_PI * v / count;
    const double ra = set.same_orientation ? set.axis_rad : a;
    const cv::Vec3d rvec(set.tilt_rad * std::cos(ra), set.tilt_rad * std::sin(ra),
                         0.2 * std::sin(2 * ra));
    cv::Mat rot;
    cv::Rodrigues(rvec, rot);
    // Board centre on the optical axis-ish, at 0.5-0.8 m, offset towards the image corners.
    const cv::Vec3d centre(0.12 * std::cos(a + 0.5), 0.08 * std::sin(a + 0.5),
                           (0.5 + 0.05 * v) * set.depth_scale);
    const cv::Mat c = rot * cv::Mat(cv::Vec3d(w / 2, h / 2, 0));
    const cv::Vec3d tvec = centre - cv::Vec3d(c.at<double>(0), c.at<double>(1), c.at<double>(2));
    std::vector<cv::Point2f> img;
    cv::projectPoints(obj, rvec, tvec, k, dist, img);
    CornerView view;
    view.name = "synthetic" + std::to_string(v);
    for (const auto& p : img) {
      const double du = set.noise_px > 0 ? noise(rng) : 0, dv = set.noise_px > 0 ? noise(rng) : 0;
      view.corners_px.emplace_back(static_cast<float>(p.x + du), static_cast<float>(p.y + dv));
    }
    views.push_back(view);
  }
  return views;
}

// The tutorial's corners fitted with the defaults (5 free coefficients, k3 -1.96): the
// polynomial turns back before the image's corners, which then cannot undistort; the fit stands
// with a warning saying how much. The published flags (k3 -0.36 there) undistort everywhere.
TEST(IntrinsicsTest, SaysWhenTheDistortionFoldsBackInsideTheImage) {
  const Tutorial t = LoadTutorial();
  absl::StatusOr<IntrinsicsResult> fitted =
      CalibrateFromCorners(t.board, t.width, t.height, t.views, IntrinsicsOptions());
  ASSERT_TRUE(fitted.ok()) << fitted.status();
  std::printf("default fit: %.1f%% of the image undistorts\n", 100 * fitted->undistortable_share);
  EXPECT_LT(fitted->undistortable_share, 1);
  EXPECT_GT(fitted->undistortable_share, 0.8);
  ASSERT_EQ(fitted->warnings.size(), 1u);
  EXPECT_NE(fitted->warnings[0].find("folds back inside the image"), std::string::npos);
  absl::StatusOr<CameraModel> model = CameraModel::Create(fitted->intrinsics);
  ASSERT_TRUE(model.ok());
  EXPECT_FALSE(model->Undistort(Eigen::Vector2d(5, 470)).has_value());  // the tester's pixel
  IntrinsicsOptions published;
  published.num_distortion_coeffs = 5;
  published.opencv_flags = 14;
  published.fixed_aspect_ratio = 1.0;
  absl::StatusOr<IntrinsicsResult> tutorial =
      CalibrateFromCorners(t.board, t.width, t.height, t.views, published);
  ASSERT_TRUE(tutorial.ok()) << tutorial.status();
  EXPECT_EQ(tutorial->undistortable_share, 1) << tutorial->warnings.size();
  EXPECT_TRUE(tutorial->warnings.empty());
}

// The tutorial's corners (640 x 480 images) stated as from 1920 x 1080 images: the fit goes through
// and the warning says how little of the stated image the corners span (22% and 32%). At their
// own size they span 67% and 73% of it and nothing is said (above).
TEST(IntrinsicsTest, SaysWhenTheCornersSpanLittleOfTheImage) {
  const Tutorial t = LoadTutorial();
  IntrinsicsOptions published;
  published.opencv_flags = 14;
  absl::StatusOr<IntrinsicsResult> r =
      CalibrateFromCorners(t.board, 1920, 1080, t.views, published);
  ASSERT_TRUE(r.ok()) << r.status();  // with the principal point fixed at the stated centre
  std::string said;
  for (const std::string& w : r->warnings) said += w + "\n";
  std::printf("1920x1080: %s", said.c_str());
  EXPECT_NE(said.find("the corners of all views span only columns"), std::string::npos) << said;
  EXPECT_NE(said.find("of the 1920x1080 image"), std::string::npos) << said;
}

// The tutorial's corners with the board written the other way round ([6, 9] for its 9 x 6) are
// refused, and the message says that the swapped layout fits.
TEST(IntrinsicsTest, NamesABoardWithColsAndRowsSwapped) {
  const Tutorial t = LoadTutorial();
  CheckerboardSpec swapped = t.board;
  std::swap(swapped.inner_corners_cols, swapped.inner_corners_rows);
  absl::StatusOr<IntrinsicsResult> r =
      CalibrateFromCorners(swapped, t.width, t.height, t.views, IntrinsicsOptions());
  ASSERT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument) << r.status();
  EXPECT_NE(r.status().message().find("(9 per row, 6 per column), the same corners fit at 0.26"),
            std::string::npos)
      << r.status();
  EXPECT_NE(r.status().message().find("are cols and rows swapped"), std::string::npos);
}

TEST(IntrinsicsTest, ModelSizesSelectTheDistortionModel) {
  const CheckerboardSpec board{9, 6, 0.04};
  const cv::Mat k = (cv::Mat_<double>(3, 3) << 820, 0, 645, 0, 815, 362, 0, 0, 1);
  struct Case {
    int n;
    std::vector<double> truth;
  };
  const std::vector<Case> cases = {
      {4, {-0.25, 0.08, 0.001, -0.0008}},
      {5, {-0.25, 0.08, 0.001, -0.0008, -0.01}},
      {8, {0.1, -0.05, 0.001, 0.0005, 0.01, 0.35, -0.03, 0.02}},
      {12, {0.1, -0.05, 0.001, 0.0005, 0.01, 0.35, -0.03, 0.02, 0.002, -0.001, 0.001, 0.0005}},
      {14,
       {0.1, -0.05, 0.001, 0.0005, 0.01, 0.35, -0.03, 0.02, 0.002, -0.001, 0.001, 0.0005, 0.01,
        -0.008}},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(testing::Message() << c.n << " coefficients");
    const std::vector<CornerView> views = ProjectedViews(board, k, cv::Mat(c.truth), 12);
    IntrinsicsOptions options;
    options.num_distortion_coeffs = c.n;
    absl::StatusOr<IntrinsicsResult> r = CalibrateFromCorners(board, 1280, 720, views, options);
    ASSERT_TRUE(r.ok()) << r.status();
    ASSERT_EQ(r->intrinsics.distortion.size(), static_cast<size_t>(c.n));
    EXPECT_NEAR(r->intrinsics.K(0, 0), 820, 0.5);
    EXPECT_NEAR(r->intrinsics.K(1, 1), 815, 0.5);
    EXPECT_LT(r->rms_reprojection_error_px, 0.01);  // corners are float-rounded only
    // The sensor tilt trades off against the principal point (the fit above stays exact), so
    // the 14-coefficient model is checked for its focal lengths and fit only.
    if (c.n == 14) continue;
    EXPECT_NEAR(r->intrinsics.K(0, 2), 645, 0.5);
    EXPECT_NEAR(r->intrinsics.K(1, 2), 362, 0.5);
    if (c.n < 8) {
      EXPECT_NEAR(r->intrinsics.distortion[0], c.truth[0], 0.002);
    }
    // The rational model's coefficients trade off against each other; the mapping they define
    // must match the truth over the field the boards covered.
    std::vector<cv::Point3d> rays;
    for (double x = -0.55; x <= 0.55; x += 0.05) {
      for (double y = -0.3; y <= 0.3; y += 0.05) rays.emplace_back(x, y, 1);
    }
    std::vector<cv::Point2d> truth_px, est_px;
    cv::Mat est_k(3, 3, CV_64F);
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) est_k.at<double>(i, j) = r->intrinsics.K(i, j);
    cv::projectPoints(rays, cv::Vec3d(0, 0, 0), cv::Vec3d(0, 0, 0), k, cv::Mat(c.truth), truth_px);
    cv::projectPoints(rays, cv::Vec3d(0, 0, 0), cv::Vec3d(0, 0, 0), est_k,
                      cv::Mat(r->intrinsics.distortion), est_px);
    double worst = 0;
    for (size_t i = 0; i < rays.size(); ++i)
      worst = std::max(worst, cv::norm(truth_px[i] - est_px[i]));
    EXPECT_LT(worst, 0.05);
    RecordProperty("worst_mapping_px_" + std::to_string(c.n), testing::PrintToString(worst));
  }
}

// Renders distorted views of a checkerboard (with a white margin) through a known camera: each
// output pixel is undistorted by OpenCV (iterated to convergence), its ray intersected with the
// board plane and the board texture sampled there; rendered at 2x and area-averaged to 1x to
// anti-alias the edges.
class BoardRenderer {
 public:
  BoardRenderer(const CheckerboardSpec& board, const cv::Mat& k, const cv::Mat& dist, cv::Size size)
      : board_(board), size_(size), big_(size.width * 2, size.height * 2) {
    const int squares_x = board.inner_corners_cols + 1, squares_y = board.inner_corners_rows + 1;
    texture_ =
        cv::Mat((squares_y + 2) * kTexels, (squares_x + 2) * kTexels, CV_8U, cv::Scalar(235));
    for (int y = 0; y < squares_y; ++y) {
      for (int x = 0; x < squares_x; ++x) {
        if ((x + y) % 2 == 0) {
          texture_(cv::Rect((x + 1) * kTexels, (y + 1) * kTexels, kTexels, kTexels)).setTo(25);
        }
      }
    }
    std::vector<cv::Point2f> pixels;
    pixels.reserve(big_.area());
    for (int v = 0; v < big_.height; ++v) {
      for (int u = 0; u < big_.width; ++u) {
        pixels.emplace_back((u + 0.5f) / 2 - 0.5f, (v + 0.5f) / 2 - 0.5f);
      }
    }
    cv::undistortPoints(
        pixels, normalized_, k, dist, cv::noArray(), cv::noArray(),
        cv::TermCriteria(cv::TermCriteria::COUNT | cv::TermCriteria::EPS, 50, 1e-10));
  }

  std::string RenderPng(const cv::Vec3d& rvec, const cv::Vec3d& tvec) const {
    cv::Mat rot;
    cv::Rodrigues(rvec, rot);
    const cv::Matx33d r(rot);
    const cv::Vec3d n(r(0, 2), r(1, 2), r(2, 2));  // board normal in the camera frame
    cv::Mat map_x(big_, CV_32F), map_y(big_, CV_32F);
    // Inner corner (0, 0) sits two squares in from the texture's corner (margin + first square).
    const double origin = 2.0 * kTexels;
    const double scale = kTexels / board_.square_size_m;
    for (int i = 0; i < big_.area(); ++i) {
      const cv::Vec3d d(normalized_[i].x, normalized_[i].y, 1);
      const double lambda = n.dot(tvec) / n.dot(d);
      const cv::Vec3d p = r.t() * (lambda * d - tvec);  // board frame
      const bool hit = lambda > 0;
      map_x.at<float>(i / big_.width, i % big_.width) =
          hit ? static_cast<float>(origin + p[0] * scale - 0.5) : -1e4f;
      map_y.at<float>(i / big_.width, i % big_.width) =
          hit ? static_cast<float>(origin + p[1] * scale - 0.5) : -1e4f;
    }
    cv::Mat rendered, out;
    cv::remap(texture_, rendered, map_x, map_y, cv::INTER_LINEAR, cv::BORDER_CONSTANT,
              cv::Scalar(128));
    cv::resize(rendered, out, size_, 0, 0, cv::INTER_AREA);
    std::vector<uchar> png;
    cv::imencode(".png", out, png);
    return std::string(png.begin(), png.end());
  }

 private:
  static constexpr int kTexels = 40;  // texture pixels per square
  CheckerboardSpec board_;
  cv::Size size_, big_;
  cv::Mat texture_;
  std::vector<cv::Point2f> normalized_;
};

TEST(IntrinsicsTest, CalibratesFromRenderedImagesAndNamesTheSkippedOne) {
  const CheckerboardSpec board{9, 6, 0.03};
  const cv::Size size(960, 720);
  const cv::Mat k = (cv::Mat_<double>(3, 3) << 700, 0, 483.2, 0, 700, 355.7, 0, 0, 1);
  const cv::Mat dist = (cv::Mat_<double>(1, 5) << -0.2, 0.1, 0.001, -0.0005, 0);
  const double w = 8 * board.square_size_m, h = 5 * board.square_size_m;
  const BoardRenderer renderer(board, k, dist, size);
  std::vector<EncodedImage> images;
  const int views = 8;
  for (int v = 0; v < views; ++v) {
    const double a = 2 * M_PI * v / views;
    const cv::Vec3d rvec(0.4 * std::cos(a), 0.4 * std::sin(a), 0.1 * v);
    cv::Mat rot;
    cv::Rodrigues(rvec, rot);
    const cv::Vec3d centre(0.07 * std::cos(a + 0.7), 0.05 * std::sin(a + 0.7), 0.45 + 0.02 * v);
    const cv::Mat c = rot * cv::Mat(cv::Vec3d(w / 2, h / 2, 0));
    const cv::Vec3d tvec = centre - cv::Vec3d(c.at<double>(0), c.at<double>(1), c.at<double>(2));
    images.push_back({"view" + std::to_string(v) + ".png", renderer.RenderPng(rvec, tvec)});
    if (v == 3) {
      std::vector<uchar> png;
      cv::imencode(".png", cv::Mat(size, CV_8U, cv::Scalar(200)), png);
      images.push_back({"blank.png", std::string(png.begin(), png.end())});
    }
  }
  IntrinsicsOptions options;
  options.num_distortion_coeffs = 5;
  absl::StatusOr<IntrinsicsResult> r = CalibrateFromImages(board, images, options);
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_EQ(r->skipped_views.size(), 1u);
  EXPECT_EQ(r->skipped_views[0], "blank.png");
  ASSERT_EQ(r->skipped_reasons.size(), 1u);
  EXPECT_NE(r->skipped_reasons[0].find("not found"), std::string::npos) << r->skipped_reasons[0];
  EXPECT_EQ(r->used_views.size(), static_cast<size_t>(views));
  EXPECT_EQ(r->per_view_rms_error_px.size(), static_cast<size_t>(views));
  const CameraIntrinsics& in = r->intrinsics;
  EXPECT_EQ(in.image_width_px, 960);
  EXPECT_EQ(in.image_height_px, 720);
  EXPECT_NEAR(in.K(0, 0), 700, 1.5);
  EXPECT_NEAR(in.K(1, 1), 700, 1.5);
  EXPECT_NEAR(in.K(0, 2), 483.2, 2.0);
  EXPECT_NEAR(in.K(1, 2), 355.7, 2.0);
  EXPECT_NEAR(in.distortion[0], -0.2, 0.02);
  EXPECT_LT(r->rms_reprojection_error_px, 0.15);
  RecordProperty("fx", testing::PrintToString(in.K(0, 0)));
  RecordProperty("fy", testing::PrintToString(in.K(1, 1)));
  RecordProperty("cx", testing::PrintToString(in.K(0, 2)));
  RecordProperty("cy", testing::PrintToString(in.K(1, 2)));
  RecordProperty("k1", testing::PrintToString(in.distortion[0]));
  RecordProperty("rms_px", testing::PrintToString(r->rms_reprojection_error_px));
}

TEST(IntrinsicsTest, ImageErrors) {
  const CheckerboardSpec board{9, 6, 0.03};
  std::vector<uchar> a, b;
  cv::imencode(".png", cv::Mat(480, 640, CV_8U, cv::Scalar(200)), a);
  cv::imencode(".png", cv::Mat(240, 320, CV_8U, cv::Scalar(200)), b);
  const EncodedImage first{"a.png", std::string(a.begin(), a.end())};
  {
    const absl::Status s =
        CalibrateFromImages(board, {first, {"b.png", std::string(b.begin(), b.end())}}, {})
            .status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(s.message().find("images[1] (b.png): size 320x240"), std::string::npos) << s;
  }
  {
    const absl::Status s =
        CalibrateFromImages(board, {first, {"junk.jpg", "not an image"}}, {}).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(s.message().find("images[1] (junk.jpg)"), std::string::npos) << s;
  }
  {
    // No board anywhere: too few views, and the message names the skipped ones.
    const absl::Status s = CalibrateFromImages(board, {first}, {}).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(s.message().find("a.png (chessboard"), std::string::npos) << s;
  }
  // CheckCheckerboardImages, for a client's check before it publishes: the same refusals in the
  // same words, and the images' size when there is none.
  const std::string whole(a.begin(), a.end());
  for (const std::vector<EncodedImage>& images : std::vector<std::vector<EncodedImage>>{
           {first, {"b.png", std::string(b.begin(), b.end())}},
           {first, {"cut.png", whole.substr(0, whole.size() / 2)}},
           {first, {"junk.jpg", "not an image"}}}) {
    const absl::Status calibrated = CalibrateFromImages(board, images, {}).status();
    std::vector<EncodedImageRef> refs;
    for (const EncodedImage& im : images) refs.push_back({im.name, im.bytes});
    EXPECT_EQ(CheckCheckerboardImages(refs).status(), calibrated) << images[1].name;
  }
  const absl::StatusOr<ImageSize> size =
      CheckCheckerboardImages({{first.name, first.bytes}, {first.name, first.bytes}});
  ASSERT_TRUE(size.ok()) << size.status();
  EXPECT_EQ(size->width_px, 640);
  EXPECT_EQ(size->height_px, 480);
  EXPECT_FALSE(CheckCheckerboardImages({}).ok());
  EXPECT_EQ(ValidateCheckerboardSpec({9, 6, 0}).message(),
            "board.square_size_m: must be positive and finite (metres), got 0");
  EXPECT_EQ(CalibrateFromImages({9, 6, -1}, {first}, {}).status().message(),
            "board.square_size_m: must be positive and finite (metres), got -1");
  EXPECT_FALSE(ValidateCheckerboardSpec({101, 6, 0.03}).ok());
  EXPECT_TRUE(ValidateCheckerboardSpec({100, 2, 0.03}).ok());
}

TEST(IntrinsicsTest, CornerViewErrors) {
  const Tutorial t = LoadTutorial();
  ASSERT_EQ(t.views.size(), 8u);
  IntrinsicsOptions options;
  options.opencv_flags = 14;
  {
    std::vector<CornerView> views = t.views;
    views[2].corners_px.pop_back();
    absl::StatusOr<IntrinsicsResult> r =
        CalibrateFromCorners(t.board, t.width, t.height, views, options);
    ASSERT_TRUE(r.ok()) << r.status();
    ASSERT_EQ(r->skipped_views.size(), 1u);
    EXPECT_EQ(r->skipped_views[0], "view2");
    EXPECT_EQ(r->skipped_reasons[0], "expected 54 corners, got 53");
    EXPECT_EQ(r->used_views.size(), 7u);
  }
  {
    std::vector<CornerView> views = t.views;
    views[1].corners_px[7].x() = NAN;
    const absl::Status s =
        CalibrateFromCorners(t.board, t.width, t.height, views, options).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(s.message().find("views[1].corners_px[7]: not finite"), std::string::npos) << s;
  }
  {
    const std::vector<CornerView> two(t.views.begin(), t.views.begin() + 2);
    const absl::Status s = CalibrateFromCorners(t.board, t.width, t.height, two, options).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  }
  {
    CheckerboardSpec bad = t.board;
    bad.square_size_m = 0;
    EXPECT_EQ(CalibrateFromCorners(bad, t.width, t.height, t.views, options).status().code(),
              absl::StatusCode::kInvalidArgument);
    EXPECT_EQ(CalibrateFromCorners(t.board, 0, t.height, t.views, options).status().code(),
              absl::StatusCode::kInvalidArgument);
  }
}

bool Contains(const absl::Status& s, const std::string& text) {
  return s.message().find(text) != std::string::npos;
}

TEST(IntrinsicsTest, RepeatedPoseIsInvalid) {
  const Tutorial t = LoadTutorial();
  ASSERT_EQ(t.views.size(), 8u);
  IntrinsicsOptions options;
  {
    // The user's report: five copies of one view. OpenCV fits them (here fx 235 px, RMS 0.24).
    const std::vector<CornerView> same(5, t.views[0]);
    const absl::Status s = CalibrateFromCorners(t.board, t.width, t.height, same, options).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_TRUE(Contains(s, "views 0-4 show the board in the same pose")) << s;
    EXPECT_TRUE(Contains(s, "1 distinct poses, need 3")) << s;
    EXPECT_TRUE(Contains(s, "at least 3 views at different tilts")) << s;
  }
  {
    // Nearly the same: re-detections of a still board, corners jittered by up to 0.3 px.
    std::vector<CornerView> jittered(5, t.views[0]);
    for (size_t v = 0; v < jittered.size(); ++v) {
      for (size_t i = 0; i < jittered[v].corners_px.size(); ++i) {
        jittered[v].corners_px[i] +=
            Eigen::Vector2f(0.3f * std::sin(v + i), 0.3f * std::cos(v * i));
      }
    }
    const absl::Status s =
        CalibrateFromCorners(t.board, t.width, t.height, jittered, options).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_TRUE(Contains(s, "views 0-4 show the board in the same pose")) << s;
  }
  {
    // Two poses, alternating: the groups are named in the caller's indices.
    const std::vector<CornerView> two = {t.views[0], t.views[1], t.views[0], t.views[1],
                                         t.views[0]};
    const absl::Status s = CalibrateFromCorners(t.board, t.width, t.height, two, options).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_TRUE(Contains(s, "views 0, 2, 4 show the board in the same pose")) << s;
    EXPECT_TRUE(Contains(s, "views 1, 3 show the board in the same pose")) << s;
    EXPECT_TRUE(Contains(s, "2 distinct poses, need 3")) << s;
  }
  {
    // A repeat among enough distinct poses counts once and does not block the calibration.
    std::vector<CornerView> views = t.views;
    views.push_back(t.views[0]);
    options.opencv_flags = 14;
    absl::StatusOr<IntrinsicsResult> r =
        CalibrateFromCorners(t.board, t.width, t.height, views, options);
    ASSERT_TRUE(r.ok()) << r.status();
    EXPECT_NEAR(r->intrinsics.K(0, 0), t.fx, 0.05 * t.fx);
  }
}

TEST(IntrinsicsTest, CornersOutsideTheImageAreInvalid) {
  const Tutorial t = LoadTutorial();
  ASSERT_EQ(t.views.size(), 8u);
  IntrinsicsOptions options;
  options.opencv_flags = 14;
  {
    // The user's report: corners 5000 px outside the image (OpenCV returned fx = 1.48e7).
    std::vector<CornerView> views = t.views;
    for (CornerView& v : views) {
      for (Eigen::Vector2f& c : v.corners_px) c.x() += 5000;
    }
    const absl::Status s =
        CalibrateFromCorners(t.board, t.width, t.height, views, options).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_TRUE(Contains(s, "views[0].corners_px[0]: (")) << s;
    EXPECT_TRUE(Contains(s, "lies outside the 640x480 image")) << s;
  }
  {
    std::vector<CornerView> views = t.views;
    views[3].corners_px[10].x() = t.width - 0.5f + 0.1f;  // just past the right edge
    const absl::Status s =
        CalibrateFromCorners(t.board, t.width, t.height, views, options).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_TRUE(Contains(s, "views[3].corners_px[10]")) << s;
  }
  {
    std::vector<CornerView> views = t.views;
    views[5].corners_px[53].y() = -0.6f;  // just past the top edge
    const absl::Status s =
        CalibrateFromCorners(t.board, t.width, t.height, views, options).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_TRUE(Contains(s, "views[5].corners_px[53]")) << s;
  }
  {
    // The image's edge itself, half a pixel beyond the outermost pixel centres, is inside.
    std::vector<CornerView> views = t.views;
    views[5].corners_px[53].y() = -0.5f;
    const absl::Status s =
        CalibrateFromCorners(t.board, t.width, t.height, views, options).status();
    // (The moved corner may still spoil the fit, which is refused for its RMS, not its place.)
    EXPECT_FALSE(Contains(s, "views[5].corners_px[53]")) << s;
    EXPECT_FALSE(Contains(s, "lies outside the")) << s;
  }
}

// A 9 x 6 board in 10 tilted views of a 1920 x 1080 camera (f 1400 px, principal point 955, 545,
// k1 -0.12, k2 0.05), corners with 0.2 px of noise, calibrated.
absl::StatusOr<IntrinsicsResult> CalibrateNoisyTiltedViews() {
  const CheckerboardSpec board{9, 6, 0.04};
  const cv::Mat k = (cv::Mat_<double>(3, 3) << 1400, 0, 955, 0, 1400, 545, 0, 0, 1);
  const cv::Mat dist = (cv::Mat_<double>(1, 5) << -0.12, 0.05, 0, 0, 0);
  ViewSet set;
  set.depth_scale = 1.3;
  set.noise_px = 0.2;  // a typical corner detector's error
  return CalibrateFromCorners(board, 1920, 1080, ProjectedViews(board, k, dist, 10, set), {});
}

TEST(IntrinsicsTest, RecoversFocalLengthFromNoisyTiltedViews) {
  absl::StatusOr<IntrinsicsResult> r = CalibrateNoisyTiltedViews();
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_NEAR(r->intrinsics.K(0, 0), 1400, 5);
  EXPECT_NEAR(r->intrinsics.K(1, 1), 1400, 5);
  EXPECT_NEAR(r->intrinsics.K(0, 2), 955, 5);
  EXPECT_NEAR(r->intrinsics.K(1, 2), 545, 5);
  EXPECT_NEAR(r->rms_reprojection_error_px, 0.2 * std::sqrt(2), 0.05);  // u and v errors
  // The reported uncertainty covers the actual error, and is small.
  EXPECT_GT(r->fx_std_px, 0);
  EXPECT_LT(r->fx_std_px, 5);
  EXPECT_LT(std::abs(r->intrinsics.K(0, 0) - 1400), 3 * r->fx_std_px);
  RecordProperty("fx", testing::PrintToString(r->intrinsics.K(0, 0)));
  RecordProperty("fx_std_px", testing::PrintToString(r->fx_std_px));
}

// A change that moves CalibrateFromCorners' result must bump kIntrinsicsAlgorithm (see
// ItsResultIsPinnedToItsAlgorithmVersion in road_test): the camera matrix to 1e-4 px, the
// distortion to 1e-7, and which views were used.
TEST(IntrinsicsTest, ItsResultIsPinnedToItsAlgorithmVersion) {
  absl::StatusOr<IntrinsicsResult> r = CalibrateNoisyTiltedViews();
  ASSERT_TRUE(r.ok()) << r.status();
  ResultDigest digest;
  for (int i = 0; i < 2; ++i) {
    for (int j = 0; j < 3; ++j) digest.Add(r->intrinsics.K(i, j), 1e-4);
  }
  for (double d : r->intrinsics.distortion) digest.Add(d, 1e-7);
  for (const std::string& v : r->used_views) {
    for (char c : v) digest.Add(int64_t{c});
  }
  std::printf("CalibrateIntrinsics/%d: %zu views, digest %s\n", kIntrinsicsAlgorithm,
              r->used_views.size(), digest.Hex().c_str());
  EXPECT_EQ(kIntrinsicsAlgorithm, 1);
  EXPECT_EQ(digest.Hex(), "7d7b63dab3ba76e8")
      << "the result for the same inputs and options changed: bump kIntrinsicsAlgorithm "
         "(core/intrinsics.h), so that "
         "artifacts of the old algorithm are reported outdated, and record the new version and "
         "digest here";
}

TEST(IntrinsicsTest, AcceptsWideAngleToTelephotoAndRejectsImplausibleFocalLengths) {
  const CheckerboardSpec board{9, 6, 0.04};
  const int width = 1280, height = 720;
  for (double per_width : {0.04, 0.3, 1.0, 20.0}) {
    SCOPED_TRACE(testing::Message() << "fx = " << per_width << " x width");
    const double f = per_width * width;
    const cv::Mat k = (cv::Mat_<double>(3, 3) << f, 0, 645, 0, f, 362, 0, 0, 1);
    ViewSet set;
    set.depth_scale = f / 820;  // the boards' image size as at fx = 820 px
    // Closer than its own size to the lens: smaller in the image and less tilted, to stay in it.
    if (per_width < 0.05) {
      set.depth_scale *= 2;
      set.tilt_rad = 0.1;
    }
    const std::vector<CornerView> views = ProjectedViews(board, k, cv::Mat(), 12, set);
    absl::StatusOr<IntrinsicsResult> r = CalibrateFromCorners(board, width, height, views, {});
    if (per_width < 0.05) {
      // A pinhole field of view of 172 degrees: past any lens this model describes.
      EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument) << r.status();
      EXPECT_TRUE(Contains(r.status(), "times the image width, outside the 0.05-50")) << r.status();
      continue;
    }
    ASSERT_TRUE(r.ok()) << r.status();
    EXPECT_NEAR(r->intrinsics.K(0, 0), f, 1e-3 * f);
  }
}

TEST(IntrinsicsTest, FrontoParallelViewsAreInvalid) {
  // Boards facing the camera squarely, only turned in their plane and moved: any focal length
  // fits them at some distance (OpenCV returns 1.5e6 px without noise, 1e4 px with it).
  const CheckerboardSpec board{9, 6, 0.04};
  const cv::Mat k = (cv::Mat_<double>(3, 3) << 1400, 0, 955, 0, 1400, 545, 0, 0, 1);
  struct Case {
    const char* name;
    cv::Mat dist;
    double noise_px;
    int flags;
  };
  const std::vector<Case> cases = {
      {"noise-free", cv::Mat(), 0, 0},
      {"noisy", cv::Mat(), 0.2, 0},
      {"noisy, principal point fixed", cv::Mat(), 0.2, 14},
      // Off-centre boards under barrel distortion look tilted to a homography, not to the fit.
      {"noisy, distorted", (cv::Mat_<double>(1, 5) << -0.3, 0.1, 0, 0, 0), 0.2, 0},
      {"noisier", cv::Mat(), 0.5, 0},
      {"noisier, distorted", (cv::Mat_<double>(1, 5) << -0.3, 0.1, 0, 0, 0), 0.5, 0},
      {"very noisy, distorted", (cv::Mat_<double>(1, 5) << -0.3, 0.1, 0, 0, 0), 1.0, 0},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(c.name);
    ViewSet set;
    set.tilt_rad = 0;
    set.depth_scale = 1.3;
    set.noise_px = c.noise_px;
    const std::vector<CornerView> views = ProjectedViews(board, k, c.dist, 8, set);
    IntrinsicsOptions options;
    options.opencv_flags = c.flags;
    const absl::Status s = CalibrateFromCorners(board, 1920, 1080, views, options).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_TRUE(Contains(s, "tilt the board by 20-45 degrees")) << s;
    // Noisier corners read as a slight tilt; then all views are found at one orientation.
    if (c.noise_px <= 0.2) {
      EXPECT_TRUE(Contains(s, "no view shows the board tilted")) << s;
      EXPECT_TRUE(Contains(s, "focal length is unobservable")) << s;
    }
  }
}

TEST(IntrinsicsTest, TooFewBoardOrientationsAreInvalid) {
  const CheckerboardSpec board{9, 6, 0.04};
  const cv::Mat k = (cv::Mat_<double>(3, 3) << 1400, 0, 955, 0, 1400, 545, 0, 0, 1);
  ViewSet set;
  set.same_orientation = true;
  set.axis_rad = 0.6;  // about neither image axis, where OpenCV does not converge
  set.depth_scale = 1.3;
  set.noise_px = 0.2;
  {
    // One tilt, the board only moved between captures.
    const std::vector<CornerView> views = ProjectedViews(board, k, cv::Mat(), 8, set);
    const absl::Status s = CalibrateFromCorners(board, 1920, 1080, views, {}).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_TRUE(Contains(s, "views 0-7 show the board at one tilt")) << s;
    EXPECT_TRUE(Contains(s, "1 distinct board orientations, need 3")) << s;
  }
  {
    // Two tilts, about different axes.
    std::vector<CornerView> views = ProjectedViews(board, k, cv::Mat(), 4, set);
    set.axis_rad += M_PI / 2;
    const std::vector<CornerView> other = ProjectedViews(board, k, cv::Mat(), 4, set);
    views.insert(views.end(), other.begin(), other.end());
    const absl::Status s = CalibrateFromCorners(board, 1920, 1080, views, {}).status();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
    EXPECT_TRUE(Contains(s, "views 0-3 show the board at one tilt")) << s;
    EXPECT_TRUE(Contains(s, "views 4-7 show the board at one tilt")) << s;
    EXPECT_TRUE(Contains(s, "2 distinct board orientations, need 3")) << s;
  }
}

TEST(IntrinsicsTest, BoardsTiltedAboutOneAxisOnlyAreInvalid) {
  // Tilted forwards and backwards only: OpenCV does not converge (RMS 9.6 px for 0.2 px noise)
  // and returned fx 12398 px for 1400.
  const CheckerboardSpec board{9, 6, 0.04};
  const cv::Mat k = (cv::Mat_<double>(3, 3) << 1400, 0, 955, 0, 1400, 545, 0, 0, 1);
  ViewSet set;
  set.same_orientation = true;
  set.depth_scale = 1.3;
  set.noise_px = 0.2;
  std::vector<CornerView> views = ProjectedViews(board, k, cv::Mat(), 4, set);
  set.tilt_rad = -set.tilt_rad;
  const std::vector<CornerView> other = ProjectedViews(board, k, cv::Mat(), 4, set);
  views.insert(views.end(), other.begin(), other.end());
  const absl::Status s = CalibrateFromCorners(board, 1920, 1080, views, {}).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
  EXPECT_TRUE(Contains(s, "the fit did not converge")) << s;
}

TEST(IntrinsicsTest, UncertainFocalLengthIsInvalid) {
  // Four of the tutorial's barely tilted views, principal point free: OpenCV returns fx 556 px
  // (all eight give 657-702) with a standard deviation of 67 px.
  const Tutorial t = LoadTutorial();
  ASSERT_EQ(t.views.size(), 8u);
  const std::vector<CornerView> four = {t.views[0], t.views[2], t.views[4], t.views[6]};
  const absl::Status s = CalibrateFromCorners(t.board, t.width, t.height, four, {}).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
  EXPECT_TRUE(Contains(s, "(1 sigma), more than 10%")) << s;
  // All eight determine it, to 3.2%.
  absl::StatusOr<IntrinsicsResult> r =
      CalibrateFromCorners(t.board, t.width, t.height, t.views, {});
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_LT(r->fx_std_px / r->intrinsics.K(0, 0), 0.05);
}

TEST(IntrinsicsTest, ValidateOptions) {
  EXPECT_TRUE(ValidateIntrinsicsOptions({}).ok());
  IntrinsicsOptions o;
  o.num_distortion_coeffs = 6;
  EXPECT_NE(ValidateIntrinsicsOptions(o).message().find("num_distortion_coeffs"),
            std::string::npos);
  o = {};
  o.fixed_aspect_ratio = 0;
  EXPECT_NE(ValidateIntrinsicsOptions(o).message().find("fixed_aspect_ratio"), std::string::npos);
  o = {};
  o.fixed_aspect_ratio = 1.5;  // OpenCV would ignore it without the flag
  EXPECT_NE(ValidateIntrinsicsOptions(o).message().find("only with CALIB_FIX_ASPECT_RATIO"),
            std::string::npos);
  o.opencv_flags = cv::CALIB_FIX_ASPECT_RATIO;
  EXPECT_TRUE(ValidateIntrinsicsOptions(o).ok());
  o = {};
  o.min_views = 0;
  EXPECT_NE(ValidateIntrinsicsOptions(o).message().find("min_views"), std::string::npos);
  o = {};
  o.opencv_flags = cv::CALIB_USE_INTRINSIC_GUESS;
  EXPECT_EQ(ValidateIntrinsicsOptions(o).code(), absl::StatusCode::kInvalidArgument);
  o = {};
  o.opencv_flags = cv::CALIB_RATIONAL_MODEL;  // contradicts the 5-coefficient default
  EXPECT_NE(ValidateIntrinsicsOptions(o).message().find("num_distortion_coeffs = 5"),
            std::string::npos);
  o.num_distortion_coeffs = 8;  // consistent
  EXPECT_TRUE(ValidateIntrinsicsOptions(o).ok());
}

}  // namespace
}  // namespace roadcalib
