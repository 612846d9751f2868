#pragma once
// Calibration report of a site: PNG figures and one HTML page per site, drawn from the server's
// GetCalibration answer of each camera, plus what only the operator's bundle holds (the scan and a
// scene image) and a grid of pixels located by the server.
//
// Per camera it writes <camera>_lidar_on_image.png (the scan projected through the calibration
// onto the scene image, or onto a dark canvas of the image's size, coloured by range),
// <camera>_reprojection.png (per cone: the observed pixel and an arrow, magnified, to where
// T_camera_lidar and the intrinsics project its LiDAR point), <camera>_road_residuals.png (the
// camera's LiDAR's road grid seen from above: RMS residual per cell in millimetres, filled holes
// grey) and <camera>_error_vs_range.png (the located grid's 95% horizontal error bound and the
// cones' reprojection residuals against range from the LiDAR), and index.html linking them with
// the calibration's figures in tables.
//
// The reprojection residuals are recomputed here from the stored calibration with core/camera
// (an implementation independent of the server's solver): ReportSummary returns them so that
// callers can check them against the server's.
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/types.h"
#include "roadcalib/v1/calibration.pb.h"

namespace roadcalib::client {

struct LocatedSample {
  double u_px = 0;
  double v_px = 0;
  v1::Location location;
};

struct CameraReportInputs {
  v1::GetCalibrationResponse calibration;
  std::string image_bytes;  // encoded scene image (PNG/JPEG) of this camera; empty: none
  std::string image_name;
  PointCloud scan_lidar;               // the LiDAR's scan (LiDAR frame); empty: none
  std::vector<LocatedSample> located;  // pixels located by the server; empty: no mapper yet
  std::vector<std::string> notes;      // shown at the top of the camera's section
};

struct ReportOptions {
  int max_scan_points = 400000;  // drawn on the image (a uniform subsample beyond)
  double arrow_scale = 20;       // reprojection arrows, times the residual
  double max_residual_mm = 50;   // top of the road residual colour scale
  int road_map_max_px = 1400;    // longer side of the road residual map
  double max_range_m = 120;      // scan points drawn up to this range
  int max_figure_px = 0;         // figures scaled down to this longer side; 0: full size
};
absl::Status ValidateReportOptions(const ReportOptions& options);

struct ConeResidual {
  std::string id;
  double range_m = 0;         // |p_lidar|
  double u_px = 0, v_px = 0;  // observed
  double projected_u_px = 0, projected_v_px = 0;
  double residual_px = 0;
  bool projected = false;  // false: behind the camera or past the lens model's radius
  bool inlier = true;      // as the server's solver flagged it
};

struct CameraReportSummary {
  std::string camera_id;
  std::vector<ConeResidual> cones;
  int64_t scan_points_drawn = 0;  // inside the image
  int64_t located_ok = 0;
  std::vector<std::string> figures;  // paths written
  std::vector<std::string> notes;    // what the report could not show, and why (also in the HTML)
};

struct ReportSummary {
  std::string html_path;
  std::vector<CameraReportSummary> cameras;
};

// Projects the correspondences of a GetCalibration answer through its intrinsics and
// T_camera_lidar. FAILED_PRECONDITION when the answer has no extrinsics.
absl::StatusOr<std::vector<ConeResidual>> RecomputeConeResiduals(
    const v1::GetCalibrationResponse& calibration);

// Writes the figures and index.html into out_dir (created if missing).
absl::StatusOr<ReportSummary> WriteSiteReport(const std::string& site_id,
                                              const std::vector<CameraReportInputs>& cameras,
                                              const std::string& out_dir,
                                              const ReportOptions& options);

}  // namespace roadcalib::client
