#pragma once
// roadcalib.v1.CalibrationService on gRPC's callback API.
//
// Stateless: every call reads what it needs from the Registry and publishes what it computes
// there. The caches (PixelLocators, site configurations) are keyed by the immutable versions they
// were built from and those versions' content digests, so replicas sharing one registry always
// agree, also about a site deleted and created again.
// Heavy steps (intrinsics, extrinsics, road fit, mapper training) run on a worker pool so that
// gRPC's callback threads stay free for locate and read calls. core/ errors (absl::Status) map to
// gRPC codes one to one.
#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <deque>
#include <functional>
#include <list>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <unordered_map>
#include <vector>

#include "absl/status/status.h"
#include "core/georeference.h"
#include "core/mapper.h"
#include "roadcalib/v1/calibration.grpc.pb.h"
#include "server/auth.h"
#include "server/registry.h"

namespace roadcalib::server {

// This server's release, recorded in every artifact it publishes and printed by --version.
inline constexpr char kServerVersion[] = "roadcalib 0.1.0";

struct ServiceOptions {
  int worker_threads = 2;                    // for the heavy calibration steps
  size_t locator_cache_entries = 64;         // mappers kept ready to locate
  size_t max_pixels_per_request = 1000000;   // PixelToWGS84 pixels, WGS84ToPixel points
  size_t max_points_per_request = 50000000;  // FitRoad scan points (16 bytes each)
  size_t max_images_per_request = 500;       // CalibrateIntrinsics views (images or corner sets)
  size_t max_correspondences_per_request = 100000;  // SolveExtrinsics cones, Georeference points
  // The largest message gRPC sends (--max_message_mb): a PixelToWGS84 / WGS84ToPixel answer over
  // it is refused with RESOURCE_EXHAUSTED naming the limit, rather than computed and then failed
  // by gRPC with a message about "sent" bytes that the log would record as OK. 0: no check.
  size_t max_response_bytes = 0;
  // Calibration steps (and the retention calls, which scan the registry) waiting for a worker;
  // more are refused with UNAVAILABLE, since each holds its (possibly huge) request in memory.
  size_t max_queued_steps = 16;
  // PixelToWGS84 / WGS84ToPixel calls of more pixels than this run on their own pool of
  // worker_threads threads, not on gRPC's callback threads: a few 1M-pixel calls at once would
  // otherwise hold every core (health checks took 4 s) and their responses' memory together.
  // At most max_queued_large_locates wait; more are refused with UNAVAILABLE.
  size_t inline_locate_pixels = 20000;
  size_t max_queued_large_locates = 4;
  // Successful PixelToWGS84 / WGS84ToPixel calls are logged one in this many (the line says so):
  // a fusion client's stream of locate calls would otherwise cost a log write each. Errors and
  // every other RPC are always logged.
  int log_one_in_ok_locates = 100;
  // Token authentication and scopes (server/auth.h); null: every call is allowed.
  std::shared_ptr<const TokenTable> tokens;
};
absl::Status ValidateServiceOptions(const ServiceOptions& options);

// A small fixed pool for calibration steps.
class WorkerPool {
 public:
  explicit WorkerPool(int threads);
  ~WorkerPool();
  // Queues `task` unless `max_queued` tasks are already waiting.
  bool TryPost(std::function<void()> task, size_t max_queued);

 private:
  std::mutex mu_;
  std::condition_variable cv_;
  std::deque<std::function<void()>> tasks_;
  bool stop_ = false;
  std::vector<std::thread> threads_;
};

class CalibrationService final : public v1::CalibrationService::CallbackService {
 public:
  CalibrationService(Registry* registry, ServiceOptions options);
  ~CalibrationService() override;

  // The server began to drain (SIGTERM), and cancels what still runs at `cancel_at`: calls
  // cancelled from then on are logged as the drain's, those before as their clients'.
  void BeginDrain(std::chrono::system_clock::time_point cancel_at) {
    drain_cancel_at_ns_.store(
        std::chrono::duration_cast<std::chrono::nanoseconds>(cancel_at.time_since_epoch()).count());
  }

  // Transport-free implementations, also used directly by tests.
  absl::Status DoPutSite(const v1::PutSiteRequest& req, v1::PutSiteResponse* resp);
  absl::Status DoCalibrateIntrinsics(const v1::CalibrateIntrinsicsRequest& req,
                                     v1::CalibrateIntrinsicsResponse* resp);
  absl::Status DoPutIntrinsics(const v1::PutIntrinsicsRequest& req,
                               v1::PutIntrinsicsResponse* resp);
  absl::Status DoSolveExtrinsics(const v1::SolveExtrinsicsRequest& req,
                                 v1::SolveExtrinsicsResponse* resp);
  absl::Status DoPutExtrinsics(const v1::PutExtrinsicsRequest& req,
                               v1::PutExtrinsicsResponse* resp);
  absl::Status DoGeoreference(const v1::GeoreferenceRequest& req, v1::GeoreferenceResponse* resp);
  absl::Status DoFitRoad(const v1::FitRoadRequest& req, v1::FitRoadResponse* resp);
  absl::Status DoTrainMapper(const v1::TrainMapperRequest& req, v1::TrainMapperResponse* resp);
  absl::Status DoPixelToWGS84(const v1::PixelToWGS84Request& req, v1::PixelToWGS84Response* resp);
  absl::Status DoWGS84ToPixel(const v1::WGS84ToPixelRequest& req, v1::WGS84ToPixelResponse* resp);
  absl::Status DoGetSite(const v1::GetSiteRequest& req, v1::GetSiteResponse* resp);
  absl::Status DoGetCalibration(const v1::GetCalibrationRequest& req,
                                v1::GetCalibrationResponse* resp);
  absl::Status DoListSites(const v1::ListSitesRequest& req, v1::ListSitesResponse* resp);
  absl::Status DoListVersions(const v1::ListVersionsRequest& req, v1::ListVersionsResponse* resp);
  absl::Status DoRestoreVersion(const v1::RestoreVersionRequest& req,
                                v1::RestoreVersionResponse* resp);
  absl::Status DoDeleteSite(const v1::DeleteSiteRequest& req, v1::DeleteSiteResponse* resp);
  absl::Status DoPruneSite(const v1::PruneSiteRequest& req, v1::PruneSiteResponse* resp);
  // Swaps the token table every call after this one is authorised by (a reloaded tokens file);
  // calls already authorised finish under the table they started with. Null is refused: a reload
  // cannot turn authentication off. A service started without tokens keeps none.
  absl::Status ReplaceTokens(std::shared_ptr<const TokenTable> tokens);

  // Lets go of the cached locators whose pixel table's file is gone (a prune on any replica
  // removed it): their mapping would keep its disk space allocated until the cache evicts them.
  // Returns how many. The server calls it once a minute; it stats outside the cache's lock.
  int DropLocatorsOfRemovedTables();
  absl::Status DoPurgeTrash(const v1::PurgeTrashRequest& req, v1::PurgeTrashResponse* resp);
  absl::Status DoListTrash(const v1::ListTrashRequest& req, v1::ListTrashResponse* resp);
  absl::Status DoUndeleteSite(const v1::UndeleteSiteRequest& req, v1::UndeleteSiteResponse* resp);

  // gRPC entry points.
  grpc::ServerUnaryReactor* PutSite(grpc::CallbackServerContext* ctx, const v1::PutSiteRequest* req,
                                    v1::PutSiteResponse* resp) override;
  grpc::ServerUnaryReactor* CalibrateIntrinsics(grpc::CallbackServerContext* ctx,
                                                const v1::CalibrateIntrinsicsRequest* req,
                                                v1::CalibrateIntrinsicsResponse* resp) override;
  grpc::ServerUnaryReactor* PutIntrinsics(grpc::CallbackServerContext* ctx,
                                          const v1::PutIntrinsicsRequest* req,
                                          v1::PutIntrinsicsResponse* resp) override;
  grpc::ServerUnaryReactor* SolveExtrinsics(grpc::CallbackServerContext* ctx,
                                            const v1::SolveExtrinsicsRequest* req,
                                            v1::SolveExtrinsicsResponse* resp) override;
  grpc::ServerUnaryReactor* PutExtrinsics(grpc::CallbackServerContext* ctx,
                                          const v1::PutExtrinsicsRequest* req,
                                          v1::PutExtrinsicsResponse* resp) override;
  grpc::ServerUnaryReactor* Georeference(grpc::CallbackServerContext* ctx,
                                         const v1::GeoreferenceRequest* req,
                                         v1::GeoreferenceResponse* resp) override;
  grpc::ServerUnaryReactor* FitRoad(grpc::CallbackServerContext* ctx, const v1::FitRoadRequest* req,
                                    v1::FitRoadResponse* resp) override;
  grpc::ServerUnaryReactor* TrainMapper(grpc::CallbackServerContext* ctx,
                                        const v1::TrainMapperRequest* req,
                                        v1::TrainMapperResponse* resp) override;
  grpc::ServerUnaryReactor* PixelToWGS84(grpc::CallbackServerContext* ctx,
                                         const v1::PixelToWGS84Request* req,
                                         v1::PixelToWGS84Response* resp) override;
  grpc::ServerUnaryReactor* WGS84ToPixel(grpc::CallbackServerContext* ctx,
                                         const v1::WGS84ToPixelRequest* req,
                                         v1::WGS84ToPixelResponse* resp) override;
  grpc::ServerUnaryReactor* GetSite(grpc::CallbackServerContext* ctx, const v1::GetSiteRequest* req,
                                    v1::GetSiteResponse* resp) override;
  grpc::ServerUnaryReactor* GetCalibration(grpc::CallbackServerContext* ctx,
                                           const v1::GetCalibrationRequest* req,
                                           v1::GetCalibrationResponse* resp) override;
  grpc::ServerUnaryReactor* ListSites(grpc::CallbackServerContext* ctx,
                                      const v1::ListSitesRequest* req,
                                      v1::ListSitesResponse* resp) override;
  grpc::ServerUnaryReactor* ListVersions(grpc::CallbackServerContext* ctx,
                                         const v1::ListVersionsRequest* req,
                                         v1::ListVersionsResponse* resp) override;
  grpc::ServerUnaryReactor* RestoreVersion(grpc::CallbackServerContext* ctx,
                                           const v1::RestoreVersionRequest* req,
                                           v1::RestoreVersionResponse* resp) override;
  grpc::ServerUnaryReactor* DeleteSite(grpc::CallbackServerContext* ctx,
                                       const v1::DeleteSiteRequest* req,
                                       v1::DeleteSiteResponse* resp) override;
  grpc::ServerUnaryReactor* PruneSite(grpc::CallbackServerContext* ctx,
                                      const v1::PruneSiteRequest* req,
                                      v1::PruneSiteResponse* resp) override;
  grpc::ServerUnaryReactor* PurgeTrash(grpc::CallbackServerContext* ctx,
                                       const v1::PurgeTrashRequest* req,
                                       v1::PurgeTrashResponse* resp) override;
  grpc::ServerUnaryReactor* ListTrash(grpc::CallbackServerContext* ctx,
                                      const v1::ListTrashRequest* req,
                                      v1::ListTrashResponse* resp) override;
  grpc::ServerUnaryReactor* UndeleteSite(grpc::CallbackServerContext* ctx,
                                         const v1::UndeleteSiteRequest* req,
                                         v1::UndeleteSiteResponse* resp) override;

 private:
  struct LocatorEntry {
    std::unique_ptr<PixelLocator> locator;
    // The mapped pixel table the locator reads, if any: a call checks it after locating
    // (Registry::MappedBlob::damaged).
    std::shared_ptr<const Registry::MappedBlob> table;
    std::unique_ptr<LidarGeoreference> georeference;
    std::vector<v1::ArtifactRef> mapper_derived_from;
    std::string mapper_lidar_id;
  };

  std::shared_ptr<const TokenTable> Tokens() const {
    std::lock_guard<std::mutex> lock(tokens_mu_);
    return tokens_;
  }

  // Where a call runs: on gRPC's callback thread, the calibration pool or the large-locate pool.
  enum class Lane { kInline, kCalibration, kLargeLocate };
  Lane LocateLane(int pixels) const {
    const size_t n = static_cast<size_t>(pixels);
    // Over the request limit: inline, to fail at once with RESOURCE_EXHAUSTED, not queue.
    return n > options_.inline_locate_pixels && n <= options_.max_pixels_per_request
               ? Lane::kLargeLocate
               : Lane::kInline;
  }
  // A PixelToWGS84 request's pixels, in either of its forms (messages, or the u_px/v_px arrays).
  static int PixelCount(const v1::PixelToWGS84Request& req) {
    return std::max({req.pixels_size(), req.u_px_size(), req.v_px_size()});
  }
  // A WGS84ToPixel request's points, in either of its forms (messages, or three arrays).
  static int PointCount(const v1::WGS84ToPixelRequest& req) {
    return std::max({req.points_size(), req.lat_deg_size(), req.lon_deg_size(), req.alt_m_size()});
  }
  // Runs `fn` in its lane, finishes the call, logs one line.
  grpc::ServerUnaryReactor* Run(grpc::CallbackServerContext* ctx, const char* rpc,
                                const std::string& site_id, Lane lane,
                                std::function<absl::Status()> fn);

  absl::StatusOr<v1::SiteConfig> LoadSite(const std::string& site_id) const;
  // NOT_FOUND unless the site has a configuration version (read nothing: it may be damaged).
  absl::Status RequireSiteExists(const std::string& site_id) const;
  // Reads and builds a locator entry (no cache).
  absl::StatusOr<std::shared_ptr<LocatorEntry>> LoadLocator(
      const std::string& site_id, const std::string& camera_id, const v1::ArtifactRef& mapper_ref,
      const std::string& lidar_id, const v1::ArtifactRef& georeference_ref);
  // Drops the cached locators whose keys start with `key_prefix`; cache_mu_ held.
  void DropCachedLocatorsLocked(const std::string& key_prefix);
  absl::StatusOr<std::shared_ptr<const LocatorEntry>> GetLocator(
      const std::string& site_id, const std::string& camera_id, const v1::ArtifactRef& mapper_ref,
      const std::string& lidar_id, const v1::ArtifactRef& georeference_ref);
  // The current mapper and georference of a camera, with the checks both directions need.
  struct Resolved {
    std::shared_ptr<const LocatorEntry> entry;
    uint64_t mapper_version = 0;
    uint64_t georeference_version = 0;
    bool mapper_stale = false;
  };
  absl::StatusOr<Resolved> ResolveLocator(const std::string& site_id, const std::string& camera_id);
  // The last resolution of a camera, reused while its site's stamp stays the same and settled,
  // for at most kResolvedMaxAge: one stat() a call instead of nine (the six artifacts'
  // directories and three version files). The entry is weak, so the locator cache alone decides
  // what stays in memory (its recency is refreshed by the full resolution, at least once a second
  // for a camera in use).
  struct ResolvedSnapshot {
    Registry::SiteStamp stamp;
    std::chrono::steady_clock::time_point taken;
    uint64_t mapper_version = 0;
    uint64_t georeference_version = 0;
    bool mapper_stale = false;
    std::weak_ptr<const LocatorEntry> entry;
  };
  // Bounds how long a version linked outside Publish (by hand, or by a writer that died before
  // stamping the site) stays unseen.
  static constexpr std::chrono::seconds kResolvedMaxAge{1};

  Registry* registry_;
  ServiceOptions options_;
  std::unique_ptr<WorkerPool> pool_;
  std::unique_ptr<WorkerPool> locate_pool_;
  mutable std::mutex tokens_mu_;
  std::shared_ptr<const TokenTable> tokens_;  // guarded by tokens_mu_

  // Parsed site configurations by site, with the version they came from (LoadSite re-reads when
  // the registry's latest version differs).
  std::atomic<uint64_t> ok_locates_{0};
  // The drain's cancellation time (ns since the epoch, system clock); 0: not draining.
  std::atomic<int64_t> drain_cancel_at_ns_{0};
  bool CutByDrain() const;
  mutable std::mutex site_cache_mu_;
  // site id -> ("<version>:<content digest>", configuration)
  mutable std::unordered_map<std::string, std::pair<std::string, v1::SiteConfig>> site_cache_;

  std::mutex cache_mu_;
  std::list<std::string> cache_lru_;  // most recent first
  std::unordered_map<
      std::string, std::pair<std::shared_ptr<const LocatorEntry>, std::list<std::string>::iterator>>
      cache_;
  std::unordered_map<std::string, ResolvedSnapshot> resolved_;  // "<site>/<camera>", cache_mu_
};

}  // namespace roadcalib::server
