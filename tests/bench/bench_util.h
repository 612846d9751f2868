#pragma once
// Helpers shared by the benchmark tools: a process's resident memory, and a bundle camera's cones
// as core/ observations (LiDAR frame metres, raw pixels).
#include <sys/types.h>

#include <vector>

#include "client/bundle.h"
#include "core/types.h"

namespace roadcalib::bench {

// VmRSS of the process in MiB (0 when /proc does not say).
double RssMb(pid_t pid);

std::vector<ConeObservation> ConesOf(const client::BundleCamera& camera);

}  // namespace roadcalib::bench
