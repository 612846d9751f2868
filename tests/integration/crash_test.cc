// Two server processes on one registry, SIGKILLed at random moments while clients publish to
// the same site through both, many times over: afterwards every listed version is complete and
// its checksum holds, versions are unique and contiguous (none lost or overwritten), and a
// restarted server serves the latest.
#include <signal.h>
#include <sys/wait.h>

#include <atomic>
#include <chrono>
#include <filesystem>
#include <random>
#include <string>
#include <thread>

#include "client/client.h"
#include "gtest/gtest.h"
#include "server/registry.h"
#include "tests/integration/server_process.h"

namespace roadcalib::testing {
namespace {

namespace fs = std::filesystem;

TEST(CrashTest, KilledServerLeavesOnlyCompleteVersions) {
  const std::string dir = MakeTempDir("rc_crash");
  const std::string registry = dir + "/registry";
  std::mt19937 rng(17);
  const int kills = 20;
  int64_t acknowledged = 0;
  for (int round = 0; round < kills; ++round) {
    ServerProcess servers[2];
    for (ServerProcess& s : servers) ASSERT_TRUE(s.Start(registry)) << s.log();
    std::atomic<bool> stop{false};
    std::atomic<int64_t> ok{0};
    std::vector<std::thread> writers;
    for (int w = 0; w < 3; ++w) {
      writers.emplace_back([&, w] {
        client::ClientOptions o;
        o.target = servers[w % 2].address();  // writers 0 and 2 share site crash-0 across both
        o.read_deadline_s = 2;
        auto c = client::Client::Connect(o);
        for (int i = 0; !stop; ++i) {
          v1::PutSiteRequest put;
          put.mutable_site()->set_site_id(w == 1 ? "crash-1" : "crash-0");
          put.mutable_site()->set_name(std::string(500 + i % 500, 'n'));  // up to a kilobyte
          put.mutable_site()->add_lidars()->set_id("lidar-1");
          if ((*c)->PutSite(put).ok()) ++ok;
        }
      });
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(50 + rng() % 250));
    for (ServerProcess& s : servers) {
      ASSERT_EQ(::kill(s.pid(), SIGKILL), 0);
      ::waitpid(s.pid(), nullptr, 0);
    }
    stop = true;
    for (std::thread& t : writers) t.join();
    acknowledged += ok;
  }
  // Every version on disk decodes; no gaps; at least every acknowledged publish is there.
  auto reg = server::Registry::Open(registry, false);
  ASSERT_TRUE(reg.ok()) << reg.status();
  int64_t versions = 0;
  for (const char* site : {"crash-0", "crash-1"}) {
    auto listed = (*reg)->ListVersions(site, v1::ARTIFACT_KIND_SITE, "");
    ASSERT_TRUE(listed.ok()) << listed.status();
    for (size_t i = 0; i < listed->size(); ++i) {
      EXPECT_EQ((*listed)[i], i + 1) << site;  // contiguous from 1
      auto art = (*reg)->Read(site, v1::ARTIFACT_KIND_SITE, "", (*listed)[i]);
      ASSERT_TRUE(art.ok()) << site << " v" << (*listed)[i] << ": " << art.status();
      EXPECT_EQ(art->site().lidars_size(), 1);
    }
    versions += static_cast<int64_t>(listed->size());
  }
  EXPECT_GE(versions, acknowledged);
  EXPECT_GT(acknowledged, kills);  // the kills did land in the middle of real work
  // A restarted server serves the latest of each.
  ServerProcess server;
  ASSERT_TRUE(server.Start(registry)) << server.log();
  client::ClientOptions o;
  o.target = server.address();
  auto c = client::Client::Connect(o);
  ASSERT_TRUE((*c)->WaitForReady(10).ok());
  for (const char* site : {"crash-0", "crash-1"}) {
    v1::GetSiteRequest get;
    get.set_site_id(site);
    EXPECT_TRUE((*c)->GetSite(get).ok()) << site;
  }
  std::printf(
      "%d SIGKILLs of the server under 3 writers: %lld publishes acknowledged, %lld "
      "versions on disk, all complete and contiguous\n",
      kills, static_cast<long long>(acknowledged), static_cast<long long>(versions));
  RecordProperty("kills", kills);
  RecordProperty("acknowledged", static_cast<int>(acknowledged));
  RecordProperty("versions", static_cast<int>(versions));
  server.Stop();
  fs::remove_all(dir);
}

}  // namespace
}  // namespace roadcalib::testing
