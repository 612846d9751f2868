// Bounded soak against the real server binary on loopback: several clients for --seconds (60
// by default) mixing locate calls (batches of 1-100 pixels), reads (GetSite, ListSites) and
// recalibrations of a site (the whole chain, again and again); the server's RSS sampled as it
// goes; then SIGTERM under load. Passes (exit 0) when no call failed before the shutdown, the RSS
// of the second half stays within 15% of its first sample, and the server drained and exited 0.
//
//   tests/bench/soak.sh [--seconds 60]
#include <signal.h>
#include <sys/wait.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <mutex>
#include <random>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "client/bundle.h"
#include "client/cli.h"
#include "client/client.h"
#include "client/csv.h"
#include "core/command_line.h"
#include "core/simulator.h"
#include "tests/bench/bench_util.h"
#include "tests/integration/server_process.h"

ABSL_FLAG(double, seconds, 60, "Load duration before the shutdown.");
ABSL_FLAG(int, locate_clients, 4, "Clients sending PixelToWGS84 in a loop.");

namespace roadcalib {
namespace {

using Clock = std::chrono::steady_clock;

int Run() {
  const std::string work = testing::MakeTempDir("rc_soak");
  SimulatorOptions sim;
  sim.seed = 1;
  sim.site_id = "soak";
  if (!WriteSimulatedSite(sim, work + "/bundle").ok()) return 1;
  absl::StatusOr<client::Bundle> bundle = client::ReadBundle(work + "/bundle");
  if (!bundle.ok()) return 1;
  testing::ServerProcess server;
  if (!server.Start(work + "/registry", {"--drain_seconds", "30"})) {
    std::cerr << server.log();
    return 1;
  }
  client::ClientOptions copt;
  copt.target = server.address();
  auto setup = client::Client::Connect(copt);
  if (!setup.ok() || !(*setup)->WaitForReady(10).ok()) return 1;
  std::ostringstream log;
  if (!client::CalibrateBundle(**setup, *bundle, {}, log).ok()) return 1;
  client::Bundle recal = *bundle;
  recal.site.set_site_id("soak-recal");
  recal.cameras[0].queries.clear();
  std::vector<std::pair<double, double>> pixels;
  for (const client::QueryPixel& q : bundle->cameras[0].queries) pixels.push_back({q.u_px, q.v_px});

  std::atomic<bool> stop_load{false}, shutting_down{false};
  std::atomic<int64_t> calls{0}, errors{0}, late_errors{0}, recalibrations{0};
  std::mutex mu;
  std::vector<std::string> error_samples;
  auto record = [&](const absl::Status& s, const char* what) {
    ++calls;
    if (s.ok()) return;
    if (shutting_down) {
      ++late_errors;  // after SIGTERM new calls are refused: expected
      return;
    }
    ++errors;
    std::lock_guard<std::mutex> lock(mu);
    if (error_samples.size() < 5) error_samples.push_back(absl::StrCat(what, ": ", s.ToString()));
  };
  std::vector<std::thread> threads;
  for (int t = 0; t < absl::GetFlag(FLAGS_locate_clients); ++t) {
    threads.emplace_back([&, t] {
      auto c = client::Client::Connect(copt);
      std::mt19937 rng(t);
      while (!stop_load) {
        v1::PixelToWGS84Request req;
        req.set_site_id("soak");
        req.set_camera_id("cam-1");
        const int n = 1 + static_cast<int>(rng() % 100);
        for (int k = 0; k < n; ++k) {
          const auto& p = pixels[rng() % pixels.size()];
          v1::Pixel* px = req.add_pixels();
          px->set_u_px(p.first);
          px->set_v_px(p.second);
        }
        record((*c)->PixelToWGS84(req).status(), "PixelToWGS84");
      }
    });
  }
  threads.emplace_back([&] {
    auto c = client::Client::Connect(copt);
    while (!stop_load) {
      v1::GetSiteRequest get;
      get.set_site_id("soak");
      record((*c)->GetSite(get).status(), "GetSite");
      record((*c)->ListSites(v1::ListSitesRequest()).status(), "ListSites");
    }
  });
  threads.emplace_back([&] {
    auto c = client::Client::Connect(copt);
    while (!stop_load) {
      std::ostringstream l;
      const absl::Status s = client::CalibrateBundle(**c, recal, {}, l);
      record(s, "CalibrateBundle");
      if (s.ok()) ++recalibrations;
      // Locate on the freshly calibrated site too (its mapper version changes every round).
      v1::PixelToWGS84Request req;
      req.set_site_id("soak-recal");
      req.set_camera_id("cam-1");
      req.add_pixels()->set_u_px(pixels[0].first);
      req.mutable_pixels(0)->set_v_px(pixels[0].second);
      record((*c)->PixelToWGS84(req).status(), "PixelToWGS84 recal");
    }
  });

  const double seconds = absl::GetFlag(FLAGS_seconds);
  std::vector<double> rss;
  const auto t0 = Clock::now();
  while (std::chrono::duration<double>(Clock::now() - t0).count() < seconds) {
    std::this_thread::sleep_for(std::chrono::seconds(5));
    rss.push_back(bench::RssMb(server.pid()));
    std::printf("t=%3.0f s  calls %lld  errors %lld  recalibrations %lld  server RSS %.0f MB\n",
                std::chrono::duration<double>(Clock::now() - t0).count(),
                static_cast<long long>(calls.load()), static_cast<long long>(errors.load()),
                static_cast<long long>(recalibrations.load()), rss.back());
    std::fflush(stdout);
  }
  // Shutdown under load: SIGTERM while the clients keep calling.
  shutting_down = true;
  const int64_t calls_before = calls.load();
  const auto t_term = Clock::now();
  const int exit_code = server.Stop();
  const double shutdown_s = std::chrono::duration<double>(Clock::now() - t_term).count();
  stop_load = true;
  for (std::thread& t : threads) t.join();

  const double first_half = rss[rss.size() / 2];
  double max_second_half = 0;
  for (size_t i = rss.size() / 2; i < rss.size(); ++i)
    max_second_half = std::max(max_second_half, rss[i]);
  const bool flat = max_second_half <= 1.15 * first_half;
  std::printf(
      "\n%lld calls (%lld recalibrations) in %.0f s, %lld errors before the shutdown; RSS %.0f MB "
      "at the first sample, %.0f at mid-run, at most %.0f after (%s); SIGTERM under load: exit %d "
      "after %.1f s, %lld calls refused once draining\n",
      static_cast<long long>(calls_before), static_cast<long long>(recalibrations.load()), seconds,
      static_cast<long long>(errors.load()), rss.front(), first_half, max_second_half,
      flat ? "flat" : "GROWING", exit_code, shutdown_s, static_cast<long long>(late_errors.load()));
  for (const std::string& e : error_samples) std::printf("  error: %s\n", e.c_str());
  std::filesystem::remove_all(work);
  return errors == 0 && flat && exit_code == 0 ? 0 : 1;
}

}  // namespace
}  // namespace roadcalib

int main(int argc, char** argv) {
  roadcalib::ParseCommandLine(argc, argv);
  return roadcalib::Run();
}
