// Error budget of pixel -> ground on simulated sites: how much of the horizontal error comes from
// the extrinsics, how much from the fitted surface. Runs the core steps directly (robust PnP,
// FitRoad, the ray cast) and locates the ground-truth queries twice: with the estimated
// T_camera_lidar, and with the simulator's true one on the same fitted surface (the surface's own
// error). Errors are horizontal in ENU, in the LiDAR's frame (no georeference involved). A second
// table splits the surface's own error by how far the surface's slope where each ray meets it is
// from the true ground's at the true point.
//
//   build/bin/error_budget --seeds 1,2,3,101
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <iterator>
#include <map>
#include <optional>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "client/bundle.h"
#include "client/csv.h"
#include "core/camera.h"
#include "core/command_line.h"
#include "core/extrinsics.h"
#include "core/mapper.h"
#include "core/pointcloud_io.h"
#include "core/road.h"
#include "core/simulator.h"
#include "tests/bench/bench_util.h"

ABSL_FLAG(std::string, seeds, "1,2,3,101", "Simulated sites (seeds).");
ABSL_FLAG(uint64_t, cone_noise_seed, 0,
          "Simulator's cone_noise_seed (0: the default): the same sites with another draw of the "
          "cones' noise.");
ABSL_FLAG(
    double, vertical_curve_radius_m, 0,
    "Vertical curve centred on the crossing, metres: > 0 a dome (crests), < 0 a bowl (sags) "
    "(0: planar grades; |R| >= 1000).");
ABSL_FLAG(std::string, samples_csv, "",
          "Also write every query: seed, id, range, surface, the height error of the surface hit "
          "and the horizontal errors: surface only, both, pose only (metres; empty: none).");

namespace roadcalib {
namespace {

struct Band {
  double sum_est = 0, sum_true = 0;
  double sum_pose = 0;  // estimated vs true extrinsics on the same surface: the pose's share
  int n = 0;
};

// The surface's own error (true extrinsics) by how far the slope of the surface the ray meets is
// from the true ground's there: a plane that is right at its returns and tilted carries its
// error metres away (a crown it spans, a kerb's two levels seen by two rings).
struct SlopeClass {
  double sum = 0;
  int n = 0, over_half_m = 0;
};
constexpr double kSlopeEdges[] = {0.01, 0.02, 0.03};  // rise over run
const char* const kSlopeLabels[] = {"< 1%", "1-2%", "2-3%", ">= 3%"};

int Run() {
  const std::string work =
      std::filesystem::temp_directory_path() / absl::StrCat("rc_budget_", getpid());
  const bench::RemoveOnExit remove_work(work);
  std::map<int, Band> bands;  // by 20 m
  SlopeClass slopes[std::size(kSlopeLabels)];
  std::ofstream samples;
  if (!absl::GetFlag(FLAGS_samples_csv).empty()) {
    samples.open(absl::GetFlag(FLAGS_samples_csv));
    samples << "seed,id,range_m,surface,lidar_points_1m,extrapolated_true,dz_true_m,"
               "horizontal_true_m,horizontal_est_m,horizontal_pose_m\n";
  }
  for (absl::string_view part : absl::StrSplit(absl::GetFlag(FLAGS_seeds), ',')) {
    uint64_t seed;
    if (!absl::SimpleAtoi(part, &seed)) continue;
    SimulatorOptions sim;
    sim.seed = seed;
    sim.site_id = absl::StrCat("sim-", seed);
    sim.wrong_associations = 0;
    sim.cone_noise_seed = absl::GetFlag(FLAGS_cone_noise_seed);
    sim.vertical_curve_radius_m = absl::GetFlag(FLAGS_vertical_curve_radius_m);
    absl::StatusOr<bench::SimulatedSite> site =
        bench::WriteAndReadSite(sim, absl::StrCat(work, "/site-", seed));
    if (!site.ok()) {
      std::cerr << site.status() << "\n";
      return 1;
    }
    const std::string& dir = site->dir;
    const CameraIntrinsics& intr = site->intrinsics;
    const std::vector<ConeObservation> cones = bench::ConesOf(site->bundle.cameras[0]);
    absl::StatusOr<ExtrinsicsResult> ext = SolveExtrinsics(intr, cones, ExtrinsicsOptions());
    absl::StatusOr<PointCloud> cloud = ReadCloud(site->bundle.lidars[0].cloud_path);
    if (!ext.ok() || !cloud.ok()) return 1;
    absl::StatusOr<RoadModel> road = FitRoad(*cloud, RoadFitOptions());
    if (!road.ok()) return 1;
    const Eigen::Isometry3d& T_true = site->T_camera_lidar_true;
    const Eigen::Isometry3d& T_enu = site->T_enu_lidar_true;
    auto est = PixelLocator::Create(*TrainMapper(intr, ext->T_camera_lidar, *road, {}));
    auto tru = PixelLocator::Create(*TrainMapper(intr, T_true, *road, {}));
    absl::StatusOr<RoadSurface> surface = RoadSurface::Create(*road);
    absl::StatusOr<CameraModel> camera = CameraModel::Create(intr);
    if (!surface.ok() || !camera.ok()) return 1;
    const Eigen::Isometry3d T_lidar_camera_true = T_true.inverse();
    absl::StatusOr<client::CsvTable> truth =
        client::CsvTable::Read(dir + "/ground_truth/queries_truth.csv");
    if (!est.ok() || !tru.ok() || !truth.ok()) return 1;
    struct SurfaceHit {
      Eigen::Vector2d east_north_m;  // of the true point
      Eigen::Vector3d normal_enu;    // of the surface where the ray (true extrinsics) met it
      double error_m;                // the surface's own horizontal error
    };
    std::vector<SurfaceHit> hits;
    for (size_t r = 0; r < truth->rows(); ++r) {
      const Eigen::Vector2d px(*truth->Num(r, "u"), *truth->Num(r, "v"));
      const Eigen::Vector3d p(*truth->Num(r, "x_lidar"), *truth->Num(r, "y_lidar"),
                              *truth->Num(r, "z_lidar"));
      const PixelLocation a = (*est)->Locate(px), b = (*tru)->Locate(px);
      if (a.status != LocateStatus::kOk || b.status != LocateStatus::kOk) continue;
      auto horizontal = [&](const Eigen::Vector3d& q) {
        return (T_enu.linear() * (q - p)).head<2>().norm();
      };
      Band& band = bands[std::min(4, static_cast<int>(*truth->Num(r, "range_m") / 20))];
      if (samples.is_open()) {
        samples << seed << "," << *truth->Str(r, "id") << "," << *truth->Num(r, "range_m") << ","
                << *truth->Str(r, "surface") << "," << *truth->Num(r, "lidar_points_1m") << ","
                << b.extrapolated << "," << (b.p_lidar_m.z() - p.z()) << ","
                << horizontal(b.p_lidar_m) << "," << horizontal(a.p_lidar_m) << ","
                << (T_enu.linear() * (a.p_lidar_m - b.p_lidar_m)).head<2>().norm() << "\n";
      }
      if (const std::optional<Eigen::Vector3d> ray = camera->Ray(px)) {
        const RayHit hit = surface->Intersect(T_lidar_camera_true.translation(),
                                              T_lidar_camera_true.linear() * *ray);
        if (hit.status == RayHitStatus::kHit) {
          hits.push_back({(T_enu * p).head<2>(), T_enu.linear() * hit.normal_lidar,
                          horizontal(b.p_lidar_m)});
        }
      }
      band.sum_est += horizontal(a.p_lidar_m);
      band.sum_true += horizontal(b.p_lidar_m);
      band.sum_pose += (T_enu.linear() * (a.p_lidar_m - b.p_lidar_m)).head<2>().norm();
      ++band.n;
    }
    std::vector<Eigen::Vector2d> east_north;
    for (const SurfaceHit& h : hits) east_north.push_back(h.east_north_m);
    absl::StatusOr<std::vector<std::optional<Eigen::Vector3d>>> normals =
        bench::TrueGroundNormalsEnu(sim, east_north);
    if (!normals.ok()) return 1;
    for (size_t j = 0; j < hits.size(); ++j) {
      if (!(*normals)[j]) continue;  // across a kerb's step the ground has no slope
      const double slope =
          std::acos(std::clamp(hits[j].normal_enu.dot(*(*normals)[j]), -1.0, 1.0));
      int c = 0;
      while (c < static_cast<int>(std::size(kSlopeEdges)) && std::tan(slope) >= kSlopeEdges[c]) {
        ++c;
      }
      slopes[c].sum += hits[j].error_m;
      slopes[c].over_half_m += hits[j].error_m > 0.5;
      ++slopes[c].n;
    }
    // The pose's error in the covariance's own parameters (left rotation vector, translation),
    // and its squared Mahalanobis distance under the solver's covariance.
    Eigen::Matrix<double, 6, 1> pose_error;
    const Eigen::AngleAxisd dR(ext->T_camera_lidar.linear() * T_true.linear().transpose());
    pose_error << dR.angle() * dR.axis(), ext->T_camera_lidar.translation() - T_true.translation();
    const double mahalanobis2 = pose_error.dot(ext->covariance.ldlt().solve(pose_error));
    std::printf(
        "seed %llu: rotation error %.4f deg (solver's 1-sigma %.4f deg), translation error %.4f m "
        "(1-sigma %.4f m), squared Mahalanobis distance %.1f, %d of %zu cones inliers\n",
        static_cast<unsigned long long>(seed), dR.angle() * 180 / M_PI, ext->rotation_sigma_deg,
        pose_error.tail<3>().norm(), ext->translation_sigma_m, mahalanobis2, ext->num_inliers,
        cones.size());
  }
  std::printf(
      "\n| range | n | estimated extrinsics, m | true extrinsics (surface only), m | "
      "estimated vs true extrinsics on the same surface (pose only), m |\n");
  std::printf("|---|---|---|---|---|\n");
  const char* labels[] = {"0-20", "20-40", "40-60", "60-80", "80+"};
  Band all;
  for (const auto& [k, b] : bands) {
    std::printf("| %s m | %d | %.3f | %.3f | %.3f |\n", labels[k], b.n, b.sum_est / b.n,
                b.sum_true / b.n, b.sum_pose / b.n);
    all.sum_est += b.sum_est;
    all.sum_true += b.sum_true;
    all.sum_pose += b.sum_pose;
    all.n += b.n;
  }
  std::printf("| all | %d | %.3f | %.3f | %.3f |\n", all.n, all.sum_est / all.n,
              all.sum_true / all.n, all.sum_pose / all.n);
  double slope_sum = 0;
  for (const SlopeClass& c : slopes) slope_sum += c.sum;
  std::printf(
      "\nThe surface's own error (true extrinsics) by the slope error of the surface where the ray "
      "meets it (against the true ground's at the true point):\n\n| slope error | n | mean m | "
      "share of the error | > 0.5 m |\n|---|---|---|---|---|\n");
  for (size_t c = 0; c < std::size(kSlopeLabels); ++c) {
    std::printf("| %s | %d | %.3f | %.0f%% | %d |\n", kSlopeLabels[c], slopes[c].n,
                slopes[c].n > 0 ? slopes[c].sum / slopes[c].n : 0.0,
                slope_sum > 0 ? 100 * slopes[c].sum / slope_sum : 0.0, slopes[c].over_half_m);
  }
  return 0;
}

}  // namespace
}  // namespace roadcalib

int main(int argc, char** argv) {
  roadcalib::ParseCommandLine(argc, argv);
  return roadcalib::Run();
}
