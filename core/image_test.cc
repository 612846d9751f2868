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

TEST(ImageTest, ReportsTheSizeOfTinyImages) {
  for (const char* ext : {".png", ".jpg"}) {
    std::vector<uchar> buf;
    ASSERT_TRUE(cv::imencode(ext, cv::Mat(3, 5, CV_8UC1, cv::Scalar(10)), buf));
    absl::StatusOr<ImageSize> s = DecodeImageSize(std::string(buf.begin(), buf.end()), "tiny");
    ASSERT_TRUE(s.ok()) << ext << ": " << s.status();
    EXPECT_EQ(s->width_px, 5);
    EXPECT_EQ(s->height_px, 3);
  }
}

TEST(ImageTest, RejectsWhatIsNotAnImage) {
  EXPECT_TRUE(absl::IsInvalidArgument(DecodeImageSize("", "empty.png").status()));
  absl::StatusOr<ImageSize> s = DecodeImageSize("definitely not a png", "x.png");
  ASSERT_TRUE(absl::IsInvalidArgument(s.status()));
  EXPECT_NE(s.status().message().find("x.png"), std::string::npos);
}

// A PNG or JPEG is sized from its header, and a size beyond the project's limit (2^27 px) is
// refused before anything decodes it: a 140 KB all-zero 12000 x 12000 PNG took 117 s and 7.7 GB
// to decode in an acceptance test.
TEST(ImageTest, SizesFromTheHeaderAndRefusesABombBeforeDecoding) {
  for (const char* ext : {".png", ".jpg"}) {
    std::vector<uchar> buf;
    ASSERT_TRUE(cv::imencode(ext, cv::Mat(480, 640, CV_8UC1, cv::Scalar(7)), buf));
    const std::string bytes(buf.begin(), buf.end());
    absl::StatusOr<ImageSize> s = ImageHeaderSize(bytes, "img");
    ASSERT_TRUE(s.ok()) << ext << ": " << s.status();
    EXPECT_EQ(s->width_px, 640);
    EXPECT_EQ(s->height_px, 480);
    // Cut short before the size: refused, named.
    s = ImageHeaderSize(bytes.substr(0, 20), "cut");
    EXPECT_TRUE(absl::IsInvalidArgument(s.status())) << ext;
    EXPECT_NE(s.status().message().find("cut"), std::string::npos) << s.status();
  }
  // Only the signature and IHDR of a 12000 x 12000 PNG: nothing to decode, and yet refused.
  std::string png("\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR", 16);
  for (uint32_t v : {12000u, 12000u}) {
    for (int k = 3; k >= 0; --k) png.push_back(static_cast<char>((v >> (8 * k)) & 0xFF));
  }
  png += std::string("\x08\0\0\0\0", 5);
  for (auto* f : {&ImageHeaderSize, &DecodeImageSize}) {
    absl::StatusOr<ImageSize> s = f(png, "bomb.png");
    ASSERT_TRUE(absl::IsInvalidArgument(s.status())) << s.status();
    EXPECT_NE(s.status().message().find("bomb.png (PNG header)"), std::string::npos) << s.status();
    EXPECT_NE(s.status().message().find("12000"), std::string::npos) << s.status();
  }
  absl::StatusOr<ImageSize> s = ImageHeaderSize("GIF89a......", "x.gif");
  ASSERT_TRUE(absl::IsInvalidArgument(s.status()));
  EXPECT_NE(s.status().message().find("neither a PNG nor a JPEG"), std::string::npos);
}

// Stray bytes between a JPEG's segments (some cameras write them) are skipped as libjpeg skips
// them: the header's size is the size OpenCV decodes, where the scan used to refuse the image.
TEST(ImageTest, SizesAJpegWithStrayBytesBetweenSegmentsAsLibjpegDoes) {
  std::vector<uchar> buf;
  ASSERT_TRUE(cv::imencode(".jpg", cv::Mat(480, 640, CV_8UC1, cv::Scalar(7)), buf));
  std::string bytes(buf.begin(), buf.end());
  // After SOI (2 bytes) comes the first segment (JFIF's APP0): stray bytes go after it, with a
  // stuffed zero and fill bytes among them.
  ASSERT_EQ(static_cast<uint8_t>(bytes[2]), 0xFF);
  const size_t first_end =
      4 + ((static_cast<uint8_t>(bytes[4]) << 8) | static_cast<uint8_t>(bytes[5]));
  bytes.insert(first_end, std::string("\x12\x34\xFF\x00\x56\xFF\xFF", 7));
  const cv::Mat decoded =
      cv::imdecode(std::vector<uchar>(bytes.begin(), bytes.end()), cv::IMREAD_UNCHANGED);
  ASSERT_FALSE(decoded.empty()) << "libjpeg no longer decodes it: the test's premise is gone";
  for (auto* f : {&ImageHeaderSize, &DecodeImageSize}) {
    absl::StatusOr<ImageSize> s = f(bytes, "stray.jpg");
    ASSERT_TRUE(s.ok()) << s.status();
    EXPECT_EQ(s->width_px, decoded.cols);
    EXPECT_EQ(s->height_px, decoded.rows);
  }
}

}  // namespace
}  // namespace roadcalib
