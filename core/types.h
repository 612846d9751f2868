#pragma once
// Value types shared by roadcalib's core modules.
//
// Frames (see docs/frames.md): LiDAR frame (metres), camera frame (OpenCV: x right, y down,
// z forward, metres), road frame (LiDAR frame rotated so that z is the road's up normal), ENU
// (east, north, up, metres, about a site origin) and WGS84 (degrees, ellipsoidal height in
// metres). `T_a_b` maps coordinates of frame b into frame a: p_a = T_a_b * p_b.
// Pixels are those of the raw (distorted) image, origin at the centre of the top-left pixel,
// u to the right, v down.
#include <Eigen/Core>
#include <Eigen/Geometry>
#include <cstdint>
#include <string>
#include <vector>

namespace roadcalib {

// A pinhole camera with OpenCV's distortion model.
struct CameraIntrinsics {
  int image_width_px = 0;
  int image_height_px = 0;
  Eigen::Matrix3d K = Eigen::Matrix3d::Identity();  // camera matrix, pixels
  // OpenCV order: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]; 0, 4, 5, 8, 12 or 14 entries.
  std::vector<double> distortion;
};

// One LiDAR return. Coordinates in metres in the frame of the cloud that holds it.
struct PointXYZI {
  float x = 0, y = 0, z = 0;
  float intensity = 0;
};
using PointCloud = std::vector<PointXYZI>;

// A calibrator feature (e.g. the centre of a cone's reflective band) seen by both sensors.
struct ConeObservation {
  std::string id;
  Eigen::Vector3d p_lidar_m = Eigen::Vector3d::Zero();  // LiDAR frame, metres
  Eigen::Vector2d pixel_px = Eigen::Vector2d::Zero();   // raw image, pixels
};

// A point on the WGS84 ellipsoid: degrees, ellipsoidal height in metres.
struct GeodeticPoint {
  double lat_deg = 0;
  double lon_deg = 0;
  double alt_m = 0;
};

// A surveyed control point, known in the LiDAR frame and in WGS84.
struct ControlPoint {
  std::string id;
  Eigen::Vector3d p_lidar_m = Eigen::Vector3d::Zero();  // LiDAR frame, metres
  GeodeticPoint wgs84;
  // Survey sigmas, metres; 0 = unknown (weighted as a typical point: core/georeference.h).
  double sigma_h_m = 0;  // horizontal
  double sigma_v_m = 0;  // vertical
};

// An encoded image (PNG or JPEG bytes) with a name used in messages.
struct EncodedImage {
  std::string name;
  std::string bytes;
};

}  // namespace roadcalib
