// Performance of locating pixels, each figure next to a peer measured in the same run.
//
// 1. In process, one thread: pixels per second for the pixel table, the ray cast, the random
//    forest and the decision tree on a simulated 1920 x 1080 site; peer: scikit-learn's
//    RandomForestRegressor.predict on the same training pairs and query pixels (run by
//    tests/bench/sklearn_peer.py with Debian's python3), and its training time against ours.
// 2. Over gRPC on loopback against the real server binary: single-pixel unary PixelToWGS84
//    latency (p50, p99) at 1 client and QPS at 1, 8 and 64 concurrent clients, batched calls of
//    1k and 100k pixels; peer: the same server's empty RPC (grpc.health.v1 Check) in the same run.
//
//   tests/bench/perf.sh            (builds, then runs this with --markdown
//   docs/performance-table.md)
#include <grpcpp/grpcpp.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iostream>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "client/bundle.h"
#include "client/cli.h"
#include "client/client.h"
#include "core/command_line.h"
#include "core/extrinsics.h"
#include "core/forest.h"
#include "core/intrinsics.h"
#include "core/mapper.h"
#include "core/pixel_table.h"
#include "core/pointcloud_io.h"
#include "core/road.h"
#include "core/simulator.h"
#include "grpc/health/v1/health.grpc.pb.h"
#include "roadcalib/v1/calibration.grpc.pb.h"
#include "server/convert.h"
#include "tests/bench/bench_util.h"
#include "tests/integration/server_process.h"

ABSL_FLAG(double, seconds, 3, "Duration of each gRPC load measurement.");
ABSL_FLAG(std::string, python, "/usr/bin/python3", "Interpreter with scikit-learn for the peer.");
ABSL_FLAG(std::string, markdown, "", "Also write the tables here.");
ABSL_FLAG(int, train_pairs, 200000, "Training pairs for the forest-vs-scikit-learn comparison.");
ABSL_FLAG(std::string, sections, "locate,grpc,steps,scale", "Which parts to run.");
ABSL_FLAG(int, hot_sites, 100, "Scale: calibrated sites queried to measure the server's RSS.");
ABSL_FLAG(int, registry_sites, 10000, "Scale: sites in the registry for ListSites paging.");

namespace roadcalib {
namespace {

using Clock = std::chrono::steady_clock;
double Seconds(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

std::string out_md;
void Line(const std::string& s) {
  std::cout << s << "\n";
  out_md += s + "\n";
}

struct Site {
  std::string dir;
  CameraIntrinsics intrinsics;
  MapperModel raycast;
  std::vector<Eigen::Vector2d> road_pixels;  // pixels the ray cast locates
  std::vector<Eigen::Vector3d> road_points;
};

absl::StatusOr<Site> MakeSite(const std::string& work) {
  Site s;
  s.dir = work + "/site";
  SimulatorOptions sim;
  sim.seed = 1;
  sim.site_id = "perf";
  sim.wrong_associations = 0;
  if (absl::Status st = WriteSimulatedSite(sim, s.dir); !st.ok()) return st;
  absl::StatusOr<client::Bundle> bundle = client::ReadBundle(s.dir);
  if (!bundle.ok()) return bundle.status();
  absl::StatusOr<CameraIntrinsics> intr =
      server::FromProto(*bundle->cameras[0].intrinsics, "intrinsics");
  if (!intr.ok()) return intr.status();
  s.intrinsics = *intr;
  const std::vector<ConeObservation> cones = bench::ConesOf(bundle->cameras[0]);
  absl::StatusOr<ExtrinsicsResult> ext = SolveExtrinsics(*intr, cones, ExtrinsicsOptions());
  if (!ext.ok()) return ext.status();
  absl::StatusOr<PointCloud> cloud = ReadCloud(bundle->lidars[0].cloud_path);
  if (!cloud.ok()) return cloud.status();
  absl::StatusOr<RoadModel> road = FitRoad(*cloud, RoadFitOptions());
  if (!road.ok()) return road.status();
  absl::StatusOr<MapperModel> m = TrainMapper(*intr, ext->T_camera_lidar, *road, {});
  if (!m.ok()) return m.status();
  m->extrinsics_covariance = ext->covariance;
  s.raycast = *m;
  absl::StatusOr<std::unique_ptr<PixelLocator>> exact = PixelLocator::Create(s.raycast);
  if (!exact.ok()) return exact.status();
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> u(0, intr->image_width_px - 1),
      v(0, intr->image_height_px - 1);
  while (s.road_pixels.size() < 400000) {
    const Eigen::Vector2d px(u(rng), v(rng));
    const PixelLocation l = (*exact)->Locate(px);
    if (l.status != LocateStatus::kOk) continue;
    s.road_pixels.push_back(px);
    s.road_points.push_back(l.p_lidar_m);
  }
  return s;
}

// Pixels per second of one thread over `pixels`.
double Throughput(const PixelLocator& l, const std::vector<Eigen::Vector2d>& pixels) {
  const auto t0 = Clock::now();
  double sink = 0;
  for (const Eigen::Vector2d& p : pixels) sink += l.Locate(p).p_lidar_m.x();
  const double s = Seconds(t0);
  if (!std::isfinite(sink)) std::cerr << "non-finite sink\n";
  return pixels.size() / s;
}

void WriteFloats(const std::string& path, const std::vector<float>& v) {
  std::ofstream(path, std::ios::binary)
      .write(reinterpret_cast<const char*>(v.data()), static_cast<std::streamsize>(v.size() * 4));
}

int InProcess(const Site& site, const std::string& work) {
  const std::vector<Eigen::Vector2d> queries(site.road_pixels.begin() + 200000,
                                             site.road_pixels.end());
  absl::StatusOr<std::unique_ptr<PixelLocator>> exact = PixelLocator::Create(site.raycast);
  if (!exact.ok()) return 1;
  // A table over its own copy of the bytes.
  auto make_table = [&](const PixelTableOptions& options,
                        PixelTableReport* rep) -> absl::StatusOr<std::unique_ptr<PixelLocator>> {
    absl::StatusOr<std::string> bytes = BuildPixelTable(
        **exact, site.intrinsics.image_width_px, site.intrinsics.image_height_px, options, rep);
    if (!bytes.ok()) return bytes.status();
    auto keep = std::make_shared<std::string>(*std::move(bytes));
    return CreateTableLocator(keep, reinterpret_cast<const uint8_t*>(keep->data()), keep->size(),
                              *PixelLocator::Create(site.raycast), site.intrinsics.image_width_px,
                              site.intrinsics.image_height_px);
  };
  PixelTableReport rep, rep1;
  absl::StatusOr<std::unique_ptr<PixelLocator>> table = make_table({}, &rep);
  // The same table without fine blocks: what the second level buys.
  PixelTableOptions one_level;
  one_level.fine_blocks = false;
  absl::StatusOr<std::unique_ptr<PixelLocator>> table1 = make_table(one_level, &rep1);
  if (!table.ok() || !table1.ok()) return 1;
  std::vector<MapperModel> learned;
  for (MapperMethod m : {MapperMethod::kRandomForest, MapperMethod::kDecisionTree}) {
    MapperOptions o;
    o.method = m;
    absl::StatusOr<MapperModel> model =
        TrainMapper(site.intrinsics, site.raycast.T_camera_lidar, site.raycast.road, o);
    if (!model.ok()) return 1;
    learned.push_back(*model);
  }
  auto rf = PixelLocator::Create(learned[0]);
  auto dt = PixelLocator::Create(learned[1]);
  if (!rf.ok() || !dt.ok()) return 1;

  // The forest against scikit-learn on the same pairs: pixel -> ray-cast point.
  const int n_train = absl::GetFlag(FLAGS_train_pairs);
  std::vector<Eigen::Vector2f> x(n_train);
  std::vector<Eigen::Vector3f> y(n_train);
  std::vector<float> xy_flat, q_flat;
  for (int i = 0; i < n_train; ++i) {
    x[i] = site.road_pixels[i].cast<float>();
    y[i] = site.road_points[i].cast<float>();
    xy_flat.insert(xy_flat.end(), {x[i].x(), x[i].y(), y[i].x(), y[i].y(), y[i].z()});
  }
  for (const Eigen::Vector2d& q : queries) {
    q_flat.push_back(static_cast<float>(q.x()));
    q_flat.push_back(static_cast<float>(q.y()));
  }
  ForestOptions fo;  // the mapper's forest: 10 trees, leaves of >= 2, depth <= 40
  fo.trees = 10;
  fo.min_samples_leaf = 2;
  const auto t_train = Clock::now();
  absl::StatusOr<RegressionForest> forest = RegressionForest::Train(x, y, fo);
  const double our_train_s = Seconds(t_train);
  if (!forest.ok()) return 1;
  const auto t_pred = Clock::now();
  float sink = 0;
  for (const Eigen::Vector2d& q : queries) sink += forest->Predict(q.cast<float>()).x();
  const double our_forest_pps = queries.size() / Seconds(t_pred);
  WriteFloats(work + "/pairs.f32", xy_flat);
  WriteFloats(work + "/queries.f32", q_flat);
  const std::string cmd = absl::StrCat(absl::GetFlag(FLAGS_python), " tests/bench/sklearn_peer.py ",
                                       work, "/pairs.f32 ", work, "/queries.f32 ", fo.trees, " ",
                                       fo.min_samples_leaf, " ", fo.max_depth);
  double sk_train_s = 0, sk_pps = 0;
  if (FILE* p = popen(cmd.c_str(), "r")) {
    if (std::fscanf(p, "%lf %lf", &sk_train_s, &sk_pps) != 2) sk_train_s = sk_pps = 0;
    pclose(p);
  }

  const double table_pps = Throughput(**table, queries);
  const double table1_pps = Throughput(**table1, queries);
  const double exact_pps = Throughput(**exact, queries);
  const double rf_pps = Throughput(**rf, queries);
  const double dt_pps = Throughput(**dt, queries);
  Line("### Locating pixels in process (one thread)\n");
  Line(absl::StrFormat(
      "Simulated site 1 (1920 x 1080), %zu random road pixels; pixel table every %d px: %.1f MB, "
      "%.1f%% of its cells interpolated and %lld fine blocks, %.1f%% of the image's area from the "
      "table (the rest answers by the ray cast), built in %.2f s. Without fine blocks: %.1f MB, "
      "%.1f%% of the area, built in %.2f s.\n",
      queries.size(), PixelTableOptions().stride_px, rep.bytes / 1e6,
      100.0 * rep.interpolated_cells / rep.cells, static_cast<long long>(rep.fine_blocks),
      100 * rep.interpolated_area_share, rep.build_seconds, rep1.bytes / 1e6,
      100 * rep1.interpolated_area_share, rep1.build_seconds));
  Line("| method | pixels/s/core | vs scikit-learn RF predict |");
  Line("|---|---|---|");
  auto row = [&](const char* name, double pps) {
    Line(absl::StrFormat("| %s | %.3g | %s |", name, pps,
                         sk_pps > 0 ? absl::StrFormat("%.1fx", pps / sk_pps) : "-"));
  };
  row("pixel table (default: cells and fine blocks)", table_pps);
  row("pixel table, cells only", table1_pps);
  row("ray cast", exact_pps);
  row("random forest (mapper)", rf_pps);
  row("decision tree (mapper)", dt_pps);
  row("core/forest on the peer's pairs", our_forest_pps);
  row("scikit-learn RandomForestRegressor.predict", sk_pps);
  Line(absl::StrFormat(
      "\nForest training on the same %d pairs (10 trees, min_samples_leaf 2): core/forest %.2f s, "
      "scikit-learn %.2f s (%s).\n",
      n_train, our_train_s, sk_train_s,
      sk_train_s > 0 ? absl::StrFormat("%.1fx faster", sk_train_s / our_train_s) : "peer missing"));
  if (sink == 12345) std::cout << "";
  return 0;
}

// ---------------------------------------------------------------------------------------------
// gRPC load.

struct Load {
  double qps = 0;
  double p50_ms = 0, p99_ms = 0;
  int64_t errors = 0;
};

template <typename Call>
Load RunLoad(int clients, double seconds, const std::vector<std::shared_ptr<grpc::Channel>>& chans,
             Call call) {
  std::vector<std::vector<double>> lat(clients);
  std::atomic<int64_t> errors{0};
  std::vector<std::thread> threads;
  const auto t_end = Clock::now() + std::chrono::duration<double>(seconds);
  for (int c = 0; c < clients; ++c) {
    threads.emplace_back([&, c] {
      auto& l = lat[c];
      const auto& ch = chans[c % chans.size()];
      while (Clock::now() < t_end) {
        const auto t0 = Clock::now();
        if (!call(ch)) ++errors;
        l.push_back(Seconds(t0) * 1e3);
      }
    });
  }
  for (std::thread& t : threads) t.join();
  std::vector<double> all;
  for (auto& l : lat) all.insert(all.end(), l.begin(), l.end());
  std::sort(all.begin(), all.end());
  Load out;
  out.qps = all.size() / seconds;
  if (!all.empty()) {
    out.p50_ms = all[all.size() / 2];
    out.p99_ms = all[std::min(all.size() - 1, all.size() * 99 / 100)];
  }
  out.errors = errors;
  return out;
}

int OverGrpc(const Site& site, const std::string& work) {
  testing::ServerProcess server;
  if (!server.Start(work + "/registry")) {
    std::cerr << "server did not start: " << server.log() << "\n";
    return 1;
  }
  client::ClientOptions copt;
  copt.target = server.address();
  auto c = client::Client::Connect(copt);
  if (!c.ok() || !(*c)->WaitForReady(10).ok()) return 1;
  absl::StatusOr<client::Bundle> bundle = client::ReadBundle(site.dir);
  if (!bundle.ok()) return 1;
  std::ostringstream log;
  if (absl::Status s = client::CalibrateBundle(**c, *bundle, {}, log); !s.ok()) {
    std::cerr << s << "\n" << log.str();
    return 1;
  }
  const double seconds = absl::GetFlag(FLAGS_seconds);
  std::vector<std::shared_ptr<grpc::Channel>> chans;
  for (int i = 0; i < 4; ++i) {
    grpc::ChannelArguments args;
    args.SetInt("grpc.channel_id", i);  // distinct channels, not one shared subchannel
    args.SetMaxReceiveMessageSize(1 << 30);
    args.SetMaxSendMessageSize(1 << 30);
    chans.push_back(
        grpc::CreateCustomChannel(server.address(), grpc::InsecureChannelCredentials(), args));
  }
  const std::string site_id = bundle->site.site_id(), cam = bundle->cameras[0].id;
  std::atomic<size_t> next{0};
  auto health = [](const std::shared_ptr<grpc::Channel>& ch) {
    thread_local std::unique_ptr<grpc::health::v1::Health::Stub> stub;
    thread_local grpc::Channel* bound = nullptr;
    if (bound != ch.get()) stub = grpc::health::v1::Health::NewStub(ch), bound = ch.get();
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(5));
    grpc::health::v1::HealthCheckRequest req;
    grpc::health::v1::HealthCheckResponse resp;
    return stub->Check(&ctx, req, &resp).ok();
  };
  // kColumns: the pixels as the u_px/v_px arrays and the answers as the response's columns.
  enum class Form { kMessages, kWithCovariance, kColumns };
  auto locate_n = [&](size_t n, Form form = Form::kMessages) {
    return [&, n, form](const std::shared_ptr<grpc::Channel>& ch) {
      thread_local std::unique_ptr<v1::CalibrationService::Stub> stub;
      thread_local grpc::Channel* bound = nullptr;
      if (bound != ch.get()) stub = v1::CalibrationService::NewStub(ch), bound = ch.get();
      v1::PixelToWGS84Request req;
      req.set_site_id(site_id);
      req.set_camera_id(cam);
      req.set_include_horizontal_covariance(form == Form::kWithCovariance);
      req.set_columns(form == Form::kColumns);
      for (size_t k = 0; k < n; ++k) {
        const Eigen::Vector2d& p = site.road_pixels[next++ % site.road_pixels.size()];
        if (form == Form::kColumns) {
          req.add_u_px(p.x());
          req.add_v_px(p.y());
          continue;
        }
        v1::Pixel* px = req.add_pixels();
        px->set_u_px(p.x());
        px->set_v_px(p.y());
      }
      grpc::ClientContext ctx;
      ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(30));
      v1::PixelToWGS84Response resp;
      const grpc::Status s = stub->PixelToWGS84(&ctx, req, &resp);
      if (form == Form::kColumns) {
        return s.ok() && resp.columns().status().size() == n &&
               resp.columns().status()[0] == v1::LOCATION_STATUS_OK;
      }
      return s.ok() && resp.locations_size() == static_cast<int>(n) &&
             resp.locations(0).status() == v1::LOCATION_STATUS_OK;
    };
  };
  RunLoad(4, 0.5, chans, health);  // warm up: connections, the locator cache
  RunLoad(4, 0.5, chans, locate_n(1));

  Line("### Over gRPC on loopback (the server binary, 2 cores shared with the clients)\n");
  Line(
      "| clients | health Check QPS | PixelToWGS84 (1 pixel) QPS | ratio | Check p50 / p99 ms | "
      "PixelToWGS84 p50 / p99 ms | errors |");
  Line("|---|---|---|---|---|---|---|");
  for (int clients : {1, 8, 64}) {
    const Load h = RunLoad(clients, seconds, chans, health);
    const Load l = RunLoad(clients, seconds, chans, locate_n(1));
    Line(absl::StrFormat("| %d | %.0f | %.0f | %.0f%% | %.3f / %.3f | %.3f / %.3f | %d |", clients,
                         h.qps, l.qps, 100 * l.qps / h.qps, h.p50_ms, h.p99_ms, l.p50_ms, l.p99_ms,
                         h.errors + l.errors));
  }
  // With the horizontal covariance asked for, and as columns, against the same calls as
  // messages: each measured twice, alternating, the better kept (the first large calls also warm
  // the allocators).
  Line("\nBatched PixelToWGS84, one client:\n");
  Line(
      "| pixels per call | calls/s | pixels/s | p50 ms | with include_horizontal_covariance: "
      "pixels/s | ratio | as columns (u_px/v_px, columns): pixels/s | ratio | errors |");
  Line("|---|---|---|---|---|---|---|---|---|");
  for (size_t n : {size_t{1000}, size_t{100000}}) {
    Load l, c, k;
    int64_t errors = 0;
    for (int round = 0; round < 2; ++round) {
      const Load a = RunLoad(1, seconds, chans, locate_n(n));
      const Load b = RunLoad(1, seconds, chans, locate_n(n, Form::kWithCovariance));
      const Load d = RunLoad(1, seconds, chans, locate_n(n, Form::kColumns));
      if (a.qps > l.qps) l = a;
      if (b.qps > c.qps) c = b;
      if (d.qps > k.qps) k = d;
      errors += a.errors + b.errors + d.errors;
    }
    Line(absl::StrFormat("| %zu | %.1f | %.3g | %.2f | %.3g | %.0f%% | %.3g | %.0f%% | %d |", n,
                         l.qps, l.qps * n, l.p50_ms, c.qps * n, 100 * c.qps / l.qps, k.qps * n,
                         100 * k.qps / l.qps, errors));
  }
  Line("");
  server.Stop();
  return 0;
}

// ---------------------------------------------------------------------------------------------
// Calibration steps: wall time and peak RSS, each in a forked child (its own peak), minus the
// peak of a child that does nothing (the pages it inherits).

struct StepCost {
  double seconds = 0;
  double peak_rss_mb = 0;
};

StepCost InChild(const std::function<bool()>& step) {
  const auto t0 = Clock::now();
  const pid_t pid = fork();
  if (pid == 0) _exit(step() ? 0 : 1);
  int status = 0;
  rusage ru{};
  wait4(pid, &status, 0, &ru);
  StepCost c;
  c.seconds = Seconds(t0);
  c.peak_rss_mb = (WIFEXITED(status) && WEXITSTATUS(status) == 0) ? ru.ru_maxrss / 1024.0 : -1;
  return c;
}

int Steps(const Site& site, const std::string& work) {
  absl::StatusOr<client::Bundle> bundle = client::ReadBundle(site.dir);
  absl::StatusOr<PointCloud> cloud = ReadCloud(bundle->lidars[0].cloud_path);
  if (!cloud.ok()) return 1;
  // Denser scans: the simulated one replicated with 2 cm of jitter (more frames of one pose).
  auto densify = [&](size_t n) {
    PointCloud out;
    out.reserve(n);
    std::mt19937 rng(3);
    std::normal_distribution<float> j(0, 0.02f);
    while (out.size() < n) {
      for (const PointXYZI& p : *cloud) {
        if (out.size() == n) break;
        out.push_back({p.x + j(rng), p.y + j(rng), p.z + j(rng), p.intensity});
      }
    }
    return out;
  };
  const PointCloud m1 = densify(1000000), m5 = densify(5000000);
  const std::vector<ConeObservation> cones = bench::ConesOf(bundle->cameras[0]);
  // A checkerboard camera of the same rig for Zhang's method.
  SimulatorOptions sim;
  sim.seed = 1;
  sim.site_id = "perf-board";
  sim.checkerboard_corners = true;
  const std::string board_dir = work + "/board";
  if (!WriteSimulatedSite(sim, board_dir).ok()) return 1;
  absl::StatusOr<client::Bundle> board_bundle = client::ReadBundle(board_dir);
  if (!board_bundle.ok() || !board_bundle->cameras[0].checkerboard) return 1;
  const v1::CalibrateIntrinsicsRequest& creq = *board_bundle->cameras[0].checkerboard;
  CheckerboardSpec board;
  board.inner_corners_cols = static_cast<int>(creq.board().inner_corners_cols());
  board.inner_corners_rows = static_cast<int>(creq.board().inner_corners_rows());
  board.square_size_m = creq.board().square_size_m();
  std::vector<CornerView> views;
  for (const v1::CornerView& v : creq.corners().views()) {
    CornerView cv;
    cv.name = v.name();
    for (int i = 0; i + 1 < v.corners_uv_px_size(); i += 2) {
      cv.corners_px.emplace_back(v.corners_uv_px(i), v.corners_uv_px(i + 1));
    }
    views.push_back(cv);
  }
  const StepCost base = InChild([] { return true; });
  struct Row {
    std::string name, input;
    StepCost cost;
  };
  std::vector<Row> rows;
  rows.push_back(
      {"CalibrateIntrinsics (Zhang, corners)", absl::StrCat(views.size(), " views"), InChild([&] {
         return CalibrateFromCorners(board, site.intrinsics.image_width_px,
                                     site.intrinsics.image_height_px, views, {})
             .ok();
       })});
  rows.push_back({"SolveExtrinsics (robust)", absl::StrCat(cones.size(), " cones"), InChild([&] {
                    return SolveExtrinsics(site.intrinsics, cones, ExtrinsicsOptions()).ok();
                  })});
  for (const PointCloud* c : std::vector<const PointCloud*>{&*cloud, &m1, &m5}) {
    rows.push_back({"FitRoad", absl::StrCat(c->size(), " points"),
                    InChild([&, c] { return FitRoad(*c, RoadFitOptions()).ok(); })});
  }
  const RoadModel road = site.raycast.road;
  const Eigen::Isometry3d T = site.raycast.T_camera_lidar;
  rows.push_back({"TrainMapper raycast + pixel table", "1920 x 1080", InChild([&] {
                    absl::StatusOr<MapperModel> m = TrainMapper(site.intrinsics, T, road, {});
                    if (!m.ok()) return false;
                    auto l = PixelLocator::Create(*m);
                    return l.ok() && BuildPixelTable(**l, site.intrinsics.image_width_px,
                                                     site.intrinsics.image_height_px, {})
                                         .ok();
                  })});
  for (MapperMethod method : {MapperMethod::kRandomForest, MapperMethod::kDecisionTree}) {
    MapperOptions o;
    o.method = method;
    rows.push_back({absl::StrCat("TrainMapper ", std::string(MapperMethodName(method))),
                    "1 cm up-sampling, 400k pairs",
                    InChild([&, o] { return TrainMapper(site.intrinsics, T, road, o).ok(); })});
  }
  Line("### Calibration steps (core, one thread; peak RSS above the process's baseline)\n");
  Line("| step | input | wall s | peak RSS MB |");
  Line("|---|---|---|---|");
  for (const Row& r : rows) {
    Line(absl::StrFormat("| %s | %s | %.2f | %.0f |", r.name, r.input, r.cost.seconds,
                         r.cost.peak_rss_mb < 0 ? -1.0 : r.cost.peak_rss_mb - base.peak_rss_mb));
  }
  Line("");
  return 0;
}

// ---------------------------------------------------------------------------------------------
// Scale: a registry of many sites, cold and hot sites, image size.

int Scale(const Site& site, const std::string& work) {
  // tmpfs, so that the figures are the service's and not this disk's fsync latency.
  const std::string root = testing::MakeTempDir("rc_scale");  // /tmp
  const std::string shm = std::filesystem::exists("/dev/shm")
                              ? "/dev/shm/rc_scale_" + std::to_string(getpid())
                              : root + "/reg";
  testing::ServerProcess server;
  if (!server.Start(shm)) return 1;
  client::ClientOptions copt;
  copt.target = server.address();
  auto c = client::Client::Connect(copt);
  if (!c.ok() || !(*c)->WaitForReady(10).ok()) return 1;
  Line("### Scale (registry on tmpfs)\n");
  // ListSites paging as the registry grows.
  Line(
      "| sites in the registry | PutSite per site ms | ListSites, all pages of 100, ms | of 1000, "
      "ms |");
  Line("|---|---|---|---|");
  const int total = absl::GetFlag(FLAGS_registry_sites);
  int have = 0;
  for (int target : {total / 10, total}) {
    const auto t0 = Clock::now();
    const int from = have;
    for (; have < target; ++have) {
      v1::PutSiteRequest put;
      put.mutable_site()->set_site_id(absl::StrFormat("s%05d", have));
      put.mutable_site()->set_name("scale");
      put.mutable_site()->mutable_origin()->set_lat_deg(48.2);
      put.mutable_site()->mutable_origin()->set_lon_deg(11.6);
      if (!(*c)->PutSite(put).ok()) return 1;
    }
    const double put_ms = Seconds(t0) * 1e3 / std::max(1, target - from);
    double page_ms[2];
    int idx = 0;
    for (int page : {100, 1000}) {
      const auto t1 = Clock::now();
      std::string token;
      size_t seen = 0;
      do {
        v1::ListSitesRequest req;
        req.set_page_size(page);
        req.set_page_token(token);
        auto resp = (*c)->ListSites(req);
        if (!resp.ok()) return 1;
        seen += resp->sites_size();
        token = resp->next_page_token();
      } while (!token.empty());
      page_ms[idx++] = Seconds(t1) * 1e3;
      if (seen < static_cast<size_t>(target)) return 1;
    }
    Line(absl::StrFormat("| %d | %.2f | %.0f | %.0f |", target, put_ms, page_ms[0], page_ms[1]));
  }
  // Hot sites: the same bundle calibrated under many site ids, then each queried once.
  absl::StatusOr<client::Bundle> bundle = client::ReadBundle(site.dir);
  if (!bundle.ok()) return 1;
  const int hot = absl::GetFlag(FLAGS_hot_sites);
  double calibrate_s = 0;
  for (int i = 0; i < hot; ++i) {
    client::Bundle b = *bundle;
    b.site.set_site_id(absl::StrFormat("hot%03d", i));
    b.cameras[0].queries.clear();  // no locate here: the sites stay cold
    std::ostringstream log;
    const auto t0 = Clock::now();
    if (!client::CalibrateBundle(**c, b, {}, log).ok()) return 1;
    calibrate_s += Seconds(t0);
  }
  // A fresh server process: every site is cold (the files are in the page cache).
  server.Stop();
  c->reset();
  if (!server.Start(shm)) return 1;
  copt.target = server.address();
  c = client::Client::Connect(copt);
  if (!c.ok() || !(*c)->WaitForReady(10).ok()) return 1;
  const double rss_before = bench::RssMb(server.pid());
  std::vector<double> cold_ms, warm_ms;
  for (int i = 0; i < hot; ++i) {
    for (std::vector<double>* out : {&cold_ms, &warm_ms}) {
      v1::PixelToWGS84Request req;
      req.set_site_id(absl::StrFormat("hot%03d", i));
      req.set_camera_id(bundle->cameras[0].id);
      v1::Pixel* px = req.add_pixels();
      px->set_u_px(site.road_pixels[i].x());
      px->set_v_px(site.road_pixels[i].y());
      const auto t1 = Clock::now();
      if (!(*c)->PixelToWGS84(req).ok()) return 1;
      out->push_back(Seconds(t1) * 1e3);
    }
  }
  const double rss_hot = bench::RssMb(server.pid());
  std::sort(cold_ms.begin(), cold_ms.end());
  std::sort(warm_ms.begin(), warm_ms.end());
  Line(absl::StrFormat(
      "\n%d calibrated sites (%.1f s each through the client): first query on a cold site p50 %.1f "
      "ms (max %.1f: reads and checks the mapper, maps its table), the next one p50 %.2f ms. A "
      "fresh server's RSS %.0f MB, %.0f MB after one query on each of the %d sites (the locator "
      "cache keeps 64 by default): %.1f MB a cached site.\n",
      hot, calibrate_s / hot, cold_ms[cold_ms.size() / 2], cold_ms.back(),
      warm_ms[warm_ms.size() / 2], rss_before, rss_hot, hot,
      (rss_hot - rss_before) / std::min(hot, 64)));
  server.Stop();
  std::filesystem::remove_all(shm);
  std::filesystem::remove_all(root);

  // Image size: the pixel table's build time and size.
  Line("| image | pixel table MB | build s | interpolated cells | area from the table |");
  Line("|---|---|---|---|---|");
  for (double scale : {2.0 / 3, 1.0, 2.0}) {
    MapperModel m = site.raycast;
    m.intrinsics.image_width_px = static_cast<int>(std::lround(1920 * scale));
    m.intrinsics.image_height_px = static_cast<int>(std::lround(1080 * scale));
    m.intrinsics.K.topRows<2>() *= scale;
    auto l = PixelLocator::Create(m);
    if (!l.ok()) return 1;
    PixelTableReport rep;
    if (!BuildPixelTable(**l, m.intrinsics.image_width_px, m.intrinsics.image_height_px, {}, &rep)
             .ok()) {
      return 1;
    }
    Line(absl::StrFormat("| %d x %d | %.1f | %.2f | %.1f%% | %.1f%% |", m.intrinsics.image_width_px,
                         m.intrinsics.image_height_px, rep.bytes / 1e6, rep.build_seconds,
                         100.0 * rep.interpolated_cells / rep.cells,
                         100 * rep.interpolated_area_share));
  }
  Line("");
  return 0;
}

}  // namespace
}  // namespace roadcalib

int main(int argc, char** argv) {
  roadcalib::ParseCommandLine(argc, argv);
  const std::string work = roadcalib::testing::MakeTempDir("rc_perf");
  absl::StatusOr<roadcalib::Site> site = roadcalib::MakeSite(work);
  if (!site.ok()) {
    std::cerr << site.status() << "\n";
    return 1;
  }
  const std::string sections = absl::GetFlag(FLAGS_sections);
  auto want = [&](const char* name) { return sections.find(name) != std::string::npos; };
  int rc = 0;
  if (rc == 0 && want("locate")) rc = roadcalib::InProcess(*site, work);
  if (rc == 0 && want("grpc")) rc = roadcalib::OverGrpc(*site, work);
  if (rc == 0 && want("steps")) rc = roadcalib::Steps(*site, work);
  if (rc == 0 && want("scale")) rc = roadcalib::Scale(*site, work);
  if (rc != 0) std::cerr << "perf_bench: a section failed\n";
  std::filesystem::remove_all(work);
  if (const std::string md = absl::GetFlag(FLAGS_markdown); !md.empty() && rc == 0) {
    std::ofstream(md) << roadcalib::out_md;
  }
  return rc;
}
