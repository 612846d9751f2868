#include "core/camera.h"

#include <gtest/gtest.h>

#include <Eigen/Eigenvalues>
#include <cmath>
#include <functional>
#include <limits>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <random>
#include <vector>

namespace roadcalib {
namespace {

CameraIntrinsics MakeIntrinsics(std::vector<double> distortion, double fx = 1000,
                                double fy = 1000) {
  CameraIntrinsics in;
  in.image_width_px = 1920;
  in.image_height_px = 1080;
  in.K << fx, 0, 959.5, 0, fy, 539.5, 0, 0, 1;
  in.distortion = std::move(distortion);
  return in;
}

// The wide lens of the brief: the radial polynomial folds back at r ~ 1.48.
CameraIntrinsics WideLens() { return MakeIntrinsics({-0.35, 0.15, 0, 0, -0.03}); }

cv::Mat CvK(const CameraIntrinsics& in) {
  cv::Mat k(3, 3, CV_64F);
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) k.at<double>(r, c) = in.K(r, c);
  return k;
}

// OpenCV's projection of camera-frame points (the independent reference).
std::vector<Eigen::Vector2d> CvProject(const CameraIntrinsics& in,
                                       const std::vector<Eigen::Vector3d>& pts) {
  std::vector<cv::Point3d> obj;
  for (const auto& p : pts) obj.emplace_back(p.x(), p.y(), p.z());
  std::vector<cv::Point2d> img;
  cv::projectPoints(obj, cv::Vec3d(0, 0, 0), cv::Vec3d(0, 0, 0), CvK(in), in.distortion, img);
  std::vector<Eigen::Vector2d> out;
  for (const auto& q : img) out.emplace_back(q.x, q.y);
  return out;
}

TEST(CameraModelTest, ProjectMatchesOpenCvForEveryDistortionModel) {
  const std::vector<std::vector<double>> models = {
      {},
      {-0.2, 0.05, 0.001, -0.0005},
      {-0.28, 0.09, 0.0008, -0.0004, -0.012},
      {0.4, -0.1, 0.001, 0.0005, 0.01, 0.7, -0.05, 0.02},
      {0.4, -0.1, 0.001, 0.0005, 0.01, 0.7, -0.05, 0.02, 0.002, -0.001, 0.0015, 0.0007},
      {0.4, -0.1, 0.001, 0.0005, 0.01, 0.7, -0.05, 0.02, 0.002, -0.001, 0.0015, 0.0007, 0.01,
       -0.02},
  };
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> xy(-0.9, 0.9), z(0.5, 80);
  for (const auto& d : models) {
    SCOPED_TRACE(testing::Message() << "distortion size " << d.size());
    const CameraIntrinsics in = MakeIntrinsics(d, 1010, 990);
    absl::StatusOr<CameraModel> cam = CameraModel::Create(in);
    ASSERT_TRUE(cam.ok()) << cam.status();
    std::vector<Eigen::Vector3d> pts;
    for (int i = 0; i < 500; ++i) {
      const double depth = z(rng);
      pts.emplace_back(xy(rng) * depth, xy(rng) * 0.6 * depth, depth);
    }
    const std::vector<Eigen::Vector2d> ref = CvProject(in, pts);
    int projected = 0;
    for (size_t i = 0; i < pts.size(); ++i) {
      const std::optional<Eigen::Vector2d> px = cam->Project(pts[i]);
      if (!px) continue;
      ++projected;
      EXPECT_NEAR((*px - ref[i]).norm(), 0, 1e-6) << "point " << i;
    }
    // All these lenses are monotonic well past |xy| = 1.1.
    EXPECT_EQ(projected, static_cast<int>(pts.size()));
  }
}

TEST(CameraModelTest, MaxRadiusIsTheFoldBackOfTheRadialPolynomial) {
  absl::StatusOr<CameraModel> cam = CameraModel::Create(WideLens());
  ASSERT_TRUE(cam.ok()) << cam.status();
  // d/dr [r (1 + k1 r^2 + k2 r^4 + k3 r^6)] = 1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3 with s = r^2:
  // solve the cubic through its companion matrix and take the smallest positive real root.
  const double k1 = -0.35, k2 = 0.15, k3 = -0.03;
  const double a3 = 7 * k3, a2 = 5 * k2, a1 = 3 * k1, a0 = 1;
  Eigen::Matrix3d companion;
  companion << 0, 0, -a0 / a3, 1, 0, -a1 / a3, 0, 1, -a2 / a3;
  const Eigen::Vector3cd roots = companion.eigenvalues();
  double s_min = std::numeric_limits<double>::infinity();
  for (int i = 0; i < 3; ++i) {
    if (std::abs(roots[i].imag()) < 1e-9 && roots[i].real() > 0) {
      s_min = std::min(s_min, roots[i].real());
    }
  }
  ASSERT_TRUE(std::isfinite(s_min));
  EXPECT_NEAR(cam->max_undistorted_radius(), std::sqrt(s_min), 1e-9);

  // Without distortion, or with a lens that keeps increasing, there is no limit.
  absl::StatusOr<CameraModel> pinhole = CameraModel::Create(MakeIntrinsics({}));
  ASSERT_TRUE(pinhole.ok());
  EXPECT_TRUE(std::isinf(pinhole->max_undistorted_radius()));
  absl::StatusOr<CameraModel> pincushion = CameraModel::Create(MakeIntrinsics({0.1, 0.01, 0, 0}));
  ASSERT_TRUE(pincushion.ok());
  EXPECT_TRUE(std::isinf(pincushion->max_undistorted_radius()));
}

TEST(CameraModelTest, PointPastFoldBackIsRejectedWhereOpenCvFoldsItIntoTheImage) {
  const CameraIntrinsics in = WideLens();
  absl::StatusOr<CameraModel> cam = CameraModel::Create(in);
  ASSERT_TRUE(cam.ok());
  const double r_max = cam->max_undistorted_radius();
  // A point 1.3 x past the fold-back radius, along the horizontal axis (~63 degrees off axis).
  const Eigen::Vector3d p(1.3 * r_max, 0, 1);
  const Eigen::Vector2d cv_px = CvProject(in, {p})[0];
  EXPECT_TRUE(cam->InImage(cv_px)) << "OpenCV folds it back to " << cv_px.transpose();
  // ... and OpenCV's pixel is nearer the centre than the one at the fold-back radius itself.
  const Eigen::Vector2d edge_px = CvProject(in, {Eigen::Vector3d(r_max, 0, 1)})[0];
  EXPECT_LT(cv_px.x(), edge_px.x());
  EXPECT_FALSE(cam->Project(p).has_value());
  // Just inside the limit the projection is accepted.
  EXPECT_TRUE(cam->Project(Eigen::Vector3d(0.999 * r_max, 0, 1)).has_value());
}

// A tangential term folds the image before the radial polynomial does, along some bearings (the
// simulator's wide lens with p1 = 0.003 folds at 58.7 degrees off axis where the radial limit is
// 58.8): such points used to project into the image and locate on the other branch, 0.1-0.9 m
// away. Every point that projects now undistorts back onto itself, and points just past the
// fold, with a Jacobian that reverses orientation, do not project. With no fold between,
// different points give different pixels.
TEST(CameraModelTest, TangentialFoldIsRejectedAndEveryProjectedPointRoundTrips) {
  for (const std::vector<double>& d :
       {std::vector<double>{-0.32, 0.12, 0.003, -9e-5, -0.02},
        std::vector<double>{-0.32, 0.12, 0.01, 0.004, -0.02},
        std::vector<double>{0.0, 0.0, 0.02, -0.01},
        std::vector<double>{-0.3, 0.1, 0, 0, 0, 0, 0, 0, 0.01, -0.002, 0.005, 0.001}}) {
    absl::StatusOr<CameraModel> cam = CameraModel::Create(MakeIntrinsics(d, 1180, 1178));
    ASSERT_TRUE(cam.ok()) << cam.status();
    const double r_max = std::min(cam->max_undistorted_radius(), 3.0);
    std::mt19937 rng(7);
    std::uniform_real_distribution<double> unit(0, 1);
    int projected = 0, past_fold = 0;
    double worst = 0;
    for (int i = 0; i < 200000; ++i) {
      const double r = r_max * std::sqrt(unit(rng)), t = 2 * M_PI * unit(rng);
      const Eigen::Vector2d xy(r * std::cos(t), r * std::sin(t));
      const std::optional<Eigen::Vector2d> px = cam->Project(Eigen::Vector3d(xy.x(), xy.y(), 1));
      // The Jacobian of the pixel by xy, by central differences.
      const double h = 1e-6;
      const auto at = [&](double dx, double dy) {
        return cam->Project(Eigen::Vector3d(xy.x() + dx, xy.y() + dy, 1));
      };
      if (!px) {
        ++past_fold;
        continue;
      }
      ++projected;
      const std::optional<Eigen::Vector2d> back = cam->Undistort(*px, 1e-6);
      ASSERT_TRUE(back.has_value()) << "d[2] " << d[2] << " xy " << xy.transpose();
      worst = std::max(worst, (*back - xy).norm());
      const auto xp = at(h, 0), xm = at(-h, 0), yp = at(0, h), ym = at(0, -h);
      if (xp && xm && yp && ym) {
        Eigen::Matrix2d j;
        j.col(0) = (*xp - *xm) / (2 * h);
        j.col(1) = (*yp - *ym) / (2 * h);
        EXPECT_GT(j.determinant(), 0) << "xy " << xy.transpose();
      }
    }
    EXPECT_LT(worst, 1e-6) << "d[2] " << d[2];
    EXPECT_GT(projected, 1000);
    if (d[2] >= 0.01 && std::isfinite(cam->max_undistorted_radius())) {
      EXPECT_GT(past_fold, 0) << "d[2] " << d[2];
    }
  }
}

TEST(CameraModelTest, RejectsPointsBehindOrOnTheCameraPlane) {
  absl::StatusOr<CameraModel> cam = CameraModel::Create(MakeIntrinsics({}));
  ASSERT_TRUE(cam.ok());
  EXPECT_FALSE(cam->Project({0, 0, 0}).has_value());
  EXPECT_FALSE(cam->Project({1, 1, -5}).has_value());
  EXPECT_FALSE(cam->Project({1, 1, 1e-10}).has_value());
  EXPECT_FALSE(cam->Project({std::nan(""), 1, 5}).has_value());
  const std::optional<Eigen::Vector2d> px = cam->Project({1, -0.5, 10});
  ASSERT_TRUE(px.has_value());
  EXPECT_NEAR(px->x(), 959.5 + 100, 1e-9);
  EXPECT_NEAR(px->y(), 539.5 - 50, 1e-9);
}

TEST(CameraModelTest, UndistortRoundTripsInTheCornersOfAWideLensBetterThanOpenCv) {
  const CameraIntrinsics in = WideLens();
  absl::StatusOr<CameraModel> cam = CameraModel::Create(in);
  ASSERT_TRUE(cam.ok());
  const double r_max = cam->max_undistorted_radius();
  // Ground truth: undistorted points on rings out to 98% of the fold-back radius.
  std::vector<Eigen::Vector2d> truth;
  std::vector<cv::Point2d> pixels;
  for (double r = 0.05; r <= 0.98 * r_max; r += 0.01) {
    for (int a = 0; a < 72; ++a) {
      const double ang = a * 2 * M_PI / 72;
      const Eigen::Vector3d p(r * std::cos(ang), r * std::sin(ang), 1);
      const std::optional<Eigen::Vector2d> px = cam->Project(p);
      ASSERT_TRUE(px.has_value());
      if (!cam->InImage(*px)) continue;
      truth.push_back(p.head<2>());
      pixels.emplace_back(px->x(), px->y());
    }
  }
  ASSERT_GT(truth.size(), 1000u);
  std::vector<cv::Point2d> cv_xy;
  cv::undistortPoints(pixels, cv_xy, CvK(in), in.distortion);
  double ours_max_px = 0, cv_max_px = 0;
  for (size_t i = 0; i < truth.size(); ++i) {
    const Eigen::Vector2d pixel(pixels[i].x, pixels[i].y);
    const std::optional<Eigen::Vector2d> xy = cam->Undistort(pixel);
    ASSERT_TRUE(xy.has_value()) << "pixel " << pixel.transpose();
    ours_max_px = std::max(ours_max_px, 1000 * (*xy - truth[i]).norm());
    cv_max_px =
        std::max(cv_max_px, 1000 * (Eigen::Vector2d(cv_xy[i].x, cv_xy[i].y) - truth[i]).norm());
  }
  // Error in pixel units (fx = 1000) of the undistorted position.
  RecordProperty("ours_max_error_px", testing::PrintToString(ours_max_px));
  RecordProperty("opencv_max_error_px", testing::PrintToString(cv_max_px));
  EXPECT_LT(ours_max_px, 1e-3);
  EXPECT_GT(cv_max_px, 1.0) << "OpenCV's 5 fixed iterations should be visibly off near the edge";

  // Ray() points along the true direction.
  const std::optional<Eigen::Vector3d> ray = cam->Ray(Eigen::Vector2d(pixels[0].x, pixels[0].y));
  ASSERT_TRUE(ray.has_value());
  const Eigen::Vector3d dir = Eigen::Vector3d(truth[0].x(), truth[0].y(), 1).normalized();
  EXPECT_NEAR((*ray - dir).norm(), 0, 1e-7);
}

TEST(CameraModelTest, UndistortRejectsPixelsNoRayReaches) {
  absl::StatusOr<CameraModel> cam = CameraModel::Create(WideLens());
  ASSERT_TRUE(cam.ok());
  // The largest distorted radius the lens produces is g(r_max) = r_max * radial(r_max); the image
  // corner (normalized radius ~1.10) lies beyond it, so no ray reaches it.
  const double r = cam->max_undistorted_radius(), r2 = r * r;
  const double g_max = r * (1 - 0.35 * r2 + 0.15 * r2 * r2 - 0.03 * r2 * r2 * r2);
  const Eigen::Vector2d corner(0, 0);
  const double corner_r = std::hypot(959.5, 539.5) / 1000;
  ASSERT_GT(corner_r, g_max);
  EXPECT_FALSE(cam->Undistort(corner).has_value());
  EXPECT_FALSE(cam->Ray(corner).has_value());
  EXPECT_FALSE(cam->Undistort({std::nan(""), 3}).has_value());
  // A pixel just inside the largest distorted radius is still solved.
  const Eigen::Vector2d inside(959.5 + 0.99 * g_max * 1000, 539.5);
  const std::optional<Eigen::Vector2d> xy = cam->Undistort(inside);
  ASSERT_TRUE(xy.has_value());
  EXPECT_LE(xy->norm(), r);
}

TEST(CameraModelTest, InImageUsesPixelCentreConvention) {
  absl::StatusOr<CameraModel> cam = CameraModel::Create(MakeIntrinsics({}));
  ASSERT_TRUE(cam.ok());
  EXPECT_TRUE(cam->InImage({-0.5, -0.5}));
  EXPECT_TRUE(cam->InImage({1919.49, 1079.49}));
  EXPECT_FALSE(cam->InImage({1919.5, 500}));
  EXPECT_FALSE(cam->InImage({500, 1079.5}));
  EXPECT_FALSE(cam->InImage({-0.51, 500}));
  // With a margin the bounds widen by it on every side.
  EXPECT_TRUE(cam->InImage({-0.59, 500}, 0.1));
  EXPECT_TRUE(cam->InImage({1919.59, 1079.59}, 0.1));
  EXPECT_FALSE(cam->InImage({-0.61, 500}, 0.1));
  EXPECT_FALSE(cam->InImage({500, 1079.61}, 0.1));
}

TEST(CameraModelTest, ValidateIntrinsicsNamesTheBadField) {
  EXPECT_TRUE(ValidateIntrinsics(WideLens()).ok());
  struct Case {
    std::function<void(CameraIntrinsics&)> mutate;
    std::string substring;
  };
  const std::vector<Case> cases = {
      {[](CameraIntrinsics& c) { c.image_width_px = 0; }, "image_size"},
      {[](CameraIntrinsics& c) { c.image_height_px = -3; }, "image_size"},
      {[](CameraIntrinsics& c) { c.image_width_px = 70000; }, "65536 px a side"},
      {[](CameraIntrinsics& c) {
         c.image_width_px = 20000;
         c.image_height_px = 20000;
       },
       "134217728 px in all"},
      {[](CameraIntrinsics& c) { c.K(0, 0) = -1; }, "fx and fy"},
      {[](CameraIntrinsics& c) { c.K(1, 1) = 0; }, "fx and fy"},
      {[](CameraIntrinsics& c) { c.K(0, 2) = std::nan(""); }, "not finite"},
      {[](CameraIntrinsics& c) { c.K(2, 2) = 2; }, "not a camera matrix"},
      {[](CameraIntrinsics& c) { c.K(0, 1) = 0.5; }, "skew"},
      {[](CameraIntrinsics& c) { c.distortion = {0.1, 0.2, 0, 0, 0, 0}; }, "6 coefficients"},
      {[](CameraIntrinsics& c) { c.distortion[2] = INFINITY; }, "distortion[2]: not finite"},
  };
  for (const Case& c : cases) {
    CameraIntrinsics in = WideLens();
    c.mutate(in);
    const absl::Status s = ValidateIntrinsics(in);
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << c.substring;
    EXPECT_NE(s.message().find(c.substring), std::string::npos) << s;
    EXPECT_EQ(CameraModel::Create(in).status().code(), absl::StatusCode::kInvalidArgument);
  }
}

}  // namespace
}  // namespace roadcalib
