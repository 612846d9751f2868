// The accuracy benchmark (issue: digital twin): runs the service's whole chain on simulated sites
// for each mapper method and for paper mode, and prints the paper's Table 1 columns (mean, max,
// min, std of the horizontal pixel -> WGS84 error), the reprojection error, the error by range
// band, and writes a plot of error against distance from the LiDAR (the paper's Fig. 7) as SVG.
//
// The chain runs through the real gRPC service (in process, on a loopback port) and the same
// client code as the CLI. One site (--holdout_seeds) is kept aside: no parameter was tuned on it,
// and it is reported separately.
#include <grpcpp/grpcpp.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <limits>
#include <map>
#include <sstream>

#include "absl/flags/flag.h"
#include "absl/flags/usage.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "client/bundle.h"
#include "client/cli.h"
#include "client/client.h"
#include "client/csv.h"
#include "core/command_line.h"
#include "core/geodesy.h"
#include "core/simulator.h"
#include "server/registry.h"
#include "server/service.h"
#include "tests/bench/bench_util.h"

ABSL_FLAG(std::string, seeds, "1,2,3", "Simulated sites (seeds) of the main table.");
ABSL_FLAG(std::string, holdout_seeds, "101", "Sites kept aside (no tuning), reported separately.");
ABSL_FLAG(
    std::string, configs,
    "raycast,random_forest,decision_tree,paper_rf,paper_dt,paper_raycast,paper_rf_epnp",
    "Configurations: raycast, random_forest, decision_tree (project mode); paper_rf, "
    "paper_dt (the paper's chain: EPnP+LM, 12-parameter fit, spherical ENU, RF/DT); "
    "paper_raycast (paper mode with the exact mapper); paper_rf_epnp (paper_rf with EPnP "
    "unrefined); raycast_quadric (raycast on quadric patches); raycast_planes (raycast with the "
    "surface's planes only between rings: no ring interpolation); raycast_no_minor (raycast "
    "without the minor levels).");
ABSL_FLAG(std::string, svg, "", "Write the error-vs-distance plot here (SVG).");
ABSL_FLAG(std::string, markdown, "", "Also write the tables as Markdown here.");
ABSL_FLAG(std::string, samples_csv, "", "Also write one CSV line per query and config here.");
ABSL_FLAG(int, queries, 400, "Query pixels per site.");
ABSL_FLAG(uint64_t, fit_sampling_seed, 0,
          "FitRoad's RoadFitOptions.sampling_seed (0: the default): how much the figures depend "
          "on the plane fits' consensus samples.");
ABSL_FLAG(uint64_t, cone_noise_seed, 0,
          "Simulator's cone_noise_seed (0: the default): the same sites with another draw of the "
          "cones' noise, to average the figures over draws of the pose's error.");
const roadcalib::SimulatorOptions kSimDefaults;

// Sensors and setup other than the benchmark's default (the simulator's defaults), to check that
// nothing in the chain is tuned to one camera, LiDAR or cone count.
ABSL_FLAG(std::string, lens, "wide", "Simulator's lens preset: wide, tumtraf8mm, pinhole.");
ABSL_FLAG(int, image_width_px, kSimDefaults.image_width_px, "Simulated image width, pixels.");
ABSL_FLAG(int, image_height_px, kSimDefaults.image_height_px, "Simulated image height, pixels.");
ABSL_FLAG(int, lidar_beams, kSimDefaults.lidar_beams, "Simulated LiDAR's beams.");
ABSL_FLAG(std::string, lidar_pattern, "spinning",
          "Simulated LiDAR's scan pattern: spinning or non_repetitive (no rings).");
ABSL_FLAG(int, lidar_frames, kSimDefaults.lidar_frames,
          "Simulated LiDAR frames merged into the road scan.");
ABSL_FLAG(double, lidar_range_noise_m, kSimDefaults.lidar_range_noise_m,
          "Simulated LiDAR range noise (1 sigma), metres.");
ABSL_FLAG(int, num_cones, kSimDefaults.num_cones, "Calibrator cones per site.");
ABSL_FLAG(double, camera_height_m, 0,
          "Camera height above the road, metres (0: drawn from the seed, 6-9 m).");
ABSL_FLAG(double, camera_pitch_deg, 0,
          "Camera pitch below the horizon, degrees (0: drawn from the seed, 8-20).");
ABSL_FLAG(int, num_vehicles, kSimDefaults.num_vehicles,
          "Parked vehicles per site (their shadows hide road and kerbs).");
ABSL_FLAG(double, vertical_curve_radius_m, 0,
          "Vertical curve centred on the crossing, metres: > 0 a dome (crests), < 0 a bowl (sags) "
          "(0: planar grades; |R| >= 1000).");
ABSL_FLAG(bool, checkerboard_corners, false,
          "Give each site checkerboard corners instead of its exact intrinsics, so that the chain "
          "calibrates the camera by Zhang's method first.");
ABSL_FLAG(std::string, summary_row, "",
          "Also append one Markdown row named by this label to --summary_file: raycast against "
          "paper_rf on the main and the held-out sites (both configs must run).");
ABSL_FLAG(std::string, summary_file, "",
          "File that --summary_row appends to (with the table's header when it is new or empty).");
ABSL_FLAG(int, wrong_associations, 0,
          "Wrong cone associations per site. The paper's data was hand-cleaned, so the table that "
          "compares with it uses 0; the robust chain also copes with more.");

namespace {

using namespace roadcalib;  // NOLINT: a tool, not a library

struct Config {
  std::string name;
  v1::MapperMethod mapper;
  v1::Mode mode;
  v1::PnpMethod pnp = v1::PNP_METHOD_UNSPECIFIED;  // unspecified: from the mode
  bool quadric_patches = false;
  bool disable_ring_interpolation = false;
  bool disable_minor_levels = false;
};

struct Sample {
  double range_m;
  double error_m;
  double bound95_m;  // the service's 95% horizontal bound; 0: not estimated
  // Squared Mahalanobis distance of the ENU error under the service's horizontal covariance;
  // NaN where none is given.
  double mahalanobis2 = std::numeric_limits<double>::quiet_NaN();
};

// One line per query and config, for diagnosis (--samples_csv).
std::string* samples_csv = nullptr;

struct Result {
  std::vector<Sample> samples;
  int total = 0;
  std::vector<double> reproj_px;
  double seconds = 0;
};

// East and north (metres) of the second point from the first, in the first's local ENU frame.
Eigen::Vector2d HorizontalErrorEnu(double lat1, double lon1, double lat2, double lon2) {
  auto enu = EnuConverter::Create({lat1, lon1, 0}, EnuModel::kEllipsoid);
  return enu->ToEnu({lat2, lon2, 0}).head<2>();
}

// 95% quantile of the chi-square distribution with 2 degrees of freedom: -2 ln 0.05.
constexpr double kChi2Two95 = 5.991464547107979;

struct Stats {
  int n = 0;
  double mean = 0, max = 0, min = 0, std = 0, p95 = 0, median = 0;
};
Stats Summarize(std::vector<double> e) {
  Stats s;
  s.n = static_cast<int>(e.size());
  if (e.empty()) return s;
  std::sort(e.begin(), e.end());
  for (double v : e) s.mean += v;
  s.mean /= e.size();
  for (double v : e) s.std += (v - s.mean) * (v - s.mean);
  s.std = std::sqrt(s.std / e.size());
  s.min = e.front();
  s.max = e.back();
  s.median = e[e.size() / 2];
  s.p95 = e[std::min(e.size() - 1, static_cast<size_t>(std::ceil(0.95 * e.size())) - 1)];
  return s;
}

absl::Status RunSite(client::Client& client, const std::string& bundle_dir, const Config& cfg,
                     const std::string& site_id, Result* out) {
  absl::StatusOr<client::Bundle> bundle = client::ReadBundle(bundle_dir);
  if (!bundle.ok()) return bundle.status();
  bundle->site.set_site_id(site_id);
  client::CalibrateOptions opt;
  opt.mapper = cfg.mapper;
  opt.mode = cfg.mode;
  opt.pnp = cfg.pnp;
  opt.quadric_patches = cfg.quadric_patches;
  opt.disable_ring_interpolation = cfg.disable_ring_interpolation;
  opt.disable_minor_levels = cfg.disable_minor_levels;
  opt.fit_sampling_seed = absl::GetFlag(FLAGS_fit_sampling_seed);
  std::ostringstream log;
  const auto t0 = std::chrono::steady_clock::now();
  if (absl::Status s = client::CalibrateBundle(client, *bundle, opt, log); !s.ok()) return s;
  out->seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();

  v1::GetSiteRequest get;
  get.set_site_id(site_id);
  absl::StatusOr<v1::GetSiteResponse> site = client.GetSite(get);
  if (!site.ok()) return site.status();
  for (const v1::CurrentArtifact& a : site->artifacts()) {
    if (a.metadata().ref().kind() == v1::ARTIFACT_KIND_EXTRINSICS) {
      out->reproj_px.push_back(a.metadata().metrics().at("mean_reprojection_error_px"));
    }
  }
  absl::StatusOr<client::CsvTable> truth =
      client::CsvTable::Read(bundle_dir + "/ground_truth/queries_truth.csv");
  if (!truth.ok()) return truth.status();
  std::vector<client::QueryPixel> queries;
  for (size_t r = 0; r < truth->rows(); ++r) {
    queries.push_back({*truth->Str(r, "id"), *truth->Num(r, "u"), *truth->Num(r, "v")});
  }
  absl::StatusOr<std::vector<client::LocatedRow>> rows =
      client::LocatePixels(client, site_id, bundle->cameras[0].id, queries,
                           /*include_covariance=*/true);
  if (!rows.ok()) return rows.status();
  for (size_t r = 0; r < rows->size(); ++r) {
    ++out->total;
    const v1::Location& l = (*rows)[r].location;
    const bool ok = l.status() == v1::LOCATION_STATUS_OK;
    const Eigen::Vector2d err_enu =
        ok ? HorizontalErrorEnu(*truth->Num(r, "lat"), *truth->Num(r, "lon"), l.wgs84().lat_deg(),
                                l.wgs84().lon_deg())
           : Eigen::Vector2d::Zero();
    const double err = err_enu.norm();
    Sample sample{*truth->Num(r, "range_m"), err, l.horizontal_error_95_m()};
    if (ok && l.has_horizontal_covariance_enu()) {
      const v1::HorizontalCovariance& c = l.horizontal_covariance_enu();
      Eigen::Matrix2d cov;
      cov << c.east_east_m2(), c.east_north_m2(), c.east_north_m2(), c.north_north_m2();
      sample.mahalanobis2 = err_enu.dot(cov.ldlt().solve(err_enu));
    }
    if (samples_csv != nullptr) {
      const Eigen::Vector3d truth_lidar(*truth->Num(r, "x_lidar"), *truth->Num(r, "y_lidar"),
                                        *truth->Num(r, "z_lidar"));
      const Eigen::Vector3d got(l.point_lidar().x_m(), l.point_lidar().y_m(), l.point_lidar().z_m());
      absl::StrAppendFormat(
          samples_csv, "%s,%s,%s,%.3f,%s,%s,%s,%d,%.4f,%.4f,%.4f,%.4f,%.4f\n", cfg.name, site_id,
          *truth->Str(r, "id"), *truth->Num(r, "range_m"), *truth->Str(r, "surface"),
          *truth->Str(r, "lidar_points_1m"), v1::LocationStatus_Name(l.status()),
          l.extrapolated() ? 1 : 0, err, ok ? (got - truth_lidar).norm() : 0.0,
          ok ? got.z() - truth_lidar.z() : 0.0, l.horizontal_error_95_m(), sample.mahalanobis2);
    }
    if (!ok) continue;
    out->samples.push_back(sample);
  }
  return absl::OkStatus();
}

// The located pixels' horizontal errors of one config.
Stats ErrorStats(const Result& r) {
  std::vector<double> e;
  for (const Sample& s : r.samples) e.push_back(s.error_m);
  return Summarize(e);
}

// The 95% bound's check: positions with a bound, within it, more than 1 m off and outside it
// (no bound counts as outside), their bounds; with a covariance, within its 95% ellipse.
struct BoundCounts {
  int with = 0, within = 0, uncovered = 0, with_cov = 0, within_ellipse = 0;
  std::vector<double> bounds;
};
BoundCounts CountBounds(const Result& r) {
  BoundCounts b;
  for (const Sample& s : r.samples) {
    if (s.bound95_m > 0) {
      ++b.with;
      b.within += s.error_m <= s.bound95_m;
      b.bounds.push_back(s.bound95_m);
    }
    b.uncovered += s.error_m > 1.0 && !(s.error_m <= s.bound95_m);
    if (!std::isnan(s.mahalanobis2)) {
      ++b.with_cov;
      b.within_ellipse += s.mahalanobis2 <= kChi2Two95;
    }
  }
  return b;
}

std::string Tables(const std::vector<Config>& configs, const std::map<std::string, Result>& res,
                   const std::string& title) {
  std::string out = absl::StrFormat("### %s\n\n", title);
  out += "| config | located | mean m | max m | min m | std m | median m | p95 m | reproj px | "
         "chain s |\n|---|---|---|---|---|---|---|---|---|---|\n";
  for (const Config& c : configs) {
    const Result& r = res.at(c.name);
    const Stats st = ErrorStats(r);
    double reproj = 0;
    for (double v : r.reproj_px) reproj += v / r.reproj_px.size();
    absl::StrAppendFormat(&out, "| %s | %d/%d | %.3f | %.3f | %.3f | %.3f | %.3f | %.3f | %.2f | %.1f |\n",
                          c.name, st.n, r.total, st.mean, st.max, st.min, st.std, st.median,
                          st.p95, reproj, r.seconds);
  }
  // The uncertainty's check: the share of located pixels within their 95% bound, and the
  // positions more than 1 m off that no bound covers; and the share within the 95% ellipse of
  // the horizontal covariance the bound is taken from (the covariance's calibration, direction
  // included).
  out +=
      "\n95% horizontal bound (where the mapper estimates one): share of located pixels whose "
      "error is within it, median bound, the located pixels more than 1 m off that their "
      "bound does not cover, and the share within the 95% ellipse of the returned horizontal "
      "covariance:\n\n| config | within bound | median bound m | > 1 m, uncovered | within "
      "95% ellipse |\n|---|---|---|---|---|\n";
  for (const Config& c : configs) {
    const BoundCounts b = CountBounds(res.at(c.name));
    const std::string ellipse =
        b.with_cov == 0 ? std::string("-")
                        : absl::StrFormat("%.1f%% (%d/%d)", 100.0 * b.within_ellipse / b.with_cov,
                                          b.within_ellipse, b.with_cov);
    if (b.with == 0) {
      absl::StrAppendFormat(&out, "| %s | not estimated | - | %d | %s |\n", c.name, b.uncovered,
                            ellipse);
    } else {
      absl::StrAppendFormat(&out, "| %s | %.1f%% (%d/%d) | %.3f | %d | %s |\n", c.name,
                            100.0 * b.within / b.with, b.within, b.with, Summarize(b.bounds).median,
                            b.uncovered, ellipse);
    }
  }
  out += "\nMean (p95) horizontal error by range from the LiDAR, metres:\n\n| config |";
  const double edges[] = {0, 20, 40, 60, 80, 1e9};
  const char* labels[] = {"0-20", "20-40", "40-60", "60-80", "80+"};
  for (const char* l : labels) absl::StrAppend(&out, " ", l, " m |");
  out += "\n|---|---|---|---|---|---|\n";
  for (const Config& c : configs) {
    const Result& r = res.at(c.name);
    absl::StrAppend(&out, "| ", c.name, " |");
    for (int b = 0; b < 5; ++b) {
      std::vector<double> e;
      for (const Sample& s : r.samples) {
        if (s.range_m >= edges[b] && s.range_m < edges[b + 1]) e.push_back(s.error_m);
      }
      const Stats st = Summarize(e);
      if (st.n == 0) {
        out += " - |";
      } else {
        absl::StrAppendFormat(&out, " %.3f (%.3f) n=%d |", st.mean, st.p95, st.n);
      }
    }
    out += "\n";
  }
  return out + "\n";
}

std::string Svg(const std::vector<Config>& configs, const std::map<std::string, Result>& res) {
  const double W = 900, H = 500, L = 70, R = 170, T = 30, B = 50;
  double max_range = 100, max_err = 0.1;
  for (const auto& [name, r] : res) {
    for (const Sample& s : r.samples) {
      max_range = std::max(max_range, s.range_m);
      max_err = std::max(max_err, s.error_m);
    }
  }
  max_err = std::min(max_err, 2.0);
  const char* colors[] = {"#1f77b4", "#2ca02c", "#9467bd", "#d62728", "#ff7f0e", "#8c564b"};
  auto X = [&](double r) { return L + (W - L - R) * r / max_range; };
  auto Y = [&](double e) { return H - B - (H - T - B) * std::min(e, max_err) / max_err; };
  std::string s = absl::StrFormat(
      "<svg xmlns='http://www.w3.org/2000/svg' width='%.0f' height='%.0f' font-family='sans-serif' "
      "font-size='12'>\n<rect width='100%%' height='100%%' fill='white'/>\n",
      W, H);
  absl::StrAppendFormat(&s, "<line x1='%.0f' y1='%.0f' x2='%.0f' y2='%.0f' stroke='black'/>\n", L,
                        H - B, W - R, H - B);
  absl::StrAppendFormat(&s, "<line x1='%.0f' y1='%.0f' x2='%.0f' y2='%.0f' stroke='black'/>\n", L,
                        T, L, H - B);
  for (int i = 0; i <= 5; ++i) {
    const double r = max_range * i / 5, e = max_err * i / 5;
    absl::StrAppendFormat(&s, "<text x='%.1f' y='%.0f' text-anchor='middle'>%.0f</text>\n", X(r),
                          H - B + 18, r);
    absl::StrAppendFormat(&s, "<text x='%.0f' y='%.1f' text-anchor='end'>%.2f</text>\n", L - 6,
                          Y(e) + 4, e);
    absl::StrAppendFormat(&s, "<line x1='%.0f' y1='%.1f' x2='%.0f' y2='%.1f' stroke='#ddd'/>\n", L,
                          Y(e), W - R, Y(e));
  }
  absl::StrAppendFormat(&s,
                        "<text x='%.0f' y='%.0f' text-anchor='middle'>distance from the LiDAR "
                        "(m)</text>\n<text x='16' y='%.0f' transform='rotate(-90 16 %.0f)' "
                        "text-anchor='middle'>horizontal error (m)</text>\n",
                        (L + W - R) / 2, H - 10, (T + H - B) / 2, (T + H - B) / 2);
  for (size_t c = 0; c < configs.size(); ++c) {
    const char* col = colors[c % 6];
    for (const Sample& p : res.at(configs[c].name).samples) {
      absl::StrAppendFormat(&s, "<circle cx='%.1f' cy='%.1f' r='1.6' fill='%s' opacity='0.55'/>\n",
                            X(p.range_m), Y(p.error_m), col);
    }
    absl::StrAppendFormat(&s, "<rect x='%.0f' y='%.0f' width='10' height='10' fill='%s'/>\n",
                          W - R + 15, T + 20.0 * c, col);
    absl::StrAppendFormat(&s, "<text x='%.0f' y='%.0f'>%s</text>\n", W - R + 30,
                          T + 20.0 * c + 10, configs[c].name);
  }
  return s + "</svg>\n";
}

// The cells of one group of sites in a --summary_row: the ray cast's mean / p95, paper_rf's mean /
// p95, their ratios, the share of the ray cast's positions within their 95% bound and those more
// than 1 m off that it does not cover (kSummaryHeader).
constexpr char kSummaryHeader[] =
    "| variant | raycast mean / p95 m | paper_rf mean / p95 m | ratio | within bound | > 1 m "
    "uncovered | held-out raycast | held-out paper_rf | ratio | within bound | > 1 m uncovered "
    "|\n|---|---|---|---|---|---|---|---|---|---|---|\n";
std::string SummaryCells(const std::map<std::string, Result>& res) {
  const Stats ray = ErrorStats(res.at("raycast")), paper = ErrorStats(res.at("paper_rf"));
  const BoundCounts b = CountBounds(res.at("raycast"));
  return absl::StrFormat("%.3f / %.3f | %.3f / %.3f | %.2fx / %.2fx | %.1f%% | %d", ray.mean,
                         ray.p95, paper.mean, paper.p95, ray.mean / paper.mean, ray.p95 / paper.p95,
                         b.with == 0 ? 0.0 : 100.0 * b.within / b.with, b.uncovered);
}

std::vector<uint64_t> ParseSeeds(const std::string& s) {
  std::vector<uint64_t> out;
  for (absl::string_view p : absl::StrSplit(s, ',', absl::SkipEmpty())) {
    uint64_t v;
    if (absl::SimpleAtoi(p, &v)) out.push_back(v);
  }
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage("accuracy benchmark: the paper's Table 1 on simulated sites");
  roadcalib::ParseCommandLine(argc, argv);
  std::vector<Config> configs;
  for (absl::string_view name : absl::StrSplit(absl::GetFlag(FLAGS_configs), ',')) {
    if (name == "raycast") configs.push_back({"raycast", v1::MAPPER_METHOD_RAYCAST, v1::MODE_BEST});
    else if (name == "random_forest") configs.push_back({"random_forest", v1::MAPPER_METHOD_RANDOM_FOREST, v1::MODE_BEST});
    else if (name == "decision_tree") configs.push_back({"decision_tree", v1::MAPPER_METHOD_DECISION_TREE, v1::MODE_BEST});
    else if (name == "paper_rf") configs.push_back({"paper_rf", v1::MAPPER_METHOD_RANDOM_FOREST, v1::MODE_PAPER});
    else if (name == "paper_raycast") configs.push_back({"paper_raycast", v1::MAPPER_METHOD_RAYCAST, v1::MODE_PAPER});
    else if (name == "paper_dt") configs.push_back({"paper_dt", v1::MAPPER_METHOD_DECISION_TREE, v1::MODE_PAPER});
    else if (name == "raycast_planes")
      configs.push_back({"raycast_planes", v1::MAPPER_METHOD_RAYCAST, v1::MODE_BEST,
                         v1::PNP_METHOD_UNSPECIFIED, false, true});
    else if (name == "raycast_no_minor")
      configs.push_back({"raycast_no_minor", v1::MAPPER_METHOD_RAYCAST, v1::MODE_BEST,
                         v1::PNP_METHOD_UNSPECIFIED, false, false, true});
    else if (name == "raycast_quadric") configs.push_back({"raycast_quadric", v1::MAPPER_METHOD_RAYCAST, v1::MODE_BEST, v1::PNP_METHOD_UNSPECIFIED, true});
    else if (name == "paper_rf_epnp") configs.push_back({"paper_rf_epnp", v1::MAPPER_METHOD_RANDOM_FOREST, v1::MODE_PAPER, v1::PNP_METHOD_EPNP_ONLY});
    else {
      std::cerr << "unknown config " << name << "\n";
      return 2;
    }
  }
  if (absl::GetFlag(FLAGS_summary_row).empty() != absl::GetFlag(FLAGS_summary_file).empty()) {
    std::cerr << "--summary_row and --summary_file go together\n";
    return 2;
  }
  if (!absl::GetFlag(FLAGS_summary_row).empty()) {
    if (ParseSeeds(absl::GetFlag(FLAGS_seeds)).empty()) {
      std::cerr << "--summary_row needs --seeds\n";
      return 2;
    }
    const auto has = [&](const std::string& name) {
      return std::any_of(configs.begin(), configs.end(),
                         [&](const Config& c) { return c.name == name; });
    };
    if (!has("raycast") || !has("paper_rf")) {
      std::cerr << "--summary_row needs --configs with raycast and paper_rf\n";
      return 2;
    }
  }
  SimulatorOptions sim_base;
  sim_base.num_queries = absl::GetFlag(FLAGS_queries);
  sim_base.wrong_associations = absl::GetFlag(FLAGS_wrong_associations);
  sim_base.cone_noise_seed = absl::GetFlag(FLAGS_cone_noise_seed);
  sim_base.image_width_px = absl::GetFlag(FLAGS_image_width_px);
  sim_base.image_height_px = absl::GetFlag(FLAGS_image_height_px);
  sim_base.lidar_beams = absl::GetFlag(FLAGS_lidar_beams);
  sim_base.lidar_frames = absl::GetFlag(FLAGS_lidar_frames);
  sim_base.lidar_range_noise_m = absl::GetFlag(FLAGS_lidar_range_noise_m);
  sim_base.num_cones = absl::GetFlag(FLAGS_num_cones);
  sim_base.camera_height_m = absl::GetFlag(FLAGS_camera_height_m);
  sim_base.camera_pitch_deg = absl::GetFlag(FLAGS_camera_pitch_deg);
  sim_base.checkerboard_corners = absl::GetFlag(FLAGS_checkerboard_corners);
  sim_base.num_vehicles = absl::GetFlag(FLAGS_num_vehicles);
  sim_base.vertical_curve_radius_m = absl::GetFlag(FLAGS_vertical_curve_radius_m);
  const absl::StatusOr<LensPreset> lens = ParseLensPreset(absl::GetFlag(FLAGS_lens));
  const absl::StatusOr<LidarPattern> pattern =
      ParseLidarPattern(absl::GetFlag(FLAGS_lidar_pattern));
  absl::Status valid = lens.ok() ? pattern.status() : lens.status();
  if (valid.ok()) {
    sim_base.lens = *lens;
    sim_base.lidar_pattern = *pattern;
    valid = ValidateSimulatorOptions(sim_base);
  }
  if (!valid.ok()) {
    std::cerr << valid << "\n";
    return 2;
  }
  const std::string work = std::filesystem::temp_directory_path() / absl::StrCat("rc_accuracy_", getpid());
  std::filesystem::create_directories(work);
  const bench::RemoveOnExit remove_work(work);
  auto registry = server::Registry::Open(work + "/registry", true);
  if (!registry.ok()) {
    std::cerr << registry.status() << "\n";
    return 1;
  }
  server::ServiceOptions sopt;
  sopt.worker_threads = 2;
  server::CalibrationService service(registry->get(), sopt);
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
  builder.SetMaxReceiveMessageSize(1 << 30);
  builder.SetMaxSendMessageSize(1 << 30);
  builder.RegisterService(&service);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  client::ClientOptions copt;
  copt.target = absl::StrCat("127.0.0.1:", port);
  auto client = client::Client::Connect(copt);
  if (!client.ok() || !(*client)->WaitForReady(10).ok()) return 1;

  std::string samples;
  if (!absl::GetFlag(FLAGS_samples_csv).empty()) {
    samples =
        "config,site,id,range_m,surface,lidar_points_1m,status,extrapolated,error_m,"
        "lidar_error_m,dz_lidar_m,bound95_m,mahalanobis2\n";
    samples_csv = &samples;
  }
  std::string markdown;
  const auto t_start = std::chrono::steady_clock::now();
  std::map<std::string, Result> all_main, all_holdout;
  for (int part = 0; part < 2; ++part) {
    const std::vector<uint64_t> seeds =
        ParseSeeds(part == 0 ? absl::GetFlag(FLAGS_seeds) : absl::GetFlag(FLAGS_holdout_seeds));
    if (seeds.empty()) continue;
    std::map<std::string, Result> results;
    for (const Config& c : configs) results[c.name] = {};
    for (uint64_t seed : seeds) {
      SimulatorOptions sim = sim_base;
      sim.seed = seed;
      sim.site_id = absl::StrCat("sim-", seed);
      const std::string dir = absl::StrCat(work, "/site-", seed);
      if (absl::Status s = WriteSimulatedSite(sim, dir); !s.ok()) {
        std::cerr << "seed " << seed << ": " << s << "\n";
        return 1;
      }
      for (const Config& c : configs) {
        const std::string site_id = absl::StrCat("sim-", seed, "-", c.name);
        if (absl::Status s = RunSite(**client, dir, c, site_id, &results[c.name]); !s.ok()) {
          std::cerr << "seed " << seed << " " << c.name << ": " << s << "\n";
          return 1;
        }
        std::cerr << "seed " << seed << " " << c.name << " done\n";
      }
    }
    const std::string title =
        part == 0 ? absl::StrCat("Sites ", absl::GetFlag(FLAGS_seeds))
                  : absl::StrCat("Held-out site(s) ", absl::GetFlag(FLAGS_holdout_seeds),
                                 " (no parameter tuned on them)");
    markdown += Tables(configs, results, title);
    (part == 0 ? all_main : all_holdout) = results;
  }
  std::cout << markdown;
  const double total =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t_start).count();
  std::cout << absl::StrFormat("benchmark wall time %.1f s\n", total);
  if (const std::string svg = absl::GetFlag(FLAGS_svg); !svg.empty()) {
    std::ofstream(svg) << Svg(configs, all_main);
  }
  if (const std::string path = absl::GetFlag(FLAGS_samples_csv); !path.empty()) {
    std::ofstream(path) << samples;
  }
  if (const std::string md = absl::GetFlag(FLAGS_markdown); !md.empty()) {
    std::ofstream(md) << markdown;
  }
  if (const std::string label = absl::GetFlag(FLAGS_summary_row); !label.empty()) {
    // One row a run; the file's first run writes the header (kSummaryHeader's columns).
    std::string row = absl::StrCat(
        "| ", label, " | ", SummaryCells(all_main), " | ",
        all_holdout.empty() ? std::string("- | - | - | - | -") : SummaryCells(all_holdout),
        " |\n");
    std::cout << row;
    const std::string path = absl::GetFlag(FLAGS_summary_file);
    std::error_code ec;
    if (!std::filesystem::exists(path, ec) || std::filesystem::file_size(path, ec) == 0) {
      row = kSummaryHeader + row;
    }
    std::ofstream out(path, std::ios::app);
    out << row;
    if (!out.flush()) {
      std::cerr << path << ": cannot append the summary row\n";
      return 1;
    }
  }
  server->Shutdown();
  return 0;
}
