#include "core/extrinsics.h"

#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

#include "absl/strings/match.h"
#include "core/camera.h"
#include "core/result_digest.h"

namespace roadcalib {
namespace {

// Noise magnitudes are RMS lengths of the error vectors: 0.9 px in the image (0.64 px per axis),
// 2.5 cm in 3-D (1.44 cm per axis).
constexpr double kPixelNoisePx = 0.9;
constexpr double kLidarNoiseM = 0.025;

CameraIntrinsics Intrinsics() {
  CameraIntrinsics in;
  in.image_width_px = 1920;
  in.image_height_px = 1080;
  in.K << 1150, 0, 962.3, 0, 1150, 541.7, 0, 0, 1;
  in.distortion = {-0.12, 0.05, 0.0005, -0.0003, -0.01};
  return in;
}

// Ground truth: LiDAR frame x along the road, y left, z up, LiDAR 6.5 m above the road; the
// camera sits 0.5 m higher on the same pole, pitched 22 degrees down, slightly yawed and rolled.
Eigen::Isometry3d TrueCameraFromLidar() {
  Eigen::Matrix3d base;  // columns: camera x (right), y (down), z (forward) in LiDAR axes
  base << 0, 0, 1, -1, 0, 0, 0, -1, 0;
  const double deg = M_PI / 180;
  const Eigen::Matrix3d r_lidar_camera = (Eigen::AngleAxisd(3 * deg, Eigen::Vector3d::UnitZ()) *
                                          Eigen::AngleAxisd(22 * deg, Eigen::Vector3d::UnitY()) *
                                          Eigen::AngleAxisd(0.5 * deg, Eigen::Vector3d::UnitX()))
                                             .toRotationMatrix() *
                                         base;
  Eigen::Isometry3d t_lidar_camera = Eigen::Isometry3d::Identity();
  t_lidar_camera.linear() = r_lidar_camera;
  t_lidar_camera.translation() = Eigen::Vector3d(0.3, -0.2, 0.5);
  return t_lidar_camera.inverse();
}

double RoadZ(double x, double y) { return -6.5 + 0.01 * x - 0.02 * std::abs(y); }

struct Scene {
  std::vector<ConeObservation> cones;
  std::vector<Eigen::Vector3d> truth_lidar_m;  // noise-free band centres
};

// A calibration campaign: cones in rows across the road at geometric ranges from ~6 m to ~80 m,
// three per row (both shoulders, up to 10 m out, and the middle), band centres 0.3-0.9 m above
// the ground, all inside the image; pixels and LiDAR points both noisy. The lateral spread
// matters: on a nearly planar layout the roll about the road axis is constrained only by it.
Scene MakeScene(uint64_t seed, int count = 24) {
  const CameraModel cam = CameraModel::Create(Intrinsics()).value();
  const Eigen::Isometry3d t_cl = TrueCameraFromLidar();
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> jitter(-1, 1), height(0.3, 0.9);
  std::normal_distribution<double> pixel_noise(0, kPixelNoisePx / std::sqrt(2.0));
  std::normal_distribution<double> lidar_noise(0, kLidarNoiseM / std::sqrt(3.0));
  Scene s;
  for (int k = 0; k < count; ++k) {
    const int row = (k / 3) % 8, col = k % 3;
    double x = 6 * std::pow(13.0, row / 7.0) * (1 + 0.05 * jitter(rng));
    double lateral = (col - 1) * std::min(10.0, 0.8 * x);
    for (int attempt = 0;; ++attempt) {
      const double y = lateral + 0.5 * jitter(rng);
      const Eigen::Vector3d p(x, y, RoadZ(x, y) + height(rng));
      const std::optional<Eigen::Vector2d> px = cam.Project(t_cl * p);
      if (px && px->x() > 20 && px->y() > 20 && px->x() < 1900 && px->y() < 1060) {
        ConeObservation c;
        c.id = "cone" + std::to_string(k);
        c.pixel_px = *px + Eigen::Vector2d(pixel_noise(rng), pixel_noise(rng));
        c.p_lidar_m = p + Eigen::Vector3d(lidar_noise(rng), lidar_noise(rng), lidar_noise(rng));
        s.cones.push_back(c);
        s.truth_lidar_m.push_back(p);
        break;
      }
      // Out of view: move the cone a little further and nearer the middle.
      x *= 1.03;
      lateral *= 0.95;
    }
  }
  return s;
}

double RotationErrorDeg(const Eigen::Isometry3d& a, const Eigen::Isometry3d& b) {
  return Eigen::AngleAxisd(a.linear() * b.linear().transpose()).angle() * 180 / M_PI;
}

double TranslationErrorM(const Eigen::Isometry3d& a, const Eigen::Isometry3d& b) {
  return (a.translation() - b.translation()).norm();
}

ExtrinsicsOptions RobustOptions() {
  ExtrinsicsOptions o;
  o.lidar_noise_m = kLidarNoiseM;
  return o;
}

// Two wrong associations: the pixels of two cones far apart in the image are swapped.
std::pair<int, int> SwapFarApartPixels(Scene* s) {
  int a = 3, b = -1;
  for (size_t j = 0; j < s->cones.size(); ++j) {
    if ((s->cones[j].pixel_px - s->cones[a].pixel_px).norm() > 300) {
      b = static_cast<int>(j);
      break;
    }
  }
  std::swap(s->cones[a].pixel_px, s->cones[b].pixel_px);
  return {a, b};
}

TEST(ExtrinsicsTest, RobustSolverFlagsExactlyTheWrongAssociationsAndRecoversThePose) {
  Scene scene = MakeScene(11);
  const auto [a, b] = SwapFarApartPixels(&scene);
  ASSERT_GE(b, 0);
  absl::StatusOr<ExtrinsicsResult> r = SolveExtrinsics(Intrinsics(), scene.cones, RobustOptions());
  ASSERT_TRUE(r.ok()) << r.status();
  ASSERT_EQ(r->residuals.size(), scene.cones.size());
  for (size_t i = 0; i < scene.cones.size(); ++i) {
    const bool wrong = static_cast<int>(i) == a || static_cast<int>(i) == b;
    EXPECT_EQ(r->residuals[i].inlier, !wrong)
        << "cone " << i << " residual " << r->residuals[i].residual_px;
    EXPECT_EQ(r->residuals[i].id, scene.cones[i].id);
  }
  EXPECT_EQ(r->num_inliers, 22);
  const Eigen::Isometry3d truth = TrueCameraFromLidar();
  const double rot_err = RotationErrorDeg(r->T_camera_lidar, truth);
  const double trans_err = TranslationErrorM(r->T_camera_lidar, truth);
  EXPECT_LT(rot_err, 0.1);
  EXPECT_LT(trans_err, 0.1);
  EXPECT_GE(r->mean_reprojection_error_px, 0.5);
  EXPECT_LE(r->mean_reprojection_error_px, 2.5);
  EXPECT_LE(r->median_reprojection_error_px, r->max_reprojection_error_px);
  EXPECT_NE(r->solver.find("lm"), std::string::npos) << r->solver;
  // The road layout is nearly coplanar and says so.
  EXPECT_LT(r->planarity_ratio, 0.05);
  EXPECT_TRUE(r->near_degenerate);
  EXPECT_NE(r->degeneracy_note.find("nearly coplanar"), std::string::npos) << r->degeneracy_note;
  // The reported uncertainty is consistent with the actual error (not wildly over-confident).
  EXPECT_GT(r->rotation_sigma_deg, 0);
  EXPECT_LT(r->rotation_sigma_deg, 0.1);
  EXPECT_LT(rot_err, 5 * r->rotation_sigma_deg);
  EXPECT_LT(trans_err, 5 * r->translation_sigma_m);
  RecordProperty("solver", r->solver);
  RecordProperty("rotation_error_deg", testing::PrintToString(rot_err));
  RecordProperty("translation_error_m", testing::PrintToString(trans_err));
  RecordProperty("mean_error_px", testing::PrintToString(r->mean_reprojection_error_px));
  RecordProperty("rotation_sigma_deg", testing::PrintToString(r->rotation_sigma_deg));
  RecordProperty("translation_sigma_m", testing::PrintToString(r->translation_sigma_m));
  RecordProperty("planarity_ratio", testing::PrintToString(r->planarity_ratio));
}

TEST(ExtrinsicsTest, EpnpOnlyRunsAndIsWorseOnTheSameData) {
  Scene scene = MakeScene(11);
  SwapFarApartPixels(&scene);
  ExtrinsicsOptions epnp = RobustOptions();
  epnp.method = PnpMethod::kEpnpOnly;
  absl::StatusOr<ExtrinsicsResult> e = SolveExtrinsics(Intrinsics(), scene.cones, epnp);
  ASSERT_TRUE(e.ok()) << e.status();
  absl::StatusOr<ExtrinsicsResult> r = SolveExtrinsics(Intrinsics(), scene.cones, RobustOptions());
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(e->solver, "epnp");
  EXPECT_EQ(e->num_inliers, 24);  // no outlier rejection in the paper's method
  for (const PointResidual& p : e->residuals) EXPECT_TRUE(p.inlier);
  EXPECT_TRUE(e->near_degenerate);
  const Eigen::Isometry3d truth = TrueCameraFromLidar();
  const double e_rot = RotationErrorDeg(e->T_camera_lidar, truth);
  const double r_rot = RotationErrorDeg(r->T_camera_lidar, truth);
  EXPECT_GT(e_rot, r_rot);
  EXPECT_GT(e->mean_reprojection_error_px, r->mean_reprojection_error_px);
  RecordProperty("epnp_rotation_error_deg", testing::PrintToString(e_rot));
  RecordProperty("epnp_translation_error_m",
                 testing::PrintToString(TranslationErrorM(e->T_camera_lidar, truth)));
  RecordProperty("epnp_mean_error_px", testing::PrintToString(e->mean_reprojection_error_px));
}

TEST(ExtrinsicsTest, EpnpLmReachesTheNoiseFloorOnCleanCones) {
  // Paper mode's solver on hand-cleaned associations (the paper's data): EPnP alone is far off on
  // the near-coplanar layout, the unweighted LM refinement brings it to the robust solver's level.
  const Scene scene = MakeScene(11);
  ExtrinsicsOptions epnp = RobustOptions();
  epnp.method = PnpMethod::kEpnpOnly;
  ExtrinsicsOptions epnp_lm = RobustOptions();
  epnp_lm.method = PnpMethod::kEpnpLm;
  absl::StatusOr<ExtrinsicsResult> e = SolveExtrinsics(Intrinsics(), scene.cones, epnp);
  absl::StatusOr<ExtrinsicsResult> l = SolveExtrinsics(Intrinsics(), scene.cones, epnp_lm);
  absl::StatusOr<ExtrinsicsResult> r = SolveExtrinsics(Intrinsics(), scene.cones, RobustOptions());
  ASSERT_TRUE(e.ok() && l.ok() && r.ok());
  EXPECT_EQ(l->solver, "epnp+lm");
  EXPECT_EQ(l->num_inliers, 24);
  const Eigen::Isometry3d truth = TrueCameraFromLidar();
  const double l_rot = RotationErrorDeg(l->T_camera_lidar, truth);
  EXPECT_LT(l_rot, 0.1);
  EXPECT_LT(TranslationErrorM(l->T_camera_lidar, truth), 0.1);
  EXPECT_LT(l->mean_reprojection_error_px, e->mean_reprojection_error_px);
  EXPECT_LT(l->mean_reprojection_error_px, 2.0);  // 0.9 px noise plus 2.5 cm of LiDAR noise
  RecordProperty("epnp_lm_rotation_error_deg", testing::PrintToString(l_rot));
  RecordProperty("epnp_lm_mean_error_px", testing::PrintToString(l->mean_reprojection_error_px));
  RecordProperty("epnp_mean_error_px", testing::PrintToString(e->mean_reprojection_error_px));
}

TEST(ExtrinsicsTest, NoiseAwareThresholdKeepsGoodNearPoints) {
  // Clean associations: every cone is an inlier, including near ones whose 2.5 cm LiDAR noise
  // projects to several pixels.
  const Scene scene = MakeScene(23);
  absl::StatusOr<ExtrinsicsResult> r = SolveExtrinsics(Intrinsics(), scene.cones, RobustOptions());
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->num_inliers, 24);
  EXPECT_LT(RotationErrorDeg(r->T_camera_lidar, TrueCameraFromLidar()), 0.1);
  EXPECT_LT(TranslationErrorM(r->T_camera_lidar, TrueCameraFromLidar()), 0.1);
}

TEST(ExtrinsicsTest, MonteCarloAccuracyOutlierFlagsAndReportedSigma) {
  // Truth: the simulated pose, over independent noise draws, each with a swapped pair.
  double sum_sq_err = 0, sum_sq_sigma = 0;
  int accurate = 0, exact_flags = 0;
  const int trials = 50;
  for (int k = 0; k < trials; ++k) {
    Scene scene = MakeScene(100 + k);
    const auto [a, b] = SwapFarApartPixels(&scene);
    absl::StatusOr<ExtrinsicsResult> r =
        SolveExtrinsics(Intrinsics(), scene.cones, RobustOptions());
    ASSERT_TRUE(r.ok()) << r.status();
    const double rot_deg = RotationErrorDeg(r->T_camera_lidar, TrueCameraFromLidar());
    const double trans_m = TranslationErrorM(r->T_camera_lidar, TrueCameraFromLidar());
    accurate += rot_deg < 0.1 && trans_m < 0.1;
    bool exact = true;
    for (int i = 0; i < static_cast<int>(scene.cones.size()); ++i) {
      exact = exact && r->residuals[i].inlier == (i != a && i != b);
    }
    exact_flags += exact;
    const double err_rad = rot_deg * M_PI / 180;
    sum_sq_err += err_rad * err_rad;
    sum_sq_sigma += r->covariance.topLeftCorner<3, 3>().trace();  // predicted E[|error|^2]
  }
  const double ratio = std::sqrt(sum_sq_err / sum_sq_sigma);
  RecordProperty("rms_error_over_predicted", testing::PrintToString(ratio));
  RecordProperty("accurate_trials", accurate);
  RecordProperty("exact_flag_trials", exact_flags);
  EXPECT_GE(accurate, 0.9 * trials);
  EXPECT_GE(exact_flags, 0.9 * trials);
  // The reported covariance predicts the actual spread.
  EXPECT_GT(ratio, 0.6);
  EXPECT_LT(ratio, 1.6);
}

TEST(ExtrinsicsTest, DeterministicForASeed) {
  Scene scene = MakeScene(11);
  SwapFarApartPixels(&scene);
  const ExtrinsicsResult a = SolveExtrinsics(Intrinsics(), scene.cones, RobustOptions()).value();
  const ExtrinsicsResult b = SolveExtrinsics(Intrinsics(), scene.cones, RobustOptions()).value();
  EXPECT_TRUE(a.T_camera_lidar.isApprox(b.T_camera_lidar, 0));
  EXPECT_EQ(a.solver, b.solver);
}

// A change that moves SolveExtrinsics' result must bump kExtrinsicsAlgorithm (see
// ItsResultIsPinnedToItsAlgorithmVersion in road_test): the pose to 1e-7 (radians in the rotation
// matrix, metres), which cones are inliers, and the covariance's diagonal to 1e-12.
TEST(ExtrinsicsTest, ItsResultIsPinnedToItsAlgorithmVersion) {
  Scene scene = MakeScene(11);
  SwapFarApartPixels(&scene);
  absl::StatusOr<ExtrinsicsResult> r = SolveExtrinsics(Intrinsics(), scene.cones, RobustOptions());
  ASSERT_TRUE(r.ok()) << r.status();
  ResultDigest digest;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 4; ++j) digest.Add(r->T_camera_lidar.matrix()(i, j), 1e-7);
  }
  for (const PointResidual& p : r->residuals) digest.Add(int64_t{p.inlier});
  for (int i = 0; i < 6; ++i) digest.Add(r->covariance(i, i), 1e-12);
  std::printf("SolveExtrinsics/%d: solver %s, %d inliers, digest %s\n", kExtrinsicsAlgorithm,
              r->solver.c_str(), r->num_inliers, digest.Hex().c_str());
  EXPECT_EQ(kExtrinsicsAlgorithm, 1);
  EXPECT_EQ(digest.Hex(), "60c8aff8869a219f")
      << "the result for the same inputs and options changed: bump kExtrinsicsAlgorithm "
         "(core/extrinsics.h), so that "
         "artifacts of the old algorithm are reported outdated, and record the new version and "
         "digest here";
}

TEST(ExtrinsicsTest, ValidationNamesTheBadCone) {
  const Scene scene = MakeScene(5);
  EXPECT_TRUE(ValidateExtrinsicsInputs(Intrinsics(), scene.cones).ok());
  {
    const std::vector<ConeObservation> five(scene.cones.begin(), scene.cones.begin() + 5);
    const absl::Status s = SolveExtrinsics(Intrinsics(), five, RobustOptions()).status();
    EXPECT_EQ(ValidateExtrinsicsInputs(Intrinsics(), five), s);  // a client's check
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(s.message().find("at least 6"), std::string::npos) << s;
  }
  {
    std::vector<ConeObservation> c = scene.cones;
    c[2].p_lidar_m.y() = std::nan("");
    const absl::Status s = SolveExtrinsics(Intrinsics(), c, RobustOptions()).status();
    EXPECT_EQ(ValidateExtrinsicsInputs(Intrinsics(), c), s);  // a client's check
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(s.message().find("cones[2].p_lidar_m: not finite"), std::string::npos) << s;
  }
  {
    std::vector<ConeObservation> c = scene.cones;
    c[3].pixel_px.x() = std::nan("");
    const absl::Status s = SolveExtrinsics(Intrinsics(), c, RobustOptions()).status();
    EXPECT_EQ(ValidateExtrinsicsInputs(Intrinsics(), c), s);  // a client's check
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(s.message().find("cones[3].pixel_px: not finite"), std::string::npos) << s;
  }
  {
    std::vector<ConeObservation> c = scene.cones;
    c[4].pixel_px = Eigen::Vector2d(1920.0, 300);
    const absl::Status s = SolveExtrinsics(Intrinsics(), c, RobustOptions()).status();
    EXPECT_EQ(ValidateExtrinsicsInputs(Intrinsics(), c), s);  // a client's check
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
    EXPECT_NE(s.message().find("cones[4].pixel_px"), std::string::npos) << s;
    EXPECT_NE(s.message().find("outside"), std::string::npos) << s;
  }
  {
    CameraIntrinsics in = Intrinsics();
    in.K(0, 0) = -5;
    EXPECT_EQ(SolveExtrinsics(in, scene.cones, RobustOptions()).status().code(),
              absl::StatusCode::kInvalidArgument);
    EXPECT_EQ(ValidateExtrinsicsInputs(in, scene.cones),
              SolveExtrinsics(in, scene.cones, RobustOptions()).status());
  }
}

TEST(ExtrinsicsTest, ValidateOptions) {
  EXPECT_TRUE(ValidateExtrinsicsOptions(ExtrinsicsOptions{}).ok());
  ExtrinsicsOptions o;
  o.ransac_threshold_px = 0;
  EXPECT_NE(ValidateExtrinsicsOptions(o).message().find("ransac_threshold_px"), std::string::npos);
  o = {};
  o.lidar_noise_m = -1;
  EXPECT_NE(ValidateExtrinsicsOptions(o).message().find("lidar_noise_m"), std::string::npos);
  o = {};
  o.ransac_iterations = 0;
  EXPECT_EQ(ValidateExtrinsicsOptions(o).code(), absl::StatusCode::kInvalidArgument);
}

TEST(ExtrinsicsTest, CollinearCalibratorsAreInvalid) {
  const CameraModel cam = CameraModel::Create(Intrinsics()).value();
  const Eigen::Isometry3d t_cl = TrueCameraFromLidar();
  std::vector<ConeObservation> cones;
  for (int i = 0; i < 10; ++i) {
    ConeObservation c;
    c.id = "c" + std::to_string(i);
    c.p_lidar_m = Eigen::Vector3d(10 + 5 * i, 1.0, -5.8);
    c.pixel_px = cam.Project(t_cl * c.p_lidar_m).value();
    cones.push_back(c);
  }
  const absl::Status s = SolveExtrinsics(Intrinsics(), cones, RobustOptions()).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
  EXPECT_NE(s.message().find("collinear"), std::string::npos) << s;
}

// A systematic fault in the inputs is refused rather than solved around: pixels clicked on an
// image of half the size leave only a chance minority consistent with one pose, and LiDAR
// coordinates in millimetres put the cones kilometres away.
TEST(ExtrinsicsTest, SystematicFaultsAreInvalid) {
  Scene scene = MakeScene(5);
  std::vector<ConeObservation> half = scene.cones;
  for (ConeObservation& c : half) c.pixel_px *= 0.5;
  const absl::Status s = SolveExtrinsics(Intrinsics(), half, RobustOptions()).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
  EXPECT_TRUE(absl::StrContains(s.message(), "no pose explains")) << s;
  // 14 of 24 rows carry another cone's pixel (a cycle): the 10 right ones agree on the true pose,
  // a minority, which is refused rather than published with 14 "outliers".
  std::vector<ConeObservation> shuffled = scene.cones;
  for (size_t i = 0; i < 14; ++i) shuffled[i].pixel_px = scene.cones[(i + 1) % 14].pixel_px;
  const absl::Status few = SolveExtrinsics(Intrinsics(), shuffled, RobustOptions()).status();
  EXPECT_EQ(few.code(), absl::StatusCode::kInvalidArgument) << few;
  EXPECT_TRUE(absl::StrContains(few.message(),
                                "of the 24 cones agree with any one pose (at least "
                                "half must)"))
      << few;
  std::vector<ConeObservation> mm = scene.cones;
  for (ConeObservation& c : mm) c.p_lidar_m *= 1000;
  const absl::Status m = SolveExtrinsics(Intrinsics(), mm, RobustOptions()).status();
  EXPECT_EQ(ValidateExtrinsicsInputs(Intrinsics(), mm), m);  // a client's check
  EXPECT_EQ(m.code(), absl::StatusCode::kInvalidArgument) << m;
  EXPECT_TRUE(absl::StrContains(m.message(), "m from the LiDAR, beyond any LiDAR's range")) << m;
  EXPECT_TRUE(absl::StrContains(m.message(), "(id 'c")) << m;
  // A third of the rows swapped among themselves is still a minority: solved, and flagged.
  std::vector<ConeObservation> some = scene.cones;
  for (size_t i = 0; i + 1 < 8; i += 2) std::swap(some[i].pixel_px, some[i + 1].pixel_px);
  absl::StatusOr<ExtrinsicsResult> r = SolveExtrinsics(Intrinsics(), some, RobustOptions());
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_GE(r->num_inliers, 12);
}

TEST(ExtrinsicsTest, RandomAssociationsAreInvalid) {
  Scene scene = MakeScene(31, 14);
  std::mt19937_64 rng(4);
  std::uniform_real_distribution<double> u(0, 1919), v(0, 1079);
  for (ConeObservation& c : scene.cones) c.pixel_px = Eigen::Vector2d(u(rng), v(rng));
  const absl::Status s = SolveExtrinsics(Intrinsics(), scene.cones, RobustOptions()).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << s;
}

}  // namespace
}  // namespace roadcalib
