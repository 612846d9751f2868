#pragma once
// Encoded images (PNG, JPEG) as they arrive over the wire: size probing without exposing OpenCV.
#include <string>

#include "absl/status/statusor.h"

namespace roadcalib {

struct ImageSize {
  int width_px = 0;
  int height_px = 0;
};

// INVALID_ARGUMENT when the bytes do not decode as an image; `name` is used in the message.
absl::StatusOr<ImageSize> DecodeImageSize(const std::string& bytes, const std::string& name);

}  // namespace roadcalib
