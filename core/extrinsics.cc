#include "core/extrinsics.h"

#include <Eigen/Eigenvalues>
#include <Eigen/SVD>
#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <random>
#include <set>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/camera.h"

namespace roadcalib {
namespace {

constexpr int kMinPoints = 6;
// Farther than any LiDAR sees a calibrator (long-range units reach 200-300 m).
constexpr double kMaxConeRangeM = 1000;
constexpr int kSampleSize = 6;        // EPnP is well conditioned from 6 points on
constexpr double kNoiseSigmas = 3.0;  // inlier threshold: 3 sigma of the projected LiDAR noise
constexpr double kCoplanarRatio = 0.05;
constexpr double kCollinearRatio = 0.05;
constexpr double kCollinearFailRatio = 1e-3;  // rotation about the line is then undetermined
constexpr int kLocalOptimizationRounds = 5;
constexpr double kInf = std::numeric_limits<double>::infinity();

struct Pose {
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = Eigen::Vector3d::Zero();
};

// Rotation of a rotation vector (rad).
Eigen::Matrix3d Exp(const Eigen::Vector3d& w) {
  const double angle = w.norm();
  if (angle < 1e-15) return Eigen::Matrix3d::Identity();
  return Eigen::AngleAxisd(angle, w / angle).toRotationMatrix();
}

// The problem: undistorted bearings for the minimal solvers, raw pixels for everything that
// scores or refines (the reprojection error is defined on the raw image).
struct Problem {
  const CameraModel* camera = nullptr;
  std::vector<Eigen::Vector3d> points;      // LiDAR frame
  std::vector<Eigen::Vector2d> pixels;      // raw
  std::vector<Eigen::Vector2d> normalized;  // undistorted x/z, y/z
  double fx = 0;
  const ExtrinsicsOptions* options = nullptr;
};

// Pixel of point i under a pose; false when it cannot be projected (behind the camera, past the
// lens's monotonic radius).
bool ProjectPoint(const Problem& pb, const Pose& pose, int i, Eigen::Vector2d* px,
                  double* depth = nullptr) {
  const Eigen::Vector3d pc = pose.R * pb.points[i] + pose.t;
  if (depth != nullptr) *depth = pc.z();
  const std::optional<Eigen::Vector2d> p = pb.camera->Project(pc);
  if (!p) return false;
  *px = *p;
  return true;
}

// Noise-aware inlier threshold: a fixed pixel threshold would reject good near points whose 3-D
// noise projects to many pixels.
double Threshold(const Problem& pb, double depth) {
  const double projected_noise = depth > 0 ? pb.fx * pb.options->lidar_noise_m / depth : kInf;
  return std::max(pb.options->ransac_threshold_px, kNoiseSigmas * projected_noise);
}

struct Evaluation {
  std::vector<double> residual_px;
  std::vector<double> threshold_px;
  std::vector<bool> inlier;
  int num_inliers = 0;
  double score = kInf;  // MSAC: sum of min((r / threshold)^2, 1); lower is better
};

Evaluation Evaluate(const Problem& pb, const Pose& pose) {
  const int n = static_cast<int>(pb.points.size());
  Evaluation ev;
  ev.residual_px.assign(n, kInf);
  ev.threshold_px.assign(n, pb.options->ransac_threshold_px);
  ev.inlier.assign(n, false);
  ev.score = 0;
  for (int i = 0; i < n; ++i) {
    Eigen::Vector2d px;
    double depth = 0;
    if (ProjectPoint(pb, pose, i, &px, &depth)) {
      ev.residual_px[i] = (px - pb.pixels[i]).norm();
      ev.threshold_px[i] = Threshold(pb, depth);
    }
    const double q = ev.residual_px[i] / ev.threshold_px[i];
    ev.inlier[i] = q <= 1;
    ev.num_inliers += ev.inlier[i];
    ev.score += std::min(q * q, 1.0);
  }
  return ev;
}

std::vector<int> InlierIndices(const Evaluation& ev) {
  std::vector<int> idx;
  for (size_t i = 0; i < ev.inlier.size(); ++i) {
    if (ev.inlier[i]) idx.push_back(static_cast<int>(i));
  }
  return idx;
}

// Weighted residuals (pixels / sigma) of the points in `idx`; false if one cannot be projected.
bool Residuals(const Problem& pb, const Pose& pose, const std::vector<int>& idx,
               const std::vector<double>& sigma, Eigen::VectorXd* r) {
  r->resize(2 * idx.size());
  for (size_t k = 0; k < idx.size(); ++k) {
    Eigen::Vector2d px;
    if (!ProjectPoint(pb, pose, idx[k], &px)) return false;
    r->segment<2>(2 * k) = (px - pb.pixels[idx[k]]) / sigma[k];
  }
  return true;
}

Pose Perturb(const Pose& pose, const Eigen::Matrix<double, 6, 1>& d) {
  Pose out;
  out.R = Exp(d.head<3>()) * pose.R;
  out.t = pose.t + d.tail<3>();
  return out;
}

// Jacobian of the weighted residuals with respect to a left rotation perturbation (rad, camera
// frame) and the translation (m), by central differences: the lens model is only piecewise
// smooth at its radius limit, and 12 projections per point are cheap.
bool Jacobian(const Problem& pb, const Pose& pose, const std::vector<int>& idx,
              const std::vector<double>& sigma, Eigen::MatrixXd* jac) {
  jac->resize(2 * idx.size(), 6);
  Eigen::VectorXd rp, rm;
  for (int j = 0; j < 6; ++j) {
    const double h = j < 3 ? 1e-7 : 1e-6;
    Eigen::Matrix<double, 6, 1> d = Eigen::Matrix<double, 6, 1>::Zero();
    d[j] = h;
    if (!Residuals(pb, Perturb(pose, d), idx, sigma, &rp)) return false;
    if (!Residuals(pb, Perturb(pose, -d), idx, sigma, &rm)) return false;
    jac->col(j) = (rp - rm) / (2 * h);
  }
  return true;
}

// Per-point sigma (pixels) used to weight the reprojection error: a third of the inlier
// threshold, i.e. the larger of the pixel noise floor and the projected LiDAR noise.
std::vector<double> Sigmas(const Evaluation& ev, const std::vector<int>& idx) {
  std::vector<double> s;
  for (int i : idx) s.push_back(ev.threshold_px[i] / kNoiseSigmas);
  return s;
}

// Levenberg-Marquardt on the weighted reprojection error of the points in `idx`.
Pose RefineLm(const Problem& pb, const Pose& start, const std::vector<int>& idx,
              const std::vector<double>& sigma) {
  Pose pose = start;
  Eigen::VectorXd r;
  if (!Residuals(pb, pose, idx, sigma, &r)) return start;
  double cost = r.squaredNorm();
  double lambda = 1e-3;
  Eigen::MatrixXd jac;
  for (int it = 0; it < 100; ++it) {
    if (!Jacobian(pb, pose, idx, sigma, &jac)) break;
    const Eigen::Matrix<double, 6, 6> h = jac.transpose() * jac;
    const Eigen::Matrix<double, 6, 1> g = jac.transpose() * r;
    bool accepted = false;
    bool converged = false;
    while (!accepted && lambda < 1e12) {
      Eigen::Matrix<double, 6, 6> a = h;
      a.diagonal() += lambda * h.diagonal() + Eigen::Matrix<double, 6, 1>::Constant(1e-12);
      const Eigen::Matrix<double, 6, 1> d = a.ldlt().solve(-g);
      const Pose cand = Perturb(pose, d);
      Eigen::VectorXd rc;
      if (d.allFinite() && Residuals(pb, cand, idx, sigma, &rc) && rc.squaredNorm() < cost) {
        converged = cost - rc.squaredNorm() <= 1e-12 * cost || d.norm() < 1e-12;
        pose = cand;
        r = rc;
        cost = rc.squaredNorm();
        lambda = std::max(lambda / 10, 1e-12);
        accepted = true;
      } else {
        lambda *= 10;
      }
    }
    if (!accepted || converged) break;
  }
  return pose;
}

Pose FromCv(const cv::Mat& rvec, const cv::Mat& tvec) {
  cv::Mat rot;
  cv::Rodrigues(rvec, rot);
  Pose p;
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) p.R(r, c) = rot.at<double>(r, c);
    p.t[r] = tvec.at<double>(r);
  }
  return p;
}

// Runs an OpenCV PnP solver on undistorted bearings (K = I, no distortion: our own undistortion
// converges where OpenCV's 5 iterations do not). Returns every solution it gives.
std::vector<Pose> CvSolve(const std::vector<Eigen::Vector3d>& obj,
                          const std::vector<Eigen::Vector2d>& img, int flags) {
  std::vector<cv::Point3d> o;
  std::vector<cv::Point2d> m;
  for (const auto& p : obj) o.emplace_back(p.x(), p.y(), p.z());
  for (const auto& q : img) m.emplace_back(q.x(), q.y());
  std::vector<Pose> out;
  try {
    std::vector<cv::Mat> rvecs, tvecs;
    cv::solvePnPGeneric(o, m, cv::Mat::eye(3, 3, CV_64F), cv::noArray(), rvecs, tvecs, false,
                        static_cast<cv::SolvePnPMethod>(flags));
    for (size_t k = 0; k < rvecs.size(); ++k) {
      cv::Mat rv, tv;
      rvecs[k].convertTo(rv, CV_64F);
      tvecs[k].convertTo(tv, CV_64F);
      const Pose p = FromCv(rv, tv);
      if (p.R.allFinite() && p.t.allFinite()) out.push_back(p);
    }
  } catch (const cv::Exception&) {
    // A failed candidate is not an error: other candidates remain.
  }
  return out;
}

struct Layout {
  double planarity_ratio = 0;  // s3 / s1
  double line_ratio = 0;       // s2 / s1
  Eigen::Vector3d centroid = Eigen::Vector3d::Zero();
  Eigen::Matrix3d axes = Eigen::Matrix3d::Identity();  // columns: principal directions
};

Layout AnalyzeLayout(const std::vector<Eigen::Vector3d>& pts) {
  Layout l;
  for (const auto& p : pts) l.centroid += p;
  l.centroid /= static_cast<double>(pts.size());
  Eigen::MatrixXd a(pts.size(), 3);
  for (size_t i = 0; i < pts.size(); ++i) a.row(i) = (pts[i] - l.centroid).transpose();
  const Eigen::JacobiSVD<Eigen::MatrixXd> svd(a, Eigen::ComputeThinV);
  const Eigen::Vector3d s = svd.singularValues();
  l.planarity_ratio = s[0] > 0 ? s[2] / s[0] : 0;
  l.line_ratio = s[0] > 0 ? s[1] / s[0] : 0;
  l.axes = svd.matrixV();
  return l;
}

struct Candidate {
  Pose pose;
  Evaluation eval;
  std::string label;
  bool valid = false;
};

// Local optimization: refine on the consensus set, re-classify, repeat until the set is stable.
Candidate Refine(const Problem& pb, const Pose& init, const std::string& label) {
  Candidate c;
  c.pose = init;
  c.eval = Evaluate(pb, init);
  c.label = label;
  for (int round = 0; round < kLocalOptimizationRounds; ++round) {
    const std::vector<int> idx = InlierIndices(c.eval);
    if (static_cast<int>(idx.size()) < kMinPoints) return c;
    const Pose refined = RefineLm(pb, c.pose, idx, Sigmas(c.eval, idx));
    Evaluation ev = Evaluate(pb, refined);
    const bool same = ev.inlier == c.eval.inlier;
    if (ev.score > c.eval.score && c.valid) break;  // refinement made the consensus worse
    c.pose = refined;
    c.eval = std::move(ev);
    c.valid = c.eval.num_inliers >= kMinPoints;
    if (same) break;
  }
  return c;
}

absl::Status ValidateInputs(const CameraModel& camera, const std::vector<ConeObservation>& cones,
                            std::vector<Eigen::Vector2d>* normalized) {
  if (static_cast<int>(cones.size()) < kMinPoints) {
    return absl::InvalidArgumentError(
        absl::StrCat("cones: need at least ", kMinPoints, " correspondences, got ", cones.size()));
  }
  const CameraIntrinsics& in = camera.intrinsics();
  for (size_t i = 0; i < cones.size(); ++i) {
    const ConeObservation& c = cones[i];
    if (!c.p_lidar_m.allFinite()) {
      return absl::InvalidArgumentError(absl::StrCat("cones[", i, "].p_lidar_m: not finite"));
    }
    if (!c.pixel_px.allFinite()) {
      return absl::InvalidArgumentError(absl::StrCat("cones[", i, "].pixel_px: not finite"));
    }
    // Beyond any LiDAR's range: the usual cause is a unit (millimetres), which would otherwise
    // solve to a pose kilometres away and publish a mapper that locates nothing.
    if (const double range_m = c.p_lidar_m.norm(); range_m > kMaxConeRangeM) {
      return absl::InvalidArgumentError(absl::StrFormat(
          "cones[%d].p_lidar_m (id '%s'): %.0f m from the LiDAR, beyond any LiDAR's range (%.0f "
          "m): LiDAR coordinates in millimetres or centimetres?",
          i, c.id, range_m, kMaxConeRangeM));
    }
    if (!camera.InImage(c.pixel_px)) {
      return absl::InvalidArgumentError(
          absl::StrFormat("cones[%d].pixel_px: (%.1f, %.1f) is outside the %dx%d image", i,
                          c.pixel_px.x(), c.pixel_px.y(), in.image_width_px, in.image_height_px));
    }
    const std::optional<Eigen::Vector2d> xy = camera.Undistort(c.pixel_px);
    if (!xy) {
      return absl::InvalidArgumentError(absl::StrCat(
          "cones[", i, "].pixel_px: cannot be undistorted (beyond the lens model's valid field)"));
    }
    normalized->push_back(*xy);
  }
  return absl::OkStatus();
}

// Fills residuals, statistics, covariance and the front-of-camera check from a final pose.
absl::Status Report(const Problem& pb, const std::vector<ConeObservation>& cones, const Pose& pose,
                    const Evaluation& ev, const std::vector<bool>& inlier, ExtrinsicsResult* out) {
  const int n = static_cast<int>(cones.size());
  out->T_camera_lidar.setIdentity();
  out->T_camera_lidar.linear() = pose.R;
  out->T_camera_lidar.translation() = pose.t;
  out->residuals.clear();
  std::vector<int> idx;
  std::vector<double> inlier_res;
  for (int i = 0; i < n; ++i) {
    PointResidual r;
    r.id = cones[i].id;
    r.residual_px = ev.residual_px[i];
    r.inlier = inlier[i];
    out->residuals.push_back(r);
    if (!inlier[i]) continue;
    const double depth = (pose.R * pb.points[i] + pose.t).z();
    if (!(depth > 0)) {
      return absl::InvalidArgumentError(absl::StrFormat(
          "cones[%d] (%s) lies behind the camera with the solved pose (depth %.2f m)", i,
          cones[i].id, depth));
    }
    if (!std::isfinite(ev.residual_px[i])) {
      return absl::InvalidArgumentError(absl::StrFormat(
          "cones[%d] (%s) projects past the lens model's valid field with the solved pose", i,
          cones[i].id));
    }
    idx.push_back(i);
    inlier_res.push_back(ev.residual_px[i]);
  }
  out->num_inliers = static_cast<int>(idx.size());
  if (out->num_inliers < kMinPoints) {
    return absl::InvalidArgumentError(absl::StrCat("only ", out->num_inliers, " of ", n,
                                                   " cones are inliers; need ", kMinPoints));
  }
  out->mean_reprojection_error_px =
      std::accumulate(inlier_res.begin(), inlier_res.end(), 0.0) / inlier_res.size();
  out->max_reprojection_error_px = *std::max_element(inlier_res.begin(), inlier_res.end());
  std::vector<double> sorted = inlier_res;
  std::sort(sorted.begin(), sorted.end());
  const size_t m = sorted.size();
  out->median_reprojection_error_px =
      m % 2 == 1 ? sorted[m / 2] : 0.5 * (sorted[m / 2 - 1] + sorted[m / 2]);

  // Covariance of (left rotation perturbation, t) from the weighted Jacobian, scaled by the
  // a-posteriori variance factor SSR / (2N - 6).
  const std::vector<double> sigma = Sigmas(ev, idx);
  Eigen::MatrixXd jac;
  Eigen::VectorXd r;
  if (Jacobian(pb, pose, idx, sigma, &jac) && Residuals(pb, pose, idx, sigma, &r)) {
    const double dof = 2.0 * idx.size() - 6;
    const double variance_factor = r.squaredNorm() / dof;
    const Eigen::Matrix<double, 6, 6> info = jac.transpose() * jac;
    Eigen::FullPivLU<Eigen::Matrix<double, 6, 6>> lu(info);
    if (lu.isInvertible()) {
      out->covariance = variance_factor * lu.inverse();
      const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> rot(
          out->covariance.topLeftCorner<3, 3>());
      const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> tr(
          out->covariance.bottomRightCorner<3, 3>());
      out->rotation_sigma_deg = std::sqrt(std::max(0.0, rot.eigenvalues().maxCoeff())) * 180 / M_PI;
      out->translation_sigma_m = std::sqrt(std::max(0.0, tr.eigenvalues().maxCoeff()));
      return absl::OkStatus();
    }
  }
  // Singular information matrix (or a pose at the lens's edge): the pose is not determined.
  out->covariance.setConstant(kInf);
  out->rotation_sigma_deg = kInf;
  out->translation_sigma_m = kInf;
  return absl::OkStatus();
}

absl::StatusOr<ExtrinsicsResult> Solve(const CameraIntrinsics& intrinsics,
                                       const std::vector<ConeObservation>& cones,
                                       const ExtrinsicsOptions& options) {
  if (absl::Status s = ValidateExtrinsicsOptions(options); !s.ok()) return s;
  absl::StatusOr<CameraModel> camera = CameraModel::Create(intrinsics);
  if (!camera.ok()) return camera.status();
  Problem pb;
  pb.camera = &*camera;
  pb.options = &options;
  pb.fx = intrinsics.K(0, 0);
  if (absl::Status s = ValidateInputs(*camera, cones, &pb.normalized); !s.ok()) return s;
  for (const ConeObservation& c : cones) {
    pb.points.push_back(c.p_lidar_m);
    pb.pixels.push_back(c.pixel_px);
  }
  const int n = static_cast<int>(cones.size());

  ExtrinsicsResult result;
  const Layout layout = AnalyzeLayout(pb.points);
  result.planarity_ratio = layout.planarity_ratio;
  if (layout.line_ratio < kCollinearFailRatio) {
    return absl::InvalidArgumentError(absl::StrFormat(
        "cones: the calibrator points are collinear (width ratio %.2g); the rotation about their "
        "line is undetermined",
        layout.line_ratio));
  }
  const bool robust = options.method == PnpMethod::kRobust;
  if (layout.line_ratio < kCollinearRatio) {
    result.near_degenerate = true;
    result.degeneracy_note = absl::StrFormat(
        "calibrators are nearly collinear (width ratio %.3f): rotation about their line is "
        "poorly constrained",
        layout.line_ratio);
  } else if (layout.planarity_ratio < kCoplanarRatio) {
    result.near_degenerate = true;
    result.degeneracy_note = absl::StrFormat(
        "calibrators are nearly coplanar (thickness ratio %.3f): EPnP alone is unstable; %s",
        layout.planarity_ratio, robust ? "refined solution used" : "use the robust method");
  }

  if (!robust) {
    // The paper's method: EPnP on all points (kEpnpLm: then plain LM on all points, every pixel
    // weighted alike, no outlier rejection).
    const std::vector<Pose> poses = CvSolve(pb.points, pb.normalized, cv::SOLVEPNP_EPNP);
    if (poses.empty()) return absl::InvalidArgumentError("EPnP found no pose");
    Pose pose = poses[0];
    result.solver = "epnp";
    if (options.method == PnpMethod::kEpnpLm) {
      std::vector<int> all(n);
      for (int i = 0; i < n; ++i) all[i] = i;
      pose = RefineLm(pb, pose, all, std::vector<double>(n, 1.0));
      result.solver = "epnp+lm";
    }
    const Evaluation ev = Evaluate(pb, pose);
    if (absl::Status s = Report(pb, cones, pose, ev, std::vector<bool>(n, true), &result);
        !s.ok()) {
      return s;
    }
    return result;
  }

  Candidate best;
  auto consider = [&](const Candidate& c) {
    if (!c.valid) return;
    if (!best.valid || c.eval.score < best.eval.score - 1e-9 ||
        (std::abs(c.eval.score - best.eval.score) <= 1e-9 &&
         c.eval.num_inliers > best.eval.num_inliers)) {
      best = c;
    }
  };

  // Whole-set candidates: EPnP, SQPnP and, for a near-planar layout, IPPE on the points flattened
  // onto their best-fit plane (IPPE needs exact coplanarity; LM then uses the real points).
  for (const Pose& p : CvSolve(pb.points, pb.normalized, cv::SOLVEPNP_EPNP)) {
    consider(Refine(pb, p, "epnp"));
  }
  for (const Pose& p : CvSolve(pb.points, pb.normalized, cv::SOLVEPNP_SQPNP)) {
    consider(Refine(pb, p, "sqpnp"));
  }
  const bool near_planar = layout.planarity_ratio < 2 * kCoplanarRatio;
  auto flattened = [&](const std::vector<int>& idx) {
    std::vector<Eigen::Vector3d> flat;
    const Eigen::Vector3d normal = layout.axes.col(2);
    for (int i : idx) {
      const Eigen::Vector3d d = pb.points[i] - layout.centroid;
      flat.push_back(pb.points[i] - normal * normal.dot(d));
    }
    return flat;
  };
  std::vector<int> all(n);
  std::iota(all.begin(), all.end(), 0);
  if (near_planar) {
    for (const Pose& p : CvSolve(flattened(all), pb.normalized, cv::SOLVEPNP_IPPE)) {
      consider(Refine(pb, p, "ippe"));
    }
  }

  // RANSAC over 6-point EPnP samples, deterministic from the seed. Each new consensus set is
  // refined once (many samples give the same set).
  std::mt19937_64 rng(options.seed);
  std::set<std::vector<bool>> refined_sets;
  std::vector<int> order = all;
  for (int it = 0; it < options.ransac_iterations && n > kSampleSize; ++it) {
    // Partial Fisher-Yates for a sample without replacement.
    for (int k = 0; k < kSampleSize; ++k) {
      std::uniform_int_distribution<int> pick(k, n - 1);
      std::swap(order[k], order[pick(rng)]);
    }
    std::vector<Eigen::Vector3d> obj;
    std::vector<Eigen::Vector2d> img;
    for (int k = 0; k < kSampleSize; ++k) {
      obj.push_back(pb.points[order[k]]);
      img.push_back(pb.normalized[order[k]]);
    }
    for (const Pose& p : CvSolve(obj, img, cv::SOLVEPNP_EPNP)) {
      const Evaluation ev = Evaluate(pb, p);
      if (ev.num_inliers < kMinPoints || !refined_sets.insert(ev.inlier).second) continue;
      consider(Refine(pb, p, "ransac+epnp"));
    }
  }

  // Re-solve on the best consensus set with every solver: on a near-planar set a different
  // minimal solver can land in a better basin.
  if (best.valid) {
    const std::vector<int> idx = InlierIndices(best.eval);
    std::vector<Eigen::Vector3d> obj;
    std::vector<Eigen::Vector2d> img;
    for (int i : idx) {
      obj.push_back(pb.points[i]);
      img.push_back(pb.normalized[i]);
    }
    for (const Pose& p : CvSolve(obj, img, cv::SOLVEPNP_SQPNP)) {
      consider(Refine(pb, p, "ransac+sqpnp"));
    }
    if (near_planar) {
      for (const Pose& p : CvSolve(flattened(idx), img, cv::SOLVEPNP_IPPE)) {
        consider(Refine(pb, p, "ransac+ippe"));
      }
    }
  }
  if (!best.valid) {
    return absl::InvalidArgumentError(
        absl::StrCat("no pose explains at least ", kMinPoints, " of the ", n,
                     " cones within the inlier threshold: check the associations"));
  }

  // Final refinement on the inliers; then re-classify with the final pose.
  const std::vector<int> idx = InlierIndices(best.eval);
  const Pose final_pose = RefineLm(pb, best.pose, idx, Sigmas(best.eval, idx));
  const Evaluation ev = Evaluate(pb, final_pose);
  result.solver = best.label + "+lm";
  if (absl::Status s = Report(pb, cones, final_pose, ev, ev.inlier, &result); !s.ok()) return s;
  // Wrong associations are a few rows; a pose that only a minority agree with is a chance fit of
  // a systematic fault, which the majority of rows would otherwise be written off as outliers of.
  if (2 * result.num_inliers < n) {
    return absl::InvalidArgumentError(absl::StrCat(
        "only ", result.num_inliers, " of the ", n,
        " cones agree with any one pose (at least half must): pixels clicked on an image of "
        "another size, LiDAR points in other units or another LiDAR's frame, or another pair's "
        "cones?"));
  }
  return result;
}

}  // namespace

absl::Status ValidateExtrinsicsOptions(const ExtrinsicsOptions& options) {
  if (options.method != PnpMethod::kRobust && options.method != PnpMethod::kEpnpOnly &&
      options.method != PnpMethod::kEpnpLm) {
    return absl::InvalidArgumentError("options.method: unknown PnP method");
  }
  if (!std::isfinite(options.ransac_threshold_px) || !(options.ransac_threshold_px > 0)) {
    return absl::InvalidArgumentError(
        absl::StrCat("options.ransac_threshold_px: must be positive and finite, got ",
                     options.ransac_threshold_px));
  }
  if (!std::isfinite(options.lidar_noise_m) || options.lidar_noise_m < 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "options.lidar_noise_m: must be >= 0 and finite, got ", options.lidar_noise_m));
  }
  if (options.ransac_iterations < 1 || options.ransac_iterations > 1000000) {
    return absl::InvalidArgumentError(absl::StrCat(
        "options.ransac_iterations: must be in [1, 1000000], got ", options.ransac_iterations));
  }
  return absl::OkStatus();
}

absl::Status ValidateExtrinsicsInputs(const CameraIntrinsics& intrinsics,
                                      const std::vector<ConeObservation>& cones) {
  // Solve's own order: the camera, then the cones.
  absl::StatusOr<CameraModel> camera = CameraModel::Create(intrinsics);
  if (!camera.ok()) return camera.status();
  std::vector<Eigen::Vector2d> normalized;
  return ValidateInputs(*camera, cones, &normalized);
}

absl::StatusOr<ExtrinsicsResult> SolveExtrinsics(const CameraIntrinsics& intrinsics,
                                                 const std::vector<ConeObservation>& cones,
                                                 const ExtrinsicsOptions& options) {
  try {
    return Solve(intrinsics, cones, options);
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("OpenCV error in SolveExtrinsics: ", e.what()));
  }
}

}  // namespace roadcalib
