#pragma once
// Import and export of one camera's calibration (intrinsics and, where the format has them, the
// LiDAR -> camera extrinsics) in the file formats other tools use:
//
//   kOpenCvYaml      "opencv"     cv::FileStorage YAML: image_width, image_height, camera_matrix,
//                                 distortion_coefficients (core/calib_io's keys; OpenCV's tutorial
//                                 names are read too) and optional T_camera_lidar (4x4),
//                                 camera_name, lidar_name. File <camera>.yaml.
//   kRosCameraInfo   "ros"        camera_calibration_parsers' YAML (plumb_bob: 5 coefficients,
//                                 rational_polynomial: 8), monocular only, no extrinsics.
//                                 File <camera>_camera_info.yaml.
//   kKittiCalib      "kitti"      KITTI object-detection calib.txt: P0..P3, R0_rect,
//                                 Tr_velo_to_cam, Tr_imu_to_velo. Camera = P2. No distortion model
//                                 and no image size. File calib.txt.
//   kOpenCalibJson   "opencalib"  OpenCalib's <camera>-intrinsic.json (cam_K, cam_dist, img_dist_w,
//                                 img_dist_h) and <lidar>-to-<camera>-extrinsic.json
//                                 (sensor_calib = T_camera_lidar, 4x4).
//   kTumTrafficJson  "tumtraf"    TUM Traffic dev-kit camera JSON (image_width, image_height,
//                                 intrinsic_camera_matrix, dist_coefficients,
//                                 projection_from_<lidar>) and LiDAR JSON
//                                 (projection_matrix_into_<camera>). File <camera>.json.
//
// Frames and units: T_camera_lidar maps LiDAR coordinates (metres) into the OpenCV camera frame
// (x right, y down, z forward, metres): p_camera = T_camera_lidar * p_lidar. K is in pixels of the
// raw image, distortion in OpenCV's order. A 3x4 projection P maps homogeneous LiDAR points to
// homogeneous pixels: P = K [R | t] with [R | t] = T_camera_lidar.
//
// Import validates what it reads. Errors: NOT_FOUND for a missing file, INVALID_ARGUMENT for a
// directory in its place, PERMISSION_DENIED for a file that cannot be opened; DATA_LOSS naming the
// file and the key for a file that does not parse, lacks a key or holds a matrix of the wrong
// shape; INVALID_ARGUMENT naming the file, the key and the measured figure for values that fail
// validation: NaN/Inf, a stored rotation that is not orthonormal (||R^T R - I||_F or |det R - 1|
// above max_rotation_error), a stored P that disagrees with K [R | t] by more than
// max_projection_error_px, two files that give different P for the same camera-LiDAR pair, an image
// size that differs from the given image's, fx or fy <= 0 or a principal point outside the image.
// Stored rotations that pass are replaced by the nearest rotation (SVD). Nothing throws.
//
// Export writes the format's usual file name(s) into out_dir (created if missing), overwriting,
// with 17 significant digits so that an export -> import round trip loses nothing that matters
// (tests check 1e-9). KITTI cannot hold distortion: FAILED_PRECONDITION unless
// ExportOptions::drop_distortion.
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/types.h"

namespace roadcalib {

enum class CalibFormat {
  kOpenCvYaml,
  kRosCameraInfo,
  kKittiCalib,
  kOpenCalibJson,
  kTumTrafficJson
};

// "opencv", "ros", "kitti", "opencalib", "tumtraf" (case-insensitive); INVALID_ARGUMENT listing the
// names otherwise.
absl::StatusOr<CalibFormat> CalibFormatFromName(const std::string& name);
const char* CalibFormatName(CalibFormat format);

// One camera's calibration as the formats carry it.
struct CameraCalibration {
  std::string camera_name;  // from the file when it names it; used for file names on export
  std::string lidar_name;   // the LiDAR of T_camera_lidar, when known
  CameraIntrinsics intrinsics;
  bool has_extrinsics = false;
  Eigen::Isometry3d T_camera_lidar = Eigen::Isometry3d::Identity();  // LiDAR -> camera
};

// TUM Traffic: which camera matrix a LiDAR -> image projection P is decomposed with.
enum class TumProjectionCamera {
  // The camera file's intrinsic_camera_matrix (and its distortion for the raw image): P must be
  // K [R | t] with that K, else INVALID_ARGUMENT. The dev-kit's published s110 P's are not: they
  // were fitted with their own "optimized intrinsics" (fx 1282..1316 vs 1400 in the files) and
  // fail with ||R^T R - I|| of 0.09-0.13.
  kCameraFile,
  // P's own pinhole camera: K and [R | t] by RQ decomposition of P (the skew, 1e-4..6e-4 px in the
  // s110 files, is dropped and must cost less than max_projection_error_px), no distortion. P is a
  // pinhole projection: it holds for the images it was fitted on, presumably TUM Traffic's
  // undistorted ones (the vehicle camera's P has exactly its optimal_intrinsic_camera_matrix).
  kFromProjection,
};

// Its messages name the `roadcalib import`/`convert` flags that set each field (--image,
// --width/--height, --camera_name, --tumtraf_camera), the tool most users meet them through.
struct ImportOptions {
  // Encoded bytes of an image from this camera (PNG/JPEG); when set, the file's image size must
  // match it (and it gives the size to formats that carry none: KITTI).
  std::string image_bytes;
  std::string image_name;  // for messages
  // The image size, for formats that carry none (KITTI), and a check for the others. 0: unknown.
  int image_width_px = 0;
  int image_height_px = 0;
  // Select one entry in files that hold several (a TUM Traffic LiDAR file projects into several
  // cameras; a camera file holds projections from several LiDARs). Empty: the one the other file
  // names (TUM Traffic: the camera file's or LiDAR file's name without .json), else the only one,
  // else INVALID_ARGUMENT listing the choices. For a file that names its one camera or LiDAR, a
  // different non-empty name is an INVALID_ARGUMENT (the wrong file).
  std::string camera_name;
  std::string lidar_name;
  // ||R^T R - I|| (Frobenius) allowed for a stored rotation, and |det R - 1|.
  double max_rotation_error = 1e-3;
  // Allowed disagreement of a stored P with K [R | t] (and of two P's for the same pair), measured
  // by reprojecting points 5-100 m in front of the camera over the image.
  double max_projection_error_px = 0.5;
  TumProjectionCamera tumtraf_camera = TumProjectionCamera::kCameraFile;
  absl::Status Validate() const;
};

// paths: the file(s) of one calibration; OpenCalib takes the intrinsic JSON and optionally the
// extrinsic JSON; TUM Traffic takes the camera JSON and optionally the LiDAR JSON; the others one
// file. has_extrinsics is false when the files give no LiDAR -> camera pose.
absl::StatusOr<CameraCalibration> ImportCalibration(CalibFormat format,
                                                    const std::vector<std::string>& paths,
                                                    const ImportOptions& options);

struct ExportOptions {
  // KITTI has no distortion model: non-zero distortion is refused unless set, and then dropped.
  bool drop_distortion = false;
  absl::Status Validate() const;
};

// Writes into out_dir (created if missing) the format's usual file name(s) and returns the paths
// written: <camera>.yaml, <camera>_camera_info.yaml, calib.txt, <camera>-intrinsic.json (and
// <lidar>-to-<camera>-extrinsic.json), <camera>.json. An empty camera_name is written as "camera",
// an empty lidar_name as "lidar". The ROS format holds no extrinsics (they are not written); KITTI
// writes Tr_velo_to_cam and an identity Tr_imu_to_velo only with extrinsics. INVALID_ARGUMENT for
// a calibration that fails validation or a name that is not a plain file name.
absl::StatusOr<std::vector<std::string>> ExportCalibration(CalibFormat format,
                                                           const CameraCalibration& calibration,
                                                           const std::string& out_dir,
                                                           const ExportOptions& options);

}  // namespace roadcalib
