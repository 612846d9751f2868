// The roadcalib-server binary's command line: what it refuses to start with.
#include <filesystem>
#include <string>

#include "gtest/gtest.h"
#include "tests/integration/server_process.h"

namespace roadcalib::testing {
namespace {

namespace fs = std::filesystem;

class ServerFlagsTest : public ::testing::Test {
 protected:
  void SetUp() override { dir_ = MakeTempDir("rc_server_flags"); }
  void TearDown() override { fs::remove_all(dir_); }
  std::string dir_;
};

// `--bool_flag false` parses as --bool_flag (true) and a stray "false": the server must refuse it
// rather than run with the opposite of what was asked (here: create a registry it was told not
// to).
TEST_F(ServerFlagsTest, RefusesPositionalArgumentsAndHintsAtBoolSyntax) {
  const std::string registry = dir_ + "/registry";
  ServerProcess server;
  EXPECT_FALSE(server.Start(registry, {"--create_registry", "false"}));
  const std::string log = server.log();
  EXPECT_NE(log.find("unexpected argument 'false'"), std::string::npos) << log;
  EXPECT_NE(log.find("--create_registry=false"), std::string::npos) << log;
  EXPECT_FALSE(fs::exists(registry + "/FORMAT"));

  ServerProcess other;
  EXPECT_FALSE(other.Start(registry, {"stray", "words"}));
  EXPECT_NE(other.log().find("unexpected arguments 'stray', 'words'"), std::string::npos)
      << other.log();

  ServerProcess ok;  // the '=' form is accepted and means what it says
  EXPECT_FALSE(ok.Start(registry, {"--create_registry=false"}));
  EXPECT_NE(ok.log().find("no registry at"), std::string::npos) << ok.log();
}

// A second server on a port in use fails to start rather than sharing the port's traffic
// (gRPC's default SO_REUSEPORT would let it bind).
TEST_F(ServerFlagsTest, SecondServerOnAPortInUseFailsToStart) {
  ServerProcess first;
  ASSERT_TRUE(first.Start(dir_ + "/registry")) << first.log();
  ServerProcess second;  // a later --listen overrides the harness's port 0
  EXPECT_FALSE(second.Start(dir_ + "/registry", {"--listen", first.address()}))
      << "second server on " << first.address() << " started: " << second.log();
  EXPECT_NE(second.log().find("cannot listen on " + first.address()), std::string::npos)
      << second.log();
  EXPECT_EQ(first.Stop(), 0) << first.log();
}

}  // namespace
}  // namespace roadcalib::testing
