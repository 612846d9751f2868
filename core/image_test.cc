#include "core/image.h"

#include <opencv2/imgcodecs.hpp>

#include "gtest/gtest.h"

namespace roadcalib {
namespace {

TEST(ImageTest, ReportsTheEncodedSize) {
  for (const char* ext : {".png", ".jpg"}) {
    std::vector<uchar> buf;
    ASSERT_TRUE(cv::imencode(ext, cv::Mat(1200, 1920, CV_8UC3, cv::Scalar(10, 20, 30)), buf));
    absl::StatusOr<ImageSize> s = DecodeImageSize(std::string(buf.begin(), buf.end()), "img");
    ASSERT_TRUE(s.ok()) << s.status();
    EXPECT_EQ(s->width_px, 1920);
    EXPECT_EQ(s->height_px, 1200);
  }
}

TEST(ImageTest, RejectsWhatIsNotAnImage) {
  EXPECT_TRUE(absl::IsInvalidArgument(DecodeImageSize("", "empty.png").status()));
  absl::StatusOr<ImageSize> s = DecodeImageSize("definitely not a png", "x.png");
  ASSERT_TRUE(absl::IsInvalidArgument(s.status()));
  EXPECT_NE(s.status().message().find("x.png"), std::string::npos);
}

}  // namespace
}  // namespace roadcalib
