// The roadcalib-server binary's command line: what it refuses to start with.
#include <poll.h>
#include <sys/inotify.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cctype>
#include <chrono>
#include <csignal>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <map>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "gtest/gtest.h"
#include "tests/integration/server_process.h"

namespace roadcalib::testing {
namespace {

namespace fs = std::filesystem;

// Sets environment variables for the server processes this test starts; unsets them after.
class ScopedEnv {
 public:
  void Set(const std::string& name, const std::string& value) {
    ::setenv(name.c_str(), value.c_str(), 1);
    names_.push_back(name);
  }
  ~ScopedEnv() {
    for (const std::string& n : names_) ::unsetenv(n.c_str());
  }

 private:
  std::vector<std::string> names_;
};

// The server's own flags as `--helpfull` prints them: name -> its entry on one line
// ("(help text); default: ...; [currently: ...;]").
std::map<std::string, std::string> ServerFlagsFromHelp() {
  const CommandResult help = RunCommand({BinDir() + "/roadcalib-server", "--helpfull"});
  std::map<std::string, std::string> flags;
  std::istringstream in(help.out);
  bool ours = false;
  std::string current;
  for (std::string line; std::getline(in, line);) {
    if (line.find("Flags from ") != std::string::npos) {
      ours = line.find("server/main.cc:") != std::string::npos;
      current.clear();
      continue;
    }
    if (!ours) continue;
    const size_t text = line.find_first_not_of(' ');
    if (text == std::string::npos) continue;
    if (line.compare(text, 2, "--") == 0 && text == 4) {
      const size_t end = line.find(' ', text);
      current = line.substr(text + 2, end - text - 2);
      flags[current] = line.substr(end + 1);
    } else if (!current.empty()) {
      flags[current] += " " + line.substr(text);  // a wrapped continuation line
    }
  }
  return flags;
}

std::string Upper(std::string s) {
  for (char& c : s) c = static_cast<char>(std::toupper(static_cast<unsigned char>(c)));
  return s;
}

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

// Every flag of the server reads ROADCALIB_<FLAG> (and its help says so): each set to a value
// other than its default shows up as the flag's current value.
TEST_F(ServerFlagsTest, EveryFlagHasItsEnvironmentVariable) {
  const std::map<std::string, std::string> defaults = ServerFlagsFromHelp();
  ASSERT_GE(defaults.size(), 17u);  // the flags of server/main.cc when this test was written
  for (const char* name :
       {"listen", "registry", "max_pixels_per_request", "max_points_per_request",
        "max_images_per_request", "max_correspondences_per_request", "tokens_file", "port_file"}) {
    EXPECT_EQ(defaults.count(name), 1u) << name;
  }
  ScopedEnv env;
  std::map<std::string, std::string> expected;  // flag -> its "currently:" as --helpfull prints it
  for (const auto& [name, entry] : defaults) {
    const std::string var = "ROADCALIB_" + Upper(name);
    EXPECT_NE(entry.find("Env: " + var), std::string::npos) << "--" << name << " " << entry;
    const size_t at = entry.rfind("; default: ");
    ASSERT_NE(at, std::string::npos) << entry;
    const std::string dflt = entry.substr(at + 11, entry.find(';', at + 11) - at - 11);
    std::string value, shown;
    if (dflt == "true" || dflt == "false") {
      value = shown = dflt == "true" ? "false" : "true";
    } else if (!dflt.empty() && dflt[0] == '"') {
      value = "from-env-" + name;
      shown = "\"" + value + "\"";
    } else {
      value = shown = dflt == "7" ? "8" : "7";
    }
    env.Set(var, value);
    expected[name] = shown;
  }
  const std::map<std::string, std::string> from_env = ServerFlagsFromHelp();
  ASSERT_EQ(from_env.size(), defaults.size());
  for (const auto& [name, shown] : expected) {
    EXPECT_NE(from_env.at(name).find("currently: " + shown + ";"), std::string::npos)
        << "ROADCALIB_" << Upper(name) << " did not set --" << name << ": " << from_env.at(name);
  }
}

TEST_F(ServerFlagsTest, EnvironmentIsParsedAndTheCommandLineOverridesIt) {
  const std::string registry = dir_ + "/registry";
  {
    ScopedEnv env;  // a value that is not the flag's type: refused, naming the variable
    env.Set("ROADCALIB_MAX_PIXELS_PER_REQUEST", "lots");
    ServerProcess server;
    EXPECT_FALSE(server.Start(registry));
    EXPECT_NE(server.log().find("ROADCALIB_MAX_PIXELS_PER_REQUEST='lots'"), std::string::npos)
        << server.log();
  }
  {
    ScopedEnv env;  // a mistyped variable would leave its setting off unseen: refused
    env.Set("ROADCALIB_TOKEN_FILE", dir_ + "/tokens.yaml");
    ServerProcess server;
    EXPECT_FALSE(server.Start(registry));
    EXPECT_NE(server.log().find("ROADCALIB_TOKEN_FILE is not a variable of roadcalib-server: did "
                                "you mean ROADCALIB_TOKENS_FILE?"),
              std::string::npos)
        << server.log();
  }
  {
    // The CLI's variables (set beside the server's for an exec health probe over TLS, each within
    // 3 edits of a server variable) and Kubernetes' for a Service named roadcalib pass; one near
    // no flag's is logged as ignored.
    ScopedEnv env;
    for (const char* var :
         {"ROADCALIB_TOKEN", "ROADCALIB_SERVER", "ROADCALIB_TLS_CA_FILE",
          "ROADCALIB_TLS_CLIENT_CERT_FILE", "ROADCALIB_TLS_CLIENT_KEY_FILE", "ROADCALIB_PORT",
          "ROADCALIB_PORT_50051_TCP_ADDR", "ROADCALIB_SERVICE_HOST"}) {
      env.Set(var, "x");
    }
    env.Set("ROADCALIB_FAVOURITE_COLOUR", "blue");
    ServerProcess server;
    ASSERT_TRUE(server.Start(dir_ + "/another-registry")) << server.log();
    EXPECT_EQ(server.Stop(), 0);
    EXPECT_NE(server.log().find("ROADCALIB_FAVOURITE_COLOUR is not a variable of roadcalib-server "
                                "(ignored"),
              std::string::npos)
        << server.log();
    EXPECT_EQ(server.log().find("ROADCALIB_TLS_CA_FILE is not"), std::string::npos) << server.log();
  }
  {
    ScopedEnv env;  // the variable applies when the flag is not given...
    env.Set("ROADCALIB_CREATE_REGISTRY", "false");
    ServerProcess server;
    EXPECT_FALSE(server.Start(registry));
    EXPECT_NE(server.log().find("no registry at"), std::string::npos) << server.log();
    ServerProcess given;  // ...and the command line wins when it is
    ASSERT_TRUE(given.Start(registry, {"--create_registry=true"})) << given.log();
    EXPECT_EQ(given.Stop(), 0);
  }
}

// --version says what an operator needs of a binary: its release, the registry format and each
// step's algorithm version (an artifact of an older one is reported outdated).
TEST_F(ServerFlagsTest, VersionNamesTheReleaseFormatAndAlgorithms) {
  const CommandResult r = RunCommand({BinDir() + "/roadcalib-server", "--version"});
  EXPECT_EQ(r.exit_code, 0) << r.err;
  EXPECT_NE(r.out.find("roadcalib-server (roadcalib "), std::string::npos) << r.out;
  for (const char* part : {"registry format 1", "algorithms: CalibrateIntrinsics/",
                           " SolveExtrinsics/", " Georeference/", " FitRoad/", " TrainMapper/"}) {
    EXPECT_NE(r.out.find(part), std::string::npos) << part << " in " << r.out;
  }
  EXPECT_EQ(r.out.find("Debug build"), std::string::npos) << r.out;
}

// --help is a question, not a failure: scripts and container probes read exit 1 as one (abseil's
// own ParseCommandLine exits 1 after the usage). An unknown flag still fails.
TEST_F(ServerFlagsTest, HelpExitsZeroAndAnUnknownFlagDoesNot) {
  for (const char* binary : {"roadcalib-server", "roadcalib-sim"}) {
    for (const char* flag : {"--help", "--helpfull"}) {
      const CommandResult r = RunCommand({BinDir() + "/" + binary, flag});
      EXPECT_EQ(r.exit_code, 0) << binary << " " << flag << ": " << r.err;
      EXPECT_NE(r.out.find(binary), std::string::npos) << r.out;  // the usage line
    }
  }
  const CommandResult help = RunCommand({BinDir() + "/roadcalib-server", "--help"});
  EXPECT_NE(help.out.find("--listen HOST:PORT --registry DIR"), std::string::npos) << help.out;
  EXPECT_NE(help.out.find("--max_queued_steps"), std::string::npos) << help.out;
  const CommandResult unknown = RunCommand({BinDir() + "/roadcalib-server", "--no_such_flag"});
  EXPECT_NE(unknown.exit_code, 0);
  EXPECT_NE(unknown.err.find("no_such_flag"), std::string::npos) << unknown.err;
}

// SIGHUP (a closed terminal, an operator expecting a reload) used to end the server at once,
// without a drain or a log line; it is now logged and ignored.
TEST_F(ServerFlagsTest, HangupIsLoggedAndIgnored) {
  ServerProcess server;
  ASSERT_TRUE(server.Start(dir_ + "/registry")) << server.log();
  ASSERT_EQ(::kill(server.pid(), SIGHUP), 0);
  bool logged = false;
  for (int i = 0; i < 50 && !logged; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
    logged = server.log().find("SIGHUP: there is no --tokens_file to reload") != std::string::npos;
  }
  EXPECT_TRUE(logged) << server.log();
  EXPECT_EQ(server.Stop(), 0) << server.log();  // still running: SIGTERM drains it
}

// A supervisor may stop the server the moment its port file appears (a rollout that is undone at
// once). That SIGTERM drains, as any later one does: the handler is in place before the port file
// is written. inotify sends it within microseconds of the rename, inside the window the old order
// left (a few of these 10 starts died of it).
TEST_F(ServerFlagsTest, ATermRightAfterThePortFileAppearsDrains) {
  const std::string registry = dir_ + "/registry";
  // Whatever fails below, no server outlives the test (TearDown removes its registry).
  struct Child {
    pid_t pid = -1;
    int watch = -1;
    ~Child() {
      if (pid > 0) {
        ::kill(pid, SIGKILL);
        ::waitpid(pid, nullptr, 0);
      }
      if (watch >= 0) ::close(watch);
    }
  };
  auto slurp = [](const std::string& path) {
    std::ifstream in(path);
    return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  };
  for (int i = 0; i < 10; ++i) {
    const std::string run = dir_ + "/run" + std::to_string(i);
    ASSERT_TRUE(fs::create_directory(run));
    Child child;
    child.watch = ::inotify_init1(IN_CLOEXEC);
    ASSERT_GE(child.watch, 0);
    ASSERT_GE(::inotify_add_watch(child.watch, run.c_str(), IN_MOVED_TO), 0);
    child.pid = Spawn({BinDir() + "/roadcalib-server", "--listen", "127.0.0.1:0", "--registry",
                       registry, "--port_file", run + "/port"},
                      run + "/stdout", run + "/stderr");
    ASSERT_GT(child.pid, 0);
    alignas(inotify_event) char events[4096];
    bool port_file = false;
    for (int waited_ms = 0; !port_file; waited_ms += 100) {
      ASSERT_LT(waited_ms, 30000) << "no port file after 30 s: " << slurp(run + "/stderr");
      ASSERT_EQ(::waitpid(child.pid, nullptr, WNOHANG), 0)
          << "the server ended before its port file: " << slurp(run + "/stderr");
      pollfd ready = {child.watch, POLLIN, 0};
      if (::poll(&ready, 1, 100) != 1) continue;
      const ssize_t n = ::read(child.watch, events, sizeof(events));
      ASSERT_GT(n, 0);
      for (ssize_t at = 0; at < n;) {
        const auto* e = reinterpret_cast<const inotify_event*>(events + at);
        port_file = port_file || (e->len > 0 && std::string(e->name) == "port");
        at += sizeof(inotify_event) + e->len;
      }
    }
    ASSERT_EQ(::kill(child.pid, SIGTERM), 0);
    int st = 0;
    ASSERT_EQ(::waitpid(child.pid, &st, 0), child.pid);  // the drain's watchdog bounds it
    child.pid = -1;
    const std::string log = slurp(run + "/stderr");
    ASSERT_TRUE(WIFEXITED(st)) << "start " << i << " ended by signal "
                               << (WIFSIGNALED(st) ? WTERMSIG(st) : 0) << ": " << log;
    EXPECT_EQ(WEXITSTATUS(st), 0) << log;
    EXPECT_NE(log.find("draining in-flight calls"), std::string::npos) << log;
  }
}

// Values of the right type but no meaning stop the server at once, rather than at its first
// SIGTERM (a negative or infinite drain) or its first call (an empty cache).
TEST_F(ServerFlagsTest, OutOfRangeValuesStopTheServer) {
  const std::string registry = dir_ + "/registry";
  for (const auto& [flag, message] : std::vector<std::pair<std::string, std::string>>{
           {"--drain_seconds=-5", "--drain_seconds must be in 0..3600"},
           {"--drain_seconds=inf", "--drain_seconds must be in 0..3600"},
           {"--drain_seconds=nan", "--drain_seconds must be in 0..3600"},
           {"--locator_cache_entries=0", "--locator_cache_entries must be >= 1, got 0"},
           {"--max_queued_steps=0", "--max_queued_steps must be >= 1, got 0"},
           {"--inline_locate_pixels=-1", "--inline_locate_pixels must be >= 0, got -1"},
           {"--max_images_per_request=0", "--max_images_per_request must be >= 1, got 0"},
           // gRPC would bind 99999 modulo 65536, and 443 for no port at all.
           {"--listen=127.0.0.1:99999", "--listen: '127.0.0.1:99999' is not HOST:PORT"},
           {"--listen=127.0.0.1", "--listen: '127.0.0.1' is not HOST:PORT"},
           {"--listen=::1:5000", "unbracketed IPv6"},
           // A supervisor would wait for a port file that is never written.
           {"--port_file=/nonexistent/dir/port",
            "--port_file: cannot write /nonexistent/dir/port"}}) {
    ServerProcess server;
    EXPECT_FALSE(server.Start(registry, {flag})) << flag;
    EXPECT_NE(server.log().find(message), std::string::npos) << flag << ": " << server.log();
  }
}

// Setups that serve but that an operator should hear of at start: tokens over plaintext, a tokens
// file every user may read, a registry this process cannot write.
TEST_F(ServerFlagsTest, RiskySetupsAreNamedAtStart) {
  const std::string tokens = dir_ + "/tokens";
  std::ofstream(tokens) << "admin-0123456789abcdef calibrate,query *\n";
  fs::permissions(tokens, fs::perms::owner_read | fs::perms::owner_write | fs::perms::others_read);
  ServerProcess server;
  ASSERT_TRUE(server.Start(dir_ + "/registry-risky", {"--tokens_file", tokens})) << server.log();
  const std::string log = server.log();
  EXPECT_NE(log.find("tokens are required but TLS is off"), std::string::npos) << log;
  EXPECT_NE(log.find("is open to every user (mode 0604)"), std::string::npos) << log;
  // Group access is a pod's fsGroup reading its secret: not a warning.
  fs::permissions(tokens, fs::perms::owner_read | fs::perms::group_read);
  ServerProcess group;
  ASSERT_TRUE(group.Start(dir_ + "/registry-risky2", {"--tokens_file", tokens})) << group.log();
  EXPECT_EQ(group.log().find("open to every user"), std::string::npos) << group.log();
}

}  // namespace
}  // namespace roadcalib::testing
