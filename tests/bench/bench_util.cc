#include "tests/bench/bench_util.h"

#include <cstdlib>
#include <fstream>
#include <sstream>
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

}  // namespace roadcalib::bench
