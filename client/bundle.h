#pragma once
// Reads a site bundle (../shared/docs/site-bundle.md, format 1) into the requests the service
// takes. The service never reads paths: the client parses the bundle and sends its contents.
// Every error names the file (and line or key) at fault. Point clouds are read on demand
// (ReadLidarCloud), since they are large.
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "client/csv.h"
#include "roadcalib/v1/calibration.pb.h"

namespace roadcalib::client {

struct QueryPixel {
  std::string id;
  double u_px = 0;
  double v_px = 0;
};

struct BundleCamera {
  std::string id;
  std::string lidar_id;
  // Exactly one of these is set.
  std::optional<v1::CameraIntrinsics> intrinsics;              // intrinsics.yaml
  std::optional<v1::CalibrateIntrinsicsRequest> checkerboard;  // checkerboard/ (no site id set)
  std::vector<v1::Correspondence> cones;                       // pairs/<camera>__<lidar>/cones.csv
  std::vector<QueryPixel> queries;                             // queries/<camera>.csv, optional
  std::string queries_path;
};

struct BundleLidar {
  std::string id;
  std::string cloud_path;  // road.pcd or road.xyzi
  std::vector<v1::ControlPoint> control_points;
};

struct Bundle {
  std::string dir;
  v1::SiteConfig site;
  std::vector<BundleCamera> cameras;
  std::vector<BundleLidar> lidars;
  // What the bundle holds that site.yaml does not list (a camera's folder, a pair, a queries
  // file): not read, and most often a typo in site.yaml; calibrate prints each as a warning.
  std::vector<std::string> warnings;
};

absl::StatusOr<Bundle> ReadBundle(const std::string& dir);
// The site id of a bundle's site.yaml alone (for a batch to see which bundles share a site).
absl::StatusOr<std::string> ReadBundleSiteId(const std::string& dir);

// What a calibration needs of a bundle beyond what reading it checks: the format's minimums (6
// cones per pair, 4 control points per LiDAR), then what each step's RPC checks of its request
// before it computes, with the server's own message after the file and the step
// ("lidars/lidar-1/control_points.csv: Georeference: control_points[1].id: ..."; an answer of
// another code than INVALID_ARGUMENT names it).
// Reads every scan. `roadcalib calibrate` runs it before its first call, so that a bundle the
// server would refuse half way publishes nothing: a site's earlier calibration stays whole rather
// than left with new intrinsics and stale extrinsics.
absl::Status CheckBundleForCalibration(const Bundle& bundle);

// `message` with the id of the row its first "field[i]" names after that field
// ("correspondences[3].point_lidar (id 'c04'): not finite"): the server numbers a request's rows,
// a bundle's user knows them by id. Unchanged when it names none, or names it already.
std::string WithRowIds(absl::string_view message, absl::string_view field,
                       const std::vector<std::string>& ids);
// The rows' ids (cones, control points), in order, for WithRowIds.
template <typename Row>
std::vector<std::string> IdsOf(const std::vector<Row>& rows) {
  std::vector<std::string> ids;
  for (const Row& r : rows) ids.push_back(r.id());
  return ids;
}

// The LiDAR's scan as packed float32 x, y, z, intensity (the FitRoad wire format).
absl::StatusOr<std::string> ReadLidarCloud(const BundleLidar& lidar, uint64_t* points = nullptr);

// A queries CSV (columns id, u, v; the bundle's queries/<camera>.csv, or `roadcalib locate
// --pixels`): INVALID_ARGUMENT naming file and line for a missing column, a malformed row or a
// non-finite u/v.
absl::StatusOr<std::vector<QueryPixel>> ReadQueries(const std::string& path);

// The same file a batch at a time, with the same checks, so that millions of pixels need no
// more memory than a batch: a malformed row is found when its batch is read.
class QueryReader {
 public:
  static absl::StatusOr<QueryReader> Open(const std::string& path);
  // The next up to max_rows queries, in the file's order, in *out (emptied first): empty at the
  // end of the file.
  absl::Status Next(size_t max_rows, std::vector<QueryPixel>* out);

 private:
  explicit QueryReader(CsvReader csv) : csv_(std::move(csv)) {}
  CsvReader csv_;
};

}  // namespace roadcalib::client
