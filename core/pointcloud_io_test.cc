#include "core/pointcloud_io.h"

#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <sstream>
#include <string>
#include <vector>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"

namespace roadcalib {
namespace {

namespace fs = std::filesystem;
constexpr float kNanF = std::numeric_limits<float>::quiet_NaN();

std::string DataPath(const std::string& relative) {
  const char* root = std::getenv("ROADCALIB_SOURCE_DIR");
  return std::string(root != nullptr ? root : ".") + "/tests/data/" + relative;
}

// OpenCalib's real street-intersection frame (tests/data/opencalib-lidar2camera/SOURCE.md).
const std::string& RealPcd() {
  static const auto* path = new std::string(DataPath("opencalib-lidar2camera/0.pcd"));
  return *path;
}
constexpr size_t kRealPoints = 78238;

class PointCloudIoTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::path(::testing::TempDir()) /
           absl::StrCat("pointcloud_io_test.", ::getpid(), ".",
                        ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }

  std::string Path(const std::string& name) const { return (dir_ / name).string(); }

  static std::string Slurp(const std::string& path) {
    std::ifstream in(path, std::ios::binary);
    return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  }
  static void Spit(const std::string& path, const std::string& bytes) {
    std::ofstream(path, std::ios::binary) << bytes;
  }

  fs::path dir_;
};

// A second reader for the real file: its 11 header lines, then "x y z intensity" a line.
PointCloud ParseAsciiIndependently(const std::string& path) {
  std::ifstream in(path);
  std::string line;
  for (int i = 0; i < 11; ++i) std::getline(in, line);
  EXPECT_EQ(line, "DATA ascii");
  PointCloud out;
  while (std::getline(in, line)) {
    std::istringstream ss(line);
    std::string x, y, z, i;
    ss >> x >> y >> z >> i;
    out.push_back({std::strtof(x.c_str(), nullptr), std::strtof(y.c_str(), nullptr),
                   std::strtof(z.c_str(), nullptr), std::strtof(i.c_str(), nullptr)});
  }
  return out;
}

void ExpectSameCloud(const PointCloud& a, const PointCloud& b) {
  ASSERT_EQ(a.size(), b.size());
  for (size_t i = 0; i < a.size(); ++i) {
    // Bit-exact: every path here is lossless for float32.
    ASSERT_TRUE(a[i].x == b[i].x && a[i].y == b[i].y && a[i].z == b[i].z &&
                a[i].intensity == b[i].intensity)
        << "point " << i;
  }
}

TEST_F(PointCloudIoTest, ReadsRealOpenCalibAsciiPcd) {
  ReadCloudStats stats;
  absl::StatusOr<PointCloud> cloud = ReadPcd(RealPcd(), &stats);
  ASSERT_TRUE(cloud.ok()) << cloud.status();
  ASSERT_EQ(cloud->size(), kRealPoints);
  EXPECT_EQ(stats.points_read, static_cast<int64_t>(kRealPoints));
  EXPECT_EQ(stats.non_finite_dropped, 0);
  EXPECT_TRUE(stats.has_intensity);
  // The file's first and last data lines.
  EXPECT_EQ((*cloud)[0].x, 21.647913f);
  EXPECT_EQ((*cloud)[0].y, 0.19822195f);
  EXPECT_EQ((*cloud)[0].z, -1.8524752f);
  EXPECT_EQ((*cloud)[0].intensity, 11.0f);
  EXPECT_EQ(cloud->back().x, 8.4264965f);
  EXPECT_EQ(cloud->back().intensity, 25.0f);
  ExpectSameCloud(*cloud, ParseAsciiIndependently(RealPcd()));
  // ReadCloud dispatches on the extension.
  absl::StatusOr<PointCloud> again = ReadCloud(RealPcd());
  ASSERT_TRUE(again.ok()) << again.status();
  EXPECT_EQ(again->size(), kRealPoints);
}

TEST_F(PointCloudIoTest, RoundTripsTheRealCloudInEveryEncoding) {
  absl::StatusOr<PointCloud> cloud = ReadPcd(RealPcd());
  ASSERT_TRUE(cloud.ok()) << cloud.status();
  const struct {
    PcdEncoding encoding;
    const char* data_line;
  } cases[] = {{PcdEncoding::kAscii, "DATA ascii\n"},
               {PcdEncoding::kBinary, "DATA binary\n"},
               {PcdEncoding::kBinaryCompressed, "DATA binary_compressed\n"}};
  for (const auto& c : cases) {
    const std::string path = Path(absl::StrCat("cloud", static_cast<int>(c.encoding), ".pcd"));
    ASSERT_TRUE(WritePcd(path, *cloud, c.encoding).ok()) << c.data_line;
    const std::string bytes = Slurp(path);
    EXPECT_TRUE(absl::StrContains(bytes, c.data_line)) << c.data_line;
    EXPECT_TRUE(absl::StrContains(bytes, "FIELDS x y z intensity\n")) << c.data_line;
    ReadCloudStats stats;
    absl::StatusOr<PointCloud> back = ReadPcd(path, &stats);
    ASSERT_TRUE(back.ok()) << back.status();
    ExpectSameCloud(*cloud, *back);
    EXPECT_TRUE(stats.has_intensity);
    if (c.encoding == PcdEncoding::kBinary) {
      // The body is exactly 16 bytes a point after the header.
      EXPECT_EQ(bytes.size() - (bytes.find("DATA binary\n") + 12), 16 * kRealPoints);
    }
    if (c.encoding == PcdEncoding::kBinaryCompressed) {
      EXPECT_LT(bytes.size(), 16 * kRealPoints);
    }
  }
  // WritePcdBinary is the binary encoding; nothing but the outputs is left in the directory.
  ASSERT_TRUE(WritePcdBinary(Path("b.pcd"), *cloud).ok());
  EXPECT_EQ(Slurp(Path("b.pcd")),
            Slurp(Path(absl::StrCat("cloud", static_cast<int>(PcdEncoding::kBinary), ".pcd"))));
  EXPECT_EQ(std::distance(fs::directory_iterator(dir_), fs::directory_iterator()), 4);
}

// A binary PCD assembled byte by byte (not by PCL): double x y z, a uint16 intensity and an
// extra uint8 field, in an unusual order.
TEST_F(PointCloudIoTest, ReadsAnyFieldTypesAndOrder) {
  std::string pcd =
      "VERSION 0.7\nFIELDS ring intensity z y x\nSIZE 1 2 8 8 8\nTYPE U U F F F\n"
      "COUNT 1 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA binary\n";
  const double xyz[3][3] = {{1.5, -2.25, 3.125}, {100.0625, 0.5, -7.75}, {std::nan(""), 1, 2}};
  const uint16_t intensity[3] = {7, 65535, 3};
  for (int i = 0; i < 3; ++i) {
    char buf[27];
    buf[0] = static_cast<char>(i);
    std::memcpy(buf + 1, &intensity[i], 2);
    std::memcpy(buf + 3, &xyz[i][2], 8);
    std::memcpy(buf + 11, &xyz[i][1], 8);
    std::memcpy(buf + 19, &xyz[i][0], 8);
    pcd.append(buf, sizeof(buf));
  }
  Spit(Path("typed.pcd"), pcd);
  ReadCloudStats stats;
  absl::StatusOr<PointCloud> cloud = ReadPcd(Path("typed.pcd"), &stats);
  ASSERT_TRUE(cloud.ok()) << cloud.status();
  ASSERT_EQ(cloud->size(), 2u);
  EXPECT_EQ(stats.points_read, 3);
  EXPECT_EQ(stats.non_finite_dropped, 1);
  EXPECT_EQ((*cloud)[0].x, 1.5f);
  EXPECT_EQ((*cloud)[0].y, -2.25f);
  EXPECT_EQ((*cloud)[0].z, 3.125f);
  EXPECT_EQ((*cloud)[0].intensity, 7.0f);
  EXPECT_EQ((*cloud)[1].x, 100.0625f);
  EXPECT_EQ((*cloud)[1].intensity, 65535.0f);
}

TEST_F(PointCloudIoTest, AsciiWithoutIntensityAndWithNan) {
  Spit(Path("a.pcd"),
       "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\n"
       "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n1 2 3\nnan nan nan\n4 5 6\n");
  ReadCloudStats stats;
  absl::StatusOr<PointCloud> cloud = ReadCloud(Path("a.pcd"), &stats);
  ASSERT_TRUE(cloud.ok()) << cloud.status();
  ASSERT_EQ(cloud->size(), 2u);
  EXPECT_EQ(stats.non_finite_dropped, 1);
  EXPECT_FALSE(stats.has_intensity);
  EXPECT_EQ((*cloud)[1].x, 4.0f);
  EXPECT_EQ((*cloud)[1].intensity, 0.0f);
}

TEST_F(PointCloudIoTest, CloudWithoutZIsInvalidArgument) {
  Spit(Path("xy.pcd"),
       "VERSION 0.7\nFIELDS x y intensity\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\n"
       "HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n1 2 3\n");
  absl::StatusOr<PointCloud> cloud = ReadPcd(Path("xy.pcd"));
  EXPECT_EQ(cloud.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_TRUE(absl::StrContains(cloud.status().message(), "'z'")) << cloud.status();
}

// Padding fields are fine in binary (Ouster-style layouts), but PCL misreads them in a compressed
// body, which its own writer never produces: refused with a reason instead of read wrong.
TEST_F(PointCloudIoTest, CompressedWithPaddingFieldsIsRefused) {
  const std::string header =
      "VERSION 0.7\nFIELDS x y z _ intensity\nSIZE 4 4 4 1 4\nTYPE F F F U F\nCOUNT 1 1 1 4 1\n"
      "WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ";
  Spit(Path("pad_compressed.pcd"), header + "binary_compressed\n" + std::string(64, '\0'));
  absl::StatusOr<PointCloud> cloud = ReadPcd(Path("pad_compressed.pcd"));
  EXPECT_EQ(cloud.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_TRUE(absl::StrContains(cloud.status().message(), "padding")) << cloud.status();
  // The same layout uncompressed reads, padding skipped.
  std::string body;
  for (float p : {1.f, 2.f, 3.f, 0.f, 7.f, 4.f, 5.f, 6.f, 0.f, 8.f}) {
    body.append(reinterpret_cast<const char*>(&p), sizeof(p));
  }
  Spit(Path("pad_binary.pcd"), header + "binary\n" + body);
  cloud = ReadPcd(Path("pad_binary.pcd"));
  ASSERT_TRUE(cloud.ok()) << cloud.status();
  ASSERT_EQ(cloud->size(), 2u);
  EXPECT_EQ((*cloud)[1].x, 4.f);
  EXPECT_EQ((*cloud)[1].z, 6.f);
  EXPECT_EQ((*cloud)[1].intensity, 8.f);
}

TEST_F(PointCloudIoTest, TruncatedOrCorruptFilesAreDataLoss) {
  absl::StatusOr<PointCloud> cloud = ReadPcd(RealPcd());
  ASSERT_TRUE(cloud.ok());
  ASSERT_TRUE(WritePcd(Path("bin.pcd"), *cloud, PcdEncoding::kBinary).ok());
  ASSERT_TRUE(WritePcd(Path("lzf.pcd"), *cloud, PcdEncoding::kBinaryCompressed).ok());
  const std::string bin = Slurp(Path("bin.pcd")), lzf = Slurp(Path("lzf.pcd"));
  const std::string ascii = Slurp(RealPcd());

  std::string flipped = lzf;  // corrupt the compressed stream's sizes
  const size_t body = flipped.find("binary_compressed\n") + 18;
  flipped[body + 4] ^= 0x5a;
  const std::vector<std::pair<std::string, std::string>> bad = {
      {"bin_truncated.pcd", bin.substr(0, bin.size() - 1000)},
      {"bin_header_only.pcd", bin.substr(0, bin.find("DATA binary\n") + 12)},
      {"lzf_truncated.pcd", lzf.substr(0, lzf.size() / 2)},
      {"lzf_corrupt.pcd", flipped},
      {"ascii_truncated.pcd", ascii.substr(0, ascii.size() / 2)},
      {"empty.pcd", ""},
      // PCL 1.13 itself crashes on these two; ReadPcd must catch them first.
      {"garbage.pcd", "this is not a point cloud\n\x01\x02\x03"},
      {"no_fields.pcd", "VERSION 0.7\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2 3\n"},
      // A header that would have PCL allocate 64 GB for a 5-byte body.
      {"huge.pcd",
       "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
       "WIDTH 4000000000\nHEIGHT 1\nPOINTS 4000000000\nDATA binary\nabcde"},
      {"inconsistent.pcd",
       "VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2 3\n"},
      {"points_mismatch.pcd",
       "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nHEIGHT 1\nPOINTS 1\n"
       "DATA ascii\n1 2 3\n"},
  };
  for (const auto& [name, bytes] : bad) {
    Spit(Path(name), bytes);
    absl::StatusOr<PointCloud> r = ReadPcd(Path(name));
    EXPECT_EQ(r.status().code(), absl::StatusCode::kDataLoss) << name << ": " << r.status();
    EXPECT_TRUE(absl::StrContains(r.status().message(), Path(name))) << r.status();
  }
}

// PCL reads malformed ASCII rows without an error (a word as 0, a short row logged by point
// index): each is refused here, naming the file's line.
TEST_F(PointCloudIoTest, MalformedAsciiRowsAreDataLossNamingTheLine) {
  const std::string header =
      "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
      "WIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n";  // 10 lines
  const std::string row = "1.000 2.000 3.000 4.000\n";  // long enough for the header's size check
  const std::vector<std::pair<std::string, std::string>> bad = {
      {row + "1.000 2.000 abc 4.000\n" + row, ":12: 'abc' is not a number"},
      {row + "1.000000000 2.000000000\n" + row,
       ":12: 2 value(s); the header's FIELDS need 4 a point"},
      {row + "1.0 2.0 3.0 4.0 5.0 6.0\n" + row, ":12: 6 value(s)"},
      {"1.000,2.000,3.000,4.000\n" + row + row, ":11: 1 value(s)"},
      {row + row + "\n\n\n\n\n\n\n\n\n\n\n\n\n\n",
       ": 2 point row(s) where the header declares POINTS 3 (truncated?)"},
      {row + row + row + row, ": more point rows than the header's POINTS 3"},
  };
  for (const auto& [body, message] : bad) {
    Spit(Path("rows.pcd"), header + body);
    absl::StatusOr<PointCloud> r = ReadPcd(Path("rows.pcd"));
    EXPECT_EQ(r.status().code(), absl::StatusCode::kDataLoss) << body << r.status();
    EXPECT_TRUE(absl::StrContains(r.status().message(), Path("rows.pcd") + message))
        << body << r.status();
  }
  // Blank lines, CRLF, tabs, nan and exponents are fine.
  Spit(Path("rows.pcd"), header + "1 2 3 4\r\n\n nan\tnan nan 0\n-1e-3 2E2 3 4\n");
  absl::StatusOr<PointCloud> ok = ReadPcd(Path("rows.pcd"));
  ASSERT_TRUE(ok.ok()) << ok.status();
  EXPECT_EQ(ok->size(), 2u);  // the non-finite point dropped
}

TEST_F(PointCloudIoTest, MissingFilesAndBadPaths) {
  EXPECT_EQ(ReadPcd(Path("nope.pcd")).status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(ReadXyzi(Path("nope.xyzi")).status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(ReadCloud(Path("nope.pcd")).status().code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(ReadPcd(dir_.string()).status().code(), absl::StatusCode::kInvalidArgument);
  Spit(Path("cloud.bin"), "");
  EXPECT_EQ(ReadCloud(Path("cloud.bin")).status().code(), absl::StatusCode::kInvalidArgument);
  // Writing into a missing directory fails cleanly and leaves nothing behind.
  const absl::Status w = WritePcdBinary(Path("no/such/dir/c.pcd"), {{1, 2, 3, 4}});
  EXPECT_EQ(w.code(), absl::StatusCode::kNotFound) << w;
  EXPECT_FALSE(fs::exists(Path("no")));
}

TEST_F(PointCloudIoTest, EmptyCloudRoundTrips) {
  ASSERT_TRUE(WritePcdBinary(Path("empty.pcd"), {}).ok());
  ReadCloudStats stats;
  absl::StatusOr<PointCloud> back = ReadPcd(Path("empty.pcd"), &stats);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_TRUE(back->empty());
  EXPECT_EQ(stats.points_read, 0);
}

// The wire layout checked against hand-written IEEE-754 little-endian bytes.
TEST(XyziTest, PackMatchesLittleEndianFloat32) {
  const std::string bytes = PackXyzi({{1.0f, -2.0f, 0.5f, 100.0f}});
  const std::string expected(
      "\x00\x00\x80\x3f"   // 1.0f = 0x3f800000
      "\x00\x00\x00\xc0"   // -2.0f = 0xc0000000
      "\x00\x00\x00\x3f"   // 0.5f = 0x3f000000
      "\x00\x00\xc8\x42",  // 100.0f = 0x42c80000
      16);
  EXPECT_EQ(bytes, expected);
  absl::StatusOr<PointCloud> back = UnpackXyzi(expected);
  ASSERT_TRUE(back.ok()) << back.status();
  ASSERT_EQ(back->size(), 1u);
  EXPECT_EQ((*back)[0].y, -2.0f);
  EXPECT_EQ((*back)[0].intensity, 100.0f);
  EXPECT_TRUE(PackXyzi({}).empty());
  EXPECT_TRUE(UnpackXyzi("")->empty());
}

TEST(XyziTest, UnpackRejectsBadSizesAndNonFinitePoints) {
  absl::StatusOr<PointCloud> r = UnpackXyzi(std::string(17, '\0'));
  EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument);
  r = UnpackXyzi(PackXyzi({{1, 2, 3, 4}, {1, kNanF, 3, 4}, {kNanF, 0, 0, 0}}));
  EXPECT_EQ(r.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_TRUE(absl::StrContains(r.status().message(), "point 1 ")) << r.status();
  // A non-finite intensity alone keeps the point, at intensity 0, as the file readers do.
  r = UnpackXyzi(PackXyzi({{1, 2, 3, std::numeric_limits<float>::infinity()}}));
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ((*r)[0].z, 3.0f);
  EXPECT_EQ((*r)[0].intensity, 0.0f);
}

TEST_F(PointCloudIoTest, ReadXyziDropsNonFiniteAndRejectsPartialPoints) {
  // A point whose intensity alone is NaN keeps its position (intensity 0, counted).
  const PointCloud in = {{1, 2, 3, 4}, {kNanF, 0, 0, 0}, {-5.5f, 6.25f, -7, 0}, {8, 9, 10, kNanF}};
  Spit(Path("c.xyzi"), PackXyzi(in));
  ReadCloudStats stats;
  absl::StatusOr<PointCloud> cloud = ReadCloud(Path("c.xyzi"), &stats);
  ASSERT_TRUE(cloud.ok()) << cloud.status();
  ASSERT_EQ(cloud->size(), 3u);
  EXPECT_EQ(stats.points_read, 4);
  EXPECT_EQ(stats.non_finite_dropped, 1);
  EXPECT_EQ(stats.non_finite_intensity_zeroed, 1);
  EXPECT_EQ((*cloud)[1].y, 6.25f);
  EXPECT_EQ((*cloud)[2].z, 10.0f);
  EXPECT_EQ((*cloud)[2].intensity, 0.0f);
  Spit(Path("partial.xyzi"), PackXyzi(in).substr(0, 40));
  absl::StatusOr<PointCloud> partial = ReadXyzi(Path("partial.xyzi"));
  EXPECT_EQ(partial.status().code(), absl::StatusCode::kDataLoss);
  EXPECT_TRUE(absl::StrContains(partial.status().message(), "40 bytes")) << partial.status();
}

}  // namespace
}  // namespace roadcalib
