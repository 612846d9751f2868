#include "client/client.h"

#include <grpcpp/create_channel.h>
#include <grpcpp/grpcpp.h>

#include <chrono>
#include <fstream>
#include <random>
#include <sstream>
#include <thread>

#include "absl/strings/cord.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "grpc/health/v1/health.grpc.pb.h"

namespace roadcalib::client {
namespace {

// One call within deadline_s. A read (retry_s > 0) that meets UNAVAILABLE or CANCELLED (a server
// restarting or busy, a replica draining, its connection not yet back; not the registry's own
// storage error, ERROR_KIND_REGISTRY_STORAGE) is sent again after about
// 50 ms, 100 ms, ... (at most 1 s apart, jittered) for up to retry_s, within the same deadline and
// under the same request id.
template <typename Req, typename Resp, typename Method>
absl::StatusOr<Resp> Call(v1::CalibrationService::Stub* stub, Method method, const Req& req,
                          double deadline_s, const std::string& token, double retry_s = 0) {
  const auto start = std::chrono::steady_clock::now();
  const auto deadline = std::chrono::system_clock::now() +
                        std::chrono::milliseconds(static_cast<int64_t>(deadline_s * 1000));
  thread_local std::mt19937_64 rng(std::random_device{}());
  const std::string request_id = absl::StrFormat("c%015x", rng() >> 4);
  std::chrono::duration<double> backoff(0.05);
  for (;;) {
    grpc::ClientContext ctx;
    if (!token.empty()) ctx.AddMetadata("authorization", "Bearer " + token);
    ctx.set_deadline(deadline);
    ctx.AddMetadata("x-request-id", request_id);
    Resp resp;
    const grpc::Status status = (stub->*method)(&ctx, req, &resp);
    if (status.ok()) return resp;
    const std::chrono::duration<double> waited = std::chrono::steady_clock::now() - start;
    const auto& trailers = ctx.GetServerTrailingMetadata();
    const auto kind = trailers.find(kErrorKindMetadata);
    // The server is up and its registry's storage failed: the same call fails again until an
    // operator mends the volume, so it is not sent again.
    const bool storage =
        kind != trailers.end() && absl::string_view(kind->second.data(), kind->second.size()) ==
                                      v1::ErrorKind_Name(v1::ERROR_KIND_REGISTRY_STORAGE);
    // This client never cancels its calls: CANCELLED is the server's (a drain cut the call, or
    // gRPC refused it at the instant of the server's SIGTERM), as retryable as UNAVAILABLE.
    if ((status.error_code() != grpc::StatusCode::UNAVAILABLE &&
         status.error_code() != grpc::StatusCode::CANCELLED) ||
        storage || waited.count() + backoff.count() > retry_s ||
        // An attempt needs time to answer; else the caller would get DEADLINE_EXCEEDED in place
        // of what the server said.
        std::chrono::system_clock::now() + backoff + std::chrono::milliseconds(50) >= deadline) {
      absl::Status out(static_cast<absl::StatusCode>(status.error_code()), status.error_message());
      if (kind != trailers.end()) {
        out.SetPayload(kErrorKindPayload,
                       absl::Cord(absl::string_view(kind->second.data(), kind->second.size())));
      }
      return out;
    }
    // Jittered, so that the clients a busy or restarting server refused together do not all come
    // back together.
    std::this_thread::sleep_for(backoff * std::uniform_real_distribution<double>(0.5, 1.0)(rng));
    backoff = std::min(2 * backoff, std::chrono::duration<double>(1.0));
  }
}

}  // namespace

v1::ErrorKind ErrorKindOf(const absl::Status& status) {
  const auto name = status.GetPayload(kErrorKindPayload);
  v1::ErrorKind kind = v1::ERROR_KIND_UNSPECIFIED;
  // A name this client does not know (a newer server's) stays UNSPECIFIED.
  if (name.has_value() && !v1::ErrorKind_Parse(std::string(*name), &kind)) {
    kind = v1::ERROR_KIND_UNSPECIFIED;
  }
  return kind;
}

absl::Status ValidateClientOptions(const ClientOptions& o) {
  if (o.target.empty()) return absl::InvalidArgumentError("target: must not be empty");
  if (o.read_deadline_s <= 0 || o.locate_deadline_s <= 0 || o.calibrate_deadline_s <= 0) {
    return absl::InvalidArgumentError("deadlines: must be positive");
  }
  if ((!o.tls_cert_file.empty() || !o.tls_key_file.empty()) && o.tls_ca_file.empty()) {
    // Without a CA the channel would be plaintext, the certificate unused and the token exposed.
    return absl::InvalidArgumentError(
        "tls_cert_file / tls_key_file: a client certificate needs tls_ca_file too (the CA that "
        "signed the server's certificate); without it the channel would be plaintext");
  }
  for (size_t i = 0; i < o.token.size(); ++i) {
    const unsigned char c = static_cast<unsigned char>(o.token[i]);
    // Sent as an HTTP/2 header: gRPC would abort the process on anything else.
    if (c < 0x21 || c > 0x7e) {
      return absl::InvalidArgumentError(
          absl::StrFormat("token: character %d is 0x%02x, not a printable ASCII character (it is "
                          "sent as a header; a line end from the file it was read from?)",
                          i + 1, c));
    }
  }
  if (!(o.retry_unavailable_s >= 0 && o.retry_unavailable_s <= 3600)) {
    return absl::InvalidArgumentError("retry_unavailable_s: must be in 0..3600");
  }
  if (o.max_message_mb < 4 || o.max_message_mb > 2047) {
    return absl::InvalidArgumentError("max_message_mb: must be in 4..2047");
  }
  return absl::OkStatus();
}

Client::Client(ClientOptions options, std::shared_ptr<grpc::Channel> channel)
    : options_(std::move(options)),
      channel_(std::move(channel)),
      stub_(v1::CalibrationService::NewStub(channel_)) {}

absl::StatusOr<std::unique_ptr<Client>> Client::Connect(const ClientOptions& options) {
  if (absl::Status s = ValidateClientOptions(options); !s.ok()) return s;
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(options.max_message_mb * 1024 * 1024);
  args.SetMaxSendMessageSize(options.max_message_mb * 1024 * 1024);
  // A dropped connection (a restart, a drained replica) is tried again within 0.1-1 s rather than
  // gRPC's 1-120 s, so that the reads' retries find the server once it is back. After a failed
  // connection the channel waits for a new name resolution, which gRPC spaces 30 s apart: a
  // client that called during a restart of its server then failed for up to 30 s after the server
  // was back (3 s and more with 0.15-1 s between resolutions; 0.2-0.4 s with 0.1 s). Resolutions
  // are asked for only while connections fail.
  args.SetInt(GRPC_ARG_INITIAL_RECONNECT_BACKOFF_MS, 100);
  args.SetInt(GRPC_ARG_MAX_RECONNECT_BACKOFF_MS, 1000);
  args.SetInt(GRPC_ARG_DNS_MIN_TIME_BETWEEN_RESOLUTIONS_MS, 100);
  std::shared_ptr<grpc::ChannelCredentials> creds = grpc::InsecureChannelCredentials();
  if (!options.tls_ca_file.empty()) {
    auto read = [](const std::string& path, std::string* out) {
      std::ifstream f(path, std::ios::binary);
      std::stringstream ss;
      ss << f.rdbuf();
      *out = ss.str();
      return static_cast<bool>(f) && !out->empty();
    };
    grpc::SslCredentialsOptions ssl;
    if (!read(options.tls_ca_file, &ssl.pem_root_certs)) {
      return absl::InvalidArgumentError(
          absl::StrCat("tls_ca_file ", options.tls_ca_file, ": cannot read"));
    }
    if (!options.tls_cert_file.empty() || !options.tls_key_file.empty()) {
      if (!read(options.tls_cert_file, &ssl.pem_cert_chain) ||
          !read(options.tls_key_file, &ssl.pem_private_key)) {
        return absl::InvalidArgumentError("tls_cert_file / tls_key_file: cannot read both");
      }
    }
    creds = grpc::SslCredentials(ssl);
  }
  auto channel = grpc::CreateCustomChannel(options.target, creds, args);
  if (!channel) return absl::InternalError("cannot create a channel to " + options.target);
  return std::unique_ptr<Client>(new Client(options, std::move(channel)));
}

absl::Status Client::WaitForReady(double seconds) {
  const auto deadline = std::chrono::system_clock::now() +
                        std::chrono::milliseconds(static_cast<int64_t>(seconds * 1000));
  if (channel_->WaitForConnected(deadline)) return absl::OkStatus();
  return absl::UnavailableError(
      absl::StrCat("cannot connect to ", options_.target, " within ", seconds, " s"));
}

absl::StatusOr<bool> Client::Healthy(const std::string& service) {
  auto stub = grpc::health::v1::Health::NewStub(channel_);
  grpc::ClientContext ctx;
  ctx.set_deadline(
      std::chrono::system_clock::now() +
      std::chrono::milliseconds(static_cast<int64_t>(options_.read_deadline_s * 1000)));
  grpc::health::v1::HealthCheckRequest req;
  req.set_service(service);
  grpc::health::v1::HealthCheckResponse resp;
  const grpc::Status status = stub->Check(&ctx, req, &resp);
  if (!status.ok()) {
    return absl::Status(static_cast<absl::StatusCode>(status.error_code()), status.error_message());
  }
  return resp.status() == grpc::health::v1::HealthCheckResponse::SERVING;
}

#define RC_CLIENT_CALL_RETRY(Name, Deadline, Retry)                                               \
  absl::StatusOr<v1::Name##Response> Client::Name(const v1::Name##Request& req) {                 \
    return Call<v1::Name##Request, v1::Name##Response>(stub_.get(),                               \
                                                       &v1::CalibrationService::Stub::Name, req,  \
                                                       options_.Deadline, options_.token, Retry); \
  }
// Writes are sent once: a step the server published before the connection dropped would be
// published again.
#define RC_CLIENT_CALL(Name, Deadline) RC_CLIENT_CALL_RETRY(Name, Deadline, 0)
#define RC_CLIENT_READ(Name, Deadline) \
  RC_CLIENT_CALL_RETRY(Name, Deadline, options_.retry_unavailable_s)

RC_CLIENT_CALL(PutSite, read_deadline_s)
RC_CLIENT_CALL(CalibrateIntrinsics, calibrate_deadline_s)
RC_CLIENT_CALL(PutIntrinsics, read_deadline_s)
RC_CLIENT_CALL(SolveExtrinsics, calibrate_deadline_s)
RC_CLIENT_CALL(PutExtrinsics, read_deadline_s)
RC_CLIENT_CALL(Georeference, calibrate_deadline_s)
RC_CLIENT_CALL(FitRoad, calibrate_deadline_s)
RC_CLIENT_CALL(TrainMapper, calibrate_deadline_s)
RC_CLIENT_READ(PixelToWGS84, locate_deadline_s)
RC_CLIENT_READ(WGS84ToPixel, locate_deadline_s)
RC_CLIENT_READ(GetSite, read_deadline_s)
RC_CLIENT_READ(GetCalibration, read_deadline_s)
RC_CLIENT_READ(ListSites, read_deadline_s)
RC_CLIENT_READ(ListVersions, read_deadline_s)
RC_CLIENT_CALL(RestoreVersion, read_deadline_s)
RC_CLIENT_CALL(DeleteSite, read_deadline_s)
RC_CLIENT_CALL(PruneSite, calibrate_deadline_s)
RC_CLIENT_CALL(PurgeTrash, calibrate_deadline_s)
RC_CLIENT_CALL(ListTrash, read_deadline_s)
RC_CLIENT_CALL(UndeleteSite, read_deadline_s)
#undef RC_CLIENT_READ
#undef RC_CLIENT_CALL
#undef RC_CLIENT_CALL_RETRY

}  // namespace roadcalib::client
