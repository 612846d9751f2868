#pragma once
// Batch recalibration: `roadcalib batch` over many site bundles.
//
// Bundles come from a directory (each subdirectory holding a site.yaml is a bundle) or a list
// file (one bundle path a line, # comments). Each site runs the whole chain (CalibrateBundle) on
// one of `parallel` workers. Resumable: a bundle's inputs digest (SHA-256 over its site.yaml and
// every file under cameras/, lidars/ and pairs/, with the calibration options) is recorded in the
// site configuration's labels once its chain completes, with a fingerprint of what the chain left
// (the current artifacts' content digests); a site whose current configuration carries the same
// digest and whose artifacts still match the fingerprint, with a mapper for every camera and
// nothing stale, damaged (pixel tables read whole) or outdated (computed by an older algorithm
// than the server's: GetSite's CurrentArtifact.outdated) is skipped; keep_outdated skips outdated
// sites too. Bundles that share a site id fail
// without running (which one would hold the site is a race). A site whose chain the server refuses
// as busy (UNAVAILABLE) is run again after a back-off, up to `busy_retries` times; one that a
// server's restart cut is run again from the start once the server serves again. The site's other
// labels and its paper_mode are kept (PutSiteRequest.keep_labels_and_mode). The report (one entry
// per site: status ok / skipped / failed, seconds, the reason of a failure, the extrinsics'
// reprojection error) is printed as a table and written as JSON.
#include <ostream>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "client/cli.h"
#include "client/client.h"

namespace roadcalib::client {

inline constexpr char kBatchDigestLabel[] = "roadcalib.batch/inputs-sha256";
inline constexpr char kBatchCalibrationLabel[] = "roadcalib.batch/calibration-sha256";

struct BatchOptions {
  std::string server;
  std::string bundles;  // a directory of bundles, or a file listing bundle paths
  int parallel = 2;
  CalibrateOptions calibrate;
  ClientOptions client;  // target is set from `server`
  bool progress = true;  // a progress line on `progress_out` as sites finish
  // Reruns of a site the server refused as busy (UNAVAILABLE, ERROR_KIND_SERVER_BUSY), after a
  // back-off of busy_backoff_s doubling to 60 s, each jittered down to as little as half.
  int busy_retries = 6;
  double busy_backoff_s = 2;
  // Reruns of a site whose chain a server's restart cut (UNAVAILABLE other than busy or the
  // registry's storage errors, or CANCELLED by its drain), each once the server's health check
  // says SERVING within restart_wait_s. A server that does not is waited for once in the run:
  // later sites cut the same way fail without waiting.
  int restart_retries = 2;
  double restart_wait_s = 30;
  // Skip a site calibrated from the same inputs even when the server's algorithms would now
  // compute some of it differently (after an upgrade, to recalibrate the fleet in stages).
  bool keep_outdated = false;
};

struct BatchSite {
  std::string bundle;
  std::string site_id;
  std::string status;  // "ok", "skipped", "failed"
  double seconds = 0;
  std::string reason;                      // why it failed, or why it was skipped
  double mean_reprojection_error_px = -1;  // of the first camera, when known
  std::vector<std::string> reruns;         // why the site's chain was run again, in order
  std::vector<std::string> warnings;       // the bundle's (what it holds that is not read)
};

// Bundle directories named by `bundles` (sorted), INVALID_ARGUMENT when none: a list file's
// paths, or a directory's subdirectories that hold site.yaml or a bundle's parts (cameras/,
// lidars/, pairs/, a site.* file), and links whose target is gone (they fail in the report); the
// others, but hidden ones, go to `not_bundles`.
absl::StatusOr<std::vector<std::string>> ListBundles(
    const std::string& bundles, std::vector<std::string>* not_bundles = nullptr);

// SHA-256 (hex) of the bundle's inputs and the options.
absl::StatusOr<std::string> BundleDigest(const std::string& dir, const CalibrateOptions& options);

// Runs every bundle; per-site failures are in the result, not the status.
absl::StatusOr<std::vector<BatchSite>> RunBatch(const BatchOptions& options,
                                                std::ostream& progress_out);

std::string FormatBatchTable(const std::vector<BatchSite>& sites);
std::string BatchReportJson(const std::vector<BatchSite>& sites);

}  // namespace roadcalib::client
