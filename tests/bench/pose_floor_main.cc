// The pose's floor: the horizontal error that the extrinsics alone cost, in expectation over the
// cones' noise, for the project's robust solver, for paper mode's (EPnP + unweighted LM), and for
// an independent maximum-likelihood estimator written here (errors in variables: each cone's
// pixel residual whitened by its full 2x2 covariance sigma_px^2 I + J Sigma_3d J^T, with the
// simulator's true noise; Gauss-Newton/LM from the robust solver's pose).
//
// Each trial redraws the cones' noise around the simulator's exact points and pixels
// (ground_truth/cones_truth.csv). A query's error is the horizontal (ENU) distance between its
// true point and where its exact pixel's ray, cast from the estimated pose, meets the true
// ground's tangent plane at that point. No surface is fitted, so the surface's own error is not
// in these figures: they are what the pose alone costs, which a surface model's (independent)
// errors add to rather than cancel. Last, it checks the robust solver's covariance against its
// errors over the draws (mean squared Mahalanobis distance against a calibrated covariance's).
//
//   build/bin/pose_floor --seeds 1,2,3,101 --trials 100 [--num_cones 24] [--max_range_m 80]
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <limits>
#include <map>
#include <optional>
#include <random>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_split.h"
#include "client/bundle.h"
#include "client/csv.h"
#include "core/camera.h"
#include "core/command_line.h"
#include "core/extrinsics.h"
#include "core/georeference.h"
#include "core/simulator.h"
#include "tests/bench/bench_util.h"

ABSL_FLAG(std::string, seeds, "1,2,3,101", "Simulated sites (seeds).");
ABSL_FLAG(int, trials, 40, "Noise draws per site.");
ABSL_FLAG(int, num_cones, 24, "Cones per site.");
ABSL_FLAG(double, cone_pixel_noise_px, 0.9, "Cone pixel noise sigma per axis, pixels.");
ABSL_FLAG(double, cone_lidar_noise_m, 0.025, "Cone LiDAR noise sigma per axis, metres.");
ABSL_FLAG(int, image_width_px, 1920, "Simulated image width, pixels.");
ABSL_FLAG(int, image_height_px, 1080, "Simulated image height, pixels.");
ABSL_FLAG(
    double, vertical_curve_radius_m, 0,
    "Vertical curve centred on the crossing, metres: > 0 a dome (crests), < 0 a bowl (sags) "
    "(0: planar grades; |R| >= 1000).");
ABSL_FLAG(double, max_range_m, 0, "Only queries within this range of the LiDAR (0: all).");

namespace roadcalib {
namespace {

struct Pose {
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();  // camera <- LiDAR
  Eigen::Vector3d t = Eigen::Vector3d::Zero();
};

// Left rotation perturbation (rad, camera frame) and translation (m).
Pose Perturb(const Pose& p, const Eigen::Matrix<double, 6, 1>& d) {
  Pose q = p;
  const double a = d.head<3>().norm();
  if (a > 0) q.R = Eigen::AngleAxisd(a, d.head<3>() / a).toRotationMatrix() * p.R;
  q.t = p.t + d.tail<3>();
  return q;
}

// Whitened residuals of every cone; false when one does not project.
bool Whitened(const CameraModel& cam, const Pose& p, const std::vector<ConeObservation>& cones,
              double sigma_px, double sigma_3d_m, Eigen::VectorXd* r) {
  r->resize(2 * static_cast<int>(cones.size()));
  for (size_t i = 0; i < cones.size(); ++i) {
    const Eigen::Vector3d pc = p.R * cones[i].p_lidar_m + p.t;
    const std::optional<Eigen::Vector2d> px = cam.Project(pc);
    if (!px) return false;
    Eigen::Matrix<double, 2, 3> J;  // pixel per LiDAR-frame metre of the cone's point
    for (int k = 0; k < 3; ++k) {
      const Eigen::Vector3d d = p.R.col(k) * 1e-4;
      const std::optional<Eigen::Vector2d> a = cam.Project(pc + d), b = cam.Project(pc - d);
      if (!a || !b) return false;
      J.col(k) = (*a - *b) / 2e-4;
    }
    const Eigen::Matrix2d C = sigma_px * sigma_px * Eigen::Matrix2d::Identity() +
                              sigma_3d_m * sigma_3d_m * J * J.transpose();
    r->segment<2>(2 * static_cast<int>(i)) =
        Eigen::LLT<Eigen::Matrix2d>(C).matrixL().solve(*px - cones[i].pixel_px);
  }
  return true;
}

Pose MaximumLikelihood(const CameraModel& cam, Pose p, const std::vector<ConeObservation>& cones,
                       double sigma_px, double sigma_3d_m) {
  Eigen::VectorXd r;
  if (!Whitened(cam, p, cones, sigma_px, sigma_3d_m, &r)) return p;
  double cost = r.squaredNorm(), lambda = 1e-3;
  for (int it = 0; it < 50; ++it) {
    Eigen::MatrixXd J(r.size(), 6);
    for (int j = 0; j < 6; ++j) {
      Eigen::Matrix<double, 6, 1> d = Eigen::Matrix<double, 6, 1>::Zero();
      d[j] = 1e-6;
      Eigen::VectorXd rp, rm;
      if (!Whitened(cam, Perturb(p, d), cones, sigma_px, sigma_3d_m, &rp) ||
          !Whitened(cam, Perturb(p, -d), cones, sigma_px, sigma_3d_m, &rm)) {
        return p;
      }
      J.col(j) = (rp - rm) / 2e-6;
    }
    const Eigen::Matrix<double, 6, 6> H = J.transpose() * J;
    const Eigen::Matrix<double, 6, 1> g = J.transpose() * r;
    bool improved = false;
    for (int k = 0; k < 10 && !improved; ++k) {
      Eigen::Matrix<double, 6, 6> A = H;
      A.diagonal() *= 1 + lambda;
      const Pose q = Perturb(p, -A.ldlt().solve(g));
      Eigen::VectorXd rq;
      if (Whitened(cam, q, cones, sigma_px, sigma_3d_m, &rq) && rq.squaredNorm() < cost) {
        improved = cost - rq.squaredNorm() > 1e-12 * cost;
        p = q;
        r = rq;
        cost = rq.squaredNorm();
        lambda *= 0.3;
      } else {
        lambda *= 10;
      }
    }
    if (!improved) break;
  }
  return p;
}

struct Query {
  Eigen::Vector2d pixel_px;
  Eigen::Vector3d p_lidar_m;
  Eigen::Vector3d normal_lidar;  // the true ground's unit normal there
};

// The horizontal hit (ENU metres, relative to the true point) of a query's ray cast with pose p on
// its tangent plane, or nullopt when the ray misses it.
std::optional<Eigen::Vector2d> HorizontalOffset(const CameraModel& cam, const Pose& p,
                                                const Query& q,
                                                const Eigen::Matrix3d& R_enu_lidar) {
  const std::optional<Eigen::Vector3d> ray = cam.Ray(q.pixel_px);
  if (!ray) return std::nullopt;
  const Eigen::Vector3d o = -p.R.transpose() * p.t, d = p.R.transpose() * *ray;
  const double nd = q.normal_lidar.dot(d);
  if (!(nd < -1e-6)) return std::nullopt;
  const Eigen::Vector3d hit = o + d * (q.normal_lidar.dot(q.p_lidar_m - o) / nd);
  return Eigen::Vector2d((R_enu_lidar * (hit - q.p_lidar_m)).head<2>());
}

// Appends the horizontal error (ENU metres) of each query whose ray, cast with pose p, meets its
// tangent plane.
void GroundError(const CameraModel& cam, const Pose& p, const std::vector<Query>& queries,
                 const Eigen::Matrix3d& R_enu_lidar, std::vector<double>* all) {
  for (const Query& q : queries) {
    // A ray that misses the plane is not counted.
    if (const std::optional<Eigen::Vector2d> e = HorizontalOffset(cam, p, q, R_enu_lidar)) {
      all->push_back(e->norm());
    }
  }
}

// The pose's part of a position's bound, against the pose's error alone: per query, the solver's
// covariance propagated to the horizontal hit (central differences, the mapper's perturbation:
// left rotation in the camera frame, then translation), its 95% radius (RadialError95) and the
// squared Mahalanobis distance of the hit's offset.
struct Projected {
  int n = 0, within = 0;
  std::vector<double> ratio, m2;
};
void ProjectedCheck(const CameraModel& cam, const Pose& p, const Eigen::Matrix<double, 6, 6>& cov,
                    const std::vector<Query>& queries, const Eigen::Matrix3d& R_enu_lidar,
                    Projected* out) {
  for (const Query& q : queries) {
    const std::optional<Eigen::Vector2d> e = HorizontalOffset(cam, p, q, R_enu_lidar);
    if (!e) continue;
    Eigen::Matrix<double, 2, 6> J;
    bool ok = true;
    for (int i = 0; i < 6 && ok; ++i) {
      Eigen::Matrix<double, 6, 1> step = Eigen::Matrix<double, 6, 1>::Zero();
      step[i] = i < 3 ? 1e-5 : 1e-4;
      const std::optional<Eigen::Vector2d> a =
          HorizontalOffset(cam, Perturb(p, step), q, R_enu_lidar);
      const std::optional<Eigen::Vector2d> b =
          HorizontalOffset(cam, Perturb(p, -step), q, R_enu_lidar);
      ok = a && b;
      if (ok) J.col(i) = (*a - *b) / (2 * step[i]);
    }
    if (!ok) continue;
    const Eigen::Matrix2d c = J * cov * J.transpose();
    const double bound = RadialError95(c);
    const double m2 = e->dot(c.ldlt().solve(*e));
    if (!std::isfinite(bound) || !(bound > 0) || !std::isfinite(m2)) continue;
    ++out->n;
    out->within += e->norm() <= bound;
    out->ratio.push_back(e->norm() / bound);
    out->m2.push_back(m2);
  }
}

double Median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
  return v[v.size() / 2];
}

double RotationErrorDeg(const Pose& p, const Eigen::Isometry3d& T_true) {
  return Eigen::AngleAxisd(p.R * T_true.linear().transpose()).angle() * 180 / M_PI;
}

double Mean(const std::vector<double>& v) {
  double sum = 0;
  for (double e : v) sum += e;
  return v.empty() ? 0 : sum / v.size();
}

double P95(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[std::min(v.size() - 1, static_cast<size_t>(std::ceil(0.95 * v.size())) - 1)];
}

struct Totals {
  double rot_deg = 0, mean_m = 0;
  std::vector<double> errors;
};

// The pose error's squared Mahalanobis distance under the solver's covariance (left rotation
// vector, translation; ExtrinsicsResult::covariance), or nullopt when that is not finite.
std::optional<double> Mahalanobis2(const ExtrinsicsResult& r, const Eigen::Isometry3d& T_true) {
  if (!r.covariance.allFinite()) return std::nullopt;
  const Eigen::AngleAxisd w(T_true.linear() * r.T_camera_lidar.linear().transpose());
  Eigen::Matrix<double, 6, 1> e;
  e << w.angle() * w.axis(), T_true.translation() - r.T_camera_lidar.translation();
  const double d2 = e.dot(r.covariance.ldlt().solve(e));
  return std::isfinite(d2) ? std::optional<double>(d2) : std::nullopt;
}

// What a calibrated covariance gives. It is scaled by the a-posteriori variance factor
// SSR / nu (nu = 2 x inliers - 6), so d^2 follows 6 F(6, nu), not chi-square: mean
// 6 nu / (nu - 2), and its 95% quantile, drawn here (400k Gaussian draws, seeded).
struct ScaledF {
  double mean = 0, q95 = 0;
};
ScaledF CalibratedReference(int nu) {
  static std::map<int, ScaledF> cache;
  if (auto it = cache.find(nu); it != cache.end()) return it->second;
  std::mt19937_64 rng(7);
  std::normal_distribution<double> normal;
  std::vector<double> d2(400000);
  for (double& v : d2) {
    double num = 0, den = 0;
    for (int i = 0; i < 6; ++i) num += std::pow(normal(rng), 2);
    for (int i = 0; i < nu; ++i) den += std::pow(normal(rng), 2);
    v = num / (den / nu);
  }
  std::nth_element(d2.begin(), d2.begin() + d2.size() * 95 / 100, d2.end());
  const ScaledF f{nu > 2 ? 6.0 * nu / (nu - 2) : std::numeric_limits<double>::infinity(),
                  d2[d2.size() * 95 / 100]};
  cache[nu] = f;
  return f;
}

int Run() {
  const std::string work =
      std::filesystem::temp_directory_path() / absl::StrCat("rc_pose_floor_", getpid());
  const bench::RemoveOnExit remove_work(work);
  const int trials = absl::GetFlag(FLAGS_trials);
  if (trials < 1) {
    std::cerr << "--trials must be >= 1\n";
    return 2;
  }
  const double sigma_px = absl::GetFlag(FLAGS_cone_pixel_noise_px);
  const double sigma_3d = absl::GetFlag(FLAGS_cone_lidar_noise_m);
  constexpr const char* kNames[] = {"robust (project)", "paper (EPnP+LM)", "maximum likelihood"};
  std::printf(
      "| site | cones | solver | rotation error, deg (mean) | horizontal error, m (mean) | "
      "p95, m |\n|---|---|---|---|---|---|\n");
  Totals all[3];
  int sites = 0;
  std::string calibration;  // the robust solver's covariance against its errors, per site
  double all_m2 = 0, all_ref = 0;
  int all_within = 0, all_trials = 0;
  std::string projected_rows;
  Projected all_projected;
  for (absl::string_view part : absl::StrSplit(absl::GetFlag(FLAGS_seeds), ',')) {
    uint64_t seed;
    if (!absl::SimpleAtoi(part, &seed)) continue;
    SimulatorOptions sim;
    sim.seed = seed;
    sim.site_id = absl::StrCat("sim-", seed);
    sim.wrong_associations = 0;
    sim.num_cones = absl::GetFlag(FLAGS_num_cones);
    sim.image_width_px = absl::GetFlag(FLAGS_image_width_px);
    sim.image_height_px = absl::GetFlag(FLAGS_image_height_px);
    sim.vertical_curve_radius_m = absl::GetFlag(FLAGS_vertical_curve_radius_m);
    sim.cone_pixel_noise_px = sigma_px;
    sim.cone_lidar_noise_m = sigma_3d;
    absl::StatusOr<bench::SimulatedSite> simulated =
        bench::WriteAndReadSite(sim, absl::StrCat(work, "/site-", seed));
    if (!simulated.ok()) {
      std::cerr << simulated.status() << "\n";
      return 1;
    }
    const std::string& dir = simulated->dir;
    const CameraIntrinsics& intr = simulated->intrinsics;
    const Eigen::Isometry3d& T_true = simulated->T_camera_lidar_true;
    const Eigen::Isometry3d& T_enu = simulated->T_enu_lidar_true;
    absl::StatusOr<CameraModel> cam = CameraModel::Create(intr);
    absl::StatusOr<client::CsvTable> cones_truth =
        client::CsvTable::Read(dir + "/ground_truth/cones_truth.csv");
    absl::StatusOr<client::CsvTable> queries_truth =
        client::CsvTable::Read(dir + "/ground_truth/queries_truth.csv");
    if (!cam.ok() || !cones_truth.ok() || !queries_truth.ok()) return 1;
    std::vector<ConeObservation> exact;
    for (size_t r = 0; r < cones_truth->rows(); ++r) {
      exact.push_back(
          {*cones_truth->Str(r, "id"),
           {*cones_truth->Num(r, "x"), *cones_truth->Num(r, "y"), *cones_truth->Num(r, "z")},
           {*cones_truth->Num(r, "u"), *cones_truth->Num(r, "v")}});
    }
    // The true ground's normal at each query.
    std::vector<Query> queries;
    const double max_range = absl::GetFlag(FLAGS_max_range_m);
    std::vector<size_t> rows;
    std::vector<Eigen::Vector2d> east_north;
    for (size_t r = 0; r < queries_truth->rows(); ++r) {
      if (max_range > 0 && *queries_truth->Num(r, "range_m") > max_range) continue;
      rows.push_back(r);
      east_north.emplace_back(*queries_truth->Num(r, "e"), *queries_truth->Num(r, "n"));
    }
    absl::StatusOr<std::vector<std::optional<Eigen::Vector3d>>> normals =
        bench::TrueGroundNormalsEnu(sim, east_north);
    if (!normals.ok()) return 1;
    for (size_t j = 0; j < rows.size(); ++j) {
      const size_t r = rows[j];
      // Across a kerb's step: the level ground's normal.
      const Eigen::Vector3d n_enu = (*normals)[j].value_or(Eigen::Vector3d::UnitZ());
      queries.push_back({{*queries_truth->Num(r, "u"), *queries_truth->Num(r, "v")},
                         {*queries_truth->Num(r, "x_lidar"), *queries_truth->Num(r, "y_lidar"),
                          *queries_truth->Num(r, "z_lidar")},
                         T_enu.linear().transpose() * n_enu});
    }
    std::mt19937_64 rng(seed);
    std::normal_distribution<double> normal;
    Totals site[3];
    double sum_m2 = 0, sum_ref = 0;
    int within = 0, finite = 0;
    Projected projected;
    for (int k = 0; k < trials; ++k) {
      std::vector<ConeObservation> cones = exact;
      for (ConeObservation& c : cones) {
        c.p_lidar_m += sigma_3d * Eigen::Vector3d(normal(rng), normal(rng), normal(rng));
        c.pixel_px += sigma_px * Eigen::Vector2d(normal(rng), normal(rng));
      }
      ExtrinsicsOptions paper;
      paper.method = PnpMethod::kEpnpLm;
      absl::StatusOr<ExtrinsicsResult> robust = SolveExtrinsics(intr, cones, ExtrinsicsOptions());
      absl::StatusOr<ExtrinsicsResult> epnp_lm = SolveExtrinsics(intr, cones, paper);
      if (!robust.ok() || !epnp_lm.ok()) {
        std::cerr << "seed " << seed << ": " << robust.status() << " " << epnp_lm.status() << "\n";
        return 1;
      }
      const Pose poses[3] = {
          {robust->T_camera_lidar.linear(), robust->T_camera_lidar.translation()},
          {epnp_lm->T_camera_lidar.linear(), epnp_lm->T_camera_lidar.translation()},
          MaximumLikelihood(*cam,
                            {robust->T_camera_lidar.linear(), robust->T_camera_lidar.translation()},
                            cones, sigma_px, sigma_3d)};
      if (const std::optional<double> m2 = Mahalanobis2(*robust, T_true)) {
        const ScaledF ref = CalibratedReference(2 * robust->num_inliers - 6);
        sum_m2 += *m2;
        sum_ref += ref.mean;
        within += *m2 <= ref.q95;
        ++finite;
        ProjectedCheck(*cam, poses[0], robust->covariance, queries, T_enu.linear(), &projected);
      }
      for (int s = 0; s < 3; ++s) {
        site[s].rot_deg += RotationErrorDeg(poses[s], T_true) / trials;
        GroundError(*cam, poses[s], queries, T_enu.linear(), &site[s].errors);
      }
    }
    for (int s = 0; s < 3; ++s) {
      site[s].mean_m = Mean(site[s].errors);
      std::printf("| %llu | %zu | %s | %.4f | %.3f | %.3f |\n",
                  static_cast<unsigned long long>(seed), exact.size(), kNames[s], site[s].rot_deg,
                  site[s].mean_m, P95(site[s].errors));
      all[s].rot_deg += site[s].rot_deg;
      all[s].mean_m += site[s].mean_m;
      all[s].errors.insert(all[s].errors.end(), site[s].errors.begin(), site[s].errors.end());
    }
    absl::StrAppendFormat(&calibration, "| %llu | %d | %.2f | %.2f | %.1f%% |\n",
                          static_cast<unsigned long long>(seed), finite, sum_m2 / finite,
                          sum_ref / finite, 100.0 * within / finite);
    absl::StrAppendFormat(&projected_rows, "| %llu | %d | %.1f%% | %.3f | %.2f |\n",
                          static_cast<unsigned long long>(seed), projected.n,
                          100.0 * projected.within / std::max(1, projected.n),
                          Median(projected.ratio), Median(projected.m2));
    all_projected.n += projected.n;
    all_projected.within += projected.within;
    all_projected.ratio.insert(all_projected.ratio.end(), projected.ratio.begin(),
                               projected.ratio.end());
    all_projected.m2.insert(all_projected.m2.end(), projected.m2.begin(), projected.m2.end());
    all_m2 += sum_m2;
    all_ref += sum_ref;
    all_within += within;
    all_trials += finite;
    ++sites;
  }
  for (int s = 0; s < 3 && sites > 0; ++s) {
    std::printf("| all | %d | %s | %.4f | %.3f | %.3f |\n", absl::GetFlag(FLAGS_num_cones),
                kNames[s], all[s].rot_deg / sites, Mean(all[s].errors), P95(all[s].errors));
  }
  std::printf(
      "\nThe robust solver's covariance against its own errors (draws with a finite covariance): "
      "mean squared Mahalanobis distance, what a calibrated covariance gives (6 F(6, nu), nu = 2 x "
      "inliers - 6: the covariance carries the estimated variance factor), and the share within "
      "that distribution's 95%% quantile:\n\n"
      "| site | draws | mean d^2 | calibrated | within 95%% |\n|---|---|---|---|---|\n%s",
      calibration.c_str());
  if (all_trials > 0) {
    std::printf("| all | %d | %.2f | %.2f | %.1f%% |\n", all_trials, all_m2 / all_trials,
                all_ref / all_trials, 100.0 * all_within / all_trials);
  }
  std::printf(
      "\nThe robust solver's covariance propagated to each query's horizontal position (on the "
      "true ground's tangent plane; the pose's part of the mapper's bound) against the pose's "
      "error alone: share within its 95%% radius, median error / radius (0.34 for a line-like, "
      "0.48 for a circular calibrated Gaussian) and median squared Mahalanobis distance (1.39 "
      "for a calibrated 2-D Gaussian, a little more with the estimated variance factor):\n\n"
      "| site | positions | within 95%% radius | median error / radius | median d^2 |\n"
      "|---|---|---|---|---|\n%s",
      projected_rows.c_str());
  std::printf("| all | %d | %.1f%% | %.3f | %.2f |\n", all_projected.n,
              100.0 * all_projected.within / std::max(1, all_projected.n),
              Median(all_projected.ratio), Median(all_projected.m2));
  return 0;
}

}  // namespace
}  // namespace roadcalib

int main(int argc, char** argv) {
  roadcalib::ParseCommandLine(argc, argv);
  return roadcalib::Run();
}
