#include "tests/bench/bench_util.h"

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <sstream>
#include <string>

#include "server/convert.h"

namespace roadcalib::bench {

RemoveOnExit::~RemoveOnExit() {
  std::error_code ec;
  std::filesystem::remove_all(dir_, ec);
}

namespace {

// The 4x4 matrix after `key:` in the text of a truth.yaml ([[a, b, c, d], ...]); nullopt when
// missing or malformed.
std::optional<Eigen::Isometry3d> TruthMatrix(const std::string& yaml, const std::string& key) {
  const size_t at = yaml.find("\n" + key + ":");
  if (at == std::string::npos) return std::nullopt;
  const size_t end = yaml.find('\n', at + 1);
  std::string line = yaml.substr(at + key.size() + 2, end - at - key.size() - 2);
  for (char& c : line) {
    if (c == '[' || c == ']' || c == ',') c = ' ';
  }
  std::istringstream in(line);
  Eigen::Matrix4d m;
  for (int i = 0; i < 16; ++i) {
    if (!(in >> m(i / 4, i % 4))) return std::nullopt;
  }
  Eigen::Isometry3d t;
  t.matrix() = m;
  return t;
}

}  // namespace

double RssMb(pid_t pid) {
  std::ifstream f("/proc/" + std::to_string(pid) + "/status");
  std::string line;
  while (std::getline(f, line)) {
    if (line.rfind("VmRSS:", 0) == 0) return std::atof(line.c_str() + 6) / 1024.0;
  }
  return 0;
}

std::vector<ConeObservation> ConesOf(const client::BundleCamera& camera) {
  std::vector<ConeObservation> cones;
  for (const v1::Correspondence& c : camera.cones) {
    cones.push_back({c.id(),
                     {c.point_lidar().x_m(), c.point_lidar().y_m(), c.point_lidar().z_m()},
                     {c.u_px(), c.v_px()}});
  }
  return cones;
}

absl::StatusOr<SimulatedSite> WriteAndReadSite(const SimulatorOptions& options,
                                               const std::string& dir) {
  if (absl::Status s = WriteSimulatedSite(options, dir); !s.ok()) return s;
  SimulatedSite site;
  site.dir = dir;
  absl::StatusOr<client::Bundle> bundle = client::ReadBundle(dir);
  if (!bundle.ok()) return bundle.status();
  if (bundle->cameras.empty() || !bundle->cameras[0].intrinsics) {
    return absl::FailedPreconditionError(dir + ": the first camera has no intrinsics.yaml");
  }
  absl::StatusOr<CameraIntrinsics> intr =
      server::FromProto(*bundle->cameras[0].intrinsics, "intrinsics");
  if (!intr.ok()) return intr.status();
  std::ifstream f(dir + "/ground_truth/truth.yaml");
  const std::string yaml((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  const std::optional<Eigen::Isometry3d> T_true = TruthMatrix(yaml, "T_camera_lidar");
  const std::optional<Eigen::Isometry3d> T_enu = TruthMatrix(yaml, "T_enu_lidar");
  if (!T_true || !T_enu) return absl::DataLossError(dir + ": truth.yaml lacks a transform");
  site.bundle = *std::move(bundle);
  site.intrinsics = *intr;
  site.T_camera_lidar_true = *T_true;
  site.T_enu_lidar_true = *T_enu;
  return site;
}

absl::StatusOr<std::vector<std::optional<Eigen::Vector3d>>> TrueGroundNormalsEnu(
    const SimulatorOptions& options, const std::vector<Eigen::Vector2d>& east_north_m) {
  constexpr double kProbeM = 0.05;
  std::vector<Eigen::Vector2d> probes;
  probes.reserve(4 * east_north_m.size());
  for (const Eigen::Vector2d& en : east_north_m) {
    for (const Eigen::Vector2d& d : {Eigen::Vector2d(kProbeM, 0), Eigen::Vector2d(-kProbeM, 0),
                                     Eigen::Vector2d(0, kProbeM), Eigen::Vector2d(0, -kProbeM)}) {
      probes.push_back(en + d);
    }
  }
  absl::StatusOr<std::vector<SimulatedGroundPoint>> ground = SimulatedGround(options, probes);
  if (!ground.ok()) return ground.status();
  std::vector<std::optional<Eigen::Vector3d>> out;
  out.reserve(east_north_m.size());
  for (size_t j = 0; j < east_north_m.size(); ++j) {
    const double gx = ((*ground)[4 * j].up_m - (*ground)[4 * j + 1].up_m) / (2 * kProbeM);
    const double gy = ((*ground)[4 * j + 2].up_m - (*ground)[4 * j + 3].up_m) / (2 * kProbeM);
    out.push_back(std::hypot(gx, gy) < 0.3
                      ? std::optional<Eigen::Vector3d>(Eigen::Vector3d(-gx, -gy, 1).normalized())
                      : std::nullopt);
  }
  return out;
}

}  // namespace roadcalib::bench
