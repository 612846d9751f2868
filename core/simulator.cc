#include "core/simulator.h"

#include <GeographicLib/LocalCartesian.hpp>
#include <algorithm>
#include <array>
#include <bit>
#include <cmath>
#include <cstring>
#include <exception>
#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <optional>
#include <random>
#include <regex>
#include <utility>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "opencv2/core.hpp"

namespace roadcalib {
namespace {

using Eigen::Isometry3d;
using Eigen::Matrix3d;
using Eigen::Vector2d;
using Eigen::Vector3d;

constexpr double kPi = 3.14159265358979323846;
constexpr double kDeg = kPi / 180.0;
constexpr double kInf = std::numeric_limits<double>::infinity();

// Independent random streams per part of the site, so that e.g. asking for more queries does not
// move the cones or the world.
enum Stream : uint64_t {
  kWorldStream = 1,
  kScanStream = 2,
  kConeStream = 3,
  kControlStream = 4,
  kQueryStream = 5,
  kBoardStream = 6,
  kProbeStream = 7,
  kConeNoiseStream = 8,
};

uint64_t SplitMix64(uint64_t x) {
  x += 0x9e3779b97f4a7c15ULL;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ULL;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebULL;
  return x ^ (x >> 31);
}

// std::uniform_real_distribution and std::normal_distribution are implementation-defined, so the
// draws are made here from the raw mt19937_64 output: the same seed gives the same site with any
// standard library.
class Rng {
 public:
  Rng(uint64_t seed, Stream stream) : engine_(SplitMix64(seed ^ SplitMix64(stream))) {}

  double Uniform() { return static_cast<double>(engine_() >> 11) * 0x1.0p-53; }
  double Uniform(double lo, double hi) { return lo + (hi - lo) * Uniform(); }
  // Integer in [lo, hi].
  int UniformInt(int lo, int hi) {
    const int n = hi - lo + 1;
    return lo + std::min(n - 1, static_cast<int>(Uniform() * n));
  }
  double Sign() { return Uniform() < 0.5 ? -1.0 : 1.0; }
  // Box-Muller; the second value of each pair is kept for the next call.
  double Normal() {
    if (has_spare_) {
      has_spare_ = false;
      return spare_;
    }
    double u1 = Uniform();
    while (u1 <= 0) u1 = Uniform();
    const double u2 = Uniform();
    const double r = std::sqrt(-2.0 * std::log(u1));
    spare_ = r * std::sin(2 * kPi * u2);
    has_spare_ = true;
    return r * std::cos(2 * kPi * u2);
  }

 private:
  std::mt19937_64 engine_;
  bool has_spare_ = false;
  double spare_ = 0;
};

double SmoothStep(double x) {
  x = std::clamp(x, 0.0, 1.0);
  return x * x * (3 - 2 * x);
}

// ----------------------------------------------------------------------------------------------
// Lens: OpenCV's model with k1 k2 p1 p2 k3, written out here rather than taken from rc_camera so
// that the ground truth does not share that module's bugs.

struct Lens {
  int width = 0;
  int height = 0;
  double fx = 0, fy = 0, cx = 0, cy = 0;
  double k1 = 0, k2 = 0, p1 = 0, p2 = 0, k3 = 0;
  double max_radius = kInf;  // undistorted radius where the radial polynomial stops increasing
};

// d/dr of r * (1 + k1 r^2 + k2 r^4 + k3 r^6).
double RadialSlope(const Lens& lens, double r) {
  const double x = r * r;
  return 1 + 3 * lens.k1 * x + 5 * lens.k2 * x * x + 7 * lens.k3 * x * x * x;
}
double DistortedRadius(const Lens& lens, double r) {
  const double x = r * r;
  return r * (1 + lens.k1 * x + lens.k2 * x * x + lens.k3 * x * x * x);
}

double MaxMonotonicRadius(const Lens& lens) {
  constexpr double kStep = 1e-3;
  constexpr double kLimit = 20;
  for (double r = kStep; r < kLimit; r += kStep) {
    if (RadialSlope(lens, r) > 0) continue;
    double lo = r - kStep, hi = r;
    for (int i = 0; i < 60; ++i) {
      const double mid = 0.5 * (lo + hi);
      (RadialSlope(lens, mid) > 0 ? lo : hi) = mid;
    }
    return lo;
  }
  return kInf;
}

// Raw pixel of a camera-frame point; nullopt behind the camera or past the monotonic radius
// (such points would fold back into the image).
std::optional<Vector2d> Project(const Lens& lens, const Vector3d& p) {
  if (p.z() <= 1e-9) return std::nullopt;
  const double x = p.x() / p.z(), y = p.y() / p.z();
  const double r2 = x * x + y * y;
  if (r2 >= lens.max_radius * lens.max_radius) return std::nullopt;
  const double radial = 1 + lens.k1 * r2 + lens.k2 * r2 * r2 + lens.k3 * r2 * r2 * r2;
  const double xd = x * radial + 2 * lens.p1 * x * y + lens.p2 * (r2 + 2 * x * x);
  const double yd = y * radial + lens.p1 * (r2 + 2 * y * y) + 2 * lens.p2 * x * y;
  return Vector2d(lens.fx * xd + lens.cx, lens.fy * yd + lens.cy);
}

bool InImage(const Lens& lens, const Vector2d& px, double margin_px) {
  return px.x() >= -0.5 + margin_px && px.x() < lens.width - 0.5 - margin_px &&
         px.y() >= -0.5 + margin_px && px.y() < lens.height - 0.5 - margin_px;
}

// The nominal lens of a preset for an image size; the world perturbs it slightly per seed.
Lens NominalLens(LensPreset preset, int width, int height) {
  Lens lens;
  lens.width = width;
  lens.height = height;
  lens.cx = (width - 1) / 2.0;
  lens.cy = (height - 1) / 2.0;
  switch (preset) {
    case LensPreset::kWide:
      lens.fx = lens.fy = 0.62 * width;
      lens.k1 = -0.32;
      lens.k2 = 0.12;
      lens.p1 = 1.2e-4;
      lens.p2 = -0.9e-4;
      lens.k3 = -0.02;
      break;
    case LensPreset::kTumTraf8mm:
      // s110_camera_basler_south1_8mm.json (1920 x 1200), scaled to the image width.
      lens.fx = 1400.3096617691212 / 1920.0 * width;
      lens.fy = 1403.041082755918 / 1920.0 * width;
      lens.k1 = -0.17018194636847647;
      lens.k2 = 0.12138270789030073;
      lens.p1 = -0.00011663550730431874;
      lens.p2 = -0.0023506235533554587;
      lens.k3 = -0.030445936493878178;
      break;
    case LensPreset::kPinhole:
      lens.fx = lens.fy = 0.7 * width;
      break;
  }
  lens.max_radius = MaxMonotonicRadius(lens);
  return lens;
}

// The radial polynomial must keep increasing out to the image corners (with a margin), otherwise
// pixels near the corners would have two rays.
absl::Status CheckLensMonotonicInImage(const Lens& lens) {
  if (!std::isfinite(lens.max_radius)) return absl::OkStatus();
  double corner_px = 0;
  for (double u : {-0.5, lens.width - 0.5}) {
    for (double v : {-0.5, lens.height - 0.5}) {
      corner_px = std::max(corner_px, std::hypot((u - lens.cx) / lens.fx, (v - lens.cy) / lens.fy));
    }
  }
  const double max_distorted = DistortedRadius(lens, lens.max_radius);
  if (max_distorted < 1.03 * corner_px) {
    return absl::InvalidArgumentError(absl::StrFormat(
        "lens: the radial distortion stops increasing at distorted radius %.4f, inside the image "
        "(corner at %.4f)",
        max_distorted, corner_px));
  }
  return absl::OkStatus();
}

// ----------------------------------------------------------------------------------------------
// World.

enum class Surface { kCarriageway, kSidewalk, kOffRoad };

std::string_view SurfaceName(Surface surface) {
  switch (surface) {
    case Surface::kCarriageway:
      return "carriageway";
    case Surface::kSidewalk:
      return "sidewalk";
    case Surface::kOffRoad:
      return "off_road";
  }
  return "off_road";
}

struct Road {
  Vector2d centre = Vector2d::Zero();
  Vector2d dir = Vector2d::UnitX();     // along the road
  Vector2d normal = Vector2d::UnitY();  // to the left of dir
  double heading_rad = 0;
  double half_width_m = 0;
  double half_length_m = 0;

  // Distance from p to the road's centre segment (the arms end in round caps).
  double Distance(const Vector2d& p) const {
    const Vector2d q = p - centre;
    const double s = q.dot(dir);
    const double ds = s - std::clamp(s, -half_length_m, half_length_m);
    return std::hypot(ds, q.dot(normal));
  }
};

struct Wave {
  Vector2d k = Vector2d::Zero();  // rad/m
  double amplitude_m = 0;
  double phase = 0;
};

// The true surface: an analytic height function of (east, north). Everything but the kerb step is
// Lipschitz with constant slope_bound; the ray caster relies on that bound.
struct Ground {
  std::array<Road, 2> roads;
  double z0 = 0;  // road edge level at the ENU origin, before the vertical curve
  Vector2d grade = Vector2d::Zero();  // gradient of the base plane (longitudinal grades)
  double crown_slope = 0;             // carriageway cross-slope, falling from the crown to the kerb
  double kerb_m = 0;
  double sidewalk_m = 0;
  double sidewalk_slope = 0;  // rising away from the kerb (drains to the gutter)
  double grass_drop_m = 0;    // grass settles a few centimetres below the sidewalk's outer edge
  std::array<Wave, 2> waves;  // gentle undulation of the off-road ground
  double curve_radius_m = 0;  // vertical curve about curve_centre (0: none; < 0: a sag)
  Vector2d curve_centre = Vector2d::Zero();
  double slope_bound = 0;

  double BaseZ(const Vector2d& p) const {
    const double curve =
        curve_radius_m == 0 ? 0 : (p - curve_centre).squaredNorm() / (2 * curve_radius_m);
    return z0 + grade.dot(p) - curve;
  }

  // Signed distance to the carriageway's edge (kerb line): negative on the carriageway.
  double EdgeDistance(const Vector2d& p) const {
    return std::min(roads[0].Distance(p) - roads[0].half_width_m,
                    roads[1].Distance(p) - roads[1].half_width_m);
  }

  double Undulation(const Vector2d& p) const {
    double z = 0;
    for (const Wave& w : waves) z += w.amplitude_m * std::sin(w.k.dot(p) + w.phase);
    return z;
  }

  double Z(const Vector2d& p) const {
    const double m = EdgeDistance(p);
    double z = BaseZ(p);
    // Crown: the carriageway rises at crown_slope from each kerb line towards its middle; inside
    // the crossing the distance to the nearest kerb line gives a continuous, plateau-like crown.
    if (m <= 0) return z - crown_slope * m;
    z += kerb_m + sidewalk_slope * std::min(m, sidewalk_m);
    if (m > sidewalk_m) {
      const double x = m - sidewalk_m;
      z += -grass_drop_m * SmoothStep(x / 2.0) + Undulation(p) * SmoothStep(x / 15.0);
    }
    return z;
  }

  Surface Classify(const Vector2d& p) const {
    const double m = EdgeDistance(p);
    if (m <= 0) return Surface::kCarriageway;
    if (m <= sidewalk_m) return Surface::kSidewalk;
    return Surface::kOffRoad;
  }

  // Road paint: dashed centre lines, edge lines and stop lines on the arms (none in the crossing).
  bool IsMarking(const Vector2d& p) const {
    const double m0 = roads[0].Distance(p) - roads[0].half_width_m;
    const double m1 = roads[1].Distance(p) - roads[1].half_width_m;
    const int own = m0 <= m1 ? 0 : 1;
    const Road& road = roads[own];
    const double other_edge = own == 0 ? m1 : m0;
    if (other_edge <= 0) return false;
    const Vector2d q = p - road.centre;
    const double s = std::abs(q.dot(road.dir)), l = std::abs(q.dot(road.normal));
    if (l < 0.075 && other_edge > 3.0 && std::fmod(s, 9.0) < 3.0) return true;
    if (l > road.half_width_m - 0.45 && l < road.half_width_m - 0.30) return true;
    return other_edge > 2.0 && other_edge < 2.4;
  }

  // First crossing of the ray o + t d (|d| = 1) with the ground for t in (0, t_end], to 1e-7 m.
  // Steps are as long as the slope bound allows without skipping a crossing: over a horizontal
  // run the ground can rise by at most slope_bound * run + kerb_m (one kerb step). Within a kerb
  // height of the ground the march falls back to 5 cm steps.
  std::optional<double> Intersect(const Vector3d& o, const Vector3d& d, double t_end) const {
    const double dxy = std::hypot(d.x(), d.y());
    const double closing = -d.z() + slope_bound * dxy;
    const auto height = [&](double t) {
      return o.z() + t * d.z() - Z(Vector2d(o.x() + t * d.x(), o.y() + t * d.y()));
    };
    constexpr double kFineStep = 0.05;
    constexpr double kBand = 0.02;
    double t = 0;
    double h = height(0);
    if (!(h > 0)) return std::nullopt;
    while (t < t_end) {
      double dt = kFineStep;
      if (h > kerb_m + kBand) {
        if (closing <= 0) return std::nullopt;  // the ray leaves faster than the ground can rise
        dt = (h - kerb_m) / closing;
      }
      const double t_next = std::min(t + dt, t_end);
      const double h_next = height(t_next);
      if (h_next <= 0) {
        double lo = t, hi = t_next;
        while (hi - lo > 1e-7) {
          const double mid = 0.5 * (lo + hi);
          (height(mid) > 0 ? lo : hi) = mid;
        }
        return hi;
      }
      t = t_next;
      h = h_next;
    }
    return std::nullopt;
  }
};

// A box standing on the ground, yawed about the vertical (vehicles, bushes).
struct Box {
  Vector2d centre = Vector2d::Zero();
  double cos_yaw = 1, sin_yaw = 0;
  double half_length = 0, half_width = 0;
  double z_min = 0, z_max = 0;
  double reflectivity = 0;

  bool Contains(const Vector3d& p) const {
    const Vector2d q = p.head<2>() - centre;
    const double x = cos_yaw * q.x() + sin_yaw * q.y(), y = -sin_yaw * q.x() + cos_yaw * q.y();
    return std::abs(x) <= half_length && std::abs(y) <= half_width && p.z() >= z_min &&
           p.z() <= z_max;
  }

  std::optional<double> Intersect(const Vector3d& o, const Vector3d& d) const {
    const Vector2d q = o.head<2>() - centre;
    const double lo[3] = {-half_length, -half_width, z_min};
    const double hi[3] = {half_length, half_width, z_max};
    const double org[3] = {cos_yaw * q.x() + sin_yaw * q.y(), -sin_yaw * q.x() + cos_yaw * q.y(),
                           o.z()};
    const double dir[3] = {cos_yaw * d.x() + sin_yaw * d.y(), -sin_yaw * d.x() + cos_yaw * d.y(),
                           d.z()};
    double t_near = -kInf, t_far = kInf;
    for (int a = 0; a < 3; ++a) {
      if (std::abs(dir[a]) < 1e-12) {
        if (org[a] < lo[a] || org[a] > hi[a]) return std::nullopt;
        continue;
      }
      double t0 = (lo[a] - org[a]) / dir[a], t1 = (hi[a] - org[a]) / dir[a];
      if (t0 > t1) std::swap(t0, t1);
      t_near = std::max(t_near, t0);
      t_far = std::min(t_far, t1);
    }
    if (t_near > t_far || t_near <= 1e-9) return std::nullopt;  // missed, or origin inside
    return t_near;
  }
};

// A vertical pole.
struct Cylinder {
  Vector2d centre = Vector2d::Zero();
  double radius = 0.15;
  double z_min = 0, z_max = 0;
  double reflectivity = 0;

  bool Contains(const Vector3d& p) const {
    return (p.head<2>() - centre).norm() <= radius && p.z() >= z_min && p.z() <= z_max;
  }

  std::optional<double> Intersect(const Vector3d& o, const Vector3d& d) const {
    const Vector2d q = o.head<2>() - centre;
    const Vector2d dxy = d.head<2>();
    double best = kInf;
    const double a = dxy.squaredNorm();
    if (a > 1e-12) {
      const double b = 2 * q.dot(dxy), c = q.squaredNorm() - radius * radius;
      const double disc = b * b - 4 * a * c;
      if (disc >= 0) {
        const double t = (-b - std::sqrt(disc)) / (2 * a);
        const double z = o.z() + t * d.z();
        if (t > 1e-9 && z >= z_min && z <= z_max) best = t;
      }
    }
    if (d.z() < 0 && o.z() > z_max) {  // the top cap, seen from above
      const double t = (z_max - o.z()) / d.z();
      if ((q + t * dxy).norm() <= radius) best = std::min(best, t);
    }
    if (!std::isfinite(best)) return std::nullopt;
    return best;
  }
};

struct Hit {
  double t = 0;
  int box = -1;       // index into World::boxes, or -1
  int cylinder = -1;  // index into World::cylinders, or -1
  bool ground() const { return box < 0 && cylinder < 0; }
};

struct World {
  Ground ground;
  std::vector<Box> boxes;  // vehicles first, then bushes
  int num_vehicles = 0;
  std::vector<Cylinder> cylinders;  // LiDAR's pole, camera's pole, then street poles
  Isometry3d T_enu_lidar = Isometry3d::Identity();
  Isometry3d T_enu_camera = Isometry3d::Identity();
  Lens lens;
  std::vector<double> beam_elevations_rad;
  double crossing_angle_deg = 0;
  double camera_height_m = 0;
  double lidar_height_m = 0;
  double camera_pitch_deg = 0;
  double lidar_pitch_deg = 0;
  double camera_yaw_rad = 0;  // heading of the optical axis, from east towards north
  // Per-site reflectivities.
  double asphalt = 0, paint = 0, concrete = 0, grass = 0;

  // Nearest hit along o + t d (|d| = 1), t in (0, t_max].
  std::optional<Hit> Cast(const Vector3d& o, const Vector3d& d, double t_max) const {
    Hit hit;
    double best = t_max;
    bool found = false;
    for (size_t i = 0; i < boxes.size(); ++i) {
      const std::optional<double> t = boxes[i].Intersect(o, d);
      if (t && *t < best) {
        best = *t;
        hit = Hit{*t, static_cast<int>(i), -1};
        found = true;
      }
    }
    for (size_t i = 0; i < cylinders.size(); ++i) {
      const std::optional<double> t = cylinders[i].Intersect(o, d);
      if (t && *t < best) {
        best = *t;
        hit = Hit{*t, -1, static_cast<int>(i)};
        found = true;
      }
    }
    // Only the stretch before the nearest obstacle needs marching.
    if (const std::optional<double> t = ground.Intersect(o, d, best)) {
      if (*t < best || !found) return Hit{*t, -1, -1};
    }
    if (found) return hit;
    return std::nullopt;
  }

  bool InsideObstacle(const Vector3d& p) const {
    for (const Box& b : boxes) {
      if (b.Contains(p)) return true;
    }
    for (const Cylinder& c : cylinders) {
      if (c.Contains(p)) return true;
    }
    return false;
  }

  Vector3d LidarOrigin() const { return T_enu_lidar.translation(); }
  Vector3d CameraOrigin() const { return T_enu_camera.translation(); }
};

// The first hit from `from` towards a ground point is that point (to 1 cm).
bool SeesGroundPoint(const World& world, const Vector3d& from, const Vector3d& target) {
  const Vector3d delta = target - from;
  const double dist = delta.norm();
  const std::optional<Hit> hit = world.Cast(from, delta / dist, dist + 0.5);
  return hit && hit->ground() && std::abs(hit->t - dist) < 0.01;
}

// Nothing lies between `from` and a point above the ground.
bool SeesFreePoint(const World& world, const Vector3d& from, const Vector3d& target) {
  const Vector3d delta = target - from;
  const double dist = delta.norm();
  const std::optional<Hit> hit = world.Cast(from, delta / dist, dist);
  return !hit || hit->t > dist - 0.02;
}

// Non-uniform beam elevations like a Pandar64's: -25 .. +15 degrees, about five times denser near
// the horizon (where far road is seen) than at the ends.
std::vector<double> BeamElevationsRad(int beams) {
  constexpr double kLowDeg = -25, kHighDeg = 15, kPeakDeg = -1, kPeakWidthDeg = 5, kGain = 4;
  constexpr int kSamples = 8000;
  std::vector<double> cdf(kSamples + 1, 0.0);
  const double step = (kHighDeg - kLowDeg) / kSamples;
  for (int i = 0; i < kSamples; ++i) {
    const double phi = kLowDeg + (i + 0.5) * step;
    const double z = (phi - kPeakDeg) / kPeakWidthDeg;
    cdf[i + 1] = cdf[i] + 1 + kGain * std::exp(-z * z);
  }
  std::vector<double> out;
  out.reserve(beams);
  int i = 0;
  for (int b = 0; b < beams; ++b) {
    const double target = cdf[kSamples] * b / (beams - 1);
    while (i < kSamples - 1 && cdf[i + 1] < target) ++i;
    const double frac = std::clamp((target - cdf[i]) / (cdf[i + 1] - cdf[i]), 0.0, 1.0);
    out.push_back((kLowDeg + (i + frac) * step) * kDeg);
  }
  return out;
}

Matrix3d RotZ(double a) { return Eigen::AngleAxisd(a, Vector3d::UnitZ()).toRotationMatrix(); }
Matrix3d RotY(double a) { return Eigen::AngleAxisd(a, Vector3d::UnitY()).toRotationMatrix(); }
Matrix3d RotX(double a) { return Eigen::AngleAxisd(a, Vector3d::UnitX()).toRotationMatrix(); }

Vector2d Heading(double a) { return Vector2d(std::cos(a), std::sin(a)); }

absl::StatusOr<World> BuildWorld(const SimulatorOptions& options) {
  Rng rng(options.seed, kWorldStream);
  World world;
  Ground& g = world.ground;

  // Roads. The ground is drawn first so that it depends on the seed and arm length only.
  const double heading_a = rng.Uniform(0, kPi);
  world.crossing_angle_deg = rng.Uniform(70, 110);
  const double heading_b = heading_a + world.crossing_angle_deg * kDeg;
  const Vector2d centre(rng.Uniform(-3, 3), rng.Uniform(-3, 3));
  for (int i = 0; i < 2; ++i) {
    Road& r = g.roads[i];
    r.heading_rad = i == 0 ? heading_a : heading_b;
    r.centre = centre;
    r.dir = Heading(r.heading_rad);
    r.normal = Vector2d(-r.dir.y(), r.dir.x());
    r.half_width_m = 0.5 * rng.Uniform(7, 14);
    r.half_length_m = options.arm_length_m;
  }
  g.z0 = rng.Uniform(-0.5, 0.5);
  g.grade = rng.Uniform(0, 0.03) * Heading(rng.Uniform(0, 2 * kPi));
  g.crown_slope = rng.Uniform(0.015, 0.025);
  g.kerb_m = rng.Uniform(0.12, 0.18);
  g.sidewalk_m = rng.Uniform(2, 4);
  g.sidewalk_slope = rng.Uniform(0.01, 0.02);
  g.grass_drop_m = rng.Uniform(0.02, 0.06);
  for (Wave& w : g.waves) {
    w.k = 2 * kPi / rng.Uniform(20, 60) * Heading(rng.Uniform(0, 2 * kPi));
    w.amplitude_m = rng.Uniform(0.05, 0.2);
    w.phase = rng.Uniform(0, 2 * kPi);
  }
  // Bound on |grad Z| away from the kerb step: the crown, the sidewalk and the grass terms never
  // apply together, but summing them keeps the bound simple and safe. SmoothStep' <= 1.5.
  double wave_slope = 0, wave_amp = 0;
  for (const Wave& w : g.waves) {
    wave_slope += w.amplitude_m * w.k.norm();
    wave_amp += std::abs(w.amplitude_m);
  }
  // A vertical curve's slope grows with the distance from its centre: bound it where a ray can
  // reach. The sensors stand near the crossing, within an arm's length of it at most, and a ray
  // goes as far as the LiDAR's range; 20 m more for the ground a ray's march samples past its end.
  double curve_slope = 0;
  if (options.vertical_curve_radius_m != 0) {
    g.curve_radius_m = options.vertical_curve_radius_m;
    g.curve_centre = centre;
    curve_slope = (options.arm_length_m + options.lidar_max_range_m + 20) /
                  std::abs(options.vertical_curve_radius_m);
  }
  g.slope_bound =
      1.1 * (g.grade.norm() + g.crown_slope + g.sidewalk_slope + 1.5 / 2.0 * g.grass_drop_m +
             wave_slope + 1.5 / 15.0 * wave_amp + curve_slope) +
      0.01;

  const Road& road_a = g.roads[0];
  const Road& road_b = g.roads[1];
  const double sin_x = std::abs(std::sin(world.crossing_angle_deg * kDeg));
  // Distance along road A from the centre to road B's kerb line.
  const double b_edge_along_a = road_b.half_width_m / sin_x;

  // The LiDAR: on top of a pole on road A's sidewalk, just past the corner with road B.
  const double arm_sign = rng.Sign();
  const double side = rng.Sign();
  const auto on_sidewalk = [&](const Vector2d& p, double margin) {
    const double m = g.EdgeDistance(p);
    return m > margin && m < g.sidewalk_m - margin;
  };
  Vector2d lidar_xy;
  bool placed = false;
  for (int attempt = 0; attempt < 500 && !placed; ++attempt) {
    const double s = arm_sign * (b_edge_along_a + rng.Uniform(0.5, g.sidewalk_m + 4));
    const double l = side * (road_a.half_width_m + rng.Uniform(0.4, g.sidewalk_m - 0.3));
    lidar_xy = centre + s * road_a.dir + l * road_a.normal;
    placed = on_sidewalk(lidar_xy, 0.3);
  }
  if (!placed) return absl::InternalError("simulator: could not place the LiDAR pole");
  world.lidar_height_m =
      options.lidar_height_m > 0 ? options.lidar_height_m : rng.Uniform(5.2, 7.8);
  const Vector3d lidar_pos(lidar_xy.x(), lidar_xy.y(), g.BaseZ(lidar_xy) + world.lidar_height_m);
  const double lidar_yaw = std::atan2(centre.y() - lidar_xy.y(), centre.x() - lidar_xy.x()) +
                           rng.Uniform(-15, 15) * kDeg;
  world.lidar_pitch_deg = rng.Uniform(5, 15);
  const double lidar_roll = rng.Uniform(-2, 2) * kDeg;
  // x forward, y left, z up; a positive rotation about y tips x downwards.
  world.T_enu_lidar.linear() =
      RotZ(lidar_yaw) * RotY(world.lidar_pitch_deg * kDeg) * RotX(lidar_roll);
  world.T_enu_lidar.translation() = lidar_pos;
  // Its pole ends 25 cm below the sensor: the steepest beam (-40 deg after the pitch) clears it.
  world.cylinders.push_back(
      Cylinder{lidar_xy, 0.15, g.Z(lidar_xy) - 0.1, lidar_pos.z() - 0.25, rng.Uniform(60, 90)});

  // The camera: on its own pole further out on the same sidewalk, on a 0.4 m arm towards the road,
  // looking back along road A across the crossing.
  Vector2d camera_pole_xy;
  placed = false;
  for (int attempt = 0; attempt < 500 && !placed; ++attempt) {
    const Vector2d q = lidar_xy - centre;
    const double s = q.dot(road_a.dir) + arm_sign * rng.Uniform(5, 12);
    const double l = side * (road_a.half_width_m + rng.Uniform(0.4, g.sidewalk_m - 0.3));
    camera_pole_xy = centre + s * road_a.dir + l * road_a.normal;
    const double dist = (camera_pole_xy - lidar_xy).norm();
    placed = on_sidewalk(camera_pole_xy, 0.3) && dist >= 5 && dist <= 15;
  }
  if (!placed) return absl::InternalError("simulator: could not place the camera pole");
  const Vector2d camera_xy = camera_pole_xy - side * 0.4 * road_a.normal;
  world.camera_height_m = options.camera_height_m > 0 ? options.camera_height_m : rng.Uniform(6, 9);
  const Vector3d camera_pos(camera_xy.x(), camera_xy.y(),
                            g.BaseZ(camera_xy) + world.camera_height_m);
  {
    // Aim at road A's centre line 25-45 m ahead, then jitter.
    const Vector2d q = camera_xy - centre;
    const Vector2d target =
        centre + (q.dot(road_a.dir) - arm_sign * rng.Uniform(25, 45)) * road_a.dir;
    world.camera_yaw_rad = std::atan2(target.y() - camera_xy.y(), target.x() - camera_xy.x()) +
                           rng.Uniform(-4, 4) * kDeg;
    world.camera_pitch_deg =
        options.camera_pitch_deg > 0 ? options.camera_pitch_deg : rng.Uniform(8, 20);
    const double roll = rng.Uniform(-1.5, 1.5) * kDeg;
    const double pitch = world.camera_pitch_deg * kDeg;
    const Vector3d horizontal(std::cos(world.camera_yaw_rad), std::sin(world.camera_yaw_rad), 0);
    const Vector3d forward = std::cos(pitch) * horizontal - std::sin(pitch) * Vector3d::UnitZ();
    const Vector3d right = horizontal.cross(Vector3d::UnitZ()).normalized();
    const Vector3d down = forward.cross(right);
    Matrix3d R;  // columns: camera x (right), y (down), z (forward) in ENU
    R << right, down, forward;
    world.T_enu_camera.linear() = R * RotZ(roll);  // roll about the optical axis
    world.T_enu_camera.translation() = camera_pos;
  }
  world.cylinders.push_back(Cylinder{camera_pole_xy, 0.15, g.Z(camera_pole_xy) - 0.1,
                                     camera_pos.z() + 0.3, rng.Uniform(60, 90)});

  // Street poles on the sidewalks, clear of the sensors.
  const int num_poles = rng.UniformInt(4, 7);
  for (int attempt = 0; attempt < 2000 && static_cast<int>(world.cylinders.size()) < 2 + num_poles;
       ++attempt) {
    const int i = rng.UniformInt(0, 1);
    const Road& r = g.roads[i];
    const Road& other = g.roads[1 - i];
    const double s = rng.Sign() * rng.Uniform(other.half_width_m / sin_x + g.sidewalk_m + 1,
                                              options.arm_length_m - 2);
    const double l = rng.Sign() * (r.half_width_m + rng.Uniform(0.3, g.sidewalk_m - 0.2));
    const Vector2d p = r.centre + s * r.dir + l * r.normal;
    if (!on_sidewalk(p, 0.2)) continue;
    bool clear = (p - lidar_xy).norm() >= 4 && (p - camera_xy).norm() >= 4;
    for (size_t k = 2; k < world.cylinders.size() && clear; ++k) {
      clear = (world.cylinders[k].centre - p).norm() >= 8;
    }
    if (!clear) continue;
    const double height = rng.Uniform(6, 8);
    world.cylinders.push_back(
        Cylinder{p, 0.15, g.Z(p) - 0.1, g.Z(p) + height, rng.Uniform(60, 90)});
  }

  // Parked vehicles along the kerbs of the arms.
  const auto footprint_z = [&](const Vector2d& c, const Vector2d& along, double hl, double hw,
                               bool* on_carriageway) {
    const Vector2d across(-along.y(), along.x());
    double z_min = kInf;
    *on_carriageway = true;
    for (double a : {-1.0, 0.0, 1.0}) {
      for (double b : {-1.0, 0.0, 1.0}) {
        const Vector2d p = c + a * hl * along + b * hw * across;
        z_min = std::min(z_min, g.Z(p));
        if (g.EdgeDistance(p) > -0.05) *on_carriageway = false;
      }
    }
    return z_min;
  };
  for (int attempt = 0; attempt < 5000 && world.num_vehicles < options.num_vehicles; ++attempt) {
    const int i = rng.UniformInt(0, 1);
    const Road& r = g.roads[i];
    const Road& other = g.roads[1 - i];
    const double s = rng.Sign() * rng.Uniform(other.half_width_m / sin_x + g.sidewalk_m + 4,
                                              options.arm_length_m - 4);
    const double l = rng.Sign() * (r.half_width_m - 0.9 - rng.Uniform(0.2, 0.5));
    const Vector2d c = r.centre + s * r.dir + l * r.normal;
    const double yaw = r.heading_rad + rng.Uniform(-2, 2) * kDeg;
    bool on_carriageway = false;
    const double z = footprint_z(c, Heading(yaw), 2.25, 0.9, &on_carriageway);
    // Only on its own arm, not in the crossing.
    if (!on_carriageway || other.Distance(c) - other.half_width_m < 3.5) continue;
    bool clear = true;
    for (const Box& b : world.boxes) clear = clear && (b.centre - c).norm() > 6.5;
    if (!clear) continue;
    // Sunk 5 cm so that no gap shows under the box on the crowned road.
    world.boxes.push_back(
        Box{c, std::cos(yaw), std::sin(yaw), 2.25, 0.9, z - 0.05, z + 1.5, rng.Uniform(15, 60)});
    ++world.num_vehicles;
  }

  // Bushes off the road, near enough to be seen.
  int bushes = 0;
  for (int attempt = 0; attempt < 2000 && bushes < options.num_bushes; ++attempt) {
    const Vector2d p = centre + Heading(rng.Uniform(0, 2 * kPi)) * rng.Uniform(5, 60);
    const double m = g.EdgeDistance(p);
    if (m < g.sidewalk_m + 1 || m > g.sidewalk_m + 12) continue;
    if ((p - lidar_xy).norm() < 5 || (p - camera_xy).norm() < 5) continue;
    const double hl = 0.5 * rng.Uniform(1, 3), hw = 0.5 * rng.Uniform(1, 3);
    const double yaw = rng.Uniform(0, kPi);
    bool unused = false;
    const double z = footprint_z(p, Heading(yaw), hl, hw, &unused);
    world.boxes.push_back(Box{p, std::cos(yaw), std::sin(yaw), hl, hw, z - 0.05,
                              z + rng.Uniform(0.6, 1.8), rng.Uniform(8, 20)});
    ++bushes;
  }

  // The lens: the preset with a manufacturing spread of focal length and principal point.
  world.lens = NominalLens(options.lens, options.image_width_px, options.image_height_px);
  const double focal_scale = 1 + rng.Uniform(-0.01, 0.01);
  world.lens.fx *= focal_scale;
  world.lens.fy *= focal_scale * (1 + rng.Uniform(-0.002, 0.002));
  world.lens.cx += rng.Uniform(-0.01, 0.01) * options.image_width_px;
  world.lens.cy += rng.Uniform(-0.01, 0.01) * options.image_height_px;
  if (absl::Status s = CheckLensMonotonicInImage(world.lens); !s.ok()) return s;

  world.beam_elevations_rad = BeamElevationsRad(options.lidar_beams);
  world.asphalt = rng.Uniform(14, 22);
  world.paint = rng.Uniform(70, 100);
  world.concrete = rng.Uniform(30, 45);
  world.grass = rng.Uniform(6, 15);
  return world;
}

// ----------------------------------------------------------------------------------------------
// Measurements.

struct Scan {
  PointCloud cloud;                  // LiDAR frame, as written
  std::vector<Vector3d> points_enu;  // the same returns in ENU, for the truth's density column
};

Scan SimulateScan(const World& world, const SimulatorOptions& options) {
  Rng rng(options.seed, kScanStream);
  constexpr double kAzimuthStepDeg = 0.2;
  const int num_azimuths = static_cast<int>(std::lround(360.0 / kAzimuthStepDeg));
  const std::vector<double>& elevations = world.beam_elevations_rad;
  std::vector<double> cos_el(elevations.size()), sin_el(elevations.size());
  for (size_t b = 0; b < elevations.size(); ++b) {
    cos_el[b] = std::cos(elevations[b]);
    sin_el[b] = std::sin(elevations[b]);
  }
  const Matrix3d R = world.T_enu_lidar.linear();
  const Vector3d origin = world.LidarOrigin();
  const double max_range = options.lidar_max_range_m;
  Scan scan;
  scan.cloud.reserve(static_cast<size_t>(options.lidar_frames) * num_azimuths * elevations.size() /
                     2);
  // One ray: its return, if any, with range noise, dropout and intensity.
  const auto cast = [&](const Vector3d& d_lidar) {
    const Vector3d d = R * d_lidar;
    const std::optional<Hit> hit = world.Cast(origin, d, max_range);
    // Draw the noise for every ray, hit or not, so that one ray's outcome does not shift the
    // noise of all the following rays.
    const double noise = options.lidar_range_noise_m * rng.Normal();
    const double intensity_noise = rng.Normal();
    const double dropout = rng.Uniform();
    if (!hit) return;
    // Weak far returns drop out more often.
    const double rel = hit->t / max_range;
    if (dropout < 0.005 + 0.25 * rel * rel) return;
    const Vector3d p_enu = origin + hit->t * d;
    double reflectivity = 0, spread = 0.08;
    if (hit->box >= 0) {
      reflectivity = world.boxes[hit->box].reflectivity;
    } else if (hit->cylinder >= 0) {
      reflectivity = world.cylinders[hit->cylinder].reflectivity;
    } else {
      const Vector2d xy = p_enu.head<2>();
      const double m = world.ground.EdgeDistance(xy);
      if (std::abs(m) < 0.01) {
        reflectivity = 40;  // the kerb's face
      } else if (m < 0) {
        const bool paint = world.ground.IsMarking(xy);
        reflectivity = paint ? world.paint : world.asphalt;
        spread = paint ? 0.1 : 0.15;
      } else if (m <= world.ground.sidewalk_m) {
        reflectivity = world.concrete;
        spread = 0.1;
      } else {
        reflectivity = world.grass;
        spread = 0.25;
      }
    }
    const double range = hit->t + noise;
    if (range <= 0.1) return;
    const Vector3d p_lidar = range * d_lidar;
    const double intensity = std::clamp(reflectivity * (1 + spread * intensity_noise), 0.0, 255.0);
    scan.cloud.push_back(PointXYZI{static_cast<float>(p_lidar.x()), static_cast<float>(p_lidar.y()),
                                   static_cast<float>(p_lidar.z()),
                                   static_cast<float>(std::round(intensity))});
    scan.points_enu.push_back(origin + range * d);
  };
  if (options.lidar_pattern == LidarPattern::kNonRepetitive) {
    // The same rays a frame, each in its own direction: the elevation by inverting the beams'
    // density (a fine table of it, interpolated), the azimuth uniform.
    const std::vector<double> quantiles = BeamElevationsRad(4097);
    const int64_t rays = static_cast<int64_t>(num_azimuths) * elevations.size();
    for (int frame = 0; frame < options.lidar_frames; ++frame) {
      for (int64_t r = 0; r < rays; ++r) {
        const double q = rng.Uniform(0, quantiles.size() - 1);
        const size_t i = std::min(static_cast<size_t>(q), quantiles.size() - 2);
        const double el = quantiles[i] + (q - i) * (quantiles[i + 1] - quantiles[i]);
        const double az = rng.Uniform(0, 2 * kPi);
        cast(Vector3d(std::cos(el) * std::cos(az), std::cos(el) * std::sin(az), std::sin(el)));
      }
    }
    return scan;
  }
  for (int frame = 0; frame < options.lidar_frames; ++frame) {
    // Spinning LiDARs are not synchronised to frames: each frame samples other azimuths.
    const double az0 = rng.Uniform(0, kAzimuthStepDeg) * kDeg;
    for (int a = 0; a < num_azimuths; ++a) {
      const double az = az0 + a * kAzimuthStepDeg * kDeg;
      const double ca = std::cos(az), sa = std::sin(az);
      for (size_t b = 0; b < elevations.size(); ++b) {
        cast(Vector3d(cos_el[b] * ca, cos_el[b] * sa, sin_el[b]));
      }
    }
  }
  return scan;
}

// Counts scan returns near ground points through a 1 m grid of the returns' ENU positions.
class DensityGrid {
 public:
  explicit DensityGrid(const std::vector<Vector3d>& points) : points_(points) {
    for (size_t i = 0; i < points.size(); ++i) {
      cells_[Key(Cell(points[i].x()), Cell(points[i].y()))].push_back(i);
    }
  }

  // Returns within radius_xy horizontally and dz vertically of p; radius_xy <= 1 m.
  int CountNear(const Vector3d& p, double radius_xy, double dz) const {
    int count = 0;
    const int64_t cx = Cell(p.x()), cy = Cell(p.y());
    for (int64_t ix = cx - 1; ix <= cx + 1; ++ix) {
      for (int64_t iy = cy - 1; iy <= cy + 1; ++iy) {
        const auto it = cells_.find(Key(ix, iy));
        if (it == cells_.end()) continue;
        for (size_t i : it->second) {
          const Vector3d& q = points_[i];
          if ((q.head<2>() - p.head<2>()).norm() <= radius_xy && std::abs(q.z() - p.z()) <= dz) {
            ++count;
          }
        }
      }
    }
    return count;
  }

 private:
  static int64_t Cell(double x) { return static_cast<int64_t>(std::floor(x)); }
  static int64_t Key(int64_t ix, int64_t iy) { return (ix << 32) ^ (iy & 0xffffffff); }

  const std::vector<Vector3d>& points_;
  std::map<int64_t, std::vector<size_t>> cells_;
};

struct Cone {
  std::string id;
  Vector3d p_enu = Vector3d::Zero();
  Vector3d p_lidar = Vector3d::Zero();   // exact
  Vector3d measured = Vector3d::Zero();  // as written
  Vector2d pixel = Vector2d::Zero();     // exact
  Vector2d clicked = Vector2d::Zero();   // exact + noise, of this cone
  Vector2d written = Vector2d::Zero();   // as written (another cone's click when wrong)
  double camera_range_m = 0;
  int pixel_of = -1;  // >= 0: the row carries that cone's pixel
};

bool InLidarFov(const World& world, const Vector3d& p_lidar) {
  const double el = std::atan2(p_lidar.z(), p_lidar.head<2>().norm());
  return el > world.beam_elevations_rad.front() + 0.2 * kDeg &&
         el < world.beam_elevations_rad.back() - 0.2 * kDeg;
}

// A point on the ground at about `distance` (3-D) from the camera, on a random bearing within the
// camera's horizontal fan.
std::optional<Vector2d> SampleFromCamera(const World& world, Rng& rng, double distance) {
  const Vector3d cam = world.CameraOrigin();
  const double dz = cam.z() - world.ground.BaseZ(cam.head<2>());
  if (distance <= dz) return std::nullopt;
  const double horizontal = std::sqrt(distance * distance - dz * dz);
  const double bearing = world.camera_yaw_rad + rng.Uniform(-75, 75) * kDeg;
  return Vector2d(cam.head<2>() + horizontal * Heading(bearing));
}

// Smallest camera range of ground in the image (the bottom edge's footprint), so that range strata
// are not spent where the camera cannot see.
double MinVisibleGroundRange(const World& world, uint64_t seed) {
  Rng rng(seed, kProbeStream);
  const Isometry3d T_camera_enu = world.T_enu_camera.inverse();
  double best = kInf;
  for (int i = 0; i < 4000; ++i) {
    const std::optional<Vector2d> xy = SampleFromCamera(world, rng, rng.Uniform(1, 60));
    if (!xy) continue;
    const Vector3d p(xy->x(), xy->y(), world.ground.Z(*xy));
    const Vector3d p_camera = T_camera_enu * p;
    const std::optional<Vector2d> px = Project(world.lens, p_camera);
    if (px && InImage(world.lens, *px, 0)) best = std::min(best, p_camera.norm());
  }
  return best;
}

absl::StatusOr<std::vector<Cone>> PlaceCones(const World& world, const SimulatorOptions& options) {
  Rng rng(options.seed, kConeStream);
  constexpr double kMaxRange = 80;
  const double kMinRange = std::clamp(MinVisibleGroundRange(world, options.seed), 5.0, 40.0);
  const int n = options.num_cones;
  const Isometry3d T_camera_enu = world.T_enu_camera.inverse();
  const Isometry3d T_lidar_enu = world.T_enu_lidar.inverse();
  std::vector<Cone> cones;
  for (int i = 0; i < n; ++i) {
    bool placed = false;
    for (int attempt = 0; attempt < 6000 && !placed; ++attempt) {
      // Stratified in range from the nearest visible ground, denser near the camera so that the
      // cones spread over the image rather than bunching at the horizon;
      // after many failures in its stratum a cone may go anywhere.
      const double u = attempt < 3000 ? (i + rng.Uniform()) / n : rng.Uniform();
      const double range = kMinRange + (kMaxRange - kMinRange) * u * u;
      const std::optional<Vector2d> xy = SampleFromCamera(world, rng, range);
      const double band = rng.Uniform(0.3, 0.9);
      if (!xy || world.ground.EdgeDistance(*xy) > -0.3) continue;
      const Vector3d p(xy->x(), xy->y(), world.ground.Z(*xy) + band);
      const Vector3d p_camera = T_camera_enu * p;
      const double cam_range = p_camera.norm();
      if (cam_range < kMinRange || cam_range > kMaxRange) continue;
      const std::optional<Vector2d> px = Project(world.lens, p_camera);
      if (!px || !InImage(world.lens, *px, 15)) continue;
      const Vector3d p_lidar = T_lidar_enu * p;
      if (p_lidar.norm() > std::min(100.0, options.lidar_max_range_m) || p_lidar.norm() < 3 ||
          !InLidarFov(world, p_lidar)) {
        continue;
      }
      // A real cone is footed on the road: keep it clear of obstacles, with 0.4 m of room.
      if (world.InsideObstacle(p) || world.InsideObstacle(p + Vector3d(0.4, 0, 0)) ||
          world.InsideObstacle(p - Vector3d(0.4, 0, 0)) ||
          world.InsideObstacle(p + Vector3d(0, 0.4, 0)) ||
          world.InsideObstacle(p - Vector3d(0, 0.4, 0))) {
        continue;
      }
      bool separated = true;
      for (const Cone& c : cones) {
        separated = separated && (c.p_enu - p).norm() > 2 && (c.pixel - *px).norm() > 25;
      }
      if (!separated) continue;
      if (!SeesFreePoint(world, world.CameraOrigin(), p) ||
          !SeesFreePoint(world, world.LidarOrigin(), p)) {
        continue;
      }
      Cone cone;
      cone.id = absl::StrFormat("c%02d", i + 1);
      cone.p_enu = p;
      cone.p_lidar = p_lidar;
      cone.pixel = *px;
      cone.camera_range_m = cam_range;
      cones.push_back(cone);
      placed = true;
    }
    if (!placed) {
      return absl::FailedPreconditionError(
          absl::StrFormat("simulator: could place only %d of %d cones in the camera's view", i, n));
    }
  }
  for (Cone& c : cones) {
    c.measured =
        c.p_lidar + options.cone_lidar_noise_m * Vector3d(rng.Normal(), rng.Normal(), rng.Normal());
    c.clicked = c.pixel + options.cone_pixel_noise_px * Vector2d(rng.Normal(), rng.Normal());
  }
  // Another draw of the noise alone: from its own stream, mixed with the site's seed so that one
  // cone_noise_seed gives every site its own draw. The default draw above is still taken, so the
  // wrong associations below stay those of the site.
  if (options.cone_noise_seed != 0) {
    Rng noise_rng(SplitMix64(options.seed) ^ options.cone_noise_seed, kConeNoiseStream);
    for (Cone& c : cones) {
      c.measured =
          c.p_lidar + options.cone_lidar_noise_m *
                          Vector3d(noise_rng.Normal(), noise_rng.Normal(), noise_rng.Normal());
      c.clicked =
          c.pixel + options.cone_pixel_noise_px * Vector2d(noise_rng.Normal(), noise_rng.Normal());
    }
  }
  for (Cone& c : cones) c.written = c.clicked;
  // Wrong associations: one row gets another cone's click; several rows trade clicks in a cycle
  // (two: a plain swap). The clicks must land well away from the true pixel to be a real error.
  const int k = options.wrong_associations;
  if (k > 0) {
    constexpr double kMinShiftPx = 60;
    bool done = false;
    for (int attempt = 0; attempt < 2000 && !done; ++attempt) {
      std::vector<int> rows;
      while (static_cast<int>(rows.size()) < k) {
        const int r = rng.UniformInt(0, n - 1);
        if (std::find(rows.begin(), rows.end(), r) == rows.end()) rows.push_back(r);
      }
      std::vector<int> sources;
      if (k == 1) {
        const int s = rng.UniformInt(0, n - 1);
        if (s == rows[0]) continue;
        sources.push_back(s);
      } else {
        for (int a = 0; a < k; ++a) sources.push_back(rows[(a + 1) % k]);
      }
      bool far = true;
      for (int a = 0; a < k; ++a) {
        far = far && (cones[rows[a]].pixel - cones[sources[a]].pixel).norm() > kMinShiftPx;
      }
      if (!far) continue;
      for (int a = 0; a < k; ++a) {
        cones[rows[a]].pixel_of = sources[a];
        cones[rows[a]].written = cones[sources[a]].clicked;
      }
      done = true;
    }
    if (!done) {
      return absl::FailedPreconditionError(
          "simulator: could not find cones far enough apart in the image for the wrong "
          "associations");
    }
  }
  return cones;
}

struct ControlPointTruth {
  std::string id;
  Vector3d p_enu = Vector3d::Zero();
  Vector3d p_lidar = Vector3d::Zero();  // exact
  Vector3d measured_lidar = Vector3d::Zero();
  Vector3d measured_enu = Vector3d::Zero();
};

absl::StatusOr<std::vector<ControlPointTruth>> PlaceControlPoints(const World& world,
                                                                  const SimulatorOptions& options) {
  Rng rng(options.seed, kControlStream);
  const int n = options.num_control_points;
  const Vector2d centre = world.ground.roads[0].centre;
  const Isometry3d T_lidar_enu = world.T_enu_lidar.inverse();
  const double max_range = std::min(80.0, options.lidar_max_range_m);
  std::vector<ControlPointTruth> points;
  for (int k = 0; k < n; ++k) {
    bool placed = false;
    for (int attempt = 0; attempt < 5000 && !placed; ++attempt) {
      // Spread around the crossing: one per angular sector.
      const double angle = 2 * kPi * (k + rng.Uniform(0.1, 0.9)) / n;
      const Vector2d xy = centre + rng.Uniform(8, 45) * Heading(angle);
      // Surveyors mark paint corners and kerbs: prefer paved ground.
      if (attempt < 2500 && world.ground.Classify(xy) == Surface::kOffRoad) continue;
      const Vector3d p(xy.x(), xy.y(), world.ground.Z(xy));
      const Vector3d p_lidar = T_lidar_enu * p;
      if (p_lidar.norm() < 8 || p_lidar.norm() > max_range || !InLidarFov(world, p_lidar)) {
        continue;
      }
      bool separated = true;
      for (const ControlPointTruth& c : points) separated = separated && (c.p_enu - p).norm() > 3;
      if (!separated || !SeesGroundPoint(world, world.LidarOrigin(), p)) continue;
      ControlPointTruth c;
      c.id = absl::StrFormat("gcp-%d", k + 1);
      c.p_enu = p;
      c.p_lidar = p_lidar;
      points.push_back(c);
      placed = true;
    }
    if (!placed) {
      return absl::FailedPreconditionError(absl::StrFormat(
          "simulator: could place only %d of %d control points in the LiDAR's view", k, n));
    }
  }
  const double sigma_h = options.survey_noise_m, sigma_v = 1.5 * options.survey_noise_m;
  for (ControlPointTruth& c : points) {
    c.measured_lidar = c.p_lidar + options.control_point_lidar_noise_m *
                                       Vector3d(rng.Normal(), rng.Normal(), rng.Normal());
    c.measured_enu =
        c.p_enu + Vector3d(sigma_h * rng.Normal(), sigma_h * rng.Normal(), sigma_v * rng.Normal());
  }
  return points;
}

struct QueryTruth {
  std::string id;
  Vector2d pixel = Vector2d::Zero();
  Vector3d p_enu = Vector3d::Zero();
  Vector3d p_lidar = Vector3d::Zero();
  double camera_range_m = 0;
  Surface surface = Surface::kCarriageway;
  int lidar_points_1m = 0;
};

std::vector<QueryTruth> PlaceQueries(const World& world, const SimulatorOptions& options) {
  Rng rng(options.seed, kQueryStream);
  constexpr double kMinRange = 5, kMaxRange = 100;
  const double min_visible =
      std::clamp(MinVisibleGroundRange(world, options.seed), kMinRange, 50.0);
  const int n = options.num_queries;
  const Isometry3d T_camera_enu = world.T_enu_camera.inverse();
  const Isometry3d T_lidar_enu = world.T_enu_lidar.inverse();
  std::vector<QueryTruth> queries;
  for (int i = 0; i < n; ++i) {
    // Sidewalk queries spread evenly through the list.
    const double f = options.sidewalk_query_fraction;
    const bool sidewalk = std::floor((i + 1) * f) > std::floor(i * f);
    for (int attempt = 0; attempt < 3000; ++attempt) {
      // Uniform in camera range, so that every range bin of the benchmark gets its share.
      const double u = attempt < 1500 ? (i + rng.Uniform()) / n : rng.Uniform();
      const std::optional<Vector2d> xy =
          SampleFromCamera(world, rng, min_visible + (kMaxRange - min_visible) * u);
      if (!xy) continue;
      const double m = world.ground.EdgeDistance(*xy);
      // Keep 5 cm off the kerb line, where the height is ambiguous.
      if (sidewalk ? (m < 0.05 || m > world.ground.sidewalk_m) : m > -0.05) continue;
      const Vector3d p(xy->x(), xy->y(), world.ground.Z(*xy));
      const Vector3d p_camera = T_camera_enu * p;
      const Vector3d p_lidar = T_lidar_enu * p;
      if (p_camera.norm() < kMinRange || p_camera.norm() > kMaxRange ||
          p_lidar.norm() < kMinRange || p_lidar.norm() > kMaxRange) {
        continue;
      }
      const std::optional<Vector2d> px = Project(world.lens, p_camera);
      if (!px || !InImage(world.lens, *px, 1)) continue;
      if (!SeesGroundPoint(world, world.CameraOrigin(), p)) continue;
      QueryTruth q;
      q.id = absl::StrFormat("q%04d", i + 1);
      q.pixel = *px;
      q.p_enu = p;
      q.p_lidar = p_lidar;
      q.camera_range_m = p_camera.norm();
      q.surface = sidewalk ? Surface::kSidewalk : Surface::kCarriageway;
      queries.push_back(q);
      break;
    }
  }
  return queries;
}

struct BoardView {
  Vector3d rvec = Vector3d::Zero();  // board -> camera, OpenCV's convention
  Vector3d tvec = Vector3d::Zero();
  std::vector<Vector2d> corners;  // row-major board order, with noise
};

constexpr int kBoardCols = 9, kBoardRows = 6;
constexpr double kBoardSquareM = 0.1;

absl::StatusOr<std::vector<BoardView>> SimulateCheckerboard(const World& world,
                                                            const SimulatorOptions& options) {
  Rng rng(options.seed, kBoardStream);
  std::vector<BoardView> views;
  const Vector3d board_centre((kBoardCols - 1) * kBoardSquareM / 2,
                              (kBoardRows - 1) * kBoardSquareM / 2, 0);
  for (int attempt = 0;
       attempt < 20000 && static_cast<int>(views.size()) < options.checkerboard_views; ++attempt) {
    const double distance = rng.Uniform(1.5, 4);
    const Vector3d centre =
        distance * Vector3d(rng.Uniform(-1.1, 1.1), rng.Uniform(-0.7, 0.7), 1).normalized();
    // Tilted up to 40 degrees about the image axes and rolled up to 25: the variety of views that
    // makes Zhang's method well conditioned.
    const Matrix3d R = RotZ(rng.Uniform(-25, 25) * kDeg) * RotX(rng.Uniform(-40, 40) * kDeg) *
                       RotY(rng.Uniform(-40, 40) * kDeg);
    const Vector3d t = centre - R * board_centre;
    BoardView view;
    bool inside = true;
    for (int r = 0; r < kBoardRows && inside; ++r) {
      for (int c = 0; c < kBoardCols && inside; ++c) {
        const Vector3d p = R * Vector3d(c * kBoardSquareM, r * kBoardSquareM, 0) + t;
        const std::optional<Vector2d> px = Project(world.lens, p);
        inside = px && InImage(world.lens, *px, 10) &&
                 Vector2d(p.x() / p.z(), p.y() / p.z()).norm() < 0.97 * world.lens.max_radius;
        if (inside) view.corners.push_back(*px);
      }
    }
    if (!inside) continue;
    for (Vector2d& px : view.corners) {
      px += options.checkerboard_noise_px * Vector2d(rng.Normal(), rng.Normal());
    }
    const Eigen::AngleAxisd aa(R);
    view.rvec = aa.angle() * aa.axis();
    view.tvec = t;
    views.push_back(std::move(view));
  }
  if (static_cast<int>(views.size()) < options.checkerboard_views) {
    return absl::FailedPreconditionError("simulator: could not fit the checkerboard views");
  }
  return views;
}

// ----------------------------------------------------------------------------------------------
// Writers.

std::string Num(double v, int decimals) { return absl::StrFormat("%.*f", decimals, v); }

std::string MatrixRows(const Eigen::Matrix4d& m) {
  std::vector<std::string> rows;
  for (int r = 0; r < 4; ++r) {
    rows.push_back(
        absl::StrFormat("[%.15g, %.15g, %.15g, %.15g]", m(r, 0), m(r, 1), m(r, 2), m(r, 3)));
  }
  return absl::StrCat("[", absl::StrJoin(rows, ", "), "]");
}

std::string PcdBinary(const PointCloud& cloud) {
  static_assert(std::endian::native == std::endian::little, "PCD binary is written as stored");
  static_assert(sizeof(PointXYZI) == 16);
  std::string out = absl::StrFormat(
      "# .PCD v0.7 - Point Cloud Data file format\n"
      "VERSION 0.7\n"
      "FIELDS x y z intensity\n"
      "SIZE 4 4 4 4\n"
      "TYPE F F F F\n"
      "COUNT 1 1 1 1\n"
      "WIDTH %d\n"
      "HEIGHT 1\n"
      "VIEWPOINT 0 0 0 1 0 0 0\n"
      "POINTS %d\n"
      "DATA binary\n",
      cloud.size(), cloud.size());
  const size_t header = out.size();
  out.resize(header + cloud.size() * sizeof(PointXYZI));
  if (!cloud.empty()) std::memcpy(out.data() + header, cloud.data(), cloud.size() * 16);
  return out;
}

cv::Mat CameraMatrix(const Lens& lens) {
  return (cv::Mat_<double>(3, 3) << lens.fx, 0, lens.cx, 0, lens.fy, lens.cy, 0, 0, 1);
}
cv::Mat Distortion(const Lens& lens) {
  return (cv::Mat_<double>(1, 5) << lens.k1, lens.k2, lens.p1, lens.p2, lens.k3);
}

// OpenCV FileStorage YAML, written to memory so that file errors are ours to report.
std::string IntrinsicsYaml(const Lens& lens) {
  cv::FileStorage fs("intrinsics.yaml", cv::FileStorage::WRITE | cv::FileStorage::MEMORY);
  fs << "image_width" << lens.width << "image_height" << lens.height;
  fs << "camera_matrix" << CameraMatrix(lens);
  fs << "distortion_coefficients" << Distortion(lens);
  return fs.releaseAndGetString();
}

std::string CornersYaml(const Lens& lens, const std::vector<BoardView>& views) {
  cv::Mat points(static_cast<int>(views.size()), kBoardCols * kBoardRows, CV_32FC2);
  for (int v = 0; v < points.rows; ++v) {
    for (int c = 0; c < points.cols; ++c) {
      points.at<cv::Vec2f>(v, c) = cv::Vec2f(static_cast<float>(views[v].corners[c].x()),
                                             static_cast<float>(views[v].corners[c].y()));
    }
  }
  cv::FileStorage fs("corners.yaml", cv::FileStorage::WRITE | cv::FileStorage::MEMORY);
  fs << "image_width" << lens.width << "image_height" << lens.height;
  fs << "image_points" << points;
  return fs.releaseAndGetString();
}

absl::Status WriteFile(const std::filesystem::path& path, const std::string& content,
                       int64_t* bytes) {
  std::error_code ec;
  std::filesystem::create_directories(path.parent_path(), ec);
  if (ec) {
    return absl::PermissionDeniedError(
        absl::StrCat("simulator: cannot create ", path.parent_path().string(), ": ", ec.message()));
  }
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(content.data(), static_cast<std::streamsize>(content.size()));
  out.close();
  if (!out) return absl::InternalError(absl::StrCat("simulator: cannot write ", path.string()));
  *bytes += static_cast<int64_t>(content.size());
  return absl::OkStatus();
}

struct Geo {
  GeographicLib::LocalCartesian local;
  GeodeticPoint ToWgs84(const Vector3d& enu) const {
    GeodeticPoint p;
    local.Reverse(enu.x(), enu.y(), enu.z(), p.lat_deg, p.lon_deg, p.alt_m);
    return p;
  }
};

absl::Status WriteSite(const SimulatorOptions& options, const std::string& out_dir,
                       SimulatedSiteSummary* summary) {
  if (absl::Status s = ValidateSimulatorOptions(options); !s.ok()) return s;
  absl::StatusOr<World> world_or = BuildWorld(options);
  if (!world_or.ok()) return world_or.status();
  const World& world = *world_or;
  const Geo geo{GeographicLib::LocalCartesian(options.origin.lat_deg, options.origin.lon_deg,
                                              options.origin.alt_m)};

  const Scan scan = SimulateScan(world, options);
  absl::StatusOr<std::vector<Cone>> cones = PlaceCones(world, options);
  if (!cones.ok()) return cones.status();
  absl::StatusOr<std::vector<ControlPointTruth>> gcps = PlaceControlPoints(world, options);
  if (!gcps.ok()) return gcps.status();
  std::vector<QueryTruth> queries = PlaceQueries(world, options);
  {
    const DensityGrid grid(scan.points_enu);
    for (QueryTruth& q : queries) q.lidar_points_1m = grid.CountNear(q.p_enu, 1.0, 0.3);
  }
  std::vector<BoardView> board_views;
  if (options.checkerboard_corners) {
    absl::StatusOr<std::vector<BoardView>> views = SimulateCheckerboard(world, options);
    if (!views.ok()) return views.status();
    board_views = std::move(*views);
  }

  const std::filesystem::path root(out_dir);
  const std::filesystem::path camera_dir = root / "cameras" / options.camera_id;
  const std::filesystem::path lidar_dir = root / "lidars" / options.lidar_id;
  const std::filesystem::path truth_dir = root / "ground_truth";
  int64_t bytes = 0;
  const auto write = [&](const std::filesystem::path& path, const std::string& content) {
    return WriteFile(path, content, &bytes);
  };

  // site.yaml
  {
    std::string s = "format: 1\n";
    absl::StrAppend(&s, "site_id: ", options.site_id, "\n");
    absl::StrAppend(&s, "name: Simulated intersection (seed ", options.seed, ")\n");
    absl::StrAppend(&s, "origin: {lat: ", Num(options.origin.lat_deg, 10),
                    ", lon: ", Num(options.origin.lon_deg, 10),
                    ", h: ", Num(options.origin.alt_m, 4), "}\n");
    absl::StrAppend(&s, "cameras:\n  - {id: ", options.camera_id, ", lidar: ", options.lidar_id,
                    "}\n");
    absl::StrAppend(&s, "lidars:\n  - {id: ", options.lidar_id, "}\n");
    if (absl::Status st = write(root / "site.yaml", s); !st.ok()) return st;
  }

  // Camera: one of intrinsics.yaml or checkerboard/, never both.
  std::error_code ec;
  if (options.checkerboard_corners) {
    std::filesystem::remove(camera_dir / "intrinsics.yaml", ec);
    if (absl::Status st = write(camera_dir / "checkerboard" / "board.yaml",
                                absl::StrFormat("{inner_corners: [%d, %d], square_size_m: %g}\n",
                                                kBoardCols, kBoardRows, kBoardSquareM));
        !st.ok()) {
      return st;
    }
    if (absl::Status st = write(camera_dir / "checkerboard" / "corners.yaml",
                                CornersYaml(world.lens, board_views));
        !st.ok()) {
      return st;
    }
  } else {
    std::filesystem::remove_all(camera_dir / "checkerboard", ec);
    if (absl::Status st = write(camera_dir / "intrinsics.yaml", IntrinsicsYaml(world.lens));
        !st.ok()) {
      return st;
    }
  }

  if (absl::Status st = write(lidar_dir / "road.pcd", PcdBinary(scan.cloud)); !st.ok()) return st;

  // Control points.
  {
    std::string s = "id,x,y,z,lat,lon,alt,sigma_h,sigma_v\n";
    std::string t = "id,x,y,z,lat,lon,alt,e,n,up\n";
    for (const ControlPointTruth& c : *gcps) {
      const GeodeticPoint w = geo.ToWgs84(c.measured_enu);
      absl::StrAppend(&s, c.id, ",", Num(c.measured_lidar.x(), 6), ",",
                      Num(c.measured_lidar.y(), 6), ",", Num(c.measured_lidar.z(), 6), ",",
                      Num(w.lat_deg, 12), ",", Num(w.lon_deg, 12), ",", Num(w.alt_m, 6), ",",
                      Num(options.survey_noise_m, 4), ",", Num(1.5 * options.survey_noise_m, 4),
                      "\n");
      const GeodeticPoint wt = geo.ToWgs84(c.p_enu);
      absl::StrAppend(&t, c.id, ",", Num(c.p_lidar.x(), 6), ",", Num(c.p_lidar.y(), 6), ",",
                      Num(c.p_lidar.z(), 6), ",", Num(wt.lat_deg, 12), ",", Num(wt.lon_deg, 12),
                      ",", Num(wt.alt_m, 6), ",", Num(c.p_enu.x(), 6), ",", Num(c.p_enu.y(), 6),
                      ",", Num(c.p_enu.z(), 6), "\n");
    }
    if (absl::Status st = write(lidar_dir / "control_points.csv", s); !st.ok()) return st;
    if (absl::Status st = write(truth_dir / "control_points_truth.csv", t); !st.ok()) return st;
  }

  // Cones.
  {
    std::string s = "id,x,y,z,u,v\n";
    std::string t = "id,x,y,z,u,v,wrong,pixel_of\n";
    for (const Cone& c : *cones) {
      absl::StrAppend(&s, c.id, ",", Num(c.measured.x(), 6), ",", Num(c.measured.y(), 6), ",",
                      Num(c.measured.z(), 6), ",", Num(c.written.x(), 6), ",",
                      Num(c.written.y(), 6), "\n");
      absl::StrAppend(&t, c.id, ",", Num(c.p_lidar.x(), 6), ",", Num(c.p_lidar.y(), 6), ",",
                      Num(c.p_lidar.z(), 6), ",", Num(c.pixel.x(), 6), ",", Num(c.pixel.y(), 6),
                      ",", c.pixel_of >= 0 ? 1 : 0, ",",
                      c.pixel_of >= 0 ? (*cones)[c.pixel_of].id : "", "\n");
    }
    const std::string pair = absl::StrCat(options.camera_id, "__", options.lidar_id);
    if (absl::Status st = write(root / "pairs" / pair / "cones.csv", s); !st.ok()) return st;
    if (absl::Status st = write(truth_dir / "cones_truth.csv", t); !st.ok()) return st;
  }

  // Queries.
  double range_min = kInf, range_max = 0;
  int sidewalk_queries = 0;
  {
    std::string s = "id,u,v\n";
    std::string t =
        "id,u,v,lat,lon,alt,x_lidar,y_lidar,z_lidar,range_m,surface,camera_range_m,e,n,up,"
        "lidar_points_1m\n";
    for (const QueryTruth& q : queries) {
      const GeodeticPoint w = geo.ToWgs84(q.p_enu);
      const double range = q.p_lidar.norm();
      range_min = std::min(range_min, range);
      range_max = std::max(range_max, range);
      if (q.surface == Surface::kSidewalk) ++sidewalk_queries;
      absl::StrAppend(&s, q.id, ",", Num(q.pixel.x(), 6), ",", Num(q.pixel.y(), 6), "\n");
      absl::StrAppend(&t, q.id, ",", Num(q.pixel.x(), 6), ",", Num(q.pixel.y(), 6), ",",
                      Num(w.lat_deg, 12), ",", Num(w.lon_deg, 12), ",", Num(w.alt_m, 6), ",",
                      Num(q.p_lidar.x(), 6), ",", Num(q.p_lidar.y(), 6), ",", Num(q.p_lidar.z(), 6),
                      ",", Num(range, 4), ",", std::string(SurfaceName(q.surface)), ",",
                      Num(q.camera_range_m, 4), ",", Num(q.p_enu.x(), 6), ",", Num(q.p_enu.y(), 6),
                      ",", Num(q.p_enu.z(), 6), ",", q.lidar_points_1m, "\n");
    }
    if (absl::Status st = write(root / "queries" / (options.camera_id + ".csv"), s); !st.ok()) {
      return st;
    }
    if (absl::Status st = write(truth_dir / "queries_truth.csv", t); !st.ok()) return st;
  }
  if (queries.empty()) range_min = 0;

  const Eigen::Matrix4d T_camera_lidar =
      (world.T_enu_camera.inverse() * world.T_enu_lidar).matrix();
  const double camera_lidar_distance = (world.CameraOrigin() - world.LidarOrigin()).norm();
  double cone_min = kInf, cone_max = 0;
  std::vector<std::string> wrong_ids, wrong_sources;
  for (const Cone& c : *cones) {
    cone_min = std::min(cone_min, c.camera_range_m);
    cone_max = std::max(cone_max, c.camera_range_m);
    if (c.pixel_of >= 0) {
      wrong_ids.push_back(c.id);
      wrong_sources.push_back(absl::StrCat(c.id, ": ", (*cones)[c.pixel_of].id));
    }
  }

  // truth.yaml
  {
    const Lens& l = world.lens;
    const Ground& g = world.ground;
    std::string s = "# Ground truth of a simulated site. T_a_b maps frame b into frame a.\n";
    absl::StrAppend(&s, "format: 1\nsite_id: ", options.site_id, "\nseed: ", options.seed, "\n");
    if (options.cone_noise_seed != 0) {
      absl::StrAppend(&s, "cone_noise_seed: ", options.cone_noise_seed, "\n");
    }
    absl::StrAppend(&s, "origin: {lat: ", Num(options.origin.lat_deg, 10),
                    ", lon: ", Num(options.origin.lon_deg, 10),
                    ", h: ", Num(options.origin.alt_m, 4), "}\n");
    absl::StrAppend(&s, "camera_id: ", options.camera_id, "\nlidar_id: ", options.lidar_id, "\n");
    absl::StrAppend(&s, "T_camera_lidar: ", MatrixRows(T_camera_lidar), "\n");
    absl::StrAppend(&s, "T_enu_lidar: ", MatrixRows(world.T_enu_lidar.matrix()), "\n");
    absl::StrAppend(&s, "T_enu_camera: ", MatrixRows(world.T_enu_camera.matrix()), "\n");
    absl::StrAppend(&s, "intrinsics:\n  lens: ", std::string(LensPresetName(options.lens)), "\n");
    absl::StrAppend(&s, "  image_width: ", l.width, "\n  image_height: ", l.height, "\n");
    absl::StrAppend(
        &s, absl::StrFormat("  camera_matrix: [%.15g, 0, %.15g, 0, %.15g, %.15g, 0, 0, 1]\n", l.fx,
                            l.cx, l.fy, l.cy));
    absl::StrAppend(&s, absl::StrFormat("  distortion_coefficients: [%.15g, %.15g, %.15g, %.15g, "
                                        "%.15g]\n",
                                        l.k1, l.k2, l.p1, l.p2, l.k3));
    absl::StrAppend(&s, "  max_undistorted_radius: ",
                    std::isfinite(l.max_radius) ? absl::StrFormat("%.9g", l.max_radius) : ".inf",
                    "\n");
    absl::StrAppend(&s, "wrong_cone_associations: [", absl::StrJoin(wrong_ids, ", "), "]\n");
    absl::StrAppend(&s, "wrong_cone_pixel_sources: {", absl::StrJoin(wrong_sources, ", "), "}\n");
    absl::StrAppend(&s, "noise: {cone_pixel_px: ", options.cone_pixel_noise_px,
                    ", cone_lidar_m: ", options.cone_lidar_noise_m,
                    ", lidar_range_m: ", options.lidar_range_noise_m,
                    ", survey_h_m: ", options.survey_noise_m,
                    ", survey_v_m: ", 1.5 * options.survey_noise_m,
                    ", control_point_lidar_m: ", options.control_point_lidar_noise_m, "}\n");
    if (options.checkerboard_corners) {
      absl::StrAppend(&s, "checkerboard_views:\n");
      for (const BoardView& v : board_views) {
        absl::StrAppend(
            &s, absl::StrFormat("  - [%.12g, %.12g, %.12g, %.12g, %.12g, %.12g]\n", v.rvec.x(),
                                v.rvec.y(), v.rvec.z(), v.tvec.x(), v.tvec.y(), v.tvec.z()));
      }
    }
    absl::StrAppend(&s, "world:\n");
    absl::StrAppend(&s, absl::StrFormat("  intersection_centre_enu: [%.4f, %.4f]\n",
                                        g.roads[0].centre.x(), g.roads[0].centre.y()));
    absl::StrAppend(
        &s, absl::StrFormat("  road_heading_deg: [%.4f, %.4f]\n", g.roads[0].heading_rad / kDeg,
                            g.roads[1].heading_rad / kDeg));
    absl::StrAppend(&s, absl::StrFormat("  crossing_angle_deg: %.4f\n", world.crossing_angle_deg));
    absl::StrAppend(&s, absl::StrFormat("  road_width_m: [%.4f, %.4f]\n",
                                        2 * g.roads[0].half_width_m, 2 * g.roads[1].half_width_m));
    absl::StrAppend(&s, absl::StrFormat("  arm_length_m: %g\n", options.arm_length_m));
    absl::StrAppend(&s, absl::StrFormat("  grade: [%.6f, %.6f]\n", g.grade.x(), g.grade.y()));
    absl::StrAppend(&s, absl::StrFormat("  crown_slope: %.6f\n", g.crown_slope));
    if (g.curve_radius_m != 0) {
      absl::StrAppend(&s, absl::StrFormat("  vertical_curve_radius_m: %g\n", g.curve_radius_m));
    }
    absl::StrAppend(&s, absl::StrFormat("  kerb_height_m: %.4f\n", g.kerb_m));
    absl::StrAppend(&s, absl::StrFormat("  sidewalk_width_m: %.4f\n", g.sidewalk_m));
    absl::StrAppend(&s, absl::StrFormat("  camera_height_m: %.4f\n", world.camera_height_m));
    absl::StrAppend(&s, absl::StrFormat("  camera_pitch_deg: %.4f\n", world.camera_pitch_deg));
    absl::StrAppend(&s, absl::StrFormat("  lidar_height_m: %.4f\n", world.lidar_height_m));
    absl::StrAppend(&s, absl::StrFormat("  lidar_pitch_deg: %.4f\n", world.lidar_pitch_deg));
    absl::StrAppend(&s,
                    absl::StrFormat("  camera_lidar_distance_m: %.4f\n", camera_lidar_distance));
    absl::StrAppend(&s, "  vehicles: ", world.num_vehicles, "\n  poles: ", world.cylinders.size(),
                    "\n  bushes: ", world.boxes.size() - world.num_vehicles, "\n");
    absl::StrAppend(&s, "  lidar_points: ", scan.cloud.size(), "\n");
    absl::StrAppend(&s, "  queries: ", queries.size(), "\n");
    absl::StrAppend(&s, "  lidar_pattern: ", std::string(LidarPatternName(options.lidar_pattern)),
                    "\n");
    std::vector<std::string> el;
    for (double e : world.beam_elevations_rad) el.push_back(absl::StrFormat("%.4f", e / kDeg));
    absl::StrAppend(&s, "  lidar_beam_elevations_deg: [", absl::StrJoin(el, ", "), "]\n");
    if (absl::Status st = write(truth_dir / "truth.yaml", s); !st.ok()) return st;
  }

  if (summary != nullptr) {
    SimulatedSiteSummary& out = *summary;
    out.camera_height_m = world.camera_height_m;
    out.lidar_height_m = world.lidar_height_m;
    out.camera_pitch_deg = world.camera_pitch_deg;
    out.lidar_pitch_deg = world.lidar_pitch_deg;
    out.camera_lidar_distance_m = camera_lidar_distance;
    out.crossing_angle_deg = world.crossing_angle_deg;
    out.road_width_a_m = 2 * world.ground.roads[0].half_width_m;
    out.road_width_b_m = 2 * world.ground.roads[1].half_width_m;
    out.kerb_height_m = world.ground.kerb_m;
    out.lidar_points = static_cast<int64_t>(scan.cloud.size());
    out.cones = static_cast<int>(cones->size());
    out.wrong_associations = static_cast<int>(wrong_ids.size());
    out.control_points = static_cast<int>(gcps->size());
    out.queries = static_cast<int>(queries.size());
    out.sidewalk_queries = sidewalk_queries;
    out.query_range_min_m = range_min;
    out.query_range_max_m = range_max;
    out.cone_camera_range_min_m = cone_min;
    out.cone_camera_range_max_m = cone_max;
    out.bytes_written = bytes;
  }
  return absl::OkStatus();
}

}  // namespace

std::string_view LensPresetName(LensPreset lens) {
  switch (lens) {
    case LensPreset::kWide:
      return "wide";
    case LensPreset::kTumTraf8mm:
      return "tumtraf8mm";
    case LensPreset::kPinhole:
      return "pinhole";
  }
  return "wide";
}

std::string_view LidarPatternName(LidarPattern pattern) {
  return pattern == LidarPattern::kNonRepetitive ? "non_repetitive" : "spinning";
}

absl::StatusOr<LidarPattern> ParseLidarPattern(std::string_view name) {
  for (LidarPattern p : {LidarPattern::kSpinning, LidarPattern::kNonRepetitive}) {
    if (name == LidarPatternName(p)) return p;
  }
  return absl::InvalidArgumentError(
      absl::StrCat("unknown LiDAR pattern '", std::string(name), "' (spinning, non_repetitive)"));
}

absl::StatusOr<LensPreset> ParseLensPreset(std::string_view name) {
  for (LensPreset lens : {LensPreset::kWide, LensPreset::kTumTraf8mm, LensPreset::kPinhole}) {
    if (name == LensPresetName(lens)) return lens;
  }
  return absl::InvalidArgumentError(
      absl::StrCat("unknown lens '", std::string(name), "' (wide, tumtraf8mm, pinhole)"));
}

absl::Status ValidateSimulatorOptions(const SimulatorOptions& o) {
  const auto bad = [](const std::string& what) {
    return absl::InvalidArgumentError(absl::StrCat("simulator options: ", what));
  };
  static const std::regex kIdPattern("[a-z0-9][a-z0-9_-]{0,62}");
  if (!std::regex_match(o.site_id, kIdPattern)) {
    return bad(absl::StrCat("site_id '", o.site_id, "' must match [a-z0-9][a-z0-9_-]{0,62}"));
  }
  for (const std::string* id : {&o.camera_id, &o.lidar_id}) {
    if (!std::regex_match(*id, kIdPattern)) {
      return bad(absl::StrCat("sensor id '", *id, "' must match [a-z0-9][a-z0-9_-]{0,62}"));
    }
  }
  if (o.camera_id == o.lidar_id) return bad("camera_id and lidar_id must differ");
  if (!std::isfinite(o.origin.lat_deg) || std::abs(o.origin.lat_deg) > 89 ||
      !std::isfinite(o.origin.lon_deg) || std::abs(o.origin.lon_deg) > 180 ||
      !std::isfinite(o.origin.alt_m) || std::abs(o.origin.alt_m) > 10000) {
    return bad("origin must be a finite point with |lat| <= 89, |lon| <= 180, |h| <= 10 km");
  }
  if (o.image_width_px < 320 || o.image_width_px > 8192 || o.image_height_px < 240 ||
      o.image_height_px > 8192) {
    return bad("image size must be 320..8192 x 240..8192 pixels");
  }
  if (o.lidar_beams < 8 || o.lidar_beams > 256) return bad("lidar_beams must be 8..256");
  if (o.lidar_frames < 1 || o.lidar_frames > 10) return bad("lidar_frames must be 1..10");
  const auto noise_ok = [](double v, double max) { return std::isfinite(v) && v >= 0 && v <= max; };
  if (!noise_ok(o.lidar_range_noise_m, 0.5)) return bad("lidar_range_noise_m must be 0..0.5");
  if (!std::isfinite(o.lidar_max_range_m) || o.lidar_max_range_m < 60 ||
      o.lidar_max_range_m > 500) {
    return bad("lidar_max_range_m must be 60..500");
  }
  if (!std::isfinite(o.arm_length_m) || o.arm_length_m < 40 || o.arm_length_m > 500) {
    return bad("arm_length_m must be 40..500");
  }
  if (!std::isfinite(o.vertical_curve_radius_m) ||
      (o.vertical_curve_radius_m != 0 && std::abs(o.vertical_curve_radius_m) < 1000)) {
    return bad("vertical_curve_radius_m must be 0 or at least 1000 in magnitude");
  }
  if (o.num_cones < 6 || o.num_cones > 200) return bad("num_cones must be 6..200");
  if (!noise_ok(o.cone_pixel_noise_px, 20)) return bad("cone_pixel_noise_px must be 0..20");
  if (!noise_ok(o.cone_lidar_noise_m, 0.5)) return bad("cone_lidar_noise_m must be 0..0.5");
  if (o.wrong_associations < 0 || 2 * o.wrong_associations > o.num_cones) {
    return bad("wrong_associations must be 0..num_cones/2");
  }
  if (o.num_control_points < 4 || o.num_control_points > 100) {
    return bad("num_control_points must be 4..100");
  }
  if (!noise_ok(o.survey_noise_m, 1)) return bad("survey_noise_m must be 0..1");
  if (!noise_ok(o.control_point_lidar_noise_m, 1)) {
    return bad("control_point_lidar_noise_m must be 0..1");
  }
  if (o.num_queries < 0 || o.num_queries > 100000) return bad("num_queries must be 0..100000");
  if (!std::isfinite(o.sidewalk_query_fraction) || o.sidewalk_query_fraction < 0 ||
      o.sidewalk_query_fraction > 1) {
    return bad("sidewalk_query_fraction must be 0..1");
  }
  if (o.num_vehicles < 0 || o.num_vehicles > 40) return bad("num_vehicles must be 0..40");
  if (o.num_bushes < 0 || o.num_bushes > 40) return bad("num_bushes must be 0..40");
  if (o.checkerboard_views < 3 || o.checkerboard_views > 100) {
    return bad("checkerboard_views must be 3..100");
  }
  if (!noise_ok(o.checkerboard_noise_px, 5)) return bad("checkerboard_noise_px must be 0..5");
  const auto override_ok = [](double v, double lo, double hi) {
    return v == 0 || (std::isfinite(v) && v >= lo && v <= hi);
  };
  if (!override_ok(o.camera_height_m, 2, 30)) return bad("camera_height_m must be 0 or 2..30");
  if (!override_ok(o.camera_pitch_deg, 1, 60)) return bad("camera_pitch_deg must be 0 or 1..60");
  if (!override_ok(o.lidar_height_m, 2, 30)) return bad("lidar_height_m must be 0 or 2..30");
  return CheckLensMonotonicInImage(NominalLens(o.lens, o.image_width_px, o.image_height_px));
}

absl::Status WriteSimulatedSite(const SimulatorOptions& options, const std::string& out_dir,
                                SimulatedSiteSummary* summary) {
  // OpenCV and GeographicLib report errors by exceptions; none may escape.
  try {
    return WriteSite(options, out_dir, summary);
  } catch (const std::exception& e) {
    return absl::InternalError(absl::StrCat("simulator: ", e.what()));
  }
}

absl::StatusOr<std::vector<SimulatedGroundPoint>> SimulatedGround(
    const SimulatorOptions& options, const std::vector<Eigen::Vector2d>& east_north_m) {
  if (absl::Status s = ValidateSimulatorOptions(options); !s.ok()) return s;
  try {
    absl::StatusOr<World> world = BuildWorld(options);
    if (!world.ok()) return world.status();
    std::vector<SimulatedGroundPoint> out;
    out.reserve(east_north_m.size());
    for (const Vector2d& p : east_north_m) {
      out.push_back(SimulatedGroundPoint{world->ground.Z(p),
                                         std::string(SurfaceName(world->ground.Classify(p)))});
    }
    return out;
  } catch (const std::exception& e) {
    return absl::InternalError(absl::StrCat("simulator: ", e.what()));
  }
}

absl::StatusOr<SimulatedGroundBound> SimulatedGroundSlopeBound(const SimulatorOptions& options) {
  if (absl::Status s = ValidateSimulatorOptions(options); !s.ok()) return s;
  try {
    absl::StatusOr<World> world = BuildWorld(options);
    if (!world.ok()) return world.status();
    SimulatedGroundBound out;
    out.slope_bound = world->ground.slope_bound;
    out.kerb_m = world->ground.kerb_m;
    out.centre_en_m = world->ground.roads[0].centre;
    // Where BuildWorld's bound holds: the sensors stand within an arm of the centre and a ray
    // reaches as far as the LiDAR's range.
    out.radius_m = options.arm_length_m + options.lidar_max_range_m;
    return out;
  } catch (const std::exception& e) {
    return absl::InternalError(absl::StrCat("simulator: ", e.what()));
  }
}

}  // namespace roadcalib
