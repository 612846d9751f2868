#pragma once
// Encoded images (PNG, JPEG) as they arrive over the wire: size probing without exposing OpenCV.
#include <string>

#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace roadcalib {

struct ImageSize {
  int width_px = 0;
  int height_px = 0;
};

// The size a PNG (IHDR) or JPEG (its SOF frame header) states, read from the header alone, so
// that an image is refused before it is decoded: a 140 KB PNG can state 144 MP of pixels and
// decode into gigabytes. INVALID_ARGUMENT, with `name`, for bytes that are neither, a header cut
// short, or a size beyond camera.h's kMaxImageSidePx / kMaxImagePixels.
absl::StatusOr<ImageSize> ImageHeaderSize(absl::string_view bytes, const std::string& name);

// INVALID_ARGUMENT when the bytes do not decode as an image (ImageHeaderSize's checks first);
// `name` is used in the message.
absl::StatusOr<ImageSize> DecodeImageSize(absl::string_view bytes, const std::string& name);

}  // namespace roadcalib
