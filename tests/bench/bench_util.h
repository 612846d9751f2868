#pragma once
// Helpers shared by the benchmark tools: a process's resident memory, a bundle camera's cones
// as core/ observations (LiDAR frame metres, raw pixels), and a simulated site written and read
// back with its true transforms.
#include <sys/types.h>

#include <Eigen/Geometry>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "client/bundle.h"
#include "core/simulator.h"
#include "core/types.h"

namespace roadcalib::bench {

// Removes a tool's work directory when the tool returns, on its error exits too (the sites and
// registry it holds run to hundreds of MB).
class RemoveOnExit {
 public:
  explicit RemoveOnExit(std::string dir) : dir_(std::move(dir)) {}
  ~RemoveOnExit();
  RemoveOnExit(const RemoveOnExit&) = delete;
  RemoveOnExit& operator=(const RemoveOnExit&) = delete;

 private:
  std::string dir_;
};

// VmRSS of the process in MiB (0 when /proc does not say).
double RssMb(pid_t pid);

std::vector<ConeObservation> ConesOf(const client::BundleCamera& camera);

// A simulated site as the tools use it: its bundle, its first camera's intrinsics, and the
// simulator's true T_camera_lidar and T_enu_lidar (ground_truth/truth.yaml).
struct SimulatedSite {
  std::string dir;
  client::Bundle bundle;
  CameraIntrinsics intrinsics;
  Eigen::Isometry3d T_camera_lidar_true = Eigen::Isometry3d::Identity();
  Eigen::Isometry3d T_enu_lidar_true = Eigen::Isometry3d::Identity();
};

// Writes the site of `options` into dir and reads it back.
absl::StatusOr<SimulatedSite> WriteAndReadSite(const SimulatorOptions& options,
                                               const std::string& dir);

// The simulator's true ground normal (ENU, unit, pointing up) at each ENU (east, north) point,
// from the ground's heights 5 cm around it; nullopt across a kerb's step, where the difference is
// no slope. One build of the world for all the points.
absl::StatusOr<std::vector<std::optional<Eigen::Vector3d>>> TrueGroundNormalsEnu(
    const SimulatorOptions& options, const std::vector<Eigen::Vector2d>& east_north_m);

}  // namespace roadcalib::bench
