// Bounded randomised fuzzing of the readers that take files from outside: PCD (binary and ASCII),
// the bundle's CSV and YAML files, OpenCV intrinsics and corners YAML, and the registry's
// envelope decoder. Each valid input is mutated (bytes flipped, truncated, spliced, random bytes
// inserted) thousands of times; every call must return (a value or an error), never crash or
// hang. Counts are recorded as test properties.
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <random>
#include <string>

#include "client/bundle.h"
#include "client/csv.h"
#include "core/calib_io.h"
#include "core/pointcloud_io.h"
#include "core/simulator.h"
#include "server/registry.h"

namespace roadcalib {
namespace {

namespace fs = std::filesystem;

std::string ReadAll(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

void WriteAll(const std::string& path, const std::string& data) {
  std::ofstream(path, std::ios::binary | std::ios::trunc) << data;
}

std::string Mutate(const std::string& in, std::mt19937_64& rng) {
  std::string s = in;
  auto pos = [&](size_t n) { return n == 0 ? 0 : static_cast<size_t>(rng() % n); };
  switch (rng() % 5) {
    case 0:  // flip a few bytes
      for (int k = 0, n = 1 + static_cast<int>(rng() % 8); k < n && !s.empty(); ++k) {
        s[pos(s.size())] ^= static_cast<char>(1 + rng() % 255);
      }
      break;
    case 1:  // truncate
      s.resize(pos(s.size() + 1));
      break;
    case 2: {  // insert random bytes
      std::string junk(1 + rng() % 32, '\0');
      for (char& c : junk) c = static_cast<char>(rng());
      s.insert(pos(s.size() + 1), junk);
      break;
    }
    case 3: {  // splice a chunk elsewhere
      if (s.size() < 2) break;
      const size_t a = pos(s.size()), len = 1 + pos(std::min<size_t>(64, s.size() - a));
      s.insert(pos(s.size() + 1), s.substr(a, len));
      break;
    }
    default:  // replace digits (numbers are what parsers trip on)
      for (char& c : s) {
        if (c >= '0' && c <= '9' && rng() % 16 == 0) c = "0123456789-.eE+nNaI"[rng() % 19];
      }
  }
  return s;
}

class ReadersFuzzTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new std::string(
        (fs::temp_directory_path() / ("rc_fuzz_" + std::to_string(getpid()))).string());
    SimulatorOptions sim;
    sim.seed = 5;
    sim.site_id = "fuzz";
    ASSERT_TRUE(WriteSimulatedSite(sim, *dir_ + "/bundle").ok());
    SimulatorOptions board = sim;
    board.checkerboard_corners = true;
    ASSERT_TRUE(WriteSimulatedSite(board, *dir_ + "/board").ok());
  }
  static void TearDownTestSuite() {
    fs::remove_all(*dir_);
    delete dir_;
  }
  // Runs `read` on `n` mutations of `original` written to `path`; returns how many were accepted.
  template <typename Fn>
  int Fuzz(const std::string& original, const std::string& path, int n, uint64_t seed, Fn read) {
    std::mt19937_64 rng(seed);
    int accepted = 0;
    for (int i = 0; i < n; ++i) {
      WriteAll(path, Mutate(original, rng));
      accepted += read() ? 1 : 0;
    }
    WriteAll(path, original);
    return accepted;
  }
  static std::string* dir_;
};
std::string* ReadersFuzzTest::dir_ = nullptr;

TEST_F(ReadersFuzzTest, PointClouds) {
  // A small binary and an ASCII PCD, so that thousands of reads stay fast.
  PointCloud cloud;
  for (int i = 0; i < 500; ++i) cloud.push_back({i * 0.1f, -i * 0.05f, 0.01f * i, 1.0f * i});
  const std::string bin = *dir_ + "/small.pcd";
  ASSERT_TRUE(WritePcdBinary(bin, cloud).ok());
  std::string ascii =
      "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
      "COUNT 1 1 1 1\nWIDTH 50\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 50\nDATA ascii\n";
  for (int i = 0; i < 50; ++i)
    ascii += std::to_string(i) + " 1.5 -2 " + std::to_string(i * 3) + "\n";
  const std::string asc = *dir_ + "/ascii.pcd";
  const std::string bin_bytes = ReadAll(bin);
  const int a = Fuzz(bin_bytes, bin, 3000, 1, [&] { return ReadPcd(bin).ok(); });
  const int b = Fuzz(ascii, asc, 3000, 2, [&] { return ReadPcd(asc).ok(); });
  // The untouched files still read, and the simulator's real-size scan survives truncations.
  ASSERT_TRUE(ReadPcd(bin).ok());
  const std::string scan = *dir_ + "/bundle/lidars/lidar-1/road.pcd";
  const std::string scan_bytes = ReadAll(scan);
  const int c = Fuzz(scan_bytes, scan, 60, 3, [&] { return ReadPcd(scan).ok(); });
  RecordProperty("binary_accepted_of_3000", a);
  RecordProperty("ascii_accepted_of_3000", b);
  RecordProperty("scan_accepted_of_60", c);
  EXPECT_LT(a, 3000);  // damage is noticed at least sometimes
}

TEST_F(ReadersFuzzTest, BundleCsvAndYaml) {
  const std::string b = *dir_ + "/bundle";
  struct File {
    std::string path;
    int n;
  };
  int total = 0, accepted = 0;
  uint64_t seed = 10;
  for (const File& f :
       {File{b + "/pairs/cam-1__lidar-1/cones.csv", 1500},
        File{b + "/lidars/lidar-1/control_points.csv", 1500}, File{b + "/site.yaml", 1500},
        File{b + "/cameras/cam-1/intrinsics.yaml", 1500}, File{b + "/queries/cam-1.csv", 500}}) {
    const std::string original = ReadAll(f.path);
    ASSERT_FALSE(original.empty()) << f.path;
    accepted += Fuzz(original, f.path, f.n, seed++, [&] { return client::ReadBundle(b).ok(); });
    total += f.n;
  }
  ASSERT_TRUE(client::ReadBundle(b).ok());
  // The generic CSV reader and the OpenCV YAML readers on their own.
  const std::string csv = b + "/pairs/cam-1__lidar-1/cones.csv";
  accepted +=
      Fuzz(ReadAll(csv), csv, 1500, seed++, [&] { return client::CsvTable::Read(csv).ok(); });
  const std::string intr = b + "/cameras/cam-1/intrinsics.yaml";
  accepted +=
      Fuzz(ReadAll(intr), intr, 1500, seed++, [&] { return ReadOpenCvIntrinsics(intr).ok(); });
  const std::string corners = *dir_ + "/board/cameras/cam-1/checkerboard/corners.yaml";
  ASSERT_TRUE(fs::exists(corners));
  accepted +=
      Fuzz(ReadAll(corners), corners, 800, seed++, [&] { return ReadCornersYaml(corners).ok(); });
  total += 3800;
  RecordProperty("inputs_tried", total);
  RecordProperty("inputs_accepted", accepted);
  EXPECT_LT(accepted, total);
}

TEST_F(ReadersFuzzTest, RegistryEnvelope) {
  v1::StoredArtifact art;
  art.mutable_site()->set_site_id("fuzz");
  art.mutable_site()->set_name("a site");
  art.mutable_metadata()->set_site_id("fuzz");
  const std::string bytes = server::Registry::Encode(art);
  std::mt19937_64 rng(99);
  int accepted = 0;
  for (int i = 0; i < 20000; ++i) {
    const std::string m = Mutate(bytes, rng);
    absl::StatusOr<v1::StoredArtifact> d = server::Registry::Decode(m, "fuzz");
    if (d.ok()) {
      ++accepted;
      EXPECT_EQ(m.substr(0, bytes.size()), bytes);  // only an intact envelope decodes
    } else {
      EXPECT_TRUE(absl::IsDataLoss(d.status())) << d.status();
    }
  }
  RecordProperty("envelopes_accepted_of_20000", accepted);
}

}  // namespace
}  // namespace roadcalib
