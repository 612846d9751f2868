// roadcalib-server: the roadcalib.v1.CalibrationService over gRPC.
#include <fcntl.h>
#include <grpc/support/log.h>
#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <openssl/bio.h>
#include <openssl/err.h>
#include <openssl/evp.h>
#include <openssl/pem.h>
#include <openssl/x509.h>
#include <signal.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <optional>
#include <sstream>
#include <thread>
#include <utility>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/reflection.h"
#include "absl/flags/usage.h"
#include "absl/flags/usage_config.h"
#include "absl/status/status.h"
#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/synchronization/mutex.h"
#include "core/command_line.h"
#include "core/extrinsics.h"
#include "core/georeference.h"
#include "core/intrinsics.h"
#include "core/mapper.h"
#include "core/road.h"
#include "server/auth.h"
#include "server/log.h"
#include "server/registry.h"
#include "server/service.h"

ABSL_FLAG(std::string, listen, "127.0.0.1:50051",
          "Address to serve on, host:port (port 0 picks a free port). Env: ROADCALIB_LISTEN.");
ABSL_FLAG(std::string, registry, "",
          "Registry directory (shared by replicas). Env: ROADCALIB_REGISTRY.");
ABSL_FLAG(bool, create_registry, true,
          "Initialise the registry directory if it holds none. Env: ROADCALIB_CREATE_REGISTRY.");
ABSL_FLAG(bool, reflection, false, "Enable gRPC server reflection. Env: ROADCALIB_REFLECTION.");
ABSL_FLAG(double, drain_seconds, 20,
          "On SIGTERM/SIGINT, how long in-flight calls may take to finish before they are "
          "cancelled. Env: ROADCALIB_DRAIN_SECONDS.");
ABSL_FLAG(int, max_message_mb, 1024,
          "Largest request/response message in MiB (point clouds travel in one message: 16 bytes "
          "a point). Env: ROADCALIB_MAX_MESSAGE_MB.");
ABSL_FLAG(int, worker_threads, 2,
          "Threads for the heavy calibration steps. Env: ROADCALIB_WORKER_THREADS.");
ABSL_FLAG(int64_t, locator_cache_entries, 64,
          "Cameras kept ready to locate (LRU; ~20-30 MB each for a 1920x1080 ray-cast mapper, "
          "more for larger images). A fusion deployment that locates on more cameras per replica "
          "needs more, or its calls rebuild a mapper each. Env: ROADCALIB_LOCATOR_CACHE_ENTRIES.");
ABSL_FLAG(int64_t, max_queued_steps, 16,
          "Calibration steps (and PruneSite, PurgeTrash, ListTrash calls) waiting for a worker; "
          "more are refused with UNAVAILABLE (each holds "
          "its request in memory). Env: ROADCALIB_MAX_QUEUED_STEPS.");
ABSL_FLAG(int64_t, inline_locate_pixels, 20000,
          "PixelToWGS84/WGS84ToPixel calls of more pixels run on a pool of --worker_threads "
          "threads instead of gRPC's, so that a few huge calls cannot hold every core. Env: "
          "ROADCALIB_INLINE_LOCATE_PIXELS.");
ABSL_FLAG(int64_t, max_queued_large_locates, 4,
          "Such large calls waiting for that pool; more are refused with UNAVAILABLE. Env: "
          "ROADCALIB_MAX_QUEUED_LARGE_LOCATES.");
ABSL_FLAG(int, log_one_in_ok_locates, 100,
          "Log one in this many successful PixelToWGS84/WGS84ToPixel calls (errors and other RPCs "
          "always). Env: ROADCALIB_LOG_ONE_IN_OK_LOCATES.");
ABSL_FLAG(int64_t, max_pixels_per_request, 1000000,
          "PixelToWGS84 pixels / WGS84ToPixel points per call; more: RESOURCE_EXHAUSTED. Env: "
          "ROADCALIB_MAX_PIXELS_PER_REQUEST.");
ABSL_FLAG(int64_t, max_points_per_request, 50000000,
          "FitRoad scan points per call. Env: ROADCALIB_MAX_POINTS_PER_REQUEST.");
ABSL_FLAG(int64_t, max_images_per_request, 500,
          "CalibrateIntrinsics views per call. Env: ROADCALIB_MAX_IMAGES_PER_REQUEST.");
ABSL_FLAG(int64_t, max_correspondences_per_request, 100000,
          "SolveExtrinsics cones / Georeference control points per call. Env: "
          "ROADCALIB_MAX_CORRESPONDENCES_PER_REQUEST.");
ABSL_FLAG(std::string, tls_cert_file, "",
          "PEM certificate chain of the server: serve TLS (with --tls_key_file). Env: "
          "ROADCALIB_TLS_CERT_FILE.");
ABSL_FLAG(std::string, tls_key_file, "",
          "PEM private key of the server. Env: ROADCALIB_TLS_KEY_FILE.");
ABSL_FLAG(std::string, tls_client_ca_file, "",
          "PEM roots of client certificates: require and verify one (mTLS). Env: "
          "ROADCALIB_TLS_CLIENT_CA_FILE.");
ABSL_FLAG(std::string, tokens_file, "",
          "Tokens with scopes and sites (server/auth.h): every RPC but health needs one. Loaded "
          "again when the file changes, or on SIGHUP. Env: ROADCALIB_TOKENS_FILE.");
ABSL_FLAG(std::string, port_file, "",
          "Write the bound port to this file once serving (for tests and supervisors). Env: "
          "ROADCALIB_PORT_FILE.");

namespace {

std::atomic<int> g_signal{0};
int g_signal_pipe[2] = {-1, -1};

std::atomic<bool> g_hangup{false};

// SIGHUP (a closed terminal, or an operator expecting a reload) must not end the server without a
// drain or a log line, as its default did: the registry watch reloads the tokens file on it (and
// logs that), and nothing else.
void OnHangup(int) { g_hangup.store(true); }

// At start and at each reload: group access is how a pod's fsGroup reads its secret (deploy/:
// 0440); others' is a leak.
void WarnIfOpenToEveryone(const std::string& tokens_file) {
  struct stat st;
  if (::stat(tokens_file.c_str(), &st) == 0 && (st.st_mode & S_IRWXO) != 0) {
    roadcalib::server::LogEvent(
        "warning", absl::StrFormat("--tokens_file %s is open to every user (mode %04o): "
                                   "chmod o-rwx it",
                                   tokens_file, st.st_mode & 07777));
  }
}

void OnSignal(int sig) {
  const int saved_errno = errno;  // the interrupted code may be about to read it
  g_signal.store(sig);
  char c = 1;
  ssize_t unused = ::write(g_signal_pipe[1], &c, 1);  // non-blocking: never stalls the handler
  (void)unused;
  errno = saved_errno;
}

bool IsServerFlagFile(absl::string_view file) { return absl::EndsWith(file, "server/main.cc"); }

// The environment variable of a flag of this file: ROADCALIB_<FLAG>.
std::string EnvVarOf(absl::string_view flag_name) {
  return absl::StrCat("ROADCALIB_", absl::AsciiStrToUpper(flag_name));
}

// Every flag of this file takes ROADCALIB_<FLAG> from the environment. The flags are walked from
// abseil's registry rather than listed, so that a new flag cannot lack its variable. Applied
// before the command line is parsed, which then overrides them. INVALID_ARGUMENT naming the
// variable when its value does not parse as the flag's type.
absl::Status ApplyEnvironment() {
  for (const auto& [name, flag] : absl::GetAllFlags()) {
    if (!IsServerFlagFile(flag->Filename())) continue;
    const std::string var = EnvVarOf(name);
    const char* value = std::getenv(var.c_str());
    if (value == nullptr) continue;
    std::string error;
    if (!flag->ParseFrom(value, &error)) {
      return absl::InvalidArgumentError(absl::StrCat(var, "='", value, "': ", error));
    }
  }
  return absl::OkStatus();
}

// Levenshtein distance, for naming the variable a mistyped one meant.
size_t EditDistance(absl::string_view a, absl::string_view b) {
  std::vector<size_t> row(b.size() + 1);
  for (size_t j = 0; j <= b.size(); ++j) row[j] = j;
  for (size_t i = 1; i <= a.size(); ++i) {
    size_t diagonal = row[0];
    row[0] = i;
    for (size_t j = 1; j <= b.size(); ++j) {
      const size_t above = row[j];
      row[j] = std::min({row[j] + 1, row[j - 1] + 1, diagonal + (a[i - 1] != b[j - 1])});
      diagonal = above;
    }
  }
  return row[b.size()];
}

// The CLI's own variables, set beside the server's in its container for the exec health probe
// (deploy/base/deployment.yaml), and the variables Kubernetes injects for a Service named
// `roadcalib` (ROADCALIB_PORT, ROADCALIB_SERVICE_HOST, ...): never a mistyped server variable.
bool IsKnownOtherVariable(absl::string_view var) {
  for (const char* client : {"ROADCALIB_SERVER", "ROADCALIB_TOKEN", "ROADCALIB_TLS_CA_FILE",
                             "ROADCALIB_TLS_CLIENT_CERT_FILE", "ROADCALIB_TLS_CLIENT_KEY_FILE"}) {
    if (var == client) return true;
  }
  return absl::StartsWith(var, "ROADCALIB_SERVICE_") || absl::StartsWith(var, "ROADCALIB_PORT");
}

// A ROADCALIB_* variable that is no flag's would be ignored, and a mistyped one can turn a
// setting off unseen (ROADCALIB_TOKEN_FILE: a server without authentication). One within 3 edits
// of a flag's variable stops the server, naming that one; others are logged, and the client's
// and Kubernetes' own (IsKnownOtherVariable) pass.
absl::Status CheckUnknownVariables() {
  std::vector<std::string> known;
  for (const auto& [name, flag] : absl::GetAllFlags()) {
    if (IsServerFlagFile(flag->Filename())) {
      known.push_back(EnvVarOf(name));
    }
  }
  for (char** e = environ; *e != nullptr; ++e) {
    const absl::string_view entry(*e);
    const absl::string_view var = entry.substr(0, entry.find('='));
    if (!absl::StartsWith(var, "ROADCALIB_") || IsKnownOtherVariable(var) ||
        std::find(known.begin(), known.end(), var) != known.end()) {
      continue;
    }
    std::string nearest;
    size_t best = 4;
    for (const std::string& k : known) {
      if (const size_t d = EditDistance(var, k); d < best) best = d, nearest = k;
    }
    if (!nearest.empty()) {
      return absl::InvalidArgumentError(
          absl::StrCat(var, " is not a variable of roadcalib-server: did you mean ", nearest, "?"));
    }
    roadcalib::server::LogEvent("warning",
                                absl::StrCat(var,
                                             " is not a variable of roadcalib-server (ignored; its "
                                             "variables are ROADCALIB_<FLAG>, see --help)"));
  }
  return absl::OkStatus();
}

// The server takes no positional arguments, so any left after flag parsing is a mistake; most
// often `--bool_flag false`, which abseil reads as `--bool_flag` (true) and a stray "false".
std::string UnexpectedArgumentsMessage(int argc, char** argv, const std::vector<char*>& rest) {
  std::string msg = "unexpected argument";
  if (rest.size() > 2) msg += "s";
  for (size_t i = 1; i < rest.size(); ++i) {
    absl::StrAppend(&msg, i == 1 ? " '" : ", '", rest[i], "'");
  }
  msg += " (roadcalib-server takes flags only)";
  // argv is unchanged by parsing: find each stray true/false right after a bool flag.
  for (int i = 2; i < argc; ++i) {
    const std::string value = argv[i];
    const std::string prev = argv[i - 1];
    if (value != "true" && value != "false" && value != "1" && value != "0") continue;
    const size_t start = prev.find_first_not_of('-');
    if (start == 0 || start == std::string::npos || prev.find('=') != std::string::npos) continue;
    const std::string name = prev.substr(start);
    const absl::CommandLineFlag* flag = absl::FindCommandLineFlag(name);
    if (flag != nullptr && flag->IsOfType<bool>()) {
      absl::StrAppend(&msg, "; a bool flag takes its value after '=': --", name, "=", value);
    }
  }
  return msg;
}

}  // namespace

// --listen's HOST:PORT (a bracketed IPv6 host, or gRPC's unix:PATH): gRPC itself reads a port past
// 65535 modulo 65536 and a missing one as 443, serving somewhere no client looks.
absl::Status CheckListenAddress(const std::string& listen) {
  if (absl::StartsWith(listen, "unix:") || absl::StartsWith(listen, "unix-abstract:")) {
    return absl::OkStatus();
  }
  const size_t colon = listen.rfind(':');
  const std::string host = colon == std::string::npos ? listen : listen.substr(0, colon);
  const std::string port = colon == std::string::npos ? "" : listen.substr(colon + 1);
  int value = -1;
  if (port.empty() || !std::all_of(port.begin(), port.end(), absl::ascii_isdigit) ||
      !absl::SimpleAtoi(port, &value) || value > 65535) {
    return absl::InvalidArgumentError(absl::StrCat(
        "--listen: '", listen, "' is not HOST:PORT with a port in 0..65535 (0: any free port)"));
  }
  if (host.empty() || (absl::StrContains(host, ':') && host.front() != '[')) {
    return absl::InvalidArgumentError(
        absl::StrCat("--listen: '", listen,
                     "': the host is missing or an unbracketed IPv6 address ([::1]:PORT)"));
  }
  return absl::OkStatus();
}

// gRPC core's own lines (a TLS handshake a plaintext client failed, a bind error) as the log's
// JSON lines, not its plain "E1225 ..." text among them. Its errors are the peers' or the
// setup's, which the server survives: warnings.
void LogFromGrpc(gpr_log_func_args* args) {
  const char* file = args->file != nullptr ? std::strrchr(args->file, '/') : nullptr;
  roadcalib::server::LogEvent(
      args->severity == GPR_LOG_SEVERITY_ERROR ? "warning" : "info",
      absl::StrCat("grpc: ", args->message != nullptr ? args->message : "", " (",
                   file != nullptr ? file + 1 : (args->file ? args->file : "?"), ":", args->line,
                   ")"));
}

// gRPC reports a certificate or key that is not PEM, or a key that is not the certificate's, only
// as a failed bind ("cannot listen"): checked here first, with the reason.
absl::Status CheckCertificateAndKey(const std::string& cert_pem, const std::string& key_pem) {
  BIO* cert_bio = BIO_new_mem_buf(cert_pem.data(), static_cast<int>(cert_pem.size()));
  X509* cert = cert_bio ? PEM_read_bio_X509(cert_bio, nullptr, nullptr, nullptr) : nullptr;
  BIO* key_bio = BIO_new_mem_buf(key_pem.data(), static_cast<int>(key_pem.size()));
  // No passphrase: OpenSSL's default would prompt on a terminal and hang the start.
  pem_password_cb* no_passphrase = [](char*, int, int, void*) { return 0; };
  EVP_PKEY* key =
      key_bio ? PEM_read_bio_PrivateKey(key_bio, nullptr, no_passphrase, nullptr) : nullptr;
  absl::Status s;
  if (cert == nullptr) {
    s = absl::InvalidArgumentError("--tls_cert_file: not a PEM certificate");
  } else if (key == nullptr) {
    s = absl::InvalidArgumentError(
        "--tls_key_file: not a PEM private key (or one encrypted with a passphrase)");
  } else if (X509_check_private_key(cert, key) != 1) {
    s = absl::InvalidArgumentError(
        "--tls_key_file: the key does not belong to --tls_cert_file's certificate");
  }
  EVP_PKEY_free(key);
  X509_free(cert);
  BIO_free(key_bio);
  BIO_free(cert_bio);
  ERR_clear_error();  // gRPC reads its own errors from this thread's queue
  return s;
}

int main(int argc, char** argv) {
  using roadcalib::server::LogEvent;
  // Debian's abseil checks every absl::Mutex acquisition (gRPC's locks included) for lock-order
  // cycles, a debugging aid: 5-9% of the server's CPU samples under single-pixel load (perf),
  // though the QPS moved within run-to-run noise. The tests, which link the service without this
  // main, keep the check.
  absl::SetMutexDeadlockDetectionMode(absl::OnDeadlockCycle::kIgnore);
  // abseil's --help lists the flags of files named after the binary; ours live in main.cc.
  absl::FlagsUsageConfig usage;
  usage.contains_help_flags = IsServerFlagFile;
  usage.contains_helpshort_flags = usage.contains_help_flags;
  // What an operator needs to know of a binary: its release, the registry format it reads and
  // the version of each step's algorithm (an artifact of an older one is reported outdated).
  usage.version_string = [] {
    return absl::StrCat(
        "roadcalib-server (", roadcalib::server::kServerVersion, ")\nregistry format ",
        roadcalib::server::kRegistryFormat, "\nalgorithms: CalibrateIntrinsics/",
        roadcalib::kIntrinsicsAlgorithm, " SolveExtrinsics/", roadcalib::kExtrinsicsAlgorithm,
        " Georeference/", roadcalib::kGeoreferenceAlgorithm, " FitRoad/",
        roadcalib::kRoadFitAlgorithm, " TrainMapper/", roadcalib::kMapperAlgorithm, "\n");
  };
  absl::SetFlagsUsageConfig(usage);
  absl::SetProgramUsageMessage(
      "roadcalib-server --listen HOST:PORT --registry DIR [flags]\n"
      "Serves roadcalib.v1.CalibrationService, grpc.health.v1.Health and (with --reflection)\n"
      "server reflection. Every flag has an environment variable (ROADCALIB_<FLAG>).");
  if (absl::Status s = CheckUnknownVariables(); !s.ok()) {
    LogEvent("error", std::string(s.message()));
    return 2;
  }
  if (absl::Status s = ApplyEnvironment(); !s.ok()) {
    LogEvent("error", std::string(s.message()));
    return 2;
  }
  const std::vector<char*> positional = roadcalib::ParseCommandLine(argc, argv);
  if (positional.size() > 1) {
    LogEvent("error", UnexpectedArgumentsMessage(argc, argv, positional));
    return 2;
  }

  gpr_set_log_function(LogFromGrpc);
  // A file-size limit (ulimit -f) would kill the process at the write that crosses it; ignored,
  // the write fails with EFBIG and the call with RESOURCE_EXHAUSTED, as on a full disk.
  ::signal(SIGXFSZ, SIG_IGN);
  // Before anything says the server is up (the port file): a SIGHUP then must not end it.
  // SA_RESTART: a registry open() or fsync() it interrupts is resumed, not failed with EINTR.
  struct sigaction hup = {};
  hup.sa_handler = OnHangup;
  hup.sa_flags = SA_RESTART;
  sigemptyset(&hup.sa_mask);
  ::sigaction(SIGHUP, &hup, nullptr);
  if (absl::Status s = CheckListenAddress(absl::GetFlag(FLAGS_listen)); !s.ok()) {
    LogEvent("error", std::string(s.message()));
    return 2;
  }
  const std::string registry_dir = absl::GetFlag(FLAGS_registry);
  if (registry_dir.empty()) {
    LogEvent("error", "--registry (or ROADCALIB_REGISTRY) is required");
    return 2;
  }
  if (const double drain = absl::GetFlag(FLAGS_drain_seconds);
      !std::isfinite(drain) || drain < 0 || drain > 3600) {
    LogEvent("error", "--drain_seconds must be in 0..3600");
    return 2;
  }
  const int max_mb = absl::GetFlag(FLAGS_max_message_mb);
  if (max_mb < 4 || max_mb > 2047) {
    LogEvent("error", "--max_message_mb must be in 4..2047");
    return 2;
  }
  roadcalib::server::ServiceOptions options;
  options.worker_threads = absl::GetFlag(FLAGS_worker_threads);
  options.log_one_in_ok_locates = absl::GetFlag(FLAGS_log_one_in_ok_locates);
  options.max_response_bytes = static_cast<size_t>(max_mb) << 20;
  for (const auto& [flag, field] :
       {std::pair{&FLAGS_locator_cache_entries, &options.locator_cache_entries},
        std::pair{&FLAGS_max_queued_steps, &options.max_queued_steps},
        std::pair{&FLAGS_inline_locate_pixels, &options.inline_locate_pixels},
        std::pair{&FLAGS_max_queued_large_locates, &options.max_queued_large_locates},
        std::pair{&FLAGS_max_pixels_per_request, &options.max_pixels_per_request},
        std::pair{&FLAGS_max_points_per_request, &options.max_points_per_request},
        std::pair{&FLAGS_max_images_per_request, &options.max_images_per_request},
        std::pair{&FLAGS_max_correspondences_per_request,
                  &options.max_correspondences_per_request}}) {
    // Every count is at least 1 (a negative one would wrap), named by its flag; but
    // --inline_locate_pixels 0 sends every locate to the pool.
    const int64_t value = absl::GetFlag(*flag);
    const int64_t least = flag == &FLAGS_inline_locate_pixels ? 0 : 1;
    if (value < least) {
      LogEvent("error", absl::StrCat("--", absl::GetFlagReflectionHandle(*flag).Name(),
                                     " must be >= ", least, ", got ", value));
      return 2;
    }
    *field = static_cast<size_t>(value);
  }
  const std::string tokens_file = absl::GetFlag(FLAGS_tokens_file);
  // Taken before the load: a change while it reads is seen by the first watch tick.
  const std::optional<roadcalib::server::FileStamp> tokens_stamp =
      tokens_file.empty() ? std::nullopt : roadcalib::server::StampOf(tokens_file);
  if (const std::string& tf = tokens_file; !tf.empty()) {
    absl::StatusOr<std::shared_ptr<const roadcalib::server::TokenTable>> tokens =
        roadcalib::server::TokenTable::Load(tf);
    if (!tokens.ok()) {
      LogEvent("error", tokens.status().ToString());
      return 2;
    }
    options.tokens = *tokens;
  }
  if (auto s = roadcalib::server::ValidateServiceOptions(options); !s.ok()) {
    LogEvent("error", s.ToString());
    return 2;
  }

  grpc::EnableDefaultHealthCheckService(true);
  if (absl::GetFlag(FLAGS_reflection)) grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  int port = 0;
  std::shared_ptr<grpc::ServerCredentials> creds = grpc::InsecureServerCredentials();
  const std::string cert_file = absl::GetFlag(FLAGS_tls_cert_file);
  const std::string key_file = absl::GetFlag(FLAGS_tls_key_file);
  const std::string client_ca_file = absl::GetFlag(FLAGS_tls_client_ca_file);
  if (!cert_file.empty() || !key_file.empty() || !client_ca_file.empty()) {
    auto read = [](const std::string& path, std::string* out) {
      std::ifstream f(path, std::ios::binary);
      std::stringstream ss;
      ss << f.rdbuf();
      *out = ss.str();
      return static_cast<bool>(f) && !out->empty();
    };
    grpc::SslServerCredentialsOptions::PemKeyCertPair pair;
    if (!read(cert_file, &pair.cert_chain) || !read(key_file, &pair.private_key)) {
      LogEvent("error", "--tls_cert_file and --tls_key_file: both must name readable PEM files");
      return 2;
    }
    if (absl::Status s = CheckCertificateAndKey(pair.cert_chain, pair.private_key); !s.ok()) {
      LogEvent("error", std::string(s.message()));
      return 2;
    }
    grpc::SslServerCredentialsOptions ssl(
        client_ca_file.empty() ? GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE
                               : GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY);
    if (!client_ca_file.empty() && !read(client_ca_file, &ssl.pem_root_certs)) {
      LogEvent("error", "--tls_client_ca_file: cannot read " + client_ca_file);
      return 2;
    }
    ssl.pem_key_cert_pairs.push_back(pair);
    creds = grpc::SslServerCredentials(ssl);
  }
  // Opened (and created) once every flag, the tokens and the TLS files are known good: a start
  // that fails on them leaves no registry behind.
  auto registry =
      roadcalib::server::Registry::Open(registry_dir, absl::GetFlag(FLAGS_create_registry));
  if (!registry.ok()) {
    LogEvent("error", registry.status().ToString());
    return 1;
  }
  roadcalib::server::CalibrationService service(registry->get(), options);
  // The service holds the table now; this copy would keep a revoked one alive.
  const bool tokens_required = options.tokens != nullptr;
  options.tokens.reset();
  builder.AddListeningPort(absl::GetFlag(FLAGS_listen), creds, &port);
  // gRPC sets SO_REUSEPORT by default, which lets a second server bind a port already in use and
  // silently take part of its traffic (an old binary, another site's registry). Fail instead.
  builder.AddChannelArgument(GRPC_ARG_ALLOW_REUSEPORT, 0);
  builder.SetMaxReceiveMessageSize(max_mb * 1024 * 1024);
  builder.SetMaxSendMessageSize(max_mb * 1024 * 1024);
  builder.RegisterService(&service);
  // From the moment calls can arrive, and so before the port file says the server is up, a
  // SIGTERM drains. A signal before the main loop waits stays in the pipe. SA_RESTART, as for
  // SIGHUP: a slow call it interrupts in another thread (open() on a network mount) is resumed.
  if (::pipe2(g_signal_pipe, O_CLOEXEC) != 0 ||
      ::fcntl(g_signal_pipe[1], F_SETFL, O_NONBLOCK) != 0) {
    LogEvent("error", absl::StrCat("cannot create the signal pipe: ", std::strerror(errno)));
    return 1;
  }
  struct sigaction sa = {};
  sa.sa_handler = OnSignal;
  sa.sa_flags = SA_RESTART;
  sigemptyset(&sa.sa_mask);
  ::sigaction(SIGTERM, &sa, nullptr);
  ::sigaction(SIGINT, &sa, nullptr);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (!server || port == 0) {
    LogEvent("error", absl::StrCat("cannot listen on ", absl::GetFlag(FLAGS_listen),
                                   " (address in use by another process, or not local?)"));
    return 1;
  }
  if (const std::string pf = absl::GetFlag(FLAGS_port_file); !pf.empty()) {
    // A supervisor waits for this file: one that cannot be written is a failed start.
    const std::string tmp = pf + ".tmp";
    std::ofstream out(tmp);
    out << port << "\n";
    out.close();
    if (!out || std::rename(tmp.c_str(), pf.c_str()) != 0) {
      LogEvent("error", absl::StrCat("--port_file: cannot write ", pf, ": ", std::strerror(errno)));
      server->Shutdown();
      return 1;  // before any thread of main's is started
    }
  }
  grpc::HealthCheckServiceInterface* health = server->GetHealthCheckService();
  // The service by name too: a probe that names it (grpc_health_probe -service) must not get
  // NOT_FOUND.
  health->SetServingStatus(roadcalib::v1::CalibrationService::service_full_name(), true);
  health->SetServingStatus(true);
  // Readiness follows the registry: while the volume is gone (its FORMAT: unmounted under the
  // server, the directory moved) the service's own name, which the readiness probe asks, is
  // NOT_SERVING, as every call is UNAVAILABLE meanwhile. "" (the liveness probe's: the process)
  // stays SERVING: restarted, a replica would find no registry, or with --create_registry make an
  // empty one on the bare mount point.
  const std::string service_name = roadcalib::v1::CalibrationService::service_full_name();
  absl::Mutex health_mu;
  bool draining = false;  // guarded by health_mu: once set, nothing makes the server SERVING
  roadcalib::server::TokensFileWatch tokens_watch(
      tokens_file, tokens_stamp,
      [&service](std::shared_ptr<const roadcalib::server::TokenTable> t) {
        return service.ReplaceTokens(std::move(t));
      });
  std::thread registry_watch([&] {
    bool serving = true;
    for (int tick = 1;; ++tick) {
      {
        absl::MutexLock lock(&health_mu);
        if (health_mu.AwaitWithTimeout(absl::Condition(&draining), absl::Seconds(1))) return;
      }
      const bool hangup = g_hangup.exchange(false);
      if (!tokens_file.empty()) {
        // A changed tokens file (or SIGHUP) is loaded again: tokens rotate without a restart.
        if (std::optional<roadcalib::server::TokensFileWatch::Report> r =
                tokens_watch.Tick(hangup)) {
          LogEvent(r->reloaded ? "info" : "error", r->message);
          if (r->reloaded) WarnIfOpenToEveryone(tokens_file);
        }
      } else if (hangup) {
        LogEvent("warning",
                 "SIGHUP: there is no --tokens_file to reload, and flags are read at start only; "
                 "restart the server (SIGTERM drains) to apply a change");
      }
      // Outside the lock: a stat() hung on a network mount must not hold up the drain.
      const absl::Status root = (*registry)->CheckRoot();
      // Once a minute: a pixel table a prune removed frees its space once no cache maps it.
      if (tick % 60 == 0 && root.ok()) {
        if (const int dropped = service.DropLocatorsOfRemovedTables(); dropped > 0) {
          LogEvent("info", absl::StrCat("dropped ", dropped,
                                        " cached locator(s) whose pixel table was removed"));
        }
      }
      absl::MutexLock lock(&health_mu);
      if (draining) return;
      if (root.ok() == serving) continue;
      serving = root.ok();
      health->SetServingStatus(service_name, serving);
      LogEvent(serving ? "info" : "error",
               serving ? std::string("registry back: serving again")
                       : absl::StrCat(root.message(), ": NOT_SERVING until it is back"));
    }
  });

  LogEvent("info",
           absl::StrCat("serving on ", absl::GetFlag(FLAGS_listen), " (port ", port, "), registry ",
                        registry_dir, ", ", roadcalib::server::kServerVersion, ", TLS ",
                        cert_file.empty()        ? "off"
                        : client_ca_file.empty() ? "on"
                                                 : "on with client certificates (mTLS)",
                        ", tokens ", tokens_required ? "required" : "off"));
  // Setups that work but that an operator should hear of at start, not at the first write.
  if (::access(registry_dir.c_str(), W_OK) != 0) {
    LogEvent("warning", absl::StrCat("registry ", registry_dir,
                                     " is not writable by this process (", std::strerror(errno),
                                     "): reads and locates serve, every call that publishes "
                                     "fails UNAVAILABLE"));
  }
  if (tokens_required && cert_file.empty()) {
    LogEvent("warning",
             "tokens are required but TLS is off: they cross the network in plaintext (give "
             "--tls_cert_file and --tls_key_file, or keep the listener on a private network)");
  }
  if (!tokens_file.empty()) WarnIfOpenToEveryone(tokens_file);

  char c;
  while (::read(g_signal_pipe[0], &c, 1) < 0 && errno == EINTR) {
  }
  const double drain = absl::GetFlag(FLAGS_drain_seconds);
  LogEvent("info", absl::StrCat("signal ", g_signal.load(), ": draining in-flight calls (up to ",
                                drain, " s)"));
  // NOT_SERVING for health calls already in flight; Shutdown() below closes the listener, so new
  // calls and probes fail to connect from here on (readiness drops) while running calls finish.
  const auto deadline = std::chrono::system_clock::now() +
                        std::chrono::milliseconds(static_cast<int64_t>(drain * 1000));
  service.BeginDrain(deadline);
  {
    absl::MutexLock lock(&health_mu);
    draining = true;
    health->SetServingStatus(false);
  }
  // Shutdown() waits for running steps even past the deadline (a callback holds the server until
  // it finishes); a watchdog ends the process a little after the deadline, and a second signal
  // ends it at once. Both are safe: publishing is atomic, so nothing half-written is ever visible.
  std::thread([drain] {
    char c2;
    std::this_thread::sleep_for(
        std::chrono::milliseconds(static_cast<int64_t>(drain * 1000) + 2000));
    LogEvent("warning", "drain deadline passed with steps still running: exiting");
    (void)c2;
    std::_Exit(3);
  }).detach();
  std::thread([] {
    char c2;
    while (::read(g_signal_pipe[0], &c2, 1) < 0 && errno == EINTR) {
    }
    LogEvent("warning", "second signal: exiting without waiting for running steps");
    std::_Exit(3);
  }).detach();
  server->Shutdown(deadline);
  server->Wait();
  registry_watch.join();  // after the watchdog started: it ends a watch hung in a stat()
  LogEvent("info", "stopped");
  return 0;
}
