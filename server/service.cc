#include "server/service.h"

#include <google/protobuf/util/json_util.h>
#include <malloc.h>
#include <sys/stat.h>

#include <chrono>
#include <cmath>
#include <cstring>
#include <map>
#include <set>

#include "absl/strings/cord.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_replace.h"
#include "absl/strings/strip.h"
#include "core/camera.h"
#include "core/extrinsics.h"
#include "core/georeference.h"
#include "core/image.h"
#include "core/intrinsics.h"
#include "core/json.h"
#include "core/mapper.h"
#include "core/pixel_table.h"
#include "core/pointcloud_io.h"
#include "core/road.h"
#include "server/convert.h"
#include "server/log.h"

namespace roadcalib::server {
namespace {

// The caller of the RPC running on this thread (set around Do*), for per-site filtering.
thread_local const Principal* current_principal = nullptr;
// The call running on this thread, so that long steps can poll for its cancellation.
thread_local grpc::CallbackServerContext* current_ctx = nullptr;

std::function<bool()> CancelCheck() {
  grpc::CallbackServerContext* ctx = current_ctx;
  if (ctx == nullptr) return {};
  return [ctx] { return ctx->IsCancelled(); };
}

// Before a step publishes: a call its client gave up on (deadline, hang-up, the end of a drain)
// publishes nothing, since `roadcalib calibrate` has rolled back or will re-run it by then.
absl::Status StillWanted(const char* rpc) {
  if (current_ctx != nullptr && current_ctx->IsCancelled()) {
    return absl::CancelledError(
        absl::StrCat(rpc, ": cancelled before it published (nothing was published)"));
  }
  return absl::OkStatus();
}

// What the client of a cancelled call was told: DEADLINE_EXCEEDED once its deadline passed,
// CANCELLED otherwise (it hung up, or the server is draining). gRPC does not say which; the
// deadline it reports is converted from another clock and can read a few milliseconds late, so
// a cancellation within 100 ms of it counts as the deadline's. `cut_by_drain`: the server's drain
// reached its end, when it cancels the calls still running (CutByDrain).
absl::Status AbandonedStatus(const grpc::CallbackServerContext& ctx, const char* rpc,
                             bool cut_by_drain, const char* before = "the answer was ready") {
  if (ctx.deadline() <= std::chrono::system_clock::now() + std::chrono::milliseconds(100)) {
    return absl::DeadlineExceededError(
        absl::StrCat(rpc, ": the client's deadline passed before ", before));
  }
  return absl::CancelledError(
      absl::StrCat(rpc, ": cancelled before ", before,
                   cut_by_drain ? " (by the end of the server's drain: a SIGTERM, a rolling update)"
                                : " (by the client)"));
}

// The trailing metadata that carries a failed call's v1::ErrorKind (calibration.proto).
constexpr char kErrorKindMetadata[] = "roadcalib-error-kind";

// What a client is told of a registry file: its path under the registry, not where the registry
// lies on the server's disks (the server's log keeps that).
std::string WithoutRegistryRoot(absl::string_view message, const std::string& root) {
  if (root.empty() || root == "/") return std::string(message);
  return absl::StrReplaceAll(message, {{root + "/", "<registry>/"}});
}

// The calling token's name for audit lines ("-" without tokens), and whether it is given a site.
std::string CallerName() { return current_principal ? current_principal->name : "-"; }
bool CallerMaySee(const std::string& site_id) {
  return current_principal == nullptr || current_principal->MaySee(site_id);
}

void TrashEntryToProto(const Registry::TrashEntry& e, v1::TrashEntry* out) {
  out->set_trash_name(e.name);
  out->set_site_id(e.site_id);
  const int64_t micros = absl::ToUnixMicros(e.deleted_at);
  out->mutable_deleted_at()->set_seconds(micros / 1000000);
  out->mutable_deleted_at()->set_nanos(static_cast<int32_t>(micros % 1000000) * 1000);
  out->set_bytes(e.bytes);
}

// The gRPC status of `status`, with its kind in the trailing metadata where the code alone does
// not tell a client whether to send the call again, and without the registry's root.
grpc::Status FinishStatus(const absl::Status& status, v1::ErrorKind kind,
                          grpc::CallbackServerContext* ctx, const std::string& registry_root) {
  if (kind == v1::ERROR_KIND_UNSPECIFIED && status.GetPayload(kStorageErrorPayload).has_value()) {
    kind = v1::ERROR_KIND_REGISTRY_STORAGE;
  }
  if (kind != v1::ERROR_KIND_UNSPECIFIED) {
    ctx->AddTrailingMetadata(kErrorKindMetadata, v1::ErrorKind_Name(kind));
  }
  return grpc::Status(static_cast<grpc::StatusCode>(status.code()),
                      WithoutRegistryRoot(status.message(), registry_root));
}

// Long loops over a request's items poll this every kCancelPollItems items: an answer nobody
// waits for any more is not worth the rest of the work.
constexpr int kCancelPollItems = 4096;
// Counts an item in *polled; every kCancelPollItems-th, whether the call running on this thread
// has been cancelled.
bool CancelledAtPoll(int* polled) {
  if (++*polled < kCancelPollItems) return false;
  *polled = 0;
  return current_ctx != nullptr && current_ctx->IsCancelled();
}

std::string Json(const google::protobuf::Message& m) {
  std::string out;
  google::protobuf::util::JsonPrintOptions opts;
  opts.always_print_primitive_fields = true;
  (void)google::protobuf::util::MessageToJsonString(m, &out, opts);
  return out;
}

// The step that computes an artifact of a kind, and the version of its algorithm this server runs;
// no step for the site configuration, which a user writes.
struct StepAlgorithm {
  absl::string_view step;  // empty: none
  int version = 0;
};
StepAlgorithm StepAlgorithmOf(v1::ArtifactKind kind) {
  switch (kind) {
    case v1::ARTIFACT_KIND_INTRINSICS:
      return {"CalibrateIntrinsics", kIntrinsicsAlgorithm};
    case v1::ARTIFACT_KIND_EXTRINSICS:
      return {"SolveExtrinsics", kExtrinsicsAlgorithm};
    case v1::ARTIFACT_KIND_GEOREFERENCE:
      return {"Georeference", kGeoreferenceAlgorithm};
    case v1::ARTIFACT_KIND_ROAD_MODEL:
      return {"FitRoad", kRoadFitAlgorithm};
    case v1::ARTIFACT_KIND_MAPPER:
      return {"TrainMapper", kMapperAlgorithm};
    default:
      return {};
  }
}

// ArtifactMetadata.algorithm for an artifact of `kind` this server computes: "FitRoad/1".
std::string AlgorithmOf(v1::ArtifactKind kind) {
  const StepAlgorithm a = StepAlgorithmOf(kind);
  return a.step.empty() ? "" : absl::StrCat(a.step, "/", a.version);
}

// Why an artifact is outdated (a step of this server would compute it differently), or empty.
// A user's values (PutIntrinsics, PutExtrinsics: their parameters name the source) are never
// outdated; an artifact computed before versions were recorded is. One computed by a newer
// algorithm than this server's (a replica not yet upgraded, in a rolling update) is not: this
// server cannot do better.
std::string OutdatedReason(const v1::ArtifactMetadata& m) {
  const StepAlgorithm current = StepAlgorithmOf(m.ref().kind());
  if (current.step.empty() || absl::StrContains(m.parameters_json(), "\"source\":\"Put")) {
    return "";
  }
  const absl::string_view step = current.step;
  const absl::string_view stored = m.algorithm();
  absl::string_view rest = stored;
  int stored_version = 0;
  if (absl::ConsumePrefix(&rest, step) && absl::ConsumePrefix(&rest, "/") &&
      absl::SimpleAtoi(rest, &stored_version) && stored_version >= current.version) {
    return "";
  }
  return absl::StrCat("computed by ",
                      stored.empty()
                          ? absl::StrCat("an older ", step, " (before versions were recorded)")
                          : std::string(stored),
                      ", this server runs ", step, "/", current.version, ": run ", step,
                      " again to take its changes");
}

// A pixel table whose covariances follow another uncertainty rule than the ray cast's: it is not
// used (answering from it would give two bounds for one pixel, depending on its cell), and its
// mapper is stale until TrainMapper runs again.
bool TableOfAnotherRule(const v1::StoredMapper& mapper) {
  return !mapper.pixel_table_sha256().empty() && mapper.uncertainty_model() != kUncertaintyModel;
}

const v1::CameraConfig* FindCamera(const v1::SiteConfig& site, const std::string& id) {
  for (const v1::CameraConfig& c : site.cameras()) {
    if (c.id() == id) return &c;
  }
  return nullptr;
}

bool HasLidar(const v1::SiteConfig& site, const std::string& id) {
  for (const v1::LidarConfig& l : site.lidars()) {
    if (l.id() == id) return true;
  }
  return false;
}

absl::StatusOr<const v1::CameraConfig*> RequireCamera(const v1::SiteConfig& site,
                                                      const std::string& camera_id) {
  if (absl::Status s = ValidateId(camera_id, "camera_id"); !s.ok()) return s;
  const v1::CameraConfig* cam = FindCamera(site, camera_id);
  if (cam == nullptr) {
    return absl::NotFoundError(absl::StrCat("camera '", camera_id, "' is not in site '",
                                            site.site_id(), "' (see GetSite)"));
  }
  return cam;
}

absl::Status RequireLidar(const v1::SiteConfig& site, const std::string& lidar_id) {
  if (absl::Status s = ValidateId(lidar_id, "lidar_id"); !s.ok()) return s;
  if (!HasLidar(site, lidar_id)) {
    return absl::NotFoundError(
        absl::StrCat("lidar '", lidar_id, "' is not in site '", site.site_id(), "' (see GetSite)"));
  }
  return absl::OkStatus();
}

bool PaperMode(const v1::SiteConfig& site, v1::Mode mode) {
  if (mode == v1::MODE_PAPER) return true;
  if (mode == v1::MODE_BEST) return false;
  return site.paper_mode();
}

// Extrinsics requests may name the camera's LiDAR; it must be the one the site pairs it with.
absl::StatusOr<std::string> CameraLidar(const v1::SiteConfig& site, const std::string& camera_id,
                                        const std::string& lidar_id) {
  absl::StatusOr<const v1::CameraConfig*> cam = RequireCamera(site, camera_id);
  if (!cam.ok()) return cam.status();
  if (!lidar_id.empty() && lidar_id != (*cam)->lidar_id()) {
    return absl::InvalidArgumentError(absl::StrCat("lidar_id: camera '", camera_id,
                                                   "' is calibrated against lidar '",
                                                   (*cam)->lidar_id(), "', not '", lidar_id, "'"));
  }
  return (*cam)->lidar_id();
}

absl::Status SiteNotFound(const std::string& site_id) {
  return absl::NotFoundError(
      absl::StrCat("site '", site_id, "' not found (create it with PutSite)"));
}

// A version request's sensor: none for the site configuration, a valid id for any other kind.
absl::Status CheckSensorOfKind(v1::ArtifactKind kind, const std::string& sensor_id) {
  if (kind == v1::ARTIFACT_KIND_SITE) {
    if (sensor_id.empty()) return absl::OkStatus();
    return absl::InvalidArgumentError(
        "sensor_id: must be empty for ARTIFACT_KIND_SITE (the site configuration has no sensor)");
  }
  return ValidateId(sensor_id, "sensor_id");
}

// Whether an artifact built from `used` still holds for `current`, the input's latest version:
// another version with the same content (re-published or restored) counts as the same. Versions
// stored before content digests existed compare by number.
bool SameInput(const v1::ArtifactRef& used, const v1::ArtifactRef& current) {
  // Digests where both have one: a number may name other content in another incarnation of the
  // site (deleted and created again).
  if (!used.content_sha256().empty() && !current.content_sha256().empty()) {
    return used.content_sha256() == current.content_sha256();
  }
  return used.version() == current.version();
}

// A pose only holds for the camera model and the LiDAR it was solved with: why stored extrinsics
// do not pair with the camera's current LiDAR and intrinsics (empty: they do).
std::vector<std::string> UnpairedExtrinsics(const v1::StoredArtifact& extrinsics,
                                            const std::string& lidar_id,
                                            const v1::StoredArtifact& intrinsics) {
  std::vector<std::string> reasons;
  if (extrinsics.extrinsics().lidar_id() != lidar_id) {
    reasons.push_back(absl::StrCat("were solved against lidar '",
                                   extrinsics.extrinsics().lidar_id(),
                                   "', the site now pairs it with '", lidar_id, "'"));
  }
  for (const v1::ArtifactRef& ref : extrinsics.metadata().derived_from()) {
    if (ref.kind() == v1::ARTIFACT_KIND_INTRINSICS &&
        !SameInput(ref, intrinsics.metadata().ref())) {
      reasons.push_back(absl::StrCat("were solved with intrinsics version ", ref.version(),
                                     ", the current intrinsics are version ",
                                     intrinsics.metadata().ref().version(), " (other values)"));
    }
  }
  return reasons;
}

// Reads the current artifact, turning NOT_FOUND into FAILED_PRECONDITION naming the step to run.
absl::StatusOr<v1::StoredArtifact> RequireCurrent(const Registry& reg, const std::string& site,
                                                  v1::ArtifactKind kind, const std::string& sensor,
                                                  absl::string_view step_hint) {
  absl::StatusOr<v1::StoredArtifact> a = reg.ReadLatest(site, kind, sensor);
  if (absl::IsNotFound(a.status())) {
    return absl::FailedPreconditionError(absl::StrCat("'", sensor, "' in site '", site, "' has no ",
                                                      ArtifactKindName(kind), ": run ", step_hint,
                                                      " first"));
  }
  return a;
}

// Core validators name their fields with or without the "options." prefix; the API's field is
// always under options.
absl::Status OptionsError(const absl::Status& s) {
  if (absl::StartsWith(s.message(), "options.")) return absl::InvalidArgumentError(s.message());
  return absl::InvalidArgumentError(absl::StrCat("options.", s.message()));
}

}  // namespace

bool CalibrationService::CutByDrain() const {
  const int64_t cancel_at_ns = drain_cancel_at_ns_.load();
  if (cancel_at_ns == 0) return false;
  // gRPC cancels at the drain's deadline, read from another clock: 100 ms early counts.
  const int64_t now_ns = std::chrono::duration_cast<std::chrono::nanoseconds>(
                             std::chrono::system_clock::now().time_since_epoch())
                             .count();
  return now_ns >= cancel_at_ns - 100'000'000;
}

absl::Status ValidateServiceOptions(const ServiceOptions& o) {
  if (o.worker_threads < 1 || o.worker_threads > 256) {
    return absl::InvalidArgumentError("worker_threads: must be in 1..256");
  }
  if (o.locator_cache_entries < 1) {
    return absl::InvalidArgumentError("locator_cache_entries: must be >= 1");
  }
  if (o.max_queued_steps < 1) {
    return absl::InvalidArgumentError("max_queued_steps: must be >= 1");
  }
  if (o.max_queued_large_locates < 1) {
    return absl::InvalidArgumentError("max_queued_large_locates: must be >= 1");
  }
  if (o.max_pixels_per_request < 1) {
    return absl::InvalidArgumentError("max_pixels_per_request: must be >= 1");
  }
  if (o.max_points_per_request < 1 || o.max_images_per_request < 1 ||
      o.max_correspondences_per_request < 1) {
    return absl::InvalidArgumentError("max_*_per_request: must be >= 1");
  }
  if (o.log_one_in_ok_locates < 1) {
    return absl::InvalidArgumentError("log_one_in_ok_locates: must be >= 1");
  }
  return absl::OkStatus();
}

WorkerPool::WorkerPool(int threads) {
  for (int i = 0; i < threads; ++i) {
    threads_.emplace_back([this] {
      while (true) {
        std::function<void()> task;
        {
          std::unique_lock<std::mutex> lock(mu_);
          cv_.wait(lock, [this] { return stop_ || !tasks_.empty(); });
          if (tasks_.empty()) return;
          task = std::move(tasks_.front());
          tasks_.pop_front();
        }
        task();
      }
    });
  }
}

WorkerPool::~WorkerPool() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_ = true;
  }
  cv_.notify_all();
  for (std::thread& t : threads_) t.join();
}

bool WorkerPool::TryPost(std::function<void()> task, size_t max_queued) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (tasks_.size() >= max_queued) return false;
    tasks_.push_back(std::move(task));
  }
  cv_.notify_one();
  return true;
}

CalibrationService::CalibrationService(Registry* registry, ServiceOptions options)
    : registry_(registry),
      options_(options),
      pool_(std::make_unique<WorkerPool>(options.worker_threads)),
      locate_pool_(std::make_unique<WorkerPool>(options.worker_threads)),
      tokens_(std::move(options_.tokens)) {}  // options_ keeps none: a reload must revoke

CalibrationService::~CalibrationService() = default;

absl::Status CalibrationService::ReplaceTokens(std::shared_ptr<const TokenTable> tokens) {
  if (tokens == nullptr) {
    return absl::InvalidArgumentError("tokens: a reload cannot turn authentication off");
  }
  std::lock_guard<std::mutex> lock(tokens_mu_);
  if (tokens_ == nullptr) {
    return absl::FailedPreconditionError(
        "tokens: the server started without --tokens_file; restart it to require tokens");
  }
  tokens_ = std::move(tokens);
  return absl::OkStatus();
}

grpc::ServerUnaryReactor* CalibrationService::Run(grpc::CallbackServerContext* ctx, const char* rpc,
                                                  const std::string& site_id, Lane lane,
                                                  std::function<absl::Status()> fn) {
  grpc::ServerUnaryReactor* reactor = ctx->DefaultReactor();
  std::string request_id;
  const auto& md = ctx->client_metadata();
  if (auto it = md.find("x-request-id"); it != md.end()) {
    request_id.assign(it->second.data(), std::min<size_t>(it->second.size(), 64));
  } else {
    request_id = NewRequestId();
  }
  ctx->AddInitialMetadata("x-request-id", request_id);
  const auto start = std::chrono::steady_clock::now();
  const Principal* principal = nullptr;
  // The table this call was authorised by, kept alive until the call ends: `principal` points
  // into it, and a reload (ReplaceTokens) may swap it meanwhile.
  std::shared_ptr<const TokenTable> tokens = Tokens();
  if (tokens != nullptr) {
    std::optional<absl::string_view> authorization;
    if (auto it = md.find("authorization"); it != md.end()) {
      authorization = absl::string_view(it->second.data(), it->second.size());
    }
    absl::StatusOr<const Principal*> who = tokens->Authorize(authorization, rpc, site_id);
    if (!who.ok()) {
      RpcLogEntry e;
      e.request_id = request_id;
      e.rpc = rpc;
      e.site_id = site_id;
      e.peer = ctx->peer();
      e.code = static_cast<int>(who.status().code());
      e.message = std::string(who.status().message());
      LogRpc(e);
      reactor->Finish(grpc::Status(static_cast<grpc::StatusCode>(who.status().code()),
                                   std::string(who.status().message())));
      return reactor;
    }
    principal = *who;
  }
  // The body holds the table too (a copy: the local keeps it for the busy refusal below, which
  // names the principal after TryPost has taken its own copy of the body).
  auto body = [=, this, held_tokens = tokens, fn = std::move(fn)]() {
    (void)held_tokens;  // held, not read: the principal lives in it
    absl::Status status;
    if (ctx->IsCancelled()) {
      status = AbandonedStatus(*ctx, rpc, CutByDrain(), "it started");
    } else {
      // Nothing may escape a callback or worker thread: it would take the whole replica down.
      current_principal = principal;
      current_ctx = ctx;
      try {
        // A registry whose volume went away would answer NOT_FOUND for every site.
        status = registry_->CheckRoot();
        if (status.ok()) status = fn();
      } catch (const std::bad_alloc&) {
        status = absl::ResourceExhaustedError(absl::StrCat(rpc, ": out of memory"));
      } catch (const std::exception& e) {
        status = absl::InternalError(absl::StrCat(rpc, ": unexpected error: ", e.what()));
      }
      current_principal = nullptr;
      current_ctx = nullptr;
      // The client has its DEADLINE_EXCEEDED or CANCELLED already; the log says what it got,
      // not the OK of an answer no one received.
      if (status.ok() && ctx->IsCancelled()) {
        status = AbandonedStatus(
            *ctx, rpc, CutByDrain(),
            "it was answered (its work is done: what it published stays published)");
      } else if (absl::IsCancelled(status) && ctx->IsCancelled()) {
        // A step that stopped for the cancellation: the log says why (core/ cannot tell).
        status = AbandonedStatus(*ctx, rpc, CutByDrain(), "it finished");
      }
    }
    const bool locate =
        std::strcmp(rpc, "PixelToWGS84") == 0 || std::strcmp(rpc, "WGS84ToPixel") == 0;
    const int one_in = std::max(1, options_.log_one_in_ok_locates);
    if (!(status.ok() && locate) || ok_locates_.fetch_add(1) % one_in == 0) {
      RpcLogEntry e;
      e.request_id = request_id;
      e.rpc = rpc;
      e.site_id = site_id;
      e.peer = ctx->peer();
      if (principal != nullptr) e.principal = principal->name;
      e.code = static_cast<int>(status.code());
      e.duration_ms =
          std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start)
              .count();
      e.message = std::string(status.message());
      e.sampled_one_in = status.ok() && locate ? one_in : 1;
      LogRpc(e);
    }
    reactor->Finish(FinishStatus(status, v1::ERROR_KIND_UNSPECIFIED, ctx, registry_->root()));
  };
  if (lane != Lane::kInline) {
    const bool calibration = lane == Lane::kCalibration;
    WorkerPool& pool = calibration ? *pool_ : *locate_pool_;
    const size_t max_queued =
        calibration ? options_.max_queued_steps : options_.max_queued_large_locates;
    if (!pool.TryPost(body, max_queued)) {
      const absl::Status busy = absl::UnavailableError(
          calibration
              ? absl::StrCat("server busy: ", max_queued,
                             " calibration or retention calls already queued (max_queued_steps); "
                             "retry later")
              : absl::StrCat("server busy: ", max_queued, " calls of more than ",
                             options_.inline_locate_pixels,
                             " pixels already queued (max_queued_large_locates); retry later"));
      RpcLogEntry e;
      e.request_id = request_id;
      e.rpc = rpc;
      e.site_id = site_id;
      e.peer = ctx->peer();
      if (principal != nullptr) e.principal = principal->name;
      e.code = static_cast<int>(busy.code());
      e.message = std::string(busy.message());
      LogRpc(e);
      reactor->Finish(FinishStatus(busy, v1::ERROR_KIND_SERVER_BUSY, ctx, registry_->root()));
    }
  } else {
    body();
  }
  return reactor;
}

#define RC_RPC(Name, LaneExpr, SiteExpr)                                                          \
  grpc::ServerUnaryReactor* CalibrationService::Name(                                             \
      grpc::CallbackServerContext* ctx, const v1::Name##Request* req, v1::Name##Response* resp) { \
    return Run(ctx, #Name, SiteExpr, LaneExpr,                                                    \
               [this, req, resp] { return Do##Name(*req, resp); });                               \
  }

RC_RPC(PutSite, Lane::kInline, req->site().site_id())
RC_RPC(CalibrateIntrinsics, Lane::kCalibration, req->site_id())
RC_RPC(PutIntrinsics, Lane::kInline, req->site_id())
RC_RPC(SolveExtrinsics, Lane::kCalibration, req->site_id())
RC_RPC(PutExtrinsics, Lane::kInline, req->site_id())
RC_RPC(Georeference, Lane::kInline, req->site_id())
RC_RPC(FitRoad, Lane::kCalibration, req->site_id())
RC_RPC(TrainMapper, Lane::kCalibration, req->site_id())
RC_RPC(PixelToWGS84, LocateLane(PixelCount(*req)), req->site_id())
RC_RPC(WGS84ToPixel, LocateLane(PointCount(*req)), req->site_id())
RC_RPC(GetSite, Lane::kInline, req->site_id())
RC_RPC(GetCalibration, Lane::kInline, req->site_id())
RC_RPC(ListSites, Lane::kInline, "")
RC_RPC(ListVersions, Lane::kInline, req->site_id())
RC_RPC(RestoreVersion, Lane::kInline, req->site_id())
RC_RPC(DeleteSite, Lane::kInline, req->site_id())
// Both read or remove many files (a site's whole history): off the callback threads.
RC_RPC(PruneSite, Lane::kCalibration, req->site_id())
RC_RPC(PurgeTrash, Lane::kCalibration, "")
RC_RPC(ListTrash, Lane::kCalibration, "")
// The site's id is known only from the trash name: the admin token's sites are checked there.
RC_RPC(UndeleteSite, Lane::kInline, "")
#undef RC_RPC

absl::Status CalibrationService::RequireSiteExists(const std::string& site_id) const {
  if (absl::Status s = ValidateId(site_id, "site_id"); !s.ok()) return s;
  absl::StatusOr<uint64_t> version = registry_->LatestVersion(site_id, v1::ARTIFACT_KIND_SITE, "");
  if (!version.ok()) return version.status();
  if (*version == 0) {
    return SiteNotFound(site_id);
  }
  return absl::OkStatus();
}

absl::StatusOr<v1::SiteConfig> CalibrationService::LoadSite(const std::string& site_id) const {
  if (absl::Status s = ValidateId(site_id, "site_id"); !s.ok()) return s;
  // Keyed by the version's content digest as well as its number: a site deleted and created
  // again restarts at version 1.
  absl::StatusOr<v1::ArtifactRef> ref = registry_->LatestRef(site_id, v1::ARTIFACT_KIND_SITE, "");
  if (!ref.ok()) return ref.status();
  if (ref->version() == 0) {
    return SiteNotFound(site_id);
  }
  const std::string key = absl::StrCat(ref->version(), ":", ref->content_sha256());
  {
    std::lock_guard<std::mutex> lock(site_cache_mu_);
    if (auto it = site_cache_.find(site_id); it != site_cache_.end() && it->second.first == key) {
      return it->second.second;
    }
  }
  absl::StatusOr<v1::StoredArtifact> a =
      registry_->Read(site_id, v1::ARTIFACT_KIND_SITE, "", ref->version());
  if (!a.ok()) return a.status();
  // Cached under the key only when it is what the key names (the site may have been deleted and
  // written again between the two reads).
  if (a->metadata().ref().content_sha256() != ref->content_sha256()) return a->site();
  std::lock_guard<std::mutex> lock(site_cache_mu_);
  if (site_cache_.size() > 100000) site_cache_.clear();
  site_cache_[site_id] = {key, a->site()};
  return a->site();
}

// ---------------------------------------------------------------------------------------------

absl::Status CalibrationService::DoPutSite(const v1::PutSiteRequest& req,
                                           v1::PutSiteResponse* resp) {
  const v1::SiteConfig& site = req.site();
  if (absl::Status s = ValidateId(site.site_id(), "site.site_id"); !s.ok()) return s;
  if (site.name().size() > 1024) {
    return absl::InvalidArgumentError("site.name: longer than 1024 characters");
  }
  if (site.labels_size() > 64) {
    return absl::InvalidArgumentError("site.labels: more than 64 labels");
  }
  for (const auto& [key, value] : site.labels()) {
    if (key.empty() || key.size() > 256 || value.size() > 256) {
      return absl::InvalidArgumentError(absl::StrCat(
          "site.labels['", key.substr(0, 64), "']: keys 1-256 bytes, values up to 256 bytes"));
    }
  }
  std::set<std::string> lidars;
  for (int i = 0; i < site.lidars_size(); ++i) {
    const std::string field = absl::StrCat("site.lidars[", i, "].id");
    if (absl::Status s = ValidateId(site.lidars(i).id(), field); !s.ok()) return s;
    if (!lidars.insert(site.lidars(i).id()).second) {
      return absl::InvalidArgumentError(absl::StrCat(field, ": duplicate id"));
    }
  }
  std::set<std::string> cameras;
  for (int i = 0; i < site.cameras_size(); ++i) {
    const std::string field = absl::StrCat("site.cameras[", i, "]");
    if (absl::Status s = ValidateId(site.cameras(i).id(), field + ".id"); !s.ok()) return s;
    if (!cameras.insert(site.cameras(i).id()).second) {
      return absl::InvalidArgumentError(absl::StrCat(field, ".id: duplicate id"));
    }
    if (!lidars.count(site.cameras(i).lidar_id())) {
      return absl::InvalidArgumentError(absl::StrCat(
          field, ".lidar_id: '", site.cameras(i).lidar_id(), "' is not one of the site's lidars"));
    }
  }
  if (site.has_origin()) {
    const v1::GeodeticPoint& o = site.origin();
    if (!std::isfinite(o.lat_deg()) || std::abs(o.lat_deg()) > 90) {
      return absl::InvalidArgumentError("site.origin.lat_deg: must be finite, in [-90, 90]");
    }
    if (!std::isfinite(o.lon_deg()) || std::abs(o.lon_deg()) > 180) {
      return absl::InvalidArgumentError("site.origin.lon_deg: must be finite, in [-180, 180]");
    }
    if (!std::isfinite(o.alt_m()))
      return absl::InvalidArgumentError("site.origin.alt_m: not finite");
  }
  // A merge is published only over the version it merged with (Publish's compare-and-swap), and
  // done again when another writer came first; a caller's expected_version is never retried.
  const int attempts = req.keep_labels_and_mode() && !req.has_expected_version() ? 5 : 1;
  absl::Status aborted;
  for (int attempt = 0; attempt < attempts; ++attempt) {
    v1::StoredArtifact art;
    *art.mutable_site() = site;
    std::optional<uint64_t> expected;
    if (req.has_expected_version()) expected = req.expected_version();
    if (req.keep_labels_and_mode()) {
      v1::SiteConfig& merged = *art.mutable_site();
      absl::StatusOr<uint64_t> merged_version =
          registry_->LatestVersion(site.site_id(), v1::ARTIFACT_KIND_SITE, "");
      if (!merged_version.ok()) return merged_version.status();
      if (!expected) expected = *merged_version;
      absl::StatusOr<v1::SiteConfig> current = LoadSite(site.site_id());
      if (absl::IsDataLoss(current.status())) {
        // A damaged current version is merged over from the newest intact one, or from nothing
        // when every version is damaged: a fresh configuration is how the site heals, and a
        // damaged only version would otherwise leave DeleteSite as the one way out.
        current = absl::NotFoundError("no intact version");
        absl::StatusOr<std::vector<uint64_t>> versions =
            registry_->ListVersions(site.site_id(), v1::ARTIFACT_KIND_SITE, "");
        if (!versions.ok()) return versions.status();
        for (auto v = versions->rbegin(); v != versions->rend(); ++v) {
          absl::StatusOr<v1::StoredArtifact> a =
              registry_->Read(site.site_id(), v1::ARTIFACT_KIND_SITE, "", *v);
          // Past damaged versions only: a storage error must not drop the labels unseen.
          if (absl::IsDataLoss(a.status()) || (a.ok() && !a->has_site())) continue;
          if (!a.ok()) return a.status();
          current = a->site();
          break;
        }
      }
      if (current.ok()) {
        merged.set_paper_mode(current->paper_mode());
        *merged.mutable_labels() = current->labels();
      } else if (!absl::IsNotFound(current.status())) {
        return current.status();
      } else {
        merged.mutable_labels()->clear();
      }
      for (const auto& [key, value] : site.labels()) {
        if (value.empty()) {
          merged.mutable_labels()->erase(key);
        } else {
          (*merged.mutable_labels())[key] = value;
        }
      }
      if (merged.labels_size() > 64) {
        return absl::InvalidArgumentError("site.labels: more than 64 labels with the kept ones");
      }
    }
    art.mutable_metadata()->set_inputs_sha256(DeterministicSha256Hex(art.site()));
    art.mutable_metadata()->set_server_version(kServerVersion);
    absl::StatusOr<v1::ArtifactMetadata> meta =
        registry_->Publish(site.site_id(), v1::ARTIFACT_KIND_SITE, "", std::move(art), expected);
    if (absl::IsAborted(meta.status())) {
      aborted = meta.status();
      continue;
    }
    if (!meta.ok()) return meta.status();
    *resp->mutable_metadata() = *meta;
    return absl::OkStatus();
  }
  return aborted;
}

absl::Status CalibrationService::DoCalibrateIntrinsics(const v1::CalibrateIntrinsicsRequest& req,
                                                       v1::CalibrateIntrinsicsResponse* resp) {
  if (static_cast<size_t>(req.images().images_size() + req.corners().views_size()) >
      options_.max_images_per_request) {
    return absl::ResourceExhaustedError(absl::StrCat(
        "views: ", req.images().images_size() + req.corners().views_size(), " exceed the limit of ",
        options_.max_images_per_request, " per request (max_images_per_request)"));
  }
  absl::StatusOr<v1::SiteConfig> site = LoadSite(req.site_id());
  if (!site.ok()) return site.status();
  if (absl::StatusOr<const v1::CameraConfig*> c = RequireCamera(*site, req.camera_id()); !c.ok()) {
    return c.status();
  }
  CheckerboardSpec board;
  board.inner_corners_cols = static_cast<int>(req.board().inner_corners_cols());
  board.inner_corners_rows = static_cast<int>(req.board().inner_corners_rows());
  board.square_size_m = req.board().square_size_m();
  if (absl::Status s = ValidateCheckerboardSpec(board); !s.ok()) return s;
  IntrinsicsOptions opts;
  if (req.options().num_distortion_coeffs() != 0) {
    opts.num_distortion_coeffs = static_cast<int>(req.options().num_distortion_coeffs());
  }
  opts.opencv_flags = req.options().opencv_flags();
  if (req.options().fixed_aspect_ratio() != 0) {
    opts.fixed_aspect_ratio = req.options().fixed_aspect_ratio();
  }
  if (absl::Status s = ValidateIntrinsicsOptions(opts); !s.ok()) {
    return OptionsError(s);
  }
  absl::StatusOr<IntrinsicsResult> result;
  if (req.has_images()) {
    std::vector<EncodedImage> images;
    for (const v1::EncodedImage& im : req.images().images()) {
      images.push_back({im.name(), im.data()});
    }
    result = CalibrateFromImages(board, images, opts);
  } else if (req.has_corners()) {
    absl::StatusOr<std::vector<CornerView>> views =
        CornerViewsFromProto(req.corners(), board.inner_corners_cols, board.inner_corners_rows);
    if (!views.ok()) return views.status();
    const uint32_t width = req.corners().image_width_px(), height = req.corners().image_height_px();
    result = CalibrateFromCorners(board, static_cast<int>(width), static_cast<int>(height), *views,
                                  opts);
  } else {
    return absl::InvalidArgumentError("views: give either images or corners");
  }
  if (!result.ok()) return result.status();

  *resp->mutable_intrinsics() = ToProto(result->intrinsics);
  resp->set_rms_reprojection_error_px(result->rms_reprojection_error_px);
  for (const std::string& v : result->used_views) resp->add_used_views(v);
  for (double e : result->per_view_rms_error_px) resp->add_per_view_rms_error_px(e);
  for (const std::string& v : result->skipped_views) resp->add_skipped_views(v);
  for (const std::string& v : result->skipped_reasons) resp->add_skipped_reasons(v);
  for (const std::string& w : result->warnings) resp->add_warnings(w);

  v1::StoredArtifact art;
  *art.mutable_intrinsics() = resp->intrinsics();
  v1::ArtifactMetadata* m = art.mutable_metadata();
  m->set_inputs_sha256(DeterministicSha256Hex(req));
  m->set_parameters_json(Json(req.options()));
  m->set_server_version(kServerVersion);
  m->set_algorithm(AlgorithmOf(v1::ARTIFACT_KIND_INTRINSICS));
  (*m->mutable_metrics())["rms_reprojection_error_px"] = result->rms_reprojection_error_px;
  (*m->mutable_metrics())["undistortable_share"] = result->undistortable_share;
  (*m->mutable_metrics())["fx_std_px"] = result->fx_std_px;
  (*m->mutable_metrics())["fy_std_px"] = result->fy_std_px;
  (*m->mutable_metrics())["views_used"] = static_cast<double>(result->used_views.size());
  (*m->mutable_metrics())["views_skipped"] = static_cast<double>(result->skipped_views.size());
  if (absl::Status s = StillWanted("CalibrateIntrinsics"); !s.ok()) return s;
  absl::StatusOr<v1::ArtifactMetadata> meta = registry_->Publish(
      req.site_id(), v1::ARTIFACT_KIND_INTRINSICS, req.camera_id(), std::move(art));
  if (!meta.ok()) return meta.status();
  *resp->mutable_metadata() = *meta;
  return absl::OkStatus();
}

absl::Status CalibrationService::DoPutIntrinsics(const v1::PutIntrinsicsRequest& req,
                                                 v1::PutIntrinsicsResponse* resp) {
  absl::StatusOr<v1::SiteConfig> site = LoadSite(req.site_id());
  if (!site.ok()) return site.status();
  if (absl::StatusOr<const v1::CameraConfig*> c = RequireCamera(*site, req.camera_id()); !c.ok()) {
    return c.status();
  }
  absl::StatusOr<CameraIntrinsics> intr = FromProto(req.intrinsics(), "intrinsics");
  if (!intr.ok()) return intr.status();
  if (absl::Status s = ValidateIntrinsics(*intr); !s.ok()) {
    return absl::InvalidArgumentError(absl::StrCat("intrinsics: ", s.message()));
  }
  // On input only (CalibrateIntrinsics applies the same rule to its results): intrinsics stored
  // before it must keep loading.
  if (absl::Status s = CheckPrincipalPoint(*intr); !s.ok()) return s;
  if (!req.reference_image().data().empty()) {
    absl::StatusOr<ImageSize> size =
        DecodeImageSize(req.reference_image().data(),
                        absl::StrCat("reference_image '", req.reference_image().name(), "'"));
    if (!size.ok()) return size.status();
    if (size->width_px != intr->image_width_px || size->height_px != intr->image_height_px) {
      return absl::InvalidArgumentError(absl::StrFormat(
          "reference_image '%s' is %dx%d px but intrinsics.image_width_px x image_height_px is "
          "%dx%d: the intrinsics were calibrated for another image size",
          req.reference_image().name(), size->width_px, size->height_px, intr->image_width_px,
          intr->image_height_px));
    }
  }
  v1::StoredArtifact art;
  *art.mutable_intrinsics() = ToProto(*intr);
  v1::ArtifactMetadata* m = art.mutable_metadata();
  m->set_inputs_sha256(DeterministicSha256Hex(req.intrinsics()));
  m->set_parameters_json("{\"source\":\"PutIntrinsics\"}");
  m->set_server_version(kServerVersion);
  absl::StatusOr<v1::ArtifactMetadata> meta = registry_->Publish(
      req.site_id(), v1::ARTIFACT_KIND_INTRINSICS, req.camera_id(), std::move(art));
  if (!meta.ok()) return meta.status();
  *resp->mutable_metadata() = *meta;
  return absl::OkStatus();
}

absl::Status CalibrationService::DoSolveExtrinsics(const v1::SolveExtrinsicsRequest& req,
                                                   v1::SolveExtrinsicsResponse* resp) {
  if (static_cast<size_t>(req.correspondences_size()) > options_.max_correspondences_per_request) {
    return absl::ResourceExhaustedError(
        absl::StrCat("correspondences: ", req.correspondences_size(), " exceed the limit of ",
                     options_.max_correspondences_per_request,
                     " per request (max_correspondences_per_request)"));
  }
  absl::StatusOr<v1::SiteConfig> site = LoadSite(req.site_id());
  if (!site.ok()) return site.status();
  absl::StatusOr<std::string> lidar = CameraLidar(*site, req.camera_id(), req.lidar_id());
  if (!lidar.ok()) return lidar.status();
  const std::string& lidar_id = *lidar;
  absl::StatusOr<std::vector<ConeObservation>> cones = ConesFromProto(req.correspondences());
  if (!cones.ok()) return cones.status();
  absl::StatusOr<v1::StoredArtifact> intr_art =
      RequireCurrent(*registry_, req.site_id(), v1::ARTIFACT_KIND_INTRINSICS, req.camera_id(),
                     "CalibrateIntrinsics or PutIntrinsics");
  if (!intr_art.ok()) return intr_art.status();
  absl::StatusOr<CameraIntrinsics> intr = FromProto(intr_art->intrinsics(), "stored intrinsics");
  if (!intr.ok()) return absl::DataLossError(intr.status().message());

  ExtrinsicsOptions opts;
  const bool paper = PaperMode(*site, req.mode());
  v1::PnpMethod method = req.options().method();
  if (method == v1::PNP_METHOD_UNSPECIFIED) {
    method = paper ? v1::PNP_METHOD_EPNP_LM : v1::PNP_METHOD_ROBUST;
  }
  switch (method) {
    case v1::PNP_METHOD_ROBUST:
      opts.method = PnpMethod::kRobust;
      break;
    case v1::PNP_METHOD_EPNP_ONLY:
      opts.method = PnpMethod::kEpnpOnly;
      break;
    case v1::PNP_METHOD_EPNP_LM:
      opts.method = PnpMethod::kEpnpLm;
      break;
    default:
      return absl::InvalidArgumentError(
          absl::StrCat("options.method: unknown PnP method ", static_cast<int>(method)));
  }
  if (req.options().ransac_threshold_px() != 0) {
    opts.ransac_threshold_px = req.options().ransac_threshold_px();
  }
  if (req.options().lidar_noise_m() != 0) opts.lidar_noise_m = req.options().lidar_noise_m();
  if (absl::Status s = ValidateExtrinsicsOptions(opts); !s.ok()) {
    return OptionsError(s);
  }
  absl::StatusOr<ExtrinsicsResult> r = roadcalib::SolveExtrinsics(*intr, *cones, opts);
  if (!r.ok()) {
    return InRequestTerms(r.status(), "cones", "correspondences",
                          {{".pixel_px", ".u_px/v_px"}, {".p_lidar_m", ".point_lidar"}});
  }

  *resp->mutable_t_camera_lidar() = ToProto(r->T_camera_lidar);
  resp->set_solver(r->solver);
  resp->set_mean_reprojection_error_px(r->mean_reprojection_error_px);
  resp->set_median_reprojection_error_px(r->median_reprojection_error_px);
  resp->set_max_reprojection_error_px(r->max_reprojection_error_px);
  resp->set_num_inliers(static_cast<uint32_t>(r->num_inliers));
  for (const PointResidual& p : r->residuals) {
    v1::PointResidual* o = resp->add_residuals();
    o->set_id(p.id);
    o->set_residual_px(p.residual_px);
    o->set_inlier(p.inlier);
  }
  resp->set_rotation_sigma_deg(r->rotation_sigma_deg);
  resp->set_translation_sigma_m(r->translation_sigma_m);
  resp->set_planarity_ratio(r->planarity_ratio);
  resp->set_near_degenerate(r->near_degenerate);
  resp->set_degeneracy_note(r->degeneracy_note);

  v1::StoredArtifact art;
  v1::StoredExtrinsics* ext = art.mutable_extrinsics();
  ext->set_lidar_id(lidar_id);
  *ext->mutable_result() = *resp;
  *ext->mutable_correspondences() = req.correspondences();
  for (int i = 0; i < 6; ++i) {
    for (int j = 0; j < 6; ++j) ext->add_covariance_6x6(r->covariance(i, j));
  }
  v1::ArtifactMetadata* m = art.mutable_metadata();
  m->set_inputs_sha256(DeterministicSha256Hex(req));
  v1::ExtrinsicsOptions used = req.options();
  used.set_method(method);
  used.set_ransac_threshold_px(opts.ransac_threshold_px);
  used.set_lidar_noise_m(opts.lidar_noise_m);
  m->set_parameters_json(Json(used));
  m->set_server_version(kServerVersion);
  m->set_algorithm(AlgorithmOf(v1::ARTIFACT_KIND_EXTRINSICS));
  (*m->mutable_metrics())["mean_reprojection_error_px"] = r->mean_reprojection_error_px;
  (*m->mutable_metrics())["max_reprojection_error_px"] = r->max_reprojection_error_px;
  (*m->mutable_metrics())["inliers"] = r->num_inliers;
  (*m->mutable_metrics())["points"] = static_cast<double>(cones->size());
  (*m->mutable_metrics())["rotation_sigma_deg"] = r->rotation_sigma_deg;
  *m->add_derived_from() = intr_art->metadata().ref();
  if (absl::Status s = StillWanted("SolveExtrinsics"); !s.ok()) return s;
  absl::StatusOr<v1::ArtifactMetadata> meta = registry_->Publish(
      req.site_id(), v1::ARTIFACT_KIND_EXTRINSICS, req.camera_id(), std::move(art));
  if (!meta.ok()) return meta.status();
  *resp->mutable_metadata() = *meta;
  return absl::OkStatus();
}

absl::Status CalibrationService::DoPutExtrinsics(const v1::PutExtrinsicsRequest& req,
                                                 v1::PutExtrinsicsResponse* resp) {
  absl::StatusOr<v1::SiteConfig> site = LoadSite(req.site_id());
  if (!site.ok()) return site.status();
  absl::StatusOr<std::string> lidar = CameraLidar(*site, req.camera_id(), req.lidar_id());
  if (!lidar.ok()) return lidar.status();
  const std::string& lidar_id = *lidar;
  if (req.source().size() > 1024) {
    return absl::InvalidArgumentError("source: at most 1024 bytes");
  }
  absl::StatusOr<Eigen::Isometry3d> T =
      IsometryFromRowMajor(req.t_camera_lidar().matrix_row_major(), "T_camera_lidar");
  if (!T.ok()) return absl::InvalidArgumentError(T.status().message());
  const auto& row_major = req.t_camera_lidar().matrix_row_major();
  if (row_major[12] != 0 || row_major[13] != 0 || row_major[14] != 0 || row_major[15] != 1) {
    return absl::InvalidArgumentError("T_camera_lidar: the last row must be 0 0 0 1");
  }
  // Files carry 6-8 significant digits: accept that much, store the nearest rotation.
  const Eigen::Matrix3d R = T->linear();
  const double orthonormality = (R.transpose() * R - Eigen::Matrix3d::Identity()).norm();
  if (orthonormality > 1e-4 || R.determinant() < 0) {
    return absl::InvalidArgumentError(absl::StrFormat(
        "T_camera_lidar: the rotation is not orthonormal (|R^T R - I| = %.3g, det %.6f; at most "
        "1e-4 and det > 0)",
        orthonormality, R.determinant()));
  }
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(R, Eigen::ComputeFullU | Eigen::ComputeFullV);
  T->linear() = svd.matrixU() * svd.matrixV().transpose();
  absl::StatusOr<v1::StoredArtifact> intr_art =
      RequireCurrent(*registry_, req.site_id(), v1::ARTIFACT_KIND_INTRINSICS, req.camera_id(),
                     "CalibrateIntrinsics or PutIntrinsics");
  if (!intr_art.ok()) return intr_art.status();

  v1::StoredArtifact art;
  v1::StoredExtrinsics* ext = art.mutable_extrinsics();
  ext->set_lidar_id(lidar_id);
  ext->set_source(req.source());
  v1::SolveExtrinsicsResponse* result = ext->mutable_result();
  *result->mutable_t_camera_lidar() = ToProto(*T);
  result->set_solver("imported");
  v1::ArtifactMetadata* m = art.mutable_metadata();
  m->set_inputs_sha256(DeterministicSha256Hex(req));
  m->set_parameters_json(
      absl::StrCat("{\"source\":\"PutExtrinsics\",\"from\":\"", JsonEscape(req.source()), "\"}"));
  m->set_server_version(kServerVersion);
  *m->add_derived_from() = intr_art->metadata().ref();
  absl::StatusOr<v1::ArtifactMetadata> meta = registry_->Publish(
      req.site_id(), v1::ARTIFACT_KIND_EXTRINSICS, req.camera_id(), std::move(art));
  if (!meta.ok()) return meta.status();
  *resp->mutable_metadata() = *meta;
  return absl::OkStatus();
}

absl::Status CalibrationService::DoGeoreference(const v1::GeoreferenceRequest& req,
                                                v1::GeoreferenceResponse* resp) {
  if (static_cast<size_t>(req.control_points_size()) > options_.max_correspondences_per_request) {
    return absl::ResourceExhaustedError(
        absl::StrCat("control_points: ", req.control_points_size(), " exceed the limit of ",
                     options_.max_correspondences_per_request,
                     " per request (max_correspondences_per_request)"));
  }
  absl::StatusOr<v1::SiteConfig> site = LoadSite(req.site_id());
  if (!site.ok()) return site.status();
  if (absl::Status s = RequireLidar(*site, req.lidar_id()); !s.ok()) return s;
  absl::StatusOr<std::vector<ControlPoint>> points = ControlPointsFromProto(req.control_points());
  if (!points.ok()) return points.status();
  const bool paper = PaperMode(*site, req.mode());
  GeoreferenceOptions opts;
  v1::GeoreferenceMethod method = req.method();
  if (method == v1::GEOREFERENCE_METHOD_UNSPECIFIED) {
    method = paper ? v1::GEOREFERENCE_METHOD_AFFINE12 : v1::GEOREFERENCE_METHOD_RIGID;
  }
  opts.method = method == v1::GEOREFERENCE_METHOD_AFFINE12 ? GeoreferenceMethod::kAffine12
                                                           : GeoreferenceMethod::kRigid;
  v1::EnuModel enu = req.enu_model();
  if (enu == v1::ENU_MODEL_UNSPECIFIED)
    enu = paper ? v1::ENU_MODEL_SPHERE : v1::ENU_MODEL_ELLIPSOID;
  opts.enu_model = enu == v1::ENU_MODEL_SPHERE ? EnuModel::kSphere : EnuModel::kEllipsoid;
  opts.use_survey_sigmas = !req.ignore_survey_sigmas();
  std::optional<GeodeticPoint> origin;
  if (site->has_origin()) {
    origin =
        GeodeticPoint{site->origin().lat_deg(), site->origin().lon_deg(), site->origin().alt_m()};
  }
  absl::StatusOr<GeoreferenceResult> r = roadcalib::Georeference(*points, origin, opts);
  if (!r.ok()) {
    return InRequestTerms(r.status(), "points", "control_points", {{".p_lidar_m", ".point_lidar"}});
  }
  *resp = ToProto(*r);

  v1::StoredArtifact art;
  *art.mutable_georeference()->mutable_result() = *resp;
  v1::ArtifactMetadata* m = art.mutable_metadata();
  m->set_inputs_sha256(DeterministicSha256Hex(req));
  m->set_parameters_json(
      absl::StrFormat("{\"method\":\"%s\",\"enu_model\":\"%s\",\"use_survey_sigmas\":%s}",
                      v1::GeoreferenceMethod_Name(method), v1::EnuModel_Name(enu),
                      opts.use_survey_sigmas ? "true" : "false"));
  m->set_server_version(kServerVersion);
  m->set_algorithm(AlgorithmOf(v1::ARTIFACT_KIND_GEOREFERENCE));
  (*m->mutable_metrics())["rms_horizontal_m"] = r->rms_horizontal_m;
  (*m->mutable_metrics())["rms_vertical_m"] = r->rms_vertical_m;
  (*m->mutable_metrics())["max_horizontal_m"] = r->max_horizontal_m;
  (*m->mutable_metrics())["control_points"] = static_cast<double>(points->size());
  if (absl::Status s = StillWanted("Georeference"); !s.ok()) return s;
  absl::StatusOr<v1::ArtifactMetadata> meta = registry_->Publish(
      req.site_id(), v1::ARTIFACT_KIND_GEOREFERENCE, req.lidar_id(), std::move(art));
  if (!meta.ok()) return meta.status();
  *resp->mutable_metadata() = *meta;
  return absl::OkStatus();
}

absl::Status CalibrationService::DoFitRoad(const v1::FitRoadRequest& req,
                                           v1::FitRoadResponse* resp) {
  absl::StatusOr<v1::SiteConfig> site = LoadSite(req.site_id());
  if (!site.ok()) return site.status();
  if (absl::Status s = RequireLidar(*site, req.lidar_id()); !s.ok()) return s;
  if (req.points_xyzi().size() / 16 > options_.max_points_per_request) {
    return absl::ResourceExhaustedError(
        absl::StrCat("points_xyzi: ", req.points_xyzi().size() / 16, " points exceed the limit of ",
                     options_.max_points_per_request, " per request (max_points_per_request)"));
  }
  if (req.points_xyzi().empty()) {
    return absl::InvalidArgumentError("points_xyzi: empty (no points to fit)");
  }
  absl::StatusOr<PointCloud> cloud = UnpackXyzi(req.points_xyzi());
  if (!cloud.ok()) {
    return absl::InvalidArgumentError(absl::StrCat("points_xyzi: ", cloud.status().message()));
  }
  RoadFitOptions opts;
  opts.cancelled = CancelCheck();
  const v1::RoadFitOptions& o = req.options();
  if (o.max_range_m() != 0) opts.max_range_m = o.max_range_m();
  if (o.tile_size_m() != 0) opts.tile_size_m = o.tile_size_m();
  if (o.grid_cell_m() != 0) opts.grid_cell_m = o.grid_cell_m();
  if (o.max_ground_offset_m() != 0) opts.max_ground_offset_m = o.max_ground_offset_m();
  if (o.hole_fill_m() != 0) opts.hole_fill_m = o.hole_fill_m();
  if (o.min_points_per_region() != 0) {
    opts.min_points_per_region = static_cast<int>(o.min_points_per_region());
  }
  opts.quadric_patches = o.quadric_patches() && !PaperMode(*site, req.mode());
  opts.ring_interpolation = !o.disable_ring_interpolation() && !PaperMode(*site, req.mode());
  opts.minor_levels = !o.disable_minor_levels() && !PaperMode(*site, req.mode());
  opts.sampling_seed = o.sampling_seed();
  for (int i = 0; i < req.regions_xy_lidar_size(); ++i) {
    const v1::Polygon2& poly = req.regions_xy_lidar(i);
    if (poly.xy_m_size() < 6 || poly.xy_m_size() % 2 != 0) {
      return absl::InvalidArgumentError(absl::StrCat(
          "regions_xy_lidar[", i, "].xy_m: needs an even count of >= 6 values (3+ vertices)"));
    }
    std::vector<Eigen::Vector2d> vertices;
    for (int k = 0; k < poly.xy_m_size(); k += 2) {
      if (!std::isfinite(poly.xy_m(k)) || !std::isfinite(poly.xy_m(k + 1))) {
        return absl::InvalidArgumentError(
            absl::StrCat("regions_xy_lidar[", i, "].xy_m[", k, "]: not finite"));
      }
      vertices.emplace_back(poly.xy_m(k), poly.xy_m(k + 1));
    }
    opts.user_regions_xy_lidar_m.push_back(std::move(vertices));
  }
  if (absl::Status s = ValidateRoadFitOptions(opts); !s.ok()) {
    return OptionsError(s);
  }
  absl::StatusOr<RoadModel> model = roadcalib::FitRoad(*cloud, opts);
  if (!model.ok()) return model.status();

  v1::StoredArtifact art;
  v1::StoredRoadModel* stored = art.mutable_road_model();
  *stored = ToProto(*model);
  *stored->mutable_summary()->mutable_t_road_lidar() = ToProto(model->T_road_lidar);
  uint32_t quadrics = 0;
  for (size_t i = 0; i < model->regions.size(); ++i) {
    const RoadRegion& r = model->regions[i];
    v1::RoadRegionSummary* s = stored->mutable_summary()->add_regions();
    s->set_index(static_cast<uint32_t>(i));
    s->set_rms_residual_m(r.rms_residual_m);
    s->set_point_count(static_cast<uint64_t>(r.point_count));
    s->set_area_m2(r.area_m2);
    const Eigen::Vector3d n(-r.plane_abc_road.x(), -r.plane_abc_road.y(), 1.0);
    s->set_normal_tilt_deg(std::acos(1.0 / n.norm()) * 180.0 / M_PI);
    s->set_quadric(r.has_quadric);
    quadrics += r.has_quadric;
  }
  stored->mutable_summary()->set_quadric_regions(quadrics);
  *resp = stored->summary();
  v1::ArtifactMetadata* m = art.mutable_metadata();
  m->set_inputs_sha256(DeterministicSha256Hex(req));
  v1::RoadFitOptions used = req.options();
  // Paper mode fits planes whatever was asked.
  used.set_quadric_patches(opts.quadric_patches);
  used.set_disable_ring_interpolation(!opts.ring_interpolation);
  used.set_disable_minor_levels(!opts.minor_levels);
  m->set_parameters_json(Json(used));
  m->set_server_version(kServerVersion);
  m->set_algorithm(AlgorithmOf(v1::ARTIFACT_KIND_ROAD_MODEL));
  (*m->mutable_metrics())["input_points"] = static_cast<double>(model->input_points);
  (*m->mutable_metrics())["road_points"] = static_cast<double>(model->road_points);
  (*m->mutable_metrics())["rms_residual_m"] = model->rms_residual_m;
  (*m->mutable_metrics())["regions"] = static_cast<double>(model->regions.size());
  (*m->mutable_metrics())["quadric_regions"] = quadrics;
  (*m->mutable_metrics())["coverage"] = model->coverage;
  if (absl::Status s = StillWanted("FitRoad"); !s.ok()) return s;
  absl::StatusOr<v1::ArtifactMetadata> meta = registry_->Publish(
      req.site_id(), v1::ARTIFACT_KIND_ROAD_MODEL, req.lidar_id(), std::move(art));
  if (!meta.ok()) return meta.status();
  *resp->mutable_metadata() = *meta;
  return absl::OkStatus();
}

absl::Status CalibrationService::DoTrainMapper(const v1::TrainMapperRequest& req,
                                               v1::TrainMapperResponse* resp) {
  absl::StatusOr<v1::SiteConfig> site = LoadSite(req.site_id());
  if (!site.ok()) return site.status();
  absl::StatusOr<const v1::CameraConfig*> cam = RequireCamera(*site, req.camera_id());
  if (!cam.ok()) return cam.status();
  const std::string lidar_id = (*cam)->lidar_id();

  absl::StatusOr<v1::StoredArtifact> intr_art =
      RequireCurrent(*registry_, req.site_id(), v1::ARTIFACT_KIND_INTRINSICS, req.camera_id(),
                     "CalibrateIntrinsics or PutIntrinsics");
  if (!intr_art.ok()) return intr_art.status();
  absl::StatusOr<v1::StoredArtifact> ext_art =
      RequireCurrent(*registry_, req.site_id(), v1::ARTIFACT_KIND_EXTRINSICS, req.camera_id(),
                     "SolveExtrinsics or PutExtrinsics");
  if (!ext_art.ok()) return ext_art.status();
  absl::StatusOr<v1::StoredArtifact> road_art =
      RequireCurrent(*registry_, req.site_id(), v1::ARTIFACT_KIND_ROAD_MODEL, lidar_id, "FitRoad");
  if (!road_art.ok()) return road_art.status();

  if (const std::vector<std::string> unpaired = UnpairedExtrinsics(*ext_art, lidar_id, *intr_art);
      !unpaired.empty()) {
    return absl::FailedPreconditionError(absl::StrCat("the extrinsics of camera '", req.camera_id(),
                                                      "' ", unpaired[0],
                                                      ": run SolveExtrinsics first"));
  }
  absl::StatusOr<CameraIntrinsics> intr = FromProto(intr_art->intrinsics(), "stored intrinsics");
  if (!intr.ok()) return absl::DataLossError(intr.status().message());
  absl::StatusOr<Eigen::Isometry3d> T =
      IsometryFromRowMajor(ext_art->extrinsics().result().t_camera_lidar().matrix_row_major(),
                           "stored extrinsics.T_camera_lidar");
  if (!T.ok()) return T.status();
  absl::StatusOr<RoadModel> road = FromProto(road_art->road_model());
  if (!road.ok()) return road.status();

  const bool paper = PaperMode(*site, req.mode());
  v1::MapperMethod method = req.method();
  if (method == v1::MAPPER_METHOD_UNSPECIFIED) {
    method = paper ? v1::MAPPER_METHOD_RANDOM_FOREST : v1::MAPPER_METHOD_RAYCAST;
  }
  MapperOptions opts;
  opts.cancelled = CancelCheck();
  switch (method) {
    case v1::MAPPER_METHOD_RAYCAST:
      opts.method = MapperMethod::kRayCast;
      break;
    case v1::MAPPER_METHOD_RANDOM_FOREST:
      opts.method = MapperMethod::kRandomForest;
      break;
    case v1::MAPPER_METHOD_DECISION_TREE:
      opts.method = MapperMethod::kDecisionTree;
      break;
    default:
      return absl::InvalidArgumentError("method: unknown mapper method");
  }
  const v1::MapperOptions& o = req.options();
  if (o.upsample_spacing_m() != 0) opts.upsample_spacing_m = o.upsample_spacing_m();
  if (o.max_training_pairs() != 0) {
    opts.max_training_pairs = static_cast<int64_t>(o.max_training_pairs());
  }
  if (o.holdout_fraction() != 0) opts.holdout_fraction = o.holdout_fraction();
  if (o.forest_trees() != 0) opts.forest_trees = static_cast<int>(o.forest_trees());
  if (o.max_depth() != 0) opts.max_depth = static_cast<int>(o.max_depth());
  if (o.min_samples_leaf() != 0) opts.min_samples_leaf = static_cast<int>(o.min_samples_leaf());
  if (absl::Status s = ValidateMapperOptions(opts); !s.ok()) {
    return OptionsError(s);
  }
  absl::StatusOr<MapperModel> model = roadcalib::TrainMapper(*intr, *T, *road, opts);
  if (!model.ok()) return model.status();
  if (const auto& cov = ext_art->extrinsics().covariance_6x6(); cov.size() == 36) {
    for (int i = 0; i < 36; ++i) model->extrinsics_covariance(i / 6, i % 6) = cov[i];
  }

  v1::StoredArtifact art;
  v1::StoredMapper* stored = art.mutable_mapper();
  *stored = ToProto(*model);  // with the road's residual map: it marks the cells with returns
  stored->set_lidar_id(lidar_id);
  std::string table_bytes, table_sha;  // the pixel table's, kept until its mapper is published
  if (model->method == MapperMethod::kRayCast && !o.no_pixel_table()) {
    // The table goes into the registry before the mapper that names it.
    PixelTableOptions table_opts;
    if (o.pixel_table_stride_px() != 0)
      table_opts.stride_px = static_cast<int>(o.pixel_table_stride_px());
    table_opts.fine_blocks = !o.pixel_table_cells_only();
    table_opts.cancelled = CancelCheck();
    if (absl::Status s = ValidatePixelTableOptions(table_opts); !s.ok()) return OptionsError(s);
    absl::StatusOr<std::unique_ptr<PixelLocator>> exact = PixelLocator::Create(*model);
    if (!exact.ok()) return exact.status();
    PixelTableReport table_report;
    absl::StatusOr<std::string> table = BuildPixelTable(
        **exact, intr->image_width_px, intr->image_height_px, table_opts, &table_report);
    if (!table.ok()) return table.status();
    table_bytes = *std::move(table);
    if (absl::Status s = StillWanted("TrainMapper"); !s.ok()) return s;
    absl::StatusOr<std::string> sha = registry_->PutBlob(req.site_id(), table_bytes);
    if (!sha.ok()) return sha.status();
    stored->set_pixel_table_sha256(*sha);
    table_sha = *sha;
    stored->set_uncertainty_model(kUncertaintyModel);
    v1::TrainMapperResponse* r = stored->mutable_report();
    r->set_pixel_table_bytes(static_cast<uint64_t>(table_report.bytes));
    r->set_pixel_table_stride_px(static_cast<uint32_t>(table_opts.stride_px));
    r->set_pixel_table_interpolated_share(table_report.interpolated_area_share);
    r->set_pixel_table_max_checked_error_m(table_report.max_checked_error_m);
    r->set_pixel_table_seconds(table_report.build_seconds);
  }
  *resp = stored->report();
  v1::ArtifactMetadata* m = art.mutable_metadata();
  m->set_inputs_sha256(DeterministicSha256Hex(req));
  v1::MapperOptions used;
  used.set_upsample_spacing_m(opts.upsample_spacing_m);
  used.set_max_training_pairs(static_cast<uint64_t>(opts.max_training_pairs));
  used.set_holdout_fraction(opts.holdout_fraction);
  used.set_forest_trees(static_cast<uint32_t>(opts.forest_trees));
  used.set_max_depth(static_cast<uint32_t>(opts.max_depth));
  used.set_min_samples_leaf(static_cast<uint32_t>(opts.min_samples_leaf));
  m->set_parameters_json(absl::StrCat("{\"method\":\"", v1::MapperMethod_Name(method),
                                      "\",\"options\":", Json(used), "}"));
  m->set_server_version(kServerVersion);
  m->set_algorithm(AlgorithmOf(v1::ARTIFACT_KIND_MAPPER));
  if (model->method == MapperMethod::kRayCast) {
    if (resp->pixel_table_bytes() > 0) {
      (*m->mutable_metrics())["pixel_table_mb"] = resp->pixel_table_bytes() / 1e6;
      (*m->mutable_metrics())["pixel_table_interpolated_share"] =
          resp->pixel_table_interpolated_share();
    }
  } else {
    (*m->mutable_metrics())["pairs"] = static_cast<double>(model->report.pairs);
    (*m->mutable_metrics())["holdout_mean_error_m"] = model->report.holdout_mean_error_m;
    (*m->mutable_metrics())["holdout_p95_error_m"] = model->report.holdout_p95_error_m;
  }
  *m->add_derived_from() = intr_art->metadata().ref();
  *m->add_derived_from() = ext_art->metadata().ref();
  *m->add_derived_from() = road_art->metadata().ref();
  if (absl::Status s = StillWanted("TrainMapper"); !s.ok()) return s;
  absl::StatusOr<v1::ArtifactMetadata> meta =
      registry_->Publish(req.site_id(), v1::ARTIFACT_KIND_MAPPER, req.camera_id(), std::move(art));
  if (!meta.ok()) return meta.status();
  if (!table_bytes.empty()) {
    // A prune between the PutBlob above and the publish may have taken the table.
    if (absl::Status s = registry_->EnsureBlob(req.site_id(), table_sha, table_bytes); !s.ok()) {
      return WithMessage(s, absl::StrCat("mapper version ", meta->ref().version(),
                                         " was published, but its pixel table, removed by a prune "
                                         "meanwhile, could not be written again: ",
                                         s.message(), " (run TrainMapper again)"));
    }
  }
  *resp->mutable_metadata() = *meta;
  return absl::OkStatus();
}

absl::StatusOr<std::shared_ptr<CalibrationService::LocatorEntry>> CalibrationService::LoadLocator(
    const std::string& site_id, const std::string& camera_id, const v1::ArtifactRef& mapper_ref,
    const std::string& lidar_id, const v1::ArtifactRef& georeference_ref) {
  const uint64_t mapper_version = mapper_ref.version();
  const uint64_t georeference_version = georeference_ref.version();
  absl::StatusOr<v1::StoredArtifact> mapper_art =
      registry_->Read(site_id, v1::ARTIFACT_KIND_MAPPER, camera_id, mapper_version);
  if (!mapper_art.ok()) return mapper_art.status();
  absl::StatusOr<v1::StoredArtifact> geo_art =
      registry_->Read(site_id, v1::ARTIFACT_KIND_GEOREFERENCE, lidar_id, georeference_version);
  if (!geo_art.ok()) return geo_art.status();
  // The cache keys this entry by the refs' digests: what was read must be what they name (it is
  // not when the site was deleted and written again in between).
  if (mapper_art->metadata().ref().content_sha256() != mapper_ref.content_sha256() ||
      geo_art->metadata().ref().content_sha256() != georeference_ref.content_sha256()) {
    return absl::AbortedError(
        absl::StrCat("site '", site_id, "' changed while its mapper was being read: retry"));
  }
  const v1::StoredMapper& stored = mapper_art->mapper();
  absl::StatusOr<MapperModel> model = FromProto(stored);
  if (!model.ok()) return model.status();
  absl::StatusOr<GeoreferenceResult> geo = FromProto(geo_art->georeference().result());
  if (!geo.ok()) return geo.status();
  auto entry = std::make_shared<LocatorEntry>();
  absl::StatusOr<std::unique_ptr<PixelLocator>> locator = PixelLocator::Create(*model);
  if (locator.ok() && TableOfAnotherRule(stored)) {
    // The ray cast answers instead (slower, the same positions to within the table's tolerance).
    LogEvent("warning",
             absl::StrCat("site '", site_id, "' camera '", camera_id, "' mapper version ",
                          mapper_version, ": its pixel table predates uncertainty model ",
                          kUncertaintyModel, " (has ", stored.uncertainty_model(),
                          "); answering by the ray cast until TrainMapper runs again"));
  } else if (locator.ok() && !stored.pixel_table_sha256().empty()) {
    absl::StatusOr<std::shared_ptr<const Registry::MappedBlob>> blob =
        registry_->MapBlob(site_id, stored.pixel_table_sha256());
    if (!blob.ok()) {
      return WithMessage(blob.status(),
                         absl::StrCat("mapper version ", mapper_version, " of '", camera_id,
                                      "': pixel table: ", blob.status().message()));
    }
    locator =
        CreateTableLocator(*blob, (*blob)->data, (*blob)->size, *std::move(locator),
                           model->intrinsics.image_width_px, model->intrinsics.image_height_px);
    // The checksum and the table's checks read every page; queries need few of them.
    if (locator.ok()) (*blob)->DropResidentPages();
    entry->table = *blob;
    if ((*blob)->guard_slot < 0) {
      LogEvent("warning", absl::StrCat("pixel table ", (*blob)->path,
                                       " is mapped without the SIGBUS guard (all slots in use): "
                                       "truncating it while served would end this process"));
    }
  }
  if (!locator.ok()) {
    return absl::DataLossError(absl::StrCat("mapper version ", mapper_version, " of '", camera_id,
                                            "': ", locator.status().message()));
  }
  entry->locator = std::move(*locator);
  entry->mapper_derived_from.assign(mapper_art->metadata().derived_from().begin(),
                                    mapper_art->metadata().derived_from().end());
  entry->mapper_lidar_id = stored.lidar_id();
  absl::StatusOr<LidarGeoreference> lg = LidarGeoreference::Create(*geo);
  if (!lg.ok()) {
    return absl::DataLossError(absl::StrCat("georeference version ", georeference_version, " of '",
                                            lidar_id, "': ", lg.status().message()));
  }
  entry->georeference = std::make_unique<LidarGeoreference>(*lg);
  return entry;
}

int CalibrationService::DropLocatorsOfRemovedTables() {
  std::vector<std::pair<std::string, std::string>> tables;  // cache key, table path
  {
    std::lock_guard<std::mutex> lock(cache_mu_);
    for (const auto& [key, value] : cache_) {
      if (value.first->table != nullptr) tables.emplace_back(key, value.first->table->path);
    }
  }
  std::vector<std::string> gone;
  for (const auto& [key, path] : tables) {
    struct stat st;
    if (::stat(path.c_str(), &st) != 0 && errno == ENOENT) gone.push_back(key);
  }
  if (gone.empty()) return 0;
  std::lock_guard<std::mutex> lock(cache_mu_);
  int dropped = 0;
  for (const std::string& key : gone) {
    if (auto it = cache_.find(key); it != cache_.end()) {
      cache_lru_.erase(it->second.second);
      cache_.erase(it);
      ++dropped;
    }
  }
  return dropped;
}

void CalibrationService::DropCachedLocatorsLocked(const std::string& key_prefix) {
  for (auto it = cache_lru_.begin(); it != cache_lru_.end();) {
    if (absl::StartsWith(*it, key_prefix)) {
      cache_.erase(*it);
      it = cache_lru_.erase(it);
    } else {
      ++it;
    }
  }
}

absl::StatusOr<std::shared_ptr<const CalibrationService::LocatorEntry>>
CalibrationService::GetLocator(const std::string& site_id, const std::string& camera_id,
                               const v1::ArtifactRef& mapper_ref, const std::string& lidar_id,
                               const v1::ArtifactRef& georeference_ref) {
  // Versions and their content digests: another incarnation of the site (deleted, created
  // again) reuses the numbers.
  const std::string key = absl::StrCat(
      site_id, "/", camera_id, "@", mapper_ref.version(), ":", mapper_ref.content_sha256(), "/",
      lidar_id, "@", georeference_ref.version(), ":", georeference_ref.content_sha256());
  {
    std::lock_guard<std::mutex> lock(cache_mu_);
    if (auto it = cache_.find(key); it != cache_.end()) {
      cache_lru_.splice(cache_lru_.begin(), cache_lru_, it->second.second);
      return it->second.first;
    }
  }
  absl::StatusOr<std::shared_ptr<LocatorEntry>> loaded =
      LoadLocator(site_id, camera_id, mapper_ref, lidar_id, georeference_ref);
  // Loading parses the mapper and builds the surface through large transient buffers; glibc keeps
  // freed ones in its heap, which over many sites costs ~30% more RSS than the cached locators
  // hold (measured: 28 vs 22 MB a site). Give them back.
  malloc_trim(0);
  if (!loaded.ok()) return loaded.status();
  std::shared_ptr<const LocatorEntry> entry = *std::move(loaded);

  std::lock_guard<std::mutex> lock(cache_mu_);
  if (auto it = cache_.find(key); it != cache_.end()) return it->second.first;
  // Older versions of this camera's mapper or georeference are never asked for again (lookups
  // take the latest): drop them now rather than when the LRU reaches them.
  DropCachedLocatorsLocked(absl::StrCat(site_id, "/", camera_id, "@"));
  cache_lru_.push_front(key);
  cache_[key] = {entry, cache_lru_.begin()};
  while (cache_.size() > options_.locator_cache_entries) {
    cache_.erase(cache_lru_.back());
    cache_lru_.pop_back();
  }
  return std::shared_ptr<const LocatorEntry>(entry);
}

absl::StatusOr<CalibrationService::Resolved> CalibrationService::ResolveLocator(
    const std::string& site_id, const std::string& camera_id) {
  // Taken before anything is read: a publish while this call reads moves the stamp, so what it
  // read is not reused.
  const std::optional<Registry::SiteStamp> stamp = registry_->StampSite(site_id);
  const std::string snapshot_key = absl::StrCat(site_id, "/", camera_id);
  const auto now = std::chrono::steady_clock::now();
  if (stamp && stamp->settled) {
    std::lock_guard<std::mutex> lock(cache_mu_);
    if (auto it = resolved_.find(snapshot_key); it != resolved_.end() &&
                                                it->second.stamp == *stamp &&
                                                now - it->second.taken < kResolvedMaxAge) {
      if (std::shared_ptr<const LocatorEntry> entry = it->second.entry.lock()) {
        return Resolved{std::move(entry), it->second.mapper_version,
                        it->second.georeference_version, it->second.mapper_stale};
      }
    }
  }
  absl::StatusOr<v1::SiteConfig> site = LoadSite(site_id);
  if (!site.ok()) return site.status();
  absl::StatusOr<const v1::CameraConfig*> cam = RequireCamera(*site, camera_id);
  if (!cam.ok()) return cam.status();
  const std::string lidar_id = (*cam)->lidar_id();
  Resolved out;
  absl::StatusOr<v1::ArtifactRef> mapper_ref =
      registry_->LatestRef(site_id, v1::ARTIFACT_KIND_MAPPER, camera_id);
  if (!mapper_ref.ok()) return mapper_ref.status();
  if (mapper_ref->version() == 0) {
    return absl::FailedPreconditionError(
        absl::StrCat("camera '", camera_id, "' in site '", site_id,
                     "' has no mapper: run TrainMapper first (after SolveExtrinsics and FitRoad)"));
  }
  absl::StatusOr<v1::ArtifactRef> geo_ref =
      registry_->LatestRef(site_id, v1::ARTIFACT_KIND_GEOREFERENCE, lidar_id);
  if (!geo_ref.ok()) return geo_ref.status();
  if (geo_ref->version() == 0) {
    return absl::FailedPreconditionError(absl::StrCat("lidar '", lidar_id, "' in site '", site_id,
                                                      "' has no georeference: run Georeference "
                                                      "first"));
  }
  absl::StatusOr<std::shared_ptr<const LocatorEntry>> entry =
      GetLocator(site_id, camera_id, *mapper_ref, lidar_id, *geo_ref);
  if (!entry.ok()) return entry.status();
  if ((*entry)->mapper_lidar_id != lidar_id) {
    return absl::FailedPreconditionError(
        absl::StrCat("the mapper of camera '", camera_id, "' was built on lidar '",
                     (*entry)->mapper_lidar_id, "', the site now pairs the camera with '", lidar_id,
                     "': run SolveExtrinsics and TrainMapper first"));
  }
  out.entry = *entry;
  out.mapper_version = mapper_ref->version();
  out.georeference_version = geo_ref->version();
  for (const v1::ArtifactRef& ref : out.entry->mapper_derived_from) {
    // The directory's stat first: the version's ref is read only when a newer version exists.
    absl::StatusOr<uint64_t> latest_version =
        registry_->LatestVersion(site_id, ref.kind(), ref.sensor_id());
    if (!latest_version.ok() || *latest_version <= ref.version()) continue;
    absl::StatusOr<v1::ArtifactRef> latest =
        registry_->LatestRef(site_id, ref.kind(), ref.sensor_id());
    // A newer version that cannot be read is not known to be the same.
    if (!latest.ok() || !SameInput(ref, *latest)) out.mapper_stale = true;
  }
  if (stamp && stamp->settled) {
    std::lock_guard<std::mutex> lock(cache_mu_);
    // A bound on memory, not a policy: a snapshot is cheap to take again.
    if (resolved_.size() >= 100000) resolved_.clear();
    resolved_[snapshot_key] = {
        *stamp, now, out.mapper_version, out.georeference_version, out.mapper_stale, out.entry};
  }
  return out;
}

namespace {

// An answer of `items` pixels or points that may not fit in one message: its size is measured
// only when a generous bound per item (128 bytes; a Location with covariance is ~112) could
// reach the limit, so the check costs nothing at the default 1 GiB.
template <typename Response>
absl::Status CheckResponseSize(const Response& resp, size_t items, size_t max_bytes,
                               absl::string_view what) {
  if (max_bytes == 0 || items * 128 + 1024 < max_bytes) return absl::OkStatus();
  const size_t bytes = resp.ByteSizeLong();
  if (bytes <= max_bytes) return absl::OkStatus();
  const size_t fit = std::max<size_t>(
      1, static_cast<size_t>(static_cast<double>(items) * static_cast<double>(max_bytes) /
                             static_cast<double>(bytes) * 0.9));
  return absl::ResourceExhaustedError(absl::StrFormat(
      "the answer to %d %s is %.1f MiB, over this server's largest message (--max_message_mb %d "
      "MiB): split the call (about %d a call fit)",
      items, what, bytes / 1048576.0, max_bytes >> 20, fit));
}

}  // namespace

absl::Status CalibrationService::DoWGS84ToPixel(const v1::WGS84ToPixelRequest& req,
                                                v1::WGS84ToPixelResponse* resp) {
  const bool packed = req.lat_deg_size() > 0 || req.lon_deg_size() > 0 || req.alt_m_size() > 0;
  if (packed && req.points_size() > 0) {
    return absl::InvalidArgumentError(
        "points, lat_deg/lon_deg/alt_m: give the points one way, as messages or as three arrays, "
        "not both");
  }
  if (req.lat_deg_size() != req.lon_deg_size() || req.lat_deg_size() != req.alt_m_size()) {
    return absl::InvalidArgumentError(
        absl::StrCat("lat_deg, lon_deg, alt_m: ", req.lat_deg_size(), ", ", req.lon_deg_size(),
                     " and ", req.alt_m_size(), " values: one of each a point"));
  }
  const int n = PointCount(req);
  if (static_cast<size_t>(n) > options_.max_pixels_per_request) {
    return absl::ResourceExhaustedError(
        absl::StrCat(packed ? "lat_deg: " : "points: ", n, " points exceed the limit of ",
                     options_.max_pixels_per_request, " per request (max_pixels_per_request)"));
  }
  auto point = [&](int i) {
    return packed ? GeodeticPoint{req.lat_deg(i), req.lon_deg(i), req.alt_m(i)}
                  : GeodeticPoint{req.points(i).lat_deg(), req.points(i).lon_deg(),
                                  req.points(i).alt_m()};
  };
  // "points[3].lat_deg" or "lat_deg[3]".
  auto field = [&](int i, const char* name) {
    return packed ? absl::StrCat(name, "[", i, "]") : absl::StrCat("points[", i, "].", name);
  };
  for (int i = 0; i < n; ++i) {
    const GeodeticPoint p = point(i);
    for (const auto& [value, name] :
         {std::pair{p.lat_deg, "lat_deg"}, std::pair{p.lon_deg, "lon_deg"},
          std::pair{p.alt_m, "alt_m"}}) {
      if (!std::isfinite(value)) {
        return absl::InvalidArgumentError(absl::StrCat(field(i, name), ": not finite"));
      }
    }
    if (std::abs(p.lat_deg) > 90) {
      return absl::InvalidArgumentError(
          absl::StrCat(field(i, "lat_deg"), ": ", p.lat_deg, " is outside [-90, 90]"));
    }
    // A track with latitude and longitude swapped, or in another unit, must not project.
    if (std::abs(p.lon_deg) > 180) {
      return absl::InvalidArgumentError(
          absl::StrCat(field(i, "lon_deg"), ": ", p.lon_deg, " is outside [-180, 180]"));
    }
  }
  v1::ProjectionColumns* columns = req.columns() ? resp->mutable_columns() : nullptr;
  // Columns cost the same for every point: 3 doubles and a byte. An answer that cannot fit is
  // refused before the work; CheckResponseSize below is exact.
  constexpr size_t kColumnBytesPerPoint = 25;
  if (columns != nullptr && options_.max_response_bytes > 0 &&
      static_cast<size_t>(n) * kColumnBytesPerPoint > options_.max_response_bytes) {
    return absl::ResourceExhaustedError(absl::StrFormat(
        "the answer to %d points is at least %.1f MiB, over this server's largest message "
        "(--max_message_mb %d MiB): split the call (about %d a call fit)",
        n, n * kColumnBytesPerPoint / 1048576.0, options_.max_response_bytes >> 20,
        options_.max_response_bytes / kColumnBytesPerPoint * 9 / 10));
  }
  absl::StatusOr<Resolved> r = ResolveLocator(req.site_id(), req.camera_id());
  if (!r.ok()) return r.status();
  resp->set_mapper_version(r->mapper_version);
  resp->set_georeference_version(r->georeference_version);
  resp->set_mapper_stale(r->mapper_stale);
  if (columns != nullptr) {
    columns->mutable_status()->reserve(n);
    for (auto* c : {columns->mutable_u_px(), columns->mutable_v_px(), columns->mutable_depth_m()}) {
      c->Reserve(n);
    }
  } else {
    resp->mutable_projections()->Reserve(n);
  }
  // Seen from the LiDAR: metres from the camera, well within the test's kilometre.
  const Eigen::Vector3d viewpoint_ecef =
      ToEcef(r->entry->georeference->ToWgs84(Eigen::Vector3d::Zero()));
  constexpr double kNan = std::numeric_limits<double>::quiet_NaN();
  int polled = 0;
  for (int i = 0; i < n; ++i) {
    if (CancelledAtPoll(&polled))
      return AbandonedStatus(*current_ctx, "WGS84ToPixel", CutByDrain());
    const GeodeticPoint p = point(i);
    const PointProjection proj = r->entry->locator->Project(r->entry->georeference->ToLidar(p));
    if (proj.status == ProjectStatus::kInvalidPoint) {
      return absl::InternalError("a validated point did not project");
    }
    const v1::ProjectionStatus status = HiddenByTheEarthFromEcef(viewpoint_ecef, p)
                                            ? v1::PROJECTION_STATUS_BEYOND_HORIZON
                                            : ToProto(proj.status);
    const bool ok = status == v1::PROJECTION_STATUS_OK;
    if (columns != nullptr) {
      columns->mutable_status()->push_back(static_cast<char>(status));
      columns->add_u_px(ok ? proj.pixel_px.x() : kNan);
      columns->add_v_px(ok ? proj.pixel_px.y() : kNan);
      columns->add_depth_m(proj.depth_m);
      continue;
    }
    v1::Projection* out = resp->add_projections();
    out->set_status(status);
    out->set_depth_m(proj.depth_m);  // for every status: negative behind the camera
    if (ok) {
      out->set_u_px(proj.pixel_px.x());
      out->set_v_px(proj.pixel_px.y());
    }
  }
  if (absl::Status s =
          CheckResponseSize(*resp, static_cast<size_t>(n), options_.max_response_bytes, "points");
      !s.ok()) {
    resp->Clear();
    return s;
  }
  return absl::OkStatus();
}

absl::Status CalibrationService::DoPixelToWGS84(const v1::PixelToWGS84Request& req,
                                                v1::PixelToWGS84Response* resp) {
  const bool packed = req.u_px_size() > 0 || req.v_px_size() > 0;
  if (packed && req.pixels_size() > 0) {
    return absl::InvalidArgumentError(
        "pixels, u_px/v_px: give the pixels one way, as messages or as two arrays, not both");
  }
  if (req.u_px_size() != req.v_px_size()) {
    return absl::InvalidArgumentError(absl::StrCat(
        "u_px, v_px: ", req.u_px_size(), " and ", req.v_px_size(), " values: one of each a pixel"));
  }
  const int n = PixelCount(req);
  if (static_cast<size_t>(n) > options_.max_pixels_per_request) {
    return absl::ResourceExhaustedError(
        absl::StrCat(packed ? "u_px: " : "pixels: ", n, " pixels exceed the limit of ",
                     options_.max_pixels_per_request, " per request (max_pixels_per_request)"));
  }
  auto pixel = [&](int i) {
    return packed ? Eigen::Vector2d(req.u_px(i), req.v_px(i))
                  : Eigen::Vector2d(req.pixels(i).u_px(), req.pixels(i).v_px());
  };
  for (int i = 0; i < n; ++i) {
    const Eigen::Vector2d px = pixel(i);
    for (int axis = 0; axis < 2; ++axis) {
      if (!std::isfinite(px[axis])) {
        return absl::InvalidArgumentError(
            packed ? absl::StrCat(axis == 0 ? "u_px[" : "v_px[", i, "]: not finite")
                   : absl::StrCat("pixels[", i, "].", axis == 0 ? "u_px" : "v_px", ": not finite"));
      }
    }
  }
  absl::StatusOr<Resolved> resolved = ResolveLocator(req.site_id(), req.camera_id());
  if (!resolved.ok()) return resolved.status();
  const std::shared_ptr<const LocatorEntry>* entry = &resolved->entry;
  resp->set_mapper_version(resolved->mapper_version);
  resp->set_georeference_version(resolved->georeference_version);
  resp->set_mapper_stale(resolved->mapper_stale);
  v1::LocationColumns* columns = req.columns() ? resp->mutable_columns() : nullptr;
  const bool covariance = req.include_horizontal_covariance();
  if (columns != nullptr && options_.max_response_bytes > 0) {
    // Columns cost the same for every pixel, located or not (NaN): 8 or 11 doubles and 2 bytes.
    // An answer that cannot fit is refused before the work; CheckResponseSize below is exact.
    const size_t per_pixel = covariance ? 90 : 66;
    const size_t at_least = static_cast<size_t>(n) * per_pixel;
    if (at_least > options_.max_response_bytes) {
      return absl::ResourceExhaustedError(absl::StrFormat(
          "the answer to %d pixels is at least %.1f MiB, over this server's largest message "
          "(--max_message_mb %d MiB): split the call (about %d a call fit)",
          n, at_least / 1048576.0, options_.max_response_bytes >> 20,
          options_.max_response_bytes / per_pixel * 9 / 10));
    }
  }
  if (columns != nullptr) {
    columns->mutable_status()->reserve(n);
    columns->mutable_extrapolated()->reserve(n);
    for (auto* c :
         {columns->mutable_lat_deg(), columns->mutable_lon_deg(), columns->mutable_alt_m(),
          columns->mutable_x_lidar_m(), columns->mutable_y_lidar_m(), columns->mutable_z_lidar_m(),
          columns->mutable_range_m(), columns->mutable_horizontal_error_95_m()}) {
      c->Reserve(n);
    }
    if (covariance) {
      for (auto* c : {columns->mutable_cov_east_east_m2(), columns->mutable_cov_east_north_m2(),
                      columns->mutable_cov_north_north_m2()}) {
        c->Reserve(n);
      }
    }
  } else {
    resp->mutable_locations()->Reserve(n);
  }
  constexpr double kNan = std::numeric_limits<double>::quiet_NaN();
  int polled = 0;
  for (int i = 0; i < n; ++i) {
    if (CancelledAtPoll(&polled))
      return AbandonedStatus(*current_ctx, "PixelToWGS84", CutByDrain());
    const PixelLocation loc = (*entry)->locator->Locate(pixel(i));
    const bool ok = loc.status == LocateStatus::kOk;
    GeodeticPoint g{kNan, kNan, kNan};
    double bound_m = 0;  // 0: not estimated (a learned mapper)
    bool estimated = false;
    Eigen::Matrix2d h = Eigen::Matrix2d::Constant(kNan);
    if (ok) {
      g = (*entry)->georeference->ToWgs84(loc.p_lidar_m);
      estimated = !loc.covariance_lidar_m2.isZero(0);
      if (estimated) {
        // The bound is the 95% radius of this covariance (LidarGeoreference::HorizontalBound95M),
        // taken from it here so that it is computed once.
        h = (*entry)->georeference->HorizontalCovarianceEnuM2(loc.covariance_lidar_m2);
        bound_m = RadialError95(h);
      }
    }
    // Where Location.horizontal_covariance_enu is set.
    const bool has_covariance = estimated && covariance && std::isfinite(bound_m);
    if (columns != nullptr) {
      columns->mutable_status()->push_back(static_cast<char>(ToProto(loc.status)));
      columns->mutable_extrapolated()->push_back(ok && loc.extrapolated ? 1 : 0);
      columns->add_lat_deg(g.lat_deg);
      columns->add_lon_deg(g.lon_deg);
      columns->add_alt_m(g.alt_m);
      columns->add_x_lidar_m(ok ? loc.p_lidar_m.x() : kNan);
      columns->add_y_lidar_m(ok ? loc.p_lidar_m.y() : kNan);
      columns->add_z_lidar_m(ok ? loc.p_lidar_m.z() : kNan);
      columns->add_range_m(ok ? loc.range_m : kNan);
      columns->add_horizontal_error_95_m(ok ? bound_m : kNan);
      if (covariance) {
        columns->add_cov_east_east_m2(has_covariance ? h(0, 0) : kNan);
        columns->add_cov_east_north_m2(has_covariance ? h(0, 1) : kNan);
        columns->add_cov_north_north_m2(has_covariance ? h(1, 1) : kNan);
      }
      continue;
    }
    v1::Location* out = resp->add_locations();
    out->set_status(ToProto(loc.status));
    if (!ok) continue;
    out->mutable_wgs84()->set_lat_deg(g.lat_deg);
    out->mutable_wgs84()->set_lon_deg(g.lon_deg);
    out->mutable_wgs84()->set_alt_m(g.alt_m);
    out->mutable_point_lidar()->set_x_m(loc.p_lidar_m.x());
    out->mutable_point_lidar()->set_y_m(loc.p_lidar_m.y());
    out->mutable_point_lidar()->set_z_m(loc.p_lidar_m.z());
    out->set_range_m(loc.range_m);
    out->set_extrapolated(loc.extrapolated);
    if (estimated) out->set_horizontal_error_95_m(bound_m);
    if (has_covariance) {
      v1::HorizontalCovariance* cov = out->mutable_horizontal_covariance_enu();
      cov->set_east_east_m2(h(0, 0));
      cov->set_east_north_m2(h(0, 1));
      cov->set_north_north_m2(h(1, 1));
    }
  }
  if ((*entry)->table != nullptr && (*entry)->table->damaged()) {
    // Some answers came from zero pages: none is sent. The next call maps the file again, and
    // its checksum says whether it is still damaged.
    resp->Clear();
    {
      std::lock_guard<std::mutex> lock(cache_mu_);
      const std::string key = absl::StrCat(req.site_id(), "/", req.camera_id());
      DropCachedLocatorsLocked(key + "@");
      resolved_.erase(key);
    }
    LogEvent("error",
             absl::StrCat("site '", req.site_id(), "' camera '", req.camera_id(), "': pixel table ",
                          (*entry)->table->path, " shrank while mapped (truncated in place?)"));
    return absl::DataLossError(
        absl::StrCat("mapper version ", resolved->mapper_version, " of '", req.camera_id(),
                     "': pixel table ", (*entry)->table->path,
                     " shrank while this server read it (truncated in place): restore the file "
                     "or run TrainMapper again"));
  }
  if (absl::Status s =
          CheckResponseSize(*resp, static_cast<size_t>(n), options_.max_response_bytes, "pixels");
      !s.ok()) {
    resp->Clear();
    return s;
  }
  return absl::OkStatus();
}

absl::Status CalibrationService::DoGetSite(const v1::GetSiteRequest& req,
                                           v1::GetSiteResponse* resp) {
  absl::StatusOr<v1::SiteConfig> site = LoadSite(req.site_id());
  if (!site.ok()) return site.status();
  *resp->mutable_site() = *site;
  for (v1::ArtifactKind kind : kArtifactKinds) {
    absl::StatusOr<std::vector<std::string>> sensors =
        kind == v1::ARTIFACT_KIND_SITE ? std::vector<std::string>{""}
                                       : registry_->ListSensors(req.site_id(), kind);
    if (!sensors.ok()) return sensors.status();
    for (const std::string& raw_sensor : *sensors) {
      const std::string sensor = raw_sensor == "_" ? "" : raw_sensor;
      absl::StatusOr<std::vector<uint64_t>> versions =
          registry_->ListVersions(req.site_id(), kind, sensor);
      if (!versions.ok()) return versions.status();
      if (versions->empty()) continue;
      absl::StatusOr<v1::StoredArtifact> art =
          registry_->Read(req.site_id(), kind, sensor, versions->back());
      // One damaged file is reported beside the rest of the site, not instead of it.
      if (absl::IsDataLoss(art.status())) {
        v1::DamagedVersion* d = resp->add_damaged_artifacts();
        d->mutable_ref()->set_kind(kind);
        d->mutable_ref()->set_sensor_id(sensor);
        d->mutable_ref()->set_version(versions->back());
        d->set_error(WithoutRegistryRoot(art.status().message(), registry_->root()));
        continue;
      }
      if (!art.ok()) return art.status();
      v1::CurrentArtifact* cur = resp->add_artifacts();
      *cur->mutable_metadata() = art->metadata();
      cur->set_version_count(versions->size());
      // Any artifact computed from others (extrinsics from intrinsics; a mapper from intrinsics,
      // extrinsics and a road model) is stale once a newer version of an input exists.
      std::vector<std::string> reasons;
      // Whether running this artifact's own step again mends it: a damaged input is mended where
      // it lies (its reason says how), and a step built on it would only read the damage.
      bool rerun_mends = false;
      for (const v1::ArtifactRef& ref : art->metadata().derived_from()) {
        if (ref.kind() != v1::ARTIFACT_KIND_EXTRINSICS &&
            ref.kind() != v1::ARTIFACT_KIND_ROAD_MODEL &&
            ref.kind() != v1::ARTIFACT_KIND_INTRINSICS) {
          continue;
        }
        absl::StatusOr<v1::ArtifactRef> latest =
            registry_->LatestRef(req.site_id(), ref.kind(), ref.sensor_id());
        if (absl::IsDataLoss(latest.status())) {
          const char* step = ref.kind() == v1::ARTIFACT_KIND_INTRINSICS
                                 ? "CalibrateIntrinsics or PutIntrinsics"
                             : ref.kind() == v1::ARTIFACT_KIND_EXTRINSICS ? "SolveExtrinsics"
                                                                          : "FitRoad";
          reasons.push_back(absl::StrCat(ArtifactKindName(ref.kind()), " of '", ref.sensor_id(),
                                         "' has a damaged latest version (make an intact one "
                                         "current with RestoreVersion, or run ",
                                         step, " again)"));
          continue;
        }
        if (!latest.ok()) return latest.status();
        if (latest->version() > ref.version() && !SameInput(ref, *latest)) {
          rerun_mends = true;
          reasons.push_back(absl::StrCat(ArtifactKindName(ref.kind()), " of '", ref.sensor_id(),
                                         "' is at version ", latest->version(),
                                         " (other values), this was built from ", ref.version()));
        }
      }
      // A pose, and a mapper built on it, hold only for the LiDAR they were made with: a camera
      // the site now pairs with another is stale however recent its inputs.
      if (kind == v1::ARTIFACT_KIND_EXTRINSICS || kind == v1::ARTIFACT_KIND_MAPPER) {
        const std::string& made_with = kind == v1::ARTIFACT_KIND_EXTRINSICS
                                           ? art->extrinsics().lidar_id()
                                           : art->mapper().lidar_id();
        for (const v1::CameraConfig& cam : site->cameras()) {
          if (cam.id() == sensor && cam.lidar_id() != made_with) {
            rerun_mends = true;
            reasons.push_back(absl::StrCat("made with lidar '", made_with,
                                           "', the site now pairs camera '", sensor, "' with '",
                                           cam.lidar_id(), "'"));
          }
        }
      }
      if (kind == v1::ARTIFACT_KIND_MAPPER && req.verify_pixel_tables() &&
          !art->mapper().pixel_table_sha256().empty()) {
        absl::StatusOr<std::shared_ptr<const Registry::MappedBlob>> table =
            registry_->MapBlob(req.site_id(), art->mapper().pixel_table_sha256());
        // Only a missing or damaged table is the site's damage; another failure (out of file
        // descriptors, of address space) is this server's, and fails the call.
        if (!table.ok() && !absl::IsDataLoss(table.status())) return table.status();
        if (!table.ok()) {
          v1::DamagedVersion* d = resp->add_damaged_artifacts();
          *d->mutable_ref() = art->metadata().ref();
          d->set_error(absl::StrCat(
              "pixel table: ", WithoutRegistryRoot(table.status().message(), registry_->root())));
          rerun_mends = true;  // TrainMapper writes the table again
          reasons.push_back(
              absl::StrCat("its pixel table cannot be used (",
                           WithoutRegistryRoot(table.status().message(), registry_->root()), ")"));
        }
      }
      // `roadcalib batch` reruns a site only when something is stale.
      if (kind == v1::ARTIFACT_KIND_MAPPER && TableOfAnotherRule(art->mapper())) {
        rerun_mends = true;
        reasons.push_back(absl::StrCat("its pixel table predates uncertainty model ",
                                       kUncertaintyModel, " (has ",
                                       art->mapper().uncertainty_model(), ")"));
      }
      // Only for the configuration's sensors: a camera or LiDAR since removed from the site keeps
      // its history, but nothing would run its steps again.
      const bool of_a_lidar =
          kind == v1::ARTIFACT_KIND_GEOREFERENCE || kind == v1::ARTIFACT_KIND_ROAD_MODEL;
      const bool configured =
          kind == v1::ARTIFACT_KIND_SITE ||
          (of_a_lidar ? HasLidar(*site, sensor) : FindCamera(*site, sensor) != nullptr);
      if (std::string outdated = configured ? OutdatedReason(art->metadata()) : "";
          !outdated.empty()) {
        cur->set_outdated(true);
        cur->set_outdated_reason(std::move(outdated));
      }
      if (!reasons.empty()) {
        cur->set_stale(true);
        cur->set_stale_reason(absl::StrJoin(reasons, "; ") + (!rerun_mends ? ""
                                                              : kind == v1::ARTIFACT_KIND_MAPPER
                                                                  ? ": run TrainMapper again"
                                                                  : ": run SolveExtrinsics again"));
      }
    }
  }
  return absl::OkStatus();
}

absl::Status CalibrationService::DoGetCalibration(const v1::GetCalibrationRequest& req,
                                                  v1::GetCalibrationResponse* resp) {
  absl::StatusOr<v1::SiteConfig> site = LoadSite(req.site_id());
  if (!site.ok()) return site.status();
  absl::StatusOr<const v1::CameraConfig*> cam = RequireCamera(*site, req.camera_id());
  if (!cam.ok()) return cam.status();
  const std::string& lidar_id = (*cam)->lidar_id();
  resp->set_site_id(req.site_id());
  resp->set_camera_id(req.camera_id());
  resp->set_lidar_id(lidar_id);
  absl::StatusOr<v1::StoredArtifact> intr =
      RequireCurrent(*registry_, req.site_id(), v1::ARTIFACT_KIND_INTRINSICS, req.camera_id(),
                     "CalibrateIntrinsics or PutIntrinsics");
  if (!intr.ok()) return intr.status();
  *resp->mutable_intrinsics() = intr->intrinsics();
  *resp->mutable_intrinsics_metadata() = intr->metadata();
  // The later steps are optional here: a report shows what has run so far.
  auto latest =
      [&](v1::ArtifactKind kind,
          const std::string& sensor) -> absl::StatusOr<std::optional<v1::StoredArtifact>> {
    absl::StatusOr<v1::StoredArtifact> a = registry_->ReadLatest(req.site_id(), kind, sensor);
    if (absl::IsNotFound(a.status())) return std::nullopt;
    if (!a.ok()) return a.status();
    return std::optional<v1::StoredArtifact>(*std::move(a));
  };
  absl::StatusOr<std::optional<v1::StoredArtifact>> ext =
      latest(v1::ARTIFACT_KIND_EXTRINSICS, req.camera_id());
  if (!ext.ok()) return ext.status();
  if (*ext) {
    *resp->mutable_extrinsics() = (*ext)->extrinsics().result();
    *resp->mutable_extrinsics()->mutable_metadata() = (*ext)->metadata();
    *resp->mutable_correspondences() = (*ext)->extrinsics().correspondences();
    // What TrainMapper would refuse.
    if (const std::vector<std::string> unpaired = UnpairedExtrinsics(**ext, lidar_id, *intr);
        !unpaired.empty()) {
      resp->set_extrinsics_stale(true);
      resp->set_extrinsics_stale_reason(absl::StrCat("the extrinsics ",
                                                     absl::StrJoin(unpaired, "; "),
                                                     ": run SolveExtrinsics (or PutExtrinsics)"));
    }
  }
  absl::StatusOr<std::optional<v1::StoredArtifact>> geo =
      latest(v1::ARTIFACT_KIND_GEOREFERENCE, lidar_id);
  if (!geo.ok()) return geo.status();
  if (*geo) {
    *resp->mutable_georeference() = (*geo)->georeference().result();
    *resp->mutable_georeference()->mutable_metadata() = (*geo)->metadata();
  }
  absl::StatusOr<std::optional<v1::StoredArtifact>> road =
      latest(v1::ARTIFACT_KIND_ROAD_MODEL, lidar_id);
  if (!road.ok()) return road.status();
  if (*road) {
    const v1::StoredRoadModel& r = (*road)->road_model();
    *resp->mutable_road() = r.summary();
    *resp->mutable_road()->mutable_metadata() = (*road)->metadata();
    v1::RoadResidualMap* map = resp->mutable_road_residual_map();
    *map->mutable_t_road_lidar() = r.summary().t_road_lidar();
    map->set_grid_origin_x_road_m(r.grid_origin_x_road_m());
    map->set_grid_origin_y_road_m(r.grid_origin_y_road_m());
    map->set_cell_size_m(r.cell_size_m());
    map->set_grid_cols(r.grid_cols());
    map->set_grid_rows(r.grid_rows());
    map->set_cell_state_u8(r.cell_state_u8());
    map->set_cell_residual_rms_mm_u16le(r.cell_residual_rms_mm_u16le());
  }
  absl::StatusOr<std::optional<v1::StoredArtifact>> mapper =
      latest(v1::ARTIFACT_KIND_MAPPER, req.camera_id());
  if (!mapper.ok()) return mapper.status();
  if (*mapper) {
    *resp->mutable_mapper() = (*mapper)->mapper().report();
    *resp->mutable_mapper()->mutable_metadata() = (*mapper)->metadata();
  }
  return absl::OkStatus();
}

absl::Status CalibrationService::DoListSites(const v1::ListSitesRequest& req,
                                             v1::ListSitesResponse* resp) {
  size_t page = req.page_size() == 0 ? 100 : req.page_size();
  if (page > 1000) return absl::InvalidArgumentError("page_size: at most 1000");
  if (!req.page_token().empty()) {
    if (absl::Status s = ValidateId(req.page_token(), "page_token"); !s.ok()) return s;
  }
  absl::StatusOr<std::vector<std::string>> ids = registry_->ListSites(req.page_token(), page + 1);
  if (!ids.ok()) return ids.status();
  if (const Principal* who = current_principal; who != nullptr && !who->all_sites) {
    // A site-restricted token lists only its sites (paging over what it may see).
    std::vector<std::string> mine;
    std::string after = req.page_token();
    while (mine.size() <= page) {
      if (ids->empty()) break;
      after = ids->back();
      const bool last_batch = ids->size() < page + 1;
      for (const std::string& id : *ids) {
        if (who->MaySee(id)) mine.push_back(id);
      }
      if (last_batch || mine.size() > page) break;
      ids = registry_->ListSites(after, page + 1);
      if (!ids.ok()) return ids.status();
      if (ids->empty()) break;
    }
    *ids = std::move(mine);
  }
  const bool more = ids->size() > page;
  if (more) ids->resize(page);
  for (const std::string& id : *ids) {
    v1::SiteSummary* s = resp->add_sites();
    s->set_site_id(id);
    absl::StatusOr<v1::SiteConfig> site = LoadSite(id);
    if (site.ok()) {
      s->set_name(site->name());
      s->set_cameras(static_cast<uint32_t>(site->cameras_size()));
      s->set_lidars(static_cast<uint32_t>(site->lidars_size()));
      *s->mutable_labels() = site->labels();
      if (req.count_mappers()) {
        uint32_t mapped = 0;
        bool read = true;
        for (const v1::CameraConfig& c : site->cameras()) {
          absl::StatusOr<uint64_t> v =
              registry_->LatestVersion(id, v1::ARTIFACT_KIND_MAPPER, c.id());
          read = read && v.ok();
          mapped += v.ok() && *v > 0;
        }
        if (read) s->set_cameras_with_mapper(mapped);
      }
    } else {
      s->set_error(absl::StrCat(absl::StatusCodeToString(site.status().code()), ": ",
                                WithoutRegistryRoot(site.status().message(), registry_->root())));
    }
  }
  if (more && !ids->empty()) resp->set_next_page_token(ids->back());
  return absl::OkStatus();
}

absl::Status CalibrationService::DoListVersions(const v1::ListVersionsRequest& req,
                                                v1::ListVersionsResponse* resp) {
  // Not LoadSite: with its latest configuration damaged, a site's history is what the operator
  // needs to see.
  if (absl::Status s = RequireSiteExists(req.site_id()); !s.ok()) return s;
  if (ArtifactKindName(req.kind()).empty()) {
    return absl::InvalidArgumentError("kind: must name an artifact kind");
  }
  if (absl::Status s = CheckSensorOfKind(req.kind(), req.sensor_id()); !s.ok()) return s;
  const std::string& sensor = req.sensor_id();
  size_t page = req.page_size() == 0 ? 100 : req.page_size();
  if (page > 1000) return absl::InvalidArgumentError("page_size: at most 1000");
  uint64_t before = UINT64_MAX;
  if (!req.page_token().empty() && !absl::SimpleAtoi(req.page_token(), &before)) {
    return absl::InvalidArgumentError("page_token: not a token from ListVersions");
  }
  absl::StatusOr<std::vector<uint64_t>> versions =
      registry_->ListVersions(req.site_id(), req.kind(), sensor);
  if (!versions.ok()) return versions.status();
  // No history: an empty list for a sensor of the site, NOT_FOUND for a name it does not have (a
  // typo would otherwise read as "never calibrated"). A sensor since removed keeps its history,
  // and a site whose configuration does not read is not judged.
  if (versions->empty() && req.kind() != v1::ARTIFACT_KIND_SITE) {
    if (absl::StatusOr<v1::SiteConfig> site = LoadSite(req.site_id()); site.ok()) {
      const bool camera_kind = req.kind() == v1::ARTIFACT_KIND_INTRINSICS ||
                               req.kind() == v1::ARTIFACT_KIND_EXTRINSICS ||
                               req.kind() == v1::ARTIFACT_KIND_MAPPER;
      if (camera_kind && FindCamera(*site, sensor) == nullptr) {
        return RequireCamera(*site, sensor).status();
      }
      if (!camera_kind) {
        if (absl::Status s = RequireLidar(*site, sensor); !s.ok()) return s;
      }
    }
  }
  size_t added = 0;
  for (auto it = versions->rbegin(); it != versions->rend(); ++it) {
    if (*it >= before) continue;
    if (added == page) {
      resp->set_next_page_token(absl::StrCat(*(it - 1)));
      break;
    }
    absl::StatusOr<v1::StoredArtifact> art =
        registry_->Read(req.site_id(), req.kind(), sensor, *it);
    if (absl::IsDataLoss(art.status())) {
      // Reported, not fatal: the operator needs the intact versions to pick one to restore.
      v1::DamagedVersion* d = resp->add_damaged_versions();
      d->mutable_ref()->set_kind(req.kind());
      d->mutable_ref()->set_sensor_id(sensor);
      d->mutable_ref()->set_version(*it);
      d->set_error(WithoutRegistryRoot(art.status().message(), registry_->root()));
    } else if (!art.ok()) {
      return art.status();
    } else {
      *resp->add_versions() = art->metadata();
    }
    ++added;
  }
  return absl::OkStatus();
}

absl::Status CalibrationService::DoRestoreVersion(const v1::RestoreVersionRequest& req,
                                                  v1::RestoreVersionResponse* resp) {
  // Not LoadSite: restoring an intact configuration over a damaged latest one is the way back.
  if (absl::Status s = RequireSiteExists(req.site_id()); !s.ok()) return s;
  if (req.version() == 0) return absl::InvalidArgumentError("version: must be >= 1");
  if (ArtifactKindName(req.kind()).empty()) {
    return absl::InvalidArgumentError("kind: must name an artifact kind");
  }
  if (absl::Status s = CheckSensorOfKind(req.kind(), req.sensor_id()); !s.ok()) return s;
  const std::string& sensor = req.sensor_id();
  absl::StatusOr<v1::StoredArtifact> old =
      registry_->Read(req.site_id(), req.kind(), sensor, req.version());
  if (!old.ok()) return old.status();
  // A mapper answers from its pixel table: restoring one whose table is gone or damaged would
  // publish a camera that cannot locate.
  std::shared_ptr<const Registry::MappedBlob> table_kept;
  if (old->has_mapper() && !old->mapper().pixel_table_sha256().empty()) {
    // A blob that only this old version named may be due for PruneSite's removal: its age is
    // renewed before it is read (and put back below if a prune took it all the same).
    registry_->TouchBlob(req.site_id(), old->mapper().pixel_table_sha256());
    absl::StatusOr<std::shared_ptr<const Registry::MappedBlob>> table =
        registry_->MapBlob(req.site_id(), old->mapper().pixel_table_sha256());
    if (!table.ok()) {
      return WithMessage(table.status(),
                         absl::StrCat("mapper version ", req.version(), " of '", req.sensor_id(),
                                      "' cannot be restored: its pixel table: ",
                                      table.status().message(), " (run TrainMapper instead)"));
    }
    table_kept = *std::move(table);
  }
  v1::StoredArtifact copy = *old;
  copy.mutable_metadata()->set_restored_from_version(req.version());
  absl::StatusOr<v1::ArtifactMetadata> meta =
      registry_->Publish(req.site_id(), req.kind(), sensor, std::move(copy));
  if (!meta.ok()) return meta.status();
  if (table_kept != nullptr) {
    if (absl::Status s = registry_->EnsureBlob(
            req.site_id(), old->mapper().pixel_table_sha256(),
            absl::string_view(reinterpret_cast<const char*>(table_kept->data), table_kept->size));
        !s.ok()) {
      return WithMessage(s, absl::StrCat("mapper version ", req.version(), " was restored as ",
                                         meta->ref().version(),
                                         ", but its pixel table, removed by a prune meanwhile, "
                                         "could not be written again: ",
                                         s.message(), " (run TrainMapper)"));
    }
  }
  *resp->mutable_metadata() = *meta;
  return absl::OkStatus();
}

absl::Status CalibrationService::DoDeleteSite(const v1::DeleteSiteRequest& req,
                                              v1::DeleteSiteResponse* resp) {
  if (absl::Status s = ValidateId(req.site_id(), "site_id"); !s.ok()) return s;
  if (req.confirm_site_id() != req.site_id()) {
    return absl::InvalidArgumentError(
        "confirm_site_id: must repeat site_id (a guard against deleting the wrong site)");
  }
  // No LoadSite first: a site whose configuration is damaged or missing can be deleted too.
  absl::StatusOr<std::string> trash = registry_->DeleteSite(req.site_id());
  if (!trash.ok()) return trash.status();
  resp->set_trash_name(*trash);
  // This process's caches let go of the site now; other replicas' miss it by its digests.
  {
    std::lock_guard<std::mutex> lock(site_cache_mu_);
    site_cache_.erase(req.site_id());
  }
  std::lock_guard<std::mutex> lock(cache_mu_);
  DropCachedLocatorsLocked(req.site_id() + "/");
  std::erase_if(resolved_,
                [&](const auto& kv) { return absl::StartsWith(kv.first, req.site_id() + "/"); });
  return absl::OkStatus();
}

absl::Status CalibrationService::DoPruneSite(const v1::PruneSiteRequest& req,
                                             v1::PruneSiteResponse* resp) {
  Registry::PruneOptions options;
  options.keep_versions = req.keep_versions();
  options.dry_run = req.dry_run();
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  // Not LoadSite: a site whose latest configuration is damaged still prunes its other history.
  if (absl::Status s = RequireSiteExists(req.site_id()); !s.ok()) return s;
  absl::StatusOr<Registry::PruneReport> report = registry_->PruneSite(req.site_id(), options);
  if (!report.ok()) return report.status();
  // A prune stopped part way still logs what it removed (below), then fails the call.
  if (!req.dry_run() && !report->removed_blobs.empty()) DropLocatorsOfRemovedTables();
  // An audit line of what went, and at whose request (the RPC's line has no counts).
  if (!req.dry_run() && (!report->removed_versions.empty() || !report->removed_blobs.empty())) {
    LogEvent(
        "info",
        absl::StrCat("PruneSite '", req.site_id(), "' (keep ", req.keep_versions(), ") by ",
                     CallerName(), ": removed ", report->removed_versions.size(), " versions and ",
                     report->removed_blobs.size(), " pixel tables, ", report->freed_bytes, " bytes",
                     report->stopped.ok()
                         ? std::string()
                         : absl::StrCat(", then stopped: ", report->stopped.message())));
  }
  if (!report->stopped.ok()) {
    return WithMessage(
        report->stopped,
        absl::StrCat(report->stopped.message(), " (", report->removed_versions.size(),
                     " versions and ", report->removed_blobs.size(),
                     " pixel tables were removed before; prune again)"));
  }
  for (v1::ArtifactRef& ref : report->removed_versions) {
    *resp->add_removed_versions() = std::move(ref);
  }
  resp->set_kept_versions(report->kept_versions);
  for (const std::string& sha : report->removed_blobs) resp->add_removed_blob_sha256(sha);
  resp->set_freed_bytes(report->freed_bytes);
  resp->set_blobs_kept_reason(report->blobs_kept_reason);
  return absl::OkStatus();
}

absl::Status CalibrationService::DoPurgeTrash(const v1::PurgeTrashRequest& req,
                                              v1::PurgeTrashResponse* resp) {
  const double days = req.min_age_days();
  if (!std::isfinite(days) || !(days > 0) || days > 36500) {
    return absl::InvalidArgumentError(
        "min_age_days: must be > 0 and at most 36500 (the trash is DeleteSite's undo: say how "
        "old an entry must be to go)");
  }
  absl::StatusOr<Registry::PurgeReport> report =
      registry_->PurgeTrash(absl::Now() - absl::Seconds(days * 86400), CallerMaySee, req.dry_run());
  if (!report.ok()) return report.status();
  for (const Registry::TrashEntry& e : report->removed) {
    TrashEntryToProto(e, resp->add_removed());
    if (!req.dry_run()) {
      LogEvent("info", absl::StrCat("PurgeTrash by ", CallerName(), ": removed trash/", e.name,
                                    " (", e.bytes, " bytes)"));
    }
  }
  for (const Registry::TrashEntry& e : report->kept) TrashEntryToProto(e, resp->add_kept());
  for (const std::string& error : report->errors) {
    resp->add_errors(WithoutRegistryRoot(error, registry_->root()));
  }
  resp->set_freed_bytes(report->freed_bytes);
  return absl::OkStatus();
}

absl::Status CalibrationService::DoListTrash(const v1::ListTrashRequest& req,
                                             v1::ListTrashResponse* resp) {
  (void)req;
  absl::StatusOr<std::vector<Registry::TrashEntry>> entries = registry_->ListTrash(CallerMaySee);
  if (!entries.ok()) return entries.status();
  for (const Registry::TrashEntry& e : *entries) TrashEntryToProto(e, resp->add_entries());
  return absl::OkStatus();
}

absl::Status CalibrationService::DoUndeleteSite(const v1::UndeleteSiteRequest& req,
                                                v1::UndeleteSiteResponse* resp) {
  // The site the name says: a token given other sites may not bring it back.
  const std::string& name = req.trash_name();
  const std::string site_id = name.substr(0, name.find('.'));
  if (ValidateId(site_id, "site_id").ok() && !CallerMaySee(site_id)) {
    return absl::PermissionDeniedError(
        absl::StrCat(CallerName(), " is not allowed site '", site_id, "'"));
  }
  absl::StatusOr<std::string> undeleted = registry_->UndeleteSite(name);
  if (!undeleted.ok()) return undeleted.status();
  resp->set_site_id(*undeleted);
  LogEvent("info", absl::StrCat("UndeleteSite by ", CallerName(), ": trash/", name, " is site '",
                                *undeleted, "' again"));
  return absl::OkStatus();
}

}  // namespace roadcalib::server
