#include "tests/bench/bench_util.h"

#include <cstdlib>
#include <fstream>
#include <string>

namespace roadcalib::bench {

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

}  // namespace roadcalib::bench
