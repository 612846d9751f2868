#pragma once
// Test helper: runs the real roadcalib-server binary on a free loopback port with a temporary
// registry, and other project binaries as subprocesses.
#include <sys/types.h>

#include <string>
#include <vector>

namespace roadcalib::testing {

// build/bin of this build (from ROADCALIB_BINARY_DIR, set by ctest).
std::string BinDir();
// A fresh temporary directory (removed by the caller).
std::string MakeTempDir(const std::string& prefix);
// Starts argv (argv[0] a path) with stdout and stderr to these files, stdin from /dev/null;
// returns its pid (the caller waits for it).
pid_t Spawn(const std::vector<std::string>& argv, const std::string& out_path,
            const std::string& err_path);

class ServerProcess {
 public:
  // Starts `roadcalib-server --listen 127.0.0.1:PORT --registry DIR --port_file ...` (PORT 0: a
  // free one) and waits until it has written its port. Returns false (with the log in error())
  // when it does not start. Started again, it first ends the previous run (SIGKILL, if still
  // running) and removes its log.
  bool Start(const std::string& registry_dir, const std::vector<std::string>& extra_args = {},
             int port = 0);
  // SIGTERM, then wait; returns the exit status (or -1).
  int Stop();
  ~ServerProcess();

  int port() const { return port_; }
  std::string address() const { return "127.0.0.1:" + std::to_string(port_); }
  std::string log() const;  // the server's stderr so far
  pid_t pid() const { return pid_; }

 private:
  pid_t pid_ = -1;
  int port_ = 0;
  std::string dir_;
};

struct CommandResult {
  int exit_code = -1;
  std::string out;
  std::string err;
};
// Runs a command (argv[0] a path), capturing stdout and stderr.
CommandResult RunCommand(const std::vector<std::string>& argv);

}  // namespace roadcalib::testing
