#include "tests/integration/server_process.h"

#include <fcntl.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <thread>

namespace roadcalib::testing {
namespace {

std::string Slurp(const std::string& path) {
  std::ifstream in(path);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

}  // namespace

pid_t Spawn(const std::vector<std::string>& argv, const std::string& out_path,
            const std::string& err_path) {
  pid_t pid = fork();
  if (pid != 0) return pid;
  const int out = ::open(out_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  const int err = ::open(err_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  const int devnull = ::open("/dev/null", O_RDONLY);
  if (out < 0 || err < 0 || devnull < 0) _exit(126);
  ::dup2(out, 1);
  ::dup2(err, 2);
  ::dup2(devnull, 0);
  for (int fd : {out, err, devnull}) {
    if (fd > 2) ::close(fd);
  }
  std::vector<char*> args;
  for (const std::string& a : argv) args.push_back(const_cast<char*>(a.c_str()));
  args.push_back(nullptr);
  ::execv(args[0], args.data());
  _exit(127);
}

std::string BinDir() {
  const char* dir = std::getenv("ROADCALIB_BINARY_DIR");
  return std::string(dir ? dir : "build") + "/bin";
}

std::string MakeTempDir(const std::string& prefix) {
  std::string tmpl = "/tmp/" + prefix + "_XXXXXX";
  return mkdtemp(tmpl.data());
}

bool ServerProcess::Start(const std::string& registry_dir,
                          const std::vector<std::string>& extra_args, int port) {
  // Started again (a restart on the same port): the previous run's process and files go first.
  if (pid_ > 0) {
    ::kill(pid_, SIGKILL);
    waitpid(pid_, nullptr, 0);
    pid_ = -1;
  }
  if (!dir_.empty()) std::filesystem::remove_all(dir_);
  dir_ = MakeTempDir("rc_server");
  const std::string port_file = dir_ + "/port";
  std::vector<std::string> argv = {BinDir() + "/roadcalib-server",
                                   "--listen",
                                   "127.0.0.1:" + std::to_string(port),
                                   "--registry",
                                   registry_dir,
                                   "--port_file",
                                   port_file};
  argv.insert(argv.end(), extra_args.begin(), extra_args.end());
  pid_ = Spawn(argv, dir_ + "/stdout", dir_ + "/stderr");
  for (int i = 0; i < 300; ++i) {
    std::ifstream in(port_file);
    if (in >> port_ && port_ > 0) return true;
    int st = 0;
    if (waitpid(pid_, &st, WNOHANG) == pid_) {
      pid_ = -1;
      return false;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  return false;
}

int ServerProcess::Stop() {
  if (pid_ <= 0) return -1;
  ::kill(pid_, SIGTERM);
  int st = 0;
  waitpid(pid_, &st, 0);
  pid_ = -1;
  return WIFEXITED(st) ? WEXITSTATUS(st) : -1;
}

ServerProcess::~ServerProcess() {
  if (pid_ > 0) {
    ::kill(pid_, SIGKILL);
    int st = 0;
    waitpid(pid_, &st, 0);
  }
  if (!dir_.empty()) std::filesystem::remove_all(dir_);
}

std::string ServerProcess::log() const { return Slurp(dir_ + "/stderr"); }

CommandResult RunCommand(const std::vector<std::string>& argv) {
  const std::string dir = MakeTempDir("rc_cmd");
  CommandResult r;
  const pid_t pid = Spawn(argv, dir + "/out", dir + "/err");
  int st = 0;
  waitpid(pid, &st, 0);
  r.exit_code = WIFEXITED(st) ? WEXITSTATUS(st) : -1;
  r.out = Slurp(dir + "/out");
  r.err = Slurp(dir + "/err");
  std::filesystem::remove_all(dir);
  return r;
}

}  // namespace roadcalib::testing
