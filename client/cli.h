#pragma once
// The `roadcalib` command line: calibrate a site from its bundle, locate pixels, list and show
// sites, and compare located positions against ground truth. Commands are functions so that
// tests can drive them in process; main.cc only dispatches.
#include <functional>
#include <iosfwd>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "client/bundle.h"
#include "client/client.h"
#include "client/report.h"
#include "core/calib_formats.h"

namespace roadcalib::client {

struct CalibrateOptions {
  v1::MapperMethod mapper = v1::MAPPER_METHOD_UNSPECIFIED;
  v1::Mode mode = v1::MODE_UNSPECIFIED;
  v1::PnpMethod pnp = v1::PNP_METHOD_UNSPECIFIED;  // unspecified: from the mode
  bool quadric_patches = false;                    // FitRoad: RoadFitOptions.quadric_patches
  bool disable_ring_interpolation = false;  // FitRoad: planes only between rings (comparisons)
  uint64_t fit_sampling_seed = 0;           // FitRoad: RoadFitOptions.sampling_seed (0: default)
  bool disable_minor_levels = false;        // FitRoad: no minor levels (comparisons)
};

// A refusal of the bundle itself, before any call that publishes (CheckBundleForCalibration: a
// scan that does not read, cones the server would refuse): CalibrateBundle's error then carries
// this payload, and `roadcalib calibrate` exits 2 as for any input that does not read.
inline constexpr char kBundleRefusedPayload[] = "type.roadcalib.dev/bundle-refused";

// Runs the whole chain for every sensor of the bundle, printing each step's figures to `out`.
absl::Status CalibrateBundle(Client& client, const Bundle& bundle, const CalibrateOptions& options,
                             std::ostream& out);

struct LocatedRow {
  QueryPixel query;
  v1::Location location;
};
// What answered a LocatePixels call: one mapper and georeference version for every batch.
struct LocateAnswer {
  uint64_t mapper_version = 0;  // 0: no batch was sent (no pixels)
  uint64_t georeference_version = 0;
  bool mapper_stale = false;  // some batch's PixelToWGS84Response.mapper_stale
};
// PixelToWGS84 in batches of batch_size pixels, one row per pixel in order; include_covariance asks
// for each position's horizontal covariance too
// (PixelToWGS84Request.include_horizontal_covariance). ABORTED when two batches were answered by
// different versions (the site was recalibrated during the call: positions of two calibrations
// are not returned side by side); `answer`, if given, says what answered. A batch the server
// refuses as too large (RESOURCE_EXHAUSTED: its --max_pixels_per_request or message limit) is
// sent again in halves, and the rest in batches of the size it took.
// The same batches, the pixels drawn from `source` a batch at a time and each response handed to
// `sink` with its pixels as it arrives, so that a caller can locate millions of pixels without
// holding them; an error of the source or the sink stops the call.
using QueryBatchSource = std::function<absl::Status(size_t max, std::vector<QueryPixel>* batch)>;
using LocatedBatchSink = std::function<absl::Status(const std::vector<QueryPixel>& batch,
                                                    const v1::PixelToWGS84Response& response)>;
absl::Status LocatePixelsInBatches(Client& client, const std::string& site_id,
                                   const std::string& camera_id, const QueryBatchSource& source,
                                   bool include_covariance, size_t batch_size,
                                   const LocatedBatchSink& sink, LocateAnswer* answer = nullptr);
absl::StatusOr<std::vector<LocatedRow>> LocatePixels(Client& client, const std::string& site_id,
                                                     const std::string& camera_id,
                                                     const std::vector<QueryPixel>& pixels,
                                                     bool include_covariance = false,
                                                     size_t batch_size = 10000,
                                                     LocateAnswer* answer = nullptr);
// id,u,v,lat,lon,alt,x_lidar,y_lidar,z_lidar,status,range_m,extrapolated,horizontal_error_95_m,
// cov_ee_m2,cov_en_m2,cov_nn_m2 (bundle spec columns first; lat/lon with 10 decimals, heights and
// LiDAR coordinates with 4; the bound empty where not estimated (0 on the wire: learned mappers),
// the covariance empty where the rows carry none).
std::string FormatLocateCsv(const std::vector<LocatedRow>& rows);
extern const char kLocateCsvHeader[];  // FormatLocateCsv's header line
void AppendLocateCsvRow(const QueryPixel& query, const v1::Location& location,
                        std::string* out);  // one of its rows
std::string LocationStatusName(v1::LocationStatus status);

// Horizontal error of located answers against a ground-truth CSV (id, lat, lon, alt, range_m).
struct ErrorBand {
  std::string label;
  int located = 0;
  int total = 0;
  double mean_m = 0, median_m = 0, p95_m = 0, max_m = 0, min_m = 0, std_m = 0;
};
struct ErrorTable {
  std::vector<ErrorBand> bands;  // all, then 0-20, 20-40, 40-60, 60-80, 80+ m (range from LiDAR)
};
absl::StatusOr<ErrorTable> CompareToTruth(const std::string& answers_csv_path,
                                          const std::string& truth_csv_path);
std::string FormatErrorTable(const ErrorTable& table);

// `roadcalib report`: gathers each camera's GetCalibration answer, its LiDAR's scan from the
// bundle (when given), the scene image (when given) and a grid of pixels located by the server,
// and writes the report (client/report.h).
struct SiteReportRequest {
  std::string site_id;
  std::string camera_id;   // empty: every camera of the site
  std::string bundle_dir;  // optional: the scan of each camera's LiDAR
  std::string scan_path;   // optional: a scan (PCD or .xyzi) of camera_id's LiDAR
  std::string image_path;  // optional: a scene image of camera_id (or of the only camera)
  int grid_step_px = 40;   // the located grid's spacing
  std::string out_dir;
  ReportOptions options;
};
absl::StatusOr<ReportSummary> ReportSite(Client& client, const SiteReportRequest& request);

// `roadcalib import`: `calibration` is what ImportCalibration (core/calib_formats.h) read from
// `paths` in `format`. Creates the site when it does not exist (camera_id -> lidar_id, default
// lidar-1), then PutIntrinsics (with the image, when given, so that the server checks its size
// too) and PutExtrinsics when the files hold them.
absl::Status ImportToServer(Client& client, const std::string& site_id,
                            const std::string& camera_id, const std::string& lidar_id,
                            CalibFormat format, const std::vector<std::string>& paths,
                            const CameraCalibration& calibration, const ImportOptions& options,
                            std::ostream& out);
// `roadcalib export`: the camera's current calibration (GetCalibration) in `format`.
absl::StatusOr<std::vector<std::string>> ExportFromServer(
    Client& client, const std::string& site_id, const std::string& camera_id, CalibFormat format,
    const std::string& out_dir, const ExportOptions& options);

// `roadcalib show`: the site's sensors, then a table of its current artifacts (stale ones with
// the reason) and damaged ones, each column as wide as its longest entry.
std::string FormatSite(const v1::GetSiteResponse& site);

// Entry point of the binary: argv[1] is the command. Returns the process exit code.
int RunCli(int argc, char** argv, std::ostream& out, std::ostream& err);

}  // namespace roadcalib::client
