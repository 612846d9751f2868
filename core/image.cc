#include "core/image.h"

#include <cstdint>
#include <opencv2/imgcodecs.hpp>

#include "absl/strings/str_cat.h"
#include "core/camera.h"

namespace roadcalib {
namespace {

uint32_t BigEndian(absl::string_view b, size_t at, int bytes) {
  uint32_t v = 0;
  for (int i = 0; i < bytes; ++i) v = (v << 8) | static_cast<uint8_t>(b[at + i]);
  return v;
}

absl::StatusOr<ImageSize> JpegFrameSize(absl::string_view b, const std::string& name) {
  // Segments after SOI: FF, marker, 2-byte length (including itself). The frame header (SOF0-15
  // but DHT C4, JPG C8 and DAC CC) holds precision, height, width. Between segments the scan
  // finds the next marker as libjpeg's next_marker() does, so that both read the same frame
  // header: stray bytes before a marker are skipped (some cameras write them; libjpeg warns and
  // decodes), as are fill bytes (FF FF ...) and stuffed zeros (FF 00).
  size_t at = 2;
  while (at + 4 <= b.size()) {
    if (static_cast<uint8_t>(b[at]) != 0xFF) {
      ++at;
      continue;
    }
    const uint8_t marker = static_cast<uint8_t>(b[at + 1]);
    if (marker == 0xFF) {  // fill byte
      ++at;
      continue;
    }
    if (marker == 0x00) {  // a stuffed zero: data, not a marker
      at += 2;
      continue;
    }
    if (marker == 0xD9 || marker == 0xDA) break;  // end of image, start of scan: no frame before
    const uint32_t length = BigEndian(b, at + 2, 2);
    if (marker >= 0xC0 && marker <= 0xCF && marker != 0xC4 && marker != 0xC8 && marker != 0xCC) {
      if (length < 7 || at + 2 + 7 > b.size()) break;
      return ImageSize{static_cast<int>(BigEndian(b, at + 7, 2)),
                       static_cast<int>(BigEndian(b, at + 5, 2))};
    }
    if (length < 2) break;
    at += 2 + length;
  }
  return absl::InvalidArgumentError(
      absl::StrCat(name, ": a JPEG without a frame header (SOF) before its data"));
}

}  // namespace

absl::StatusOr<ImageSize> ImageHeaderSize(absl::string_view bytes, const std::string& name) {
  static constexpr char kPng[] = "\x89PNG\r\n\x1a\n";
  int64_t width = 0, height = 0;  // 64-bit: a PNG states 32-bit unsigned sizes
  const char* format = nullptr;
  if (bytes.size() >= 8 && bytes.compare(0, 8, kPng, 8) == 0) {
    // The signature, then the IHDR chunk: length, "IHDR", width, height (big-endian).
    if (bytes.size() < 24 || bytes.compare(12, 4, "IHDR") != 0) {
      return absl::InvalidArgumentError(absl::StrCat(name, ": a PNG without its IHDR header"));
    }
    width = BigEndian(bytes, 16, 4);
    height = BigEndian(bytes, 20, 4);
    format = "PNG";
  } else if (bytes.size() >= 3 && static_cast<uint8_t>(bytes[0]) == 0xFF &&
             static_cast<uint8_t>(bytes[1]) == 0xD8 && static_cast<uint8_t>(bytes[2]) == 0xFF) {
    absl::StatusOr<ImageSize> jpeg = JpegFrameSize(bytes, name);
    if (!jpeg.ok()) return jpeg.status();
    width = jpeg->width_px;
    height = jpeg->height_px;
    format = "JPEG";
  } else {
    return absl::InvalidArgumentError(
        absl::StrCat(name, bytes.empty() ? ": empty image" : ": neither a PNG nor a JPEG"));
  }
  if (absl::Status s =
          ValidateImageSize(width, height, absl::StrCat(name, " (", format, " header)"));
      !s.ok()) {
    return s;
  }
  return ImageSize{static_cast<int>(width), static_cast<int>(height)};
}

absl::StatusOr<ImageSize> DecodeImageSize(absl::string_view bytes, const std::string& name) {
  absl::StatusOr<ImageSize> header = ImageHeaderSize(bytes, name);  // also refuses no bytes
  if (!header.ok()) return header.status();
  try {
    const cv::Mat buf(1, static_cast<int>(bytes.size()), CV_8UC1,
                      const_cast<char*>(bytes.data()));
    // Decoded to check that it is an image at all, at an eighth of its size in each axis: the
    // size is the header's.
    // (A decoder without native scaling resizes to size / 8, which must not be empty.)
    const bool reduce = header->width_px >= 64 && header->height_px >= 64;
    const cv::Mat img =
        cv::imdecode(buf, reduce ? cv::IMREAD_REDUCED_GRAYSCALE_8 : cv::IMREAD_GRAYSCALE);
    if (img.empty()) {
      return absl::InvalidArgumentError(absl::StrCat(name, ": not a decodable PNG/JPEG image"));
    }
    return *header;
  } catch (const cv::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": ", e.what()));
  }
}

}  // namespace roadcalib
