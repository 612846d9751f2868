#pragma once
// Reading and writing LiDAR scans: PCD 0.7 (ascii, binary, binary_compressed; fields x y z and
// optional intensity) through PCL, and the raw little-endian float32 x,y,z,intensity `.xyzi`
// format. Also the packed float32 x,y,z,intensity byte layout used on the wire.
// Points are returned as stored (the sensor's frame, metres); non-finite points are dropped and
// counted, never silently kept.
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/types.h"

namespace roadcalib {

struct ReadCloudStats {
  int64_t points_read = 0;
  int64_t non_finite_dropped = 0;
  bool has_intensity = false;
};

// NOT_FOUND when the file is missing; DATA_LOSS when it is corrupt or truncated;
// INVALID_ARGUMENT when it lacks x, y or z.
absl::StatusOr<PointCloud> ReadPcd(const std::string& path, ReadCloudStats* stats = nullptr);
absl::StatusOr<PointCloud> ReadXyzi(const std::string& path, ReadCloudStats* stats = nullptr);
// Dispatches on the extension: .pcd or .xyzi.
absl::StatusOr<PointCloud> ReadCloud(const std::string& path, ReadCloudStats* stats = nullptr);

absl::Status WritePcdBinary(const std::string& path, const PointCloud& cloud);

// Packed little-endian float32 x,y,z,intensity, 16 bytes a point.
std::string PackXyzi(const PointCloud& cloud);
// INVALID_ARGUMENT when the size is not a multiple of 16 or a coordinate is not finite
// (the message names the index of the first bad point).
absl::StatusOr<PointCloud> UnpackXyzi(const std::string& bytes);

}  // namespace roadcalib
