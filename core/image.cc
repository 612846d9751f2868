#include "core/image.h"

#include <opencv2/imgcodecs.hpp>

#include "absl/strings/str_cat.h"

namespace roadcalib {

absl::StatusOr<ImageSize> DecodeImageSize(const std::string& bytes, const std::string& name) {
  if (bytes.empty()) return absl::InvalidArgumentError(absl::StrCat(name, ": empty image"));
  try {
    const cv::Mat buf(1, static_cast<int>(bytes.size()), CV_8UC1,
                      const_cast<char*>(bytes.data()));
    const cv::Mat img = cv::imdecode(buf, cv::IMREAD_UNCHANGED);
    if (img.empty()) {
      return absl::InvalidArgumentError(absl::StrCat(name, ": not a decodable PNG/JPEG image"));
    }
    return ImageSize{img.cols, img.rows};
  } catch (const cv::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": ", e.what()));
  }
}

}  // namespace roadcalib
