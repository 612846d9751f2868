#include "core/geodesy.h"

#include <gtest/gtest.h>
#include <yaml-cpp/yaml.h>

#include <GeographicLib/Geodesic.hpp>
#include <GeographicLib/LocalCartesian.hpp>
#include <GeographicLib/UTMUPS.hpp>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "absl/strings/match.h"

namespace roadcalib {
namespace {

constexpr double kDeg = M_PI / 180.0;
constexpr double kNan = std::numeric_limits<double>::quiet_NaN();

std::string DataPath(const std::string& relative) {
  const char* root = std::getenv("ROADCALIB_SOURCE_DIR");
  return std::string(root != nullptr ? root : ".") + "/tests/data/" + relative;
}

// A station of the TUM Traffic A9 test field: its published WGS84 and UTM (zone 32U) positions.
struct Station {
  std::string file;
  GeodeticPoint gps;
  double utm_east_m = 0;
  double utm_north_m = 0;
  std::string utm_zone;
};

// The TUM Traffic dev-kit calib files are JSON, which yaml-cpp parses (JSON is YAML 1.2 flow).
Station LoadStation(const std::string& file) {
  const YAML::Node root = YAML::LoadFile(DataPath("tumtraf-calib/" + file));
  Station s;
  s.file = file;
  s.gps.lat_deg = root["gps_position"]["latitude"].as<double>();
  s.gps.lon_deg = root["gps_position"]["longitude"].as<double>();
  s.gps.alt_m = root["gps_position"]["altitude"].as<double>();
  s.utm_east_m = root["utm_position"]["east"].as<double>();
  s.utm_north_m = root["utm_position"]["north"].as<double>();
  s.utm_zone = root["utm_position"]["zone"].as<std::string>();
  return s;
}

const std::vector<std::string>& StationFiles() {
  static const auto* files = new std::vector<std::string>{
      "s040_camera_basler_north_16mm.json", "s040_camera_basler_north_50mm.json",
      "s050_camera_basler_south_16mm.json", "s050_camera_basler_south_50mm.json"};
  return *files;
}

// A second, textbook implementation of geodetic -> ENU (ECEF via the prime-vertical radius, then
// the ENU rotation), written independently of GeographicLib from the WGS84 defining constants.
Eigen::Vector3d TextbookEcef(const GeodeticPoint& p) {
  const double a = 6378137.0;
  const double f = 1.0 / 298.257223563;
  const double e2 = f * (2 - f);
  const double phi = p.lat_deg * kDeg, lam = p.lon_deg * kDeg;
  const double n = a / std::sqrt(1 - e2 * std::sin(phi) * std::sin(phi));
  return {(n + p.alt_m) * std::cos(phi) * std::cos(lam),
          (n + p.alt_m) * std::cos(phi) * std::sin(lam), (n * (1 - e2) + p.alt_m) * std::sin(phi)};
}

Eigen::Vector3d TextbookEnu(const GeodeticPoint& origin, const GeodeticPoint& p) {
  const double phi = origin.lat_deg * kDeg, lam = origin.lon_deg * kDeg;
  Eigen::Matrix3d r;
  r << -std::sin(lam), std::cos(lam), 0,                                              //
      -std::sin(phi) * std::cos(lam), -std::sin(phi) * std::sin(lam), std::cos(phi),  //
      std::cos(phi) * std::cos(lam), std::cos(phi) * std::sin(lam), std::sin(phi);
  return r * (TextbookEcef(p) - TextbookEcef(origin));
}

EnuConverter MustCreate(const GeodeticPoint& origin, EnuModel model) {
  absl::StatusOr<EnuConverter> c = EnuConverter::Create(origin, model);
  EXPECT_TRUE(c.ok()) << c.status();
  return *c;
}

TEST(EnuConverterTest, RejectsBadOrigins) {
  struct Case {
    GeodeticPoint origin;
    EnuModel model;
    std::string field;
  };
  const std::vector<Case> cases = {
      {{kNan, 11, 500}, EnuModel::kEllipsoid, "origin.lat_deg"},
      {{48, kNan, 500}, EnuModel::kEllipsoid, "origin.lon_deg"},
      {{48, 11, std::numeric_limits<double>::infinity()}, EnuModel::kEllipsoid, "origin.alt_m"},
      {{90.5, 11, 500}, EnuModel::kEllipsoid, "origin.lat_deg"},
      {{-91, 11, 500}, EnuModel::kSphere, "origin.lat_deg"},
      // The spherical formula divides by cos(lat0).
      {{89.5, 11, 500}, EnuModel::kSphere, "origin.lat_deg"},
      {{48, 11, 500}, static_cast<EnuModel>(7), "model"},
  };
  for (const Case& c : cases) {
    absl::StatusOr<EnuConverter> conv = EnuConverter::Create(c.origin, c.model);
    ASSERT_FALSE(conv.ok()) << c.field;
    EXPECT_EQ(conv.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_TRUE(absl::StartsWith(conv.status().message(), c.field + ":")) << conv.status();
  }
  // The poles themselves are valid for the exact model.
  EXPECT_TRUE(EnuConverter::Create({90, 0, 0}, EnuModel::kEllipsoid).ok());
  EXPECT_TRUE(EnuConverter::Create({-90, 0, 0}, EnuModel::kEllipsoid).ok());
}

// The ellipsoid model against a second implementation and against GeographicLib::LocalCartesian
// (whose semantics it promises), for points up to 20 km and 2 km of height away.
TEST(EnuConverterTest, EllipsoidMatchesTextbookAndLocalCartesian) {
  const std::vector<GeodeticPoint> origins = {
      {48.237806, 11.637463, 542.864}, {30, -97, 150}, {-33.9, 151.2, 40}, {0, 179.9, 0}};
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> d(-0.18, 0.18);  // degrees, ~20 km
  std::uniform_real_distribution<double> dh(-500, 2000);
  double max_textbook_m = 0, max_lc_m = 0;
  for (const GeodeticPoint& o : origins) {
    const EnuConverter conv = MustCreate(o, EnuModel::kEllipsoid);
    const GeographicLib::LocalCartesian lc(o.lat_deg, o.lon_deg, o.alt_m);
    for (int i = 0; i < 200; ++i) {
      const GeodeticPoint p{o.lat_deg + d(rng), o.lon_deg + d(rng), o.alt_m + dh(rng)};
      const Eigen::Vector3d enu = conv.ToEnu(p);
      max_textbook_m = std::max(max_textbook_m, (enu - TextbookEnu(o, p)).norm());
      double x, y, z;
      lc.Forward(p.lat_deg, p.lon_deg, p.alt_m, x, y, z);
      max_lc_m = std::max(max_lc_m, (enu - Eigen::Vector3d(x, y, z)).norm());
    }
  }
  std::printf("ellipsoid ENU vs textbook: max %.3g m; vs LocalCartesian: max %.3g m\n",
              max_textbook_m, max_lc_m);
  EXPECT_LT(max_textbook_m, 1e-6);
  EXPECT_LT(max_lc_m, 1e-8);
}

// Validates that the published vectors are read right: GeographicLib's UTM reproduces every
// file's utm_position (which is given to 1 cm).
TEST(EnuConverterTest, TumTrafUtmPositionsMatchUtmOfGpsPositions) {
  double max_err_m = 0;
  for (const std::string& file : StationFiles()) {
    const Station s = LoadStation(file);
    int zone = 0;
    bool northp = false;
    double x = 0, y = 0;
    GeographicLib::UTMUPS::Forward(s.gps.lat_deg, s.gps.lon_deg, zone, northp, x, y);
    EXPECT_EQ(zone, 32) << file;
    EXPECT_TRUE(northp) << file;
    EXPECT_EQ(s.utm_zone, "32U") << file;
    const double err = std::hypot(x - s.utm_east_m, y - s.utm_north_m);
    EXPECT_LT(err, 0.01) << file;
    max_err_m = std::max(max_err_m, err);
  }
  std::printf("TUM Traffic: UTM(gps_position) vs published utm_position: max %.1f mm\n",
              max_err_m * 1e3);
}

// The ~470 m baseline between stations s040 and s050: the ENU distance and bearing from our
// converter against (1) GeographicLib's geodesic inverse and (2) the published UTM coordinates,
// turned into an ellipsoidal distance with UTM's point scale factor and into a true bearing with
// the meridian convergence. The ENU heights are set to 0 because geodesic and UTM distances live
// on the ellipsoid (at 541 m of height the ENU baseline is 541/6.37e6 = 85 ppm, 4 cm, longer).
TEST(EnuConverterTest, TumTrafBaselineAgreesWithGeodesicAndUtm) {
  const std::vector<std::pair<std::string, std::string>> pairs = {
      {"s040_camera_basler_north_16mm.json", "s050_camera_basler_south_16mm.json"},
      {"s040_camera_basler_north_50mm.json", "s050_camera_basler_south_50mm.json"},
      {"s050_camera_basler_south_16mm.json", "s040_camera_basler_north_50mm.json"}};
  const GeographicLib::Geodesic& geod = GeographicLib::Geodesic::WGS84();
  for (const auto& [file_a, file_b] : pairs) {
    const Station a = LoadStation(file_a), b = LoadStation(file_b);
    const GeodeticPoint a0{a.gps.lat_deg, a.gps.lon_deg, 0}, b0{b.gps.lat_deg, b.gps.lon_deg, 0};
    const Eigen::Vector3d enu = MustCreate(a0, EnuModel::kEllipsoid).ToEnu(b0);
    const double enu_dist_m = enu.head<2>().norm();
    const double enu_bearing_deg = std::atan2(enu.x(), enu.y()) / kDeg;

    double s12 = 0, azi1 = 0, azi2 = 0;
    geod.Inverse(a0.lat_deg, a0.lon_deg, b0.lat_deg, b0.lon_deg, s12, azi1, azi2);

    // UTM: grid distance / k (Simpson's rule along the line) and grid bearing + convergence.
    auto utm_k_gamma = [](double lat, double lon, double* k, double* gamma) {
      int zone;
      bool northp;
      double x, y;
      GeographicLib::UTMUPS::Forward(lat, lon, zone, northp, x, y, *gamma, *k);
    };
    double ka, kb, km, ga, gb, gm;
    utm_k_gamma(a0.lat_deg, a0.lon_deg, &ka, &ga);
    utm_k_gamma(b0.lat_deg, b0.lon_deg, &kb, &gb);
    utm_k_gamma((a0.lat_deg + b0.lat_deg) / 2, (a0.lon_deg + b0.lon_deg) / 2, &km, &gm);
    const double de = b.utm_east_m - a.utm_east_m, dn = b.utm_north_m - a.utm_north_m;
    const double utm_dist_m = std::hypot(de, dn) / ((ka + 4 * km + kb) / 6);
    const double utm_bearing_deg = std::atan2(de, dn) / kDeg + ga;

    const double vs_geodesic_mm = std::abs(enu_dist_m - s12) * 1e3;
    const double vs_geodesic_bearing_mm = std::abs(enu_bearing_deg - azi1) * kDeg * s12 * 1e3;
    const double vs_utm_mm = std::abs(enu_dist_m - utm_dist_m) * 1e3;
    const double vs_utm_bearing_mm = std::abs(enu_bearing_deg - utm_bearing_deg) * kDeg * s12 * 1e3;
    std::printf(
        "%s -> %s: ENU %.4f m @ %.6f deg; geodesic %.4f m @ %.6f deg (%.3f mm, %.3f mm across); "
        "UTM %.4f m @ %.6f deg (%.2f mm, %.2f mm across)\n",
        file_a.c_str(), file_b.c_str(), enu_dist_m, enu_bearing_deg, s12, azi1, vs_geodesic_mm,
        vs_geodesic_bearing_mm, utm_dist_m, utm_bearing_deg, vs_utm_mm, vs_utm_bearing_mm);
    // Against the geodesic the only difference is the tangent plane's curvature, ~s^3/(6 R^2).
    EXPECT_LT(vs_geodesic_mm, 0.1);
    EXPECT_LT(vs_geodesic_bearing_mm, 0.1);
    // Against the published UTM the limit is the data: UTM is given to 1 cm per coordinate and
    // each end is off by up to 6 mm (test above); measured 0.7-4 mm.
    EXPECT_LT(vs_utm_mm, 10);
    EXPECT_LT(vs_utm_bearing_mm, 10);

    // The up component at the real heights: the height difference minus the Earth's curvature
    // drop s^2 / (2 R) (R: the ellipsoid's radius of curvature along the line, to 1% here).
    const Eigen::Vector3d enu_h = MustCreate(a.gps, EnuModel::kEllipsoid).ToEnu(b.gps);
    const double drop_m = s12 * s12 / (2 * 6.38e6);
    EXPECT_NEAR(enu_h.z(), b.gps.alt_m - a.gps.alt_m - drop_m, 0.001 + 0.01 * drop_m);
  }
}

TEST(EnuConverterTest, RoundTripIsExact) {
  std::mt19937 rng(42);
  std::uniform_real_distribution<double> horiz(-5000, 5000), up(-300, 800);
  for (EnuModel model : {EnuModel::kEllipsoid, EnuModel::kSphere}) {
    for (const GeodeticPoint& o : std::vector<GeodeticPoint>{
             {48.2378, 11.6375, 542.9}, {30, 120, 10}, {-60, -179.99, 0}, {0, 0, -20}}) {
      const EnuConverter conv = MustCreate(o, model);
      double max_err_m = 0;
      for (int i = 0; i < 500; ++i) {
        const Eigen::Vector3d p(horiz(rng), horiz(rng), up(rng));
        const GeodeticPoint g = conv.ToWgs84(p);
        EXPECT_LE(std::abs(g.lon_deg), 180.0);
        max_err_m = std::max(max_err_m, (conv.ToEnu(g) - p).norm());
      }
      EXPECT_LT(max_err_m, 1e-6) << static_cast<int>(model) << " at " << o.lat_deg;
    }
  }
}

// The paper's spherical formula, checked on values worked by hand from it.
TEST(EnuConverterTest, SphereIsThePapersFormula) {
  const EnuConverter conv = MustCreate({60, 10, 100}, EnuModel::kSphere);
  const double arc_m = 6371000.0 * 1e-4 * kDeg;  // 1e-4 degree of great circle: 11.1195 m
  const Eigen::Vector3d enu = conv.ToEnu({60.0001, 10.0001, 103});
  EXPECT_NEAR(enu.x(), arc_m * 0.5, 1e-9);  // cos(60 deg) = 1/2
  EXPECT_NEAR(enu.y(), arc_m, 1e-9);
  EXPECT_NEAR(enu.z(), 3, 1e-12);
  // Across the antimeridian the longitude difference wraps.
  const EnuConverter dateline = MustCreate({0, 179.9999, 0}, EnuModel::kSphere);
  EXPECT_NEAR(dateline.ToEnu({0, -179.9999, 0}).x(), 2 * arc_m, 1e-6);
  EXPECT_NEAR(dateline.ToWgs84({2 * arc_m, 0, 0}).lon_deg, -179.9999, 1e-9);
}

// Design notes: a 6371 km sphere misplaces points by ~3 mm per metre at 30 degrees latitude.
// The truth is the ellipsoid (validated above); walk 100 m north and east on it and ask the
// sphere where the point is.
TEST(EnuConverterTest, SphereDriftsAboutThreeMillimetresPerMetreAt30Degrees) {
  const GeodeticPoint origin{30, 45, 0};
  const EnuConverter ellipsoid = MustCreate(origin, EnuModel::kEllipsoid);
  const EnuConverter sphere = MustCreate(origin, EnuModel::kSphere);
  for (const Eigen::Vector3d& p :
       {Eigen::Vector3d(0, 100, 0), Eigen::Vector3d(100, 0, 0), Eigen::Vector3d(100, 100, 0)}) {
    const double drift_m = (sphere.ToEnu(ellipsoid.ToWgs84(p)) - p).norm();
    std::printf("sphere drift at 30 deg, ENU (%.0f, %.0f): %.3f m\n", p.x(), p.y(), drift_m);
    EXPECT_GT(drift_m, 0.1);
    EXPECT_LT(drift_m, 0.5);
  }
}

// Copies share no mutable state: concurrent const use gives the same answers as serial use.
TEST(EnuConverterTest, ConcurrentUseOfACopyIsSafe) {
  const EnuConverter conv = MustCreate({48.2378, 11.6375, 542.9}, EnuModel::kEllipsoid);
  const GeodeticPoint p{48.2415, 11.6394, 540.6};
  const Eigen::Vector3d expected = conv.ToEnu(p);
  std::vector<std::thread> threads;
  std::vector<int> mismatches(4, 0);
  for (int t = 0; t < 4; ++t) {
    threads.emplace_back([&, t, copy = conv] {
      for (int i = 0; i < 20000; ++i) {
        const Eigen::Vector3d a = (t % 2 == 0 ? conv : copy).ToEnu(p);
        if (a != expected) ++mismatches[t];
      }
    });
  }
  for (std::thread& th : threads) th.join();
  for (int m : mismatches) EXPECT_EQ(m, 0);
}

// The Earth hides what lies beyond the horizon: a track at latitude and longitude 0, 0 seen from
// Munich, the antipode, a point 400 km off at ground level. What a roadside camera sees (the road
// 100 m off, a bridge 30 m up, a valley 1.1 km lower 20 km off) it does not, nor a track given at
// height 0 beside a site 1500 m up.
TEST(HiddenByTheEarthTest, BeyondTheHorizonOnly) {
  const GeodeticPoint camera{48.137, 11.575, 528};
  EXPECT_TRUE(HiddenByTheEarth(camera, {0, 0, 0}));
  EXPECT_TRUE(HiddenByTheEarth(camera, {-48.137, -168.425, 0}));
  EXPECT_TRUE(HiddenByTheEarth(camera, {48.137, 16.975, 520}));     // 400 km east
  EXPECT_FALSE(HiddenByTheEarth(camera, {48.1379, 11.5758, 520}));  // ~100 m
  EXPECT_FALSE(HiddenByTheEarth(camera, {48.1375, 11.5745, 550}));
  EXPECT_FALSE(HiddenByTheEarth(camera, {48.137, 11.844, -580}));  // 20 km east, 1.1 km lower
  EXPECT_FALSE(HiddenByTheEarth(camera, camera));
  EXPECT_FALSE(HiddenByTheEarth({46.8, 10.5, 1500}, {46.8005, 10.5005, 0}));
}

}  // namespace
}  // namespace roadcalib
