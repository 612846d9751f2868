#pragma once
// Calibration files in OpenCV's cv::FileStorage YAML, as OpenCV's calibration samples write them:
// intrinsics (image_width, image_height, camera_matrix, distortion_coefficients) and detected
// checkerboard corners (image_width, image_height, image_points: views x corners, 2-channel).
// Errors: NOT_FOUND for a missing file, DATA_LOSS naming the file and the key for a file that
// does not parse or lacks a key, INVALID_ARGUMENT for values that fail validation.
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/intrinsics.h"
#include "core/types.h"

namespace cv {
class FileStorage;
}  // namespace cv

namespace roadcalib {

// OK when `path` is a regular file (or a link to one) that opens for reading, or a pipe or device
// (not opened here); else NOT_FOUND ("no such file"), INVALID_ARGUMENT ("is a directory, not a
// file") or PERMISSION_DENIED, each naming the path. For readers that open files themselves, so
// that their own failure can only mean bad contents (DATA_LOSS).
absl::Status CheckReadableFile(const std::string& path);

// The text of an OpenCV FileStorage file (YAML, XML, JSON) without a leading UTF-8 byte order
// mark, which editors on Windows write and FileStorage does not parse: for
// cv::FileStorage(text, READ | MEMORY). NOT_FOUND / PERMISSION_DENIED when it cannot be read.
absl::StatusOr<std::string> ReadFileStorageText(const std::string& path);

absl::StatusOr<CameraIntrinsics> ReadOpenCvIntrinsics(const std::string& path);
absl::Status WriteOpenCvIntrinsics(const std::string& path, const CameraIntrinsics& intrinsics);
// The keys of that file (image_width, image_height, camera_matrix, distortion_coefficients: four
// zeros for none), into an open FileStorage that may carry more (an export's extrinsics). Throws
// what OpenCV throws; the caller catches it.
void WriteOpenCvIntrinsicsKeys(cv::FileStorage& fs, const CameraIntrinsics& intrinsics);

struct CornerFile {
  int image_width_px = 0;
  int image_height_px = 0;
  std::vector<CornerView> views;
};
// Accepts the bundle's key names (image_width, image_height, image_points) and those of OpenCV's
// tutorial output (image_Width, image_Height, Image_points).
absl::StatusOr<CornerFile> ReadCornersYaml(const std::string& path);

}  // namespace roadcalib
