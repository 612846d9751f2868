#pragma once
// Helpers shared by the benchmark tools: a process's resident memory, a bundle camera's cones
// as core/ observations (LiDAR frame metres, raw pixels), and the simulator's true transforms.
#include <sys/types.h>

#include <Eigen/Geometry>
#include <optional>
#include <string>
#include <vector>

#include "client/bundle.h"
#include "core/types.h"

namespace roadcalib::bench {

// VmRSS of the process in MiB (0 when /proc does not say).
double RssMb(pid_t pid);

std::vector<ConeObservation> ConesOf(const client::BundleCamera& camera);

// The 4x4 matrix after `key:` (e.g. T_camera_lidar) in the text of a simulated site's
// ground_truth/truth.yaml ([[a, b, c, d], ...]); nullopt when missing or malformed.
std::optional<Eigen::Isometry3d> TruthMatrix(const std::string& yaml, const std::string& key);

}  // namespace roadcalib::bench
