#pragma once
// Reading and writing LiDAR scans: PCD 0.7 (ascii, binary, binary_compressed; fields x y z and
// optional intensity) through PCL, and the raw little-endian float32 x,y,z,intensity `.xyzi`
// format. Also the packed float32 x,y,z,intensity byte layout used on the wire.
// Points are returned as stored (the sensor's frame, metres); points with a non-finite position
// are dropped and counted, never silently kept.
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/types.h"

namespace roadcalib {

struct ReadCloudStats {
  int64_t points_read = 0;         // points in the file, including the dropped ones
  int64_t non_finite_dropped = 0;  // points with a non-finite x, y or z
  int64_t non_finite_intensity_zeroed = 0;  // kept points whose intensity was not finite: now 0
  bool has_intensity = false;      // false: intensities are 0
};

// NOT_FOUND when the file is missing; DATA_LOSS when it is corrupt or truncated;
// INVALID_ARGUMENT when it lacks x, y or z, or is binary_compressed with padding fields ('_':
// PCL misreads those, and its own writer never makes them). PCD fields may have any PCD numeric
// type (they are converted to float); an `intensity` field is optional and other fields are
// ignored. A point is dropped (and counted) when x, y or z is not finite; a non-finite intensity
// alone is read as 0 (and counted). PCL's ASCII
// parser reads an unparsable number as 0 rather than failing; that is not detected.
absl::StatusOr<PointCloud> ReadPcd(const std::string& path, ReadCloudStats* stats = nullptr);
absl::StatusOr<PointCloud> ReadXyzi(const std::string& path, ReadCloudStats* stats = nullptr);
// Dispatches on the extension: .pcd or .xyzi.
absl::StatusOr<PointCloud> ReadCloud(const std::string& path, ReadCloudStats* stats = nullptr);

// Writes fields x y z intensity (float32). The file appears under `path` only when complete
// (written to a temporary sibling, then renamed). Non-finite points are written as they are.
absl::Status WritePcdBinary(const std::string& path, const PointCloud& cloud);

enum class PcdEncoding { kAscii, kBinary, kBinaryCompressed };
// As WritePcdBinary, in any PCD encoding. kAscii prints 9 significant digits, enough for float32
// to read back bit-exact.
absl::Status WritePcd(const std::string& path, const PointCloud& cloud, PcdEncoding encoding);

// Packed little-endian float32 x,y,z,intensity, 16 bytes a point.
std::string PackXyzi(const PointCloud& cloud);
// INVALID_ARGUMENT when the size is not a multiple of 16 or a position (x, y or z) is not finite
// (the message names the index of the first bad point); a non-finite intensity is read as 0.
absl::StatusOr<PointCloud> UnpackXyzi(const std::string& bytes);

}  // namespace roadcalib
