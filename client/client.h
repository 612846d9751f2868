#pragma once
// Thin, typed C++ client of roadcalib.v1.CalibrationService.
//
// One method per RPC, taking and returning the proto messages; every call carries a deadline
// (calibration steps get a longer one than reads and locates) and an x-request-id. gRPC errors
// come back as absl::Status with the same code and message, and the server's ErrorKind as a
// payload (ErrorKindOf). Message size limits match the
// server's (point clouds travel in one message).
#include <memory>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "roadcalib/v1/calibration.grpc.pb.h"

namespace roadcalib::client {

struct ClientOptions {
  std::string target = "127.0.0.1:50051";  // host:port
  double read_deadline_s = 30;             // GetSite, ListSites, ListVersions, PutSite, ...
  double locate_deadline_s = 30;           // PixelToWGS84
  double calibrate_deadline_s = 900;       // CalibrateIntrinsics, SolveExtrinsics, FitRoad, ...,
                                           // PruneSite, PurgeTrash
  int max_message_mb = 1024;
  // Reads (PixelToWGS84, WGS84ToPixel, GetSite, GetCalibration, ListSites, ListVersions) that
  // meet UNAVAILABLE or the server's CANCELLED (a server restarting, a replica draining) are sent
  // again for up to this long from the first send, within their deadline (a long read that a
  // drain cuts later than that is not sent again); 0: never. Not an UNAVAILABLE marked
  // ERROR_KIND_REGISTRY_STORAGE (the server's registry volume failed: it fails again until
  // mended). Writes are sent once.
  double retry_unavailable_s = 5;
  // Security (empty: off). tls_ca_file: PEM roots that sign the server's certificate (TLS);
  // tls_cert_file + tls_key_file: this client's certificate (mTLS, with tls_ca_file:
  // INVALID_ARGUMENT without it); token: sent as
  // `authorization: Bearer <token>` on every call.
  std::string tls_ca_file;
  std::string tls_cert_file;
  std::string tls_key_file;
  std::string token;
};
absl::Status ValidateClientOptions(const ClientOptions& options);

// The trailing metadata in which the server names a failed call's v1::ErrorKind, and the payload
// under which a failed call's absl::Status carries that name.
inline constexpr char kErrorKindMetadata[] = "roadcalib-error-kind";
inline constexpr char kErrorKindPayload[] = "type.roadcalib.dev/error-kind";

// What the server said of a failed call beyond its code (calibration.proto, ErrorKind: a busy
// server, a failed registry volume); ERROR_KIND_UNSPECIFIED when it said nothing.
v1::ErrorKind ErrorKindOf(const absl::Status& status);

class Client {
 public:
  static absl::StatusOr<std::unique_ptr<Client>> Connect(const ClientOptions& options);

  // Waits until the channel is connected, or fails with UNAVAILABLE after `seconds`.
  absl::Status WaitForReady(double seconds);

  absl::StatusOr<v1::PutSiteResponse> PutSite(const v1::PutSiteRequest& req);
  absl::StatusOr<v1::CalibrateIntrinsicsResponse> CalibrateIntrinsics(
      const v1::CalibrateIntrinsicsRequest& req);
  absl::StatusOr<v1::PutIntrinsicsResponse> PutIntrinsics(const v1::PutIntrinsicsRequest& req);
  absl::StatusOr<v1::SolveExtrinsicsResponse> SolveExtrinsics(
      const v1::SolveExtrinsicsRequest& req);
  absl::StatusOr<v1::PutExtrinsicsResponse> PutExtrinsics(const v1::PutExtrinsicsRequest& req);
  absl::StatusOr<v1::GeoreferenceResponse> Georeference(const v1::GeoreferenceRequest& req);
  absl::StatusOr<v1::FitRoadResponse> FitRoad(const v1::FitRoadRequest& req);
  absl::StatusOr<v1::TrainMapperResponse> TrainMapper(const v1::TrainMapperRequest& req);
  absl::StatusOr<v1::PixelToWGS84Response> PixelToWGS84(const v1::PixelToWGS84Request& req);
  absl::StatusOr<v1::WGS84ToPixelResponse> WGS84ToPixel(const v1::WGS84ToPixelRequest& req);
  absl::StatusOr<v1::GetSiteResponse> GetSite(const v1::GetSiteRequest& req);
  absl::StatusOr<v1::GetCalibrationResponse> GetCalibration(const v1::GetCalibrationRequest& req);
  absl::StatusOr<v1::ListSitesResponse> ListSites(const v1::ListSitesRequest& req);
  absl::StatusOr<v1::ListVersionsResponse> ListVersions(const v1::ListVersionsRequest& req);
  absl::StatusOr<v1::RestoreVersionResponse> RestoreVersion(const v1::RestoreVersionRequest& req);
  absl::StatusOr<v1::DeleteSiteResponse> DeleteSite(const v1::DeleteSiteRequest& req);
  absl::StatusOr<v1::PruneSiteResponse> PruneSite(const v1::PruneSiteRequest& req);
  absl::StatusOr<v1::PurgeTrashResponse> PurgeTrash(const v1::PurgeTrashRequest& req);
  absl::StatusOr<v1::ListTrashResponse> ListTrash(const v1::ListTrashRequest& req);
  absl::StatusOr<v1::UndeleteSiteResponse> UndeleteSite(const v1::UndeleteSiteRequest& req);

  // grpc.health.v1 Check of `service` ("" = the whole server): true when SERVING.
  absl::StatusOr<bool> Healthy(const std::string& service = "");

  const ClientOptions& options() const { return options_; }

 private:
  Client(ClientOptions options, std::shared_ptr<grpc::Channel> channel);

  ClientOptions options_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::CalibrationService::Stub> stub_;
};

}  // namespace roadcalib::client
