#include "server/registry.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <csignal>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>
#include <set>
#include <thread>

#include "absl/strings/match.h"
#include "absl/time/civil_time.h"
#include "absl/time/clock.h"
#include "gtest/gtest.h"

namespace roadcalib::server {
namespace {

namespace fs = std::filesystem;

// Resident kB of this process's mapping that holds `p` (/proc/self/smaps); -1 if none does.
long ResidentKb(const void* p) {
  std::ifstream smaps("/proc/self/smaps");
  const auto at = reinterpret_cast<uintptr_t>(p);
  std::string line;
  bool inside = false;
  while (std::getline(smaps, line)) {
    unsigned long lo = 0, hi = 0;
    long kb = 0;
    if (std::sscanf(line.c_str(), "%lx-%lx ", &lo, &hi) == 2) {
      inside = lo <= at && at < hi;
    } else if (inside && std::sscanf(line.c_str(), "Rss: %ld kB", &kb) == 1) {
      return kb;
    }
  }
  return -1;
}

// Flips a byte near the end of a file (the payload: its checksum no longer matches).
void FlipByteNearTheEnd(const std::string& path) {
  std::fstream f(path, std::ios::in | std::ios::out | std::ios::binary);
  f.seekg(static_cast<std::streamoff>(fs::file_size(path) - 2));
  char c;
  f.read(&c, 1);
  f.seekp(static_cast<std::streamoff>(fs::file_size(path) - 2));
  c ^= 0x20;
  f.write(&c, 1);
}

class RegistryTest : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/rc_registry_test_XXXXXX";
    root_ = mkdtemp(tmpl);
  }
  void TearDown() override { fs::remove_all(root_); }

  v1::StoredArtifact SiteArtifact(const std::string& name) {
    v1::StoredArtifact a;
    a.mutable_site()->set_site_id("site-1");
    a.mutable_site()->set_name(name);
    return a;
  }

  std::string root_;
};

TEST_F(RegistryTest, PublishesImmutableIncreasingVersions) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok()) << reg.status();
  for (int i = 1; i <= 3; ++i) {
    auto meta = (*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "",
                                SiteArtifact("n" + std::to_string(i)));
    ASSERT_TRUE(meta.ok()) << meta.status();
    EXPECT_EQ(meta->ref().version(), static_cast<uint64_t>(i));
    EXPECT_GT(meta->created_at().seconds(), 1700000000);
  }
  auto latest = (*reg)->ReadLatest("site-1", v1::ARTIFACT_KIND_SITE, "");
  ASSERT_TRUE(latest.ok());
  EXPECT_EQ(latest->site().name(), "n3");
  auto v1 = (*reg)->Read("site-1", v1::ARTIFACT_KIND_SITE, "", 1);
  ASSERT_TRUE(v1.ok());
  EXPECT_EQ(v1->site().name(), "n1");
  auto versions = (*reg)->ListVersions("site-1", v1::ARTIFACT_KIND_SITE, "");
  ASSERT_TRUE(versions.ok());
  EXPECT_EQ(*versions, (std::vector<uint64_t>{1, 2, 3}));
  // No temp files are left behind.
  for (const auto& e : fs::recursive_directory_iterator(root_)) {
    EXPECT_EQ(e.path().filename().string().find(".tmp"), std::string::npos) << e.path();
  }
}

// One stat() of a site's directory says whether anything in the site was published since: a new
// version of an artifact whose directory already exists moves it too (Publish stamps the site).
TEST_F(RegistryTest, TheSiteStampMovesWithEveryPublish) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok()) << reg.status();
  EXPECT_FALSE((*reg)->StampSite("site-1").has_value());  // no such site
  EXPECT_FALSE((*reg)->StampSite("../site-1").has_value());
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("s")).ok());
  v1::StoredArtifact intrinsics;
  intrinsics.mutable_intrinsics()->set_fx_px(1000);
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_INTRINSICS, "cam-1", intrinsics).ok());
  std::optional<Registry::SiteStamp> fresh = (*reg)->StampSite("site-1");
  ASSERT_TRUE(fresh.has_value());
  EXPECT_FALSE(fresh->settled);  // just written: a publish in the same tick would not move it
  auto other = Registry::Open(root_, false);  // another replica
  ASSERT_TRUE(other.ok()) << other.status();
  for (int round = 0; round < 2; ++round) {
    std::this_thread::sleep_for(std::chrono::milliseconds(1100));
    std::optional<Registry::SiteStamp> before = (*other)->StampSite("site-1");
    ASSERT_TRUE(before.has_value());
    EXPECT_TRUE(before->settled);
    EXPECT_TRUE(*before == *(*reg)->StampSite("site-1"));  // nothing published: the same
    intrinsics.mutable_intrinsics()->set_fx_px(1001 + round);
    ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_INTRINSICS, "cam-1", intrinsics).ok());
    std::optional<Registry::SiteStamp> after = (*other)->StampSite("site-1");
    ASSERT_TRUE(after.has_value());
    EXPECT_FALSE(*after == *before) << round << ": a publish did not move the site's stamp";
  }
  ASSERT_TRUE((*reg)->DeleteSite("site-1").ok());
  EXPECT_FALSE((*other)->StampSite("site-1").has_value());
}

// What an operator leaves in the registry (a note, a backup copy of a sensor's directory) is not
// a sensor; and a version file copied into another sensor's directory is refused as such.
TEST_F(RegistryTest, SensorsAreTheDirectoriesThatPublishMade) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok()) << reg.status();
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("s")).ok());
  v1::StoredArtifact intrinsics;
  intrinsics.mutable_intrinsics()->set_fx_px(1000);
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_INTRINSICS, "cam-1", intrinsics).ok());
  const fs::path kind_dir = fs::path(root_) / "sites/site-1/intrinsics";
  std::ofstream(kind_dir / "README") << "notes\n";
  fs::copy(kind_dir / "cam-1", kind_dir / "cam-1.bak", fs::copy_options::recursive);
  fs::copy(kind_dir / "cam-1", kind_dir / "cam-2", fs::copy_options::recursive);
  auto sensors = (*reg)->ListSensors("site-1", v1::ARTIFACT_KIND_INTRINSICS);
  ASSERT_TRUE(sensors.ok()) << sensors.status();
  EXPECT_EQ(*sensors, (std::vector<std::string>{"cam-1", "cam-2"}));
  auto copied = (*reg)->Read("site-1", v1::ARTIFACT_KIND_INTRINSICS, "cam-2", 1);
  EXPECT_TRUE(absl::IsDataLoss(copied.status())) << copied.status();
}

TEST_F(RegistryTest, MissingAndUnknown) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok());
  EXPECT_TRUE(absl::IsNotFound((*reg)->ReadLatest("nope", v1::ARTIFACT_KIND_SITE, "").status()));
  EXPECT_TRUE(absl::IsNotFound((*reg)->Read("nope", v1::ARTIFACT_KIND_MAPPER, "cam", 4).status()));
  auto latest = (*reg)->LatestVersion("nope", v1::ARTIFACT_KIND_MAPPER, "cam");
  ASSERT_TRUE(latest.ok());
  EXPECT_EQ(*latest, 0u);
  // Only a site configuration creates a site (a step outliving its deleted site must not write it
  // back).
  v1::StoredArtifact mapper;
  mapper.mutable_mapper()->set_lidar_id("lidar-1");
  EXPECT_TRUE(
      absl::IsNotFound((*reg)->Publish("nope", v1::ARTIFACT_KIND_MAPPER, "cam", mapper).status()));
  EXPECT_TRUE(absl::IsNotFound((*reg)->PutBlob("nope", "bytes").status()));
  EXPECT_FALSE(fs::exists(fs::path(root_) / "sites/nope"));
}

// The storage's own failures carry kStorageErrorPayload, which the service sends on as
// ERROR_KIND_REGISTRY_STORAGE; the caller's errors (an unknown site, a damaged file) do not.
TEST_F(RegistryTest, StorageErrorsAreMarkedAsTheServersOwn) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok()) << reg.status();
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("s")).ok());
  // A file where the kind's directory belongs: listing and publishing there fail (ENOTDIR).
  const fs::path kind_dir = fs::path(root_) / "sites/site-1/intrinsics";
  std::ofstream(kind_dir) << "not a directory\n";
  auto sensors = (*reg)->ListSensors("site-1", v1::ARTIFACT_KIND_INTRINSICS);
  ASSERT_FALSE(sensors.ok());
  EXPECT_TRUE(sensors.status().GetPayload(kStorageErrorPayload).has_value()) << sensors.status();
  EXPECT_NE(sensors.status().message().find(kind_dir.string()), std::string::npos)
      << sensors.status();
  v1::StoredArtifact intrinsics;
  intrinsics.mutable_intrinsics()->set_fx_px(1000);
  auto published = (*reg)->Publish("site-1", v1::ARTIFACT_KIND_INTRINSICS, "cam-1", intrinsics);
  ASSERT_FALSE(published.ok());
  EXPECT_TRUE(published.status().GetPayload(kStorageErrorPayload).has_value())
      << published.status();

  EXPECT_FALSE((*reg)
                   ->ReadLatest("nope", v1::ARTIFACT_KIND_SITE, "")
                   .status()
                   .GetPayload(kStorageErrorPayload)
                   .has_value());
  const fs::path site_dir = fs::path(root_) / "sites/site-1/site/_";
  for (const fs::directory_entry& e : fs::directory_iterator(site_dir)) {
    std::ofstream(e.path(), std::ios::binary | std::ios::trunc) << "RCAL";
  }
  auto damaged = (*reg)->ReadLatest("site-1", v1::ARTIFACT_KIND_SITE, "");
  EXPECT_TRUE(absl::IsDataLoss(damaged.status())) << damaged.status();
  EXPECT_FALSE(damaged.status().GetPayload(kStorageErrorPayload).has_value());
}

// A new site whose first configuration cannot be written (a full disk; here a file size limit)
// leaves nothing behind that would list as an unreadable site. An existing site keeps its own.
TEST_F(RegistryTest, ANewSiteThatFailsToPublishLeavesNoDirectory) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok()) << reg.status();
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("s")).ok());
  struct rlimit saved;
  ASSERT_EQ(::getrlimit(RLIMIT_FSIZE, &saved), 0);
  void (*old_handler)(int) = std::signal(SIGXFSZ, SIG_IGN);  // write() fails with EFBIG instead
  struct rlimit tiny = saved;
  tiny.rlim_cur = 8;
  ASSERT_EQ(::setrlimit(RLIMIT_FSIZE, &tiny), 0);
  auto fresh = (*reg)->Publish("site-2", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("t"));
  auto again = (*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("s2"));
  ::setrlimit(RLIMIT_FSIZE, &saved);
  std::signal(SIGXFSZ, old_handler);
  EXPECT_FALSE(fresh.ok());
  EXPECT_TRUE(fresh.status().GetPayload(kStorageErrorPayload).has_value()) << fresh.status();
  EXPECT_FALSE(fs::exists(fs::path(root_) / "sites/site-2"));
  auto sites = (*reg)->ListSites("", 10);
  ASSERT_TRUE(sites.ok()) << sites.status();
  EXPECT_EQ(*sites, std::vector<std::string>{"site-1"});
  EXPECT_FALSE(again.ok());
  auto kept = (*reg)->ReadLatest("site-1", v1::ARTIFACT_KIND_SITE, "");
  ASSERT_TRUE(kept.ok()) << kept.status();
  EXPECT_EQ(kept->site().name(), "s");
}

TEST_F(RegistryTest, RejectsIdsThatEscapeTheRoot) {
  for (const char* bad : {"", "../etc", "a/b", "A", "-x", ".", "x y",
                          "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa"}) {
    EXPECT_TRUE(absl::IsInvalidArgument(ValidateId(bad, "site_id"))) << bad;
  }
  EXPECT_TRUE(ValidateId("jiading-0042", "site_id").ok());
  EXPECT_TRUE(ValidateId("cam_north", "camera_id").ok());
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok());
  EXPECT_TRUE(absl::IsInvalidArgument(
      (*reg)->Publish("../x", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("x")).status()));
}

TEST_F(RegistryTest, DetectsCorruptionAndNamesTheArtifact) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok());
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("ok")).ok());
  const std::string path = root_ + "/sites/site-1/site/_/v00000000000000000001.rca";
  ASSERT_TRUE(fs::exists(path));
  FlipByteNearTheEnd(path);
  auto r = (*reg)->Read("site-1", v1::ARTIFACT_KIND_SITE, "", 1);
  ASSERT_TRUE(absl::IsDataLoss(r.status())) << r.status();
  EXPECT_NE(r.status().message().find("sites/site-1/site/_/v00000000000000000001.rca"),
            std::string::npos);
  EXPECT_NE(r.status().message().find("checksum"), std::string::npos);

  // Truncation and a foreign file.
  fs::resize_file(path, 30);
  EXPECT_TRUE(absl::IsDataLoss((*reg)->Read("site-1", v1::ARTIFACT_KIND_SITE, "", 1).status()));
  EXPECT_TRUE(absl::IsDataLoss(Registry::Decode("hello world", "x").status()));
}

TEST_F(RegistryTest, BlobsAreContentAddressedMappedAndChecked) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok());
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("s")).ok());
  std::string bytes(100000, '\0');
  for (size_t i = 0; i < bytes.size(); ++i) bytes[i] = static_cast<char>(i * 7);
  auto sha = (*reg)->PutBlob("site-1", bytes);
  ASSERT_TRUE(sha.ok()) << sha.status();
  EXPECT_EQ(sha->size(), 64u);
  auto again = (*reg)->PutBlob("site-1", bytes);  // the same bytes: the same name, no new file
  ASSERT_TRUE(again.ok());
  EXPECT_EQ(*again, *sha);
  const std::string path = root_ + "/sites/site-1/blobs/" + *sha + ".bin";
  EXPECT_EQ(fs::file_size(path), bytes.size());
  {
    auto blob = (*reg)->MapBlob("site-1", *sha);
    ASSERT_TRUE(blob.ok()) << blob.status();
    ASSERT_EQ((*blob)->size, bytes.size());
    EXPECT_EQ(std::memcmp((*blob)->data, bytes.data(), bytes.size()), 0);
    // Dropping the resident pages takes them out of the process's RSS and keeps the mapping: it
    // reads the same bytes again.
    EXPECT_GE(ResidentKb((*blob)->data), 90);  // the checksum and the memcmp read all 100 kB
    (*blob)->DropResidentPages();
    EXPECT_EQ(ResidentKb((*blob)->data), 0);
    EXPECT_EQ(std::memcmp((*blob)->data, bytes.data(), bytes.size()), 0);
    EXPECT_GE(ResidentKb((*blob)->data), 90);
  }
  // The site's artifacts do not see the blobs directory.
  auto sensors = (*reg)->ListSensors("site-1", v1::ARTIFACT_KIND_MAPPER);
  ASSERT_TRUE(sensors.ok());
  EXPECT_TRUE(sensors->empty());
  // A flipped byte, a missing file and a malformed reference are DATA_LOSS naming the blob.
  {
    std::fstream f(path, std::ios::in | std::ios::out | std::ios::binary);
    f.seekp(5000);
    f.put('\x55' ^ bytes[5000]);
  }
  auto flipped = (*reg)->MapBlob("site-1", *sha);
  ASSERT_TRUE(absl::IsDataLoss(flipped.status())) << flipped.status();
  EXPECT_NE(flipped.status().message().find(*sha), std::string::npos);
  fs::remove(path);
  EXPECT_TRUE(absl::IsDataLoss((*reg)->MapBlob("site-1", *sha).status()));
  // A FIFO in the blob's place is refused at once (it blocked the opening gRPC thread, and with
  // it every call), and so is a symbolic link, even to the right bytes.
  ASSERT_EQ(::mkfifo(path.c_str(), 0644), 0);
  auto fifo = (*reg)->MapBlob("site-1", *sha);
  ASSERT_TRUE(absl::IsDataLoss(fifo.status())) << fifo.status();
  EXPECT_NE(fifo.status().message().find("is not a regular file"), std::string::npos)
      << fifo.status();
  fs::remove(path);
  const std::string outside = root_ + "-outside.bin";
  std::ofstream(outside, std::ios::binary) << bytes;
  fs::create_symlink(outside, path);
  auto link = (*reg)->MapBlob("site-1", *sha);
  ASSERT_TRUE(absl::IsDataLoss(link.status())) << link.status();
  EXPECT_NE(link.status().message().find("is a symbolic link"), std::string::npos) << link.status();
  fs::remove(path);
  fs::remove(outside);
  EXPECT_TRUE(absl::IsDataLoss((*reg)->MapBlob("site-1", "../../etc/passwd").status()));
  EXPECT_EQ((*reg)->PutBlob("../x", bytes).status().code(), absl::StatusCode::kInvalidArgument);
}

// A blob damaged on disk is replaced when the same bytes are put again, not kept because its
// name and size match; a reader that mapped the damaged file keeps its own (old) inode.
TEST_F(RegistryTest, PutBlobRepairsADamagedBlob) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok());
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("s")).ok());
  std::string bytes(100000, '\0');
  for (size_t i = 0; i < bytes.size(); ++i) bytes[i] = static_cast<char>(i * 13 + 1);
  auto sha = (*reg)->PutBlob("site-1", bytes);
  ASSERT_TRUE(sha.ok()) << sha.status();
  const std::string path = root_ + "/sites/site-1/blobs/" + *sha + ".bin";
  auto expect_intact = [&] {
    auto blob = (*reg)->MapBlob("site-1", *sha);
    ASSERT_TRUE(blob.ok()) << blob.status();
    ASSERT_EQ((*blob)->size, bytes.size());
    EXPECT_EQ(std::memcmp((*blob)->data, bytes.data(), bytes.size()), 0);
  };

  // A flipped byte (the size still matches).
  {
    std::fstream f(path, std::ios::in | std::ios::out | std::ios::binary);
    f.seekp(777);
    f.put(static_cast<char>(bytes[777] ^ 0x01));
  }
  ASSERT_TRUE(absl::IsDataLoss((*reg)->MapBlob("site-1", *sha).status()));
  const auto inode_of = [&] {
    struct stat st;
    EXPECT_EQ(::stat(path.c_str(), &st), 0);
    return st.st_ino;
  };
  const ino_t damaged_inode = inode_of();
  auto repaired = (*reg)->PutBlob("site-1", bytes);
  ASSERT_TRUE(repaired.ok()) << repaired.status();
  EXPECT_EQ(*repaired, *sha);
  expect_intact();
  EXPECT_NE(inode_of(), damaged_inode);  // replaced by rename, not rewritten in place

  // A truncation.
  fs::resize_file(path, bytes.size() / 2);
  ASSERT_TRUE(absl::IsDataLoss((*reg)->MapBlob("site-1", *sha).status()));
  ASSERT_TRUE((*reg)->PutBlob("site-1", bytes).ok());
  expect_intact();

  // An intact blob is left alone (same inode), and no temp file is left behind.
  const ino_t intact_inode = inode_of();
  ASSERT_TRUE((*reg)->PutBlob("site-1", bytes).ok());
  EXPECT_EQ(inode_of(), intact_inode);
  for (const auto& e : fs::directory_iterator(root_ + "/sites/site-1/blobs")) {
    EXPECT_NE(e.path().filename().string().rfind(".tmp-", 0), 0u) << e.path();
  }
}

// A blob's file truncated under its mapping (by hand: the registry never does) would make reads
// past its new end raise SIGBUS and kill the server. They read zeros instead and mark the blob
// damaged, for the reader to discard what it read; a SIGBUS anywhere else still kills.
TEST_F(RegistryTest, ABlobTruncatedUnderItsMappingIsMarkedDamagedNotFatal) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok());
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("s")).ok());
  std::string bytes(5 * 65536, '\0');
  for (size_t i = 0; i < bytes.size(); ++i) bytes[i] = static_cast<char>(i * 7 + 3);
  auto sha = (*reg)->PutBlob("site-1", bytes);
  ASSERT_TRUE(sha.ok()) << sha.status();
  const std::string path = root_ + "/sites/site-1/blobs/" + *sha + ".bin";
  auto blob = (*reg)->MapBlob("site-1", *sha);
  ASSERT_TRUE(blob.ok()) << blob.status();
  auto other = (*reg)->MapBlob("site-1", *sha);  // a second mapping of the same file
  ASSERT_TRUE(other.ok()) << other.status();
  EXPECT_FALSE((*blob)->damaged());
  EXPECT_EQ((*blob)->path, path);

  fs::resize_file(path, 65536);
  const volatile uint8_t* data = (*blob)->data;
  EXPECT_EQ(data[100], static_cast<uint8_t>(bytes[100]));  // still in the file
  EXPECT_FALSE((*blob)->damaged());
  EXPECT_EQ(data[3 * 65536 + 5], 0);  // gone from the file: a zero page, no SIGBUS
  EXPECT_TRUE((*blob)->damaged());
  EXPECT_EQ(data[bytes.size() - 1], 0);
  EXPECT_FALSE((*other)->damaged());  // its own pages were not read
  EXPECT_EQ((*other)->data[4 * 65536], 0);
  EXPECT_TRUE((*other)->damaged());
  // Mapping the file again sees the truncation.
  EXPECT_TRUE(absl::IsDataLoss((*reg)->MapBlob("site-1", *sha).status()));
  blob->reset();
  other->reset();

  // A file truncated under a mapping that is not a blob's still ends the process with SIGBUS.
  EXPECT_EXIT(
      {
        const std::string plain = root_ + "/plain.bin";
        { std::ofstream(plain, std::ios::binary) << std::string(3 * 65536, 'x'); }
        const int fd = ::open(plain.c_str(), O_RDONLY);
        void* addr = ::mmap(nullptr, 3 * 65536, PROT_READ, MAP_SHARED, fd, 0);
        fs::resize_file(plain, 100);
        std::_Exit(static_cast<const volatile uint8_t*>(addr)[2 * 65536] == 0 ? 3 : 4);
      },
      testing::KilledBySignal(SIGBUS), "");
}

TEST_F(RegistryTest, FormatIsCheckedOnOpen) {
  EXPECT_TRUE(absl::IsFailedPrecondition(Registry::Open(root_, false).status()));
  ASSERT_TRUE(Registry::Open(root_, true).ok());
  ASSERT_TRUE(Registry::Open(root_, false).ok());
  std::ofstream(root_ + "/FORMAT") << "roadcalib-registry 99\n";
  auto r = Registry::Open(root_, true);
  EXPECT_TRUE(absl::IsFailedPrecondition(r.status()));
  EXPECT_NE(r.status().message().find("99"), std::string::npos);
}

// A new registry is made only in an empty directory: a --registry naming another directory with
// files in it is refused, and nothing is written there. A fresh volume's lost+found is no obstacle.
TEST_F(RegistryTest, ANewRegistryOnlyInAnEmptyDirectory) {
  const std::string other = root_ + "/var-lib";
  fs::create_directories(other + "/postgresql");
  std::ofstream(other + "/notes.txt") << "not a registry\n";
  auto r = Registry::Open(other, true);
  EXPECT_TRUE(absl::IsFailedPrecondition(r.status())) << r.status();
  EXPECT_EQ(r.status().message(),
            absl::StrCat("no registry at ", other,
                         ", and it is not empty (2 entries: notes.txt, postgresql): a new registry "
                         "is made only in an empty directory; name the registry's own directory, "
                         "or an empty or new one"));
  std::set<std::string> left;
  for (const auto& e : fs::directory_iterator(other)) left.insert(e.path().filename().string());
  EXPECT_EQ(left, (std::set<std::string>{"notes.txt", "postgresql"}));
  const std::string volume = root_ + "/volume";
  fs::create_directories(volume + "/lost+found");
  EXPECT_TRUE(Registry::Open(volume, true).ok());
  EXPECT_TRUE(Registry::Open(root_ + "/new/deeper", true).ok());
  EXPECT_TRUE(Registry::Open(volume, true).ok());  // a registry now: its own files are fine
  // A replica that read no FORMAT while the one beside it was finishing its registry lists that
  // replica's files: they are no obstacle either.
  const std::string raced = root_ + "/raced";
  fs::create_directories(raced + "/sites");
  std::ofstream(raced + "/.FORMAT.tmp-0123456789abcdef") << "roadcalib-registry 1\n";
  EXPECT_TRUE(Registry::Open(raced, true).ok());
}

// Writers in several processes never lose or overwrite a version.
TEST_F(RegistryTest, ConcurrentWritersGetUniqueVersions) {
  ASSERT_TRUE(Registry::Open(root_, true).ok());
  constexpr int kProcs = 4, kEach = 25;
  std::vector<pid_t> pids;
  for (int p = 0; p < kProcs; ++p) {
    pid_t pid = fork();
    ASSERT_GE(pid, 0);
    if (pid == 0) {
      auto reg = Registry::Open(root_, false);
      if (!reg.ok()) _exit(3);
      for (int i = 0; i < kEach; ++i) {
        v1::StoredArtifact a = SiteArtifact("p" + std::to_string(p) + "-" + std::to_string(i));
        if (!(*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", a).ok()) _exit(4);
      }
      _exit(0);
    }
    pids.push_back(pid);
  }
  for (pid_t pid : pids) {
    int st = 0;
    waitpid(pid, &st, 0);
    ASSERT_TRUE(WIFEXITED(st) && WEXITSTATUS(st) == 0);
  }
  auto reg = Registry::Open(root_, false);
  ASSERT_TRUE(reg.ok());
  auto versions = (*reg)->ListVersions("site-1", v1::ARTIFACT_KIND_SITE, "");
  ASSERT_TRUE(versions.ok());
  ASSERT_EQ(versions->size(), static_cast<size_t>(kProcs * kEach));
  std::set<std::string> names;
  for (uint64_t v : *versions) {
    auto a = (*reg)->Read("site-1", v1::ARTIFACT_KIND_SITE, "", v);
    ASSERT_TRUE(a.ok()) << a.status();
    names.insert(a->site().name());
  }
  EXPECT_EQ(names.size(), static_cast<size_t>(kProcs * kEach));  // every publish survived
  EXPECT_EQ(versions->back(), static_cast<uint64_t>(kProcs * kEach));
}

// A writer killed (SIGKILL) at random moments while it publishes: every listed version is
// complete and its checksum holds, nothing half-written is visible, and the newest version reads.
// Each writer says when its first version is out, and the kill comes at a random moment after
// that, so that the writers publish between kills however loaded the machine is.
TEST_F(RegistryTest, SurvivesWritersKilledMidPublish) {
  ASSERT_TRUE(Registry::Open(root_, true).ok());
  std::mt19937 rng(12345);
  uint64_t seen = 0;
  constexpr int kKills = 25;
  for (int k = 0; k < kKills; ++k) {
    int first_published[2];
    ASSERT_EQ(pipe(first_published), 0);
    pid_t pid = fork();
    ASSERT_GE(pid, 0);
    if (pid == 0) {
      close(first_published[0]);
      auto reg = Registry::Open(root_, false);
      if (!reg.ok()) _exit(3);
      // Large payloads so that a kill often lands inside a write.
      v1::StoredArtifact a = SiteArtifact(std::string(256 * 1024, 'x'));
      for (int i = 0;; ++i) {
        a.mutable_site()->set_name(std::to_string(i) + std::string(256 * 1024, 'x'));
        if (!(*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", a).ok()) _exit(4);
        if (i == 0) {
          const char byte = 1;
          if (write(first_published[1], &byte, 1) != 1) _exit(5);
          close(first_published[1]);
        }
      }
    }
    close(first_published[1]);
    char byte = 0;
    const ssize_t got = read(first_published[0], &byte, 1);
    close(first_published[0]);
    if (got != 1) {
      int st = 0;
      waitpid(pid, &st, 0);
      FAIL() << "the writer exited before its first publish: " << st;
    }
    std::this_thread::sleep_for(std::chrono::microseconds(rng() % 20000));
    ::kill(pid, SIGKILL);
    int st = 0;
    waitpid(pid, &st, 0);
    ASSERT_TRUE(WIFSIGNALED(st)) << "the writer stopped by itself: " << st;
    auto reg = Registry::Open(root_, false);
    ASSERT_TRUE(reg.ok()) << reg.status();
    auto versions = (*reg)->ListVersions("site-1", v1::ARTIFACT_KIND_SITE, "");
    ASSERT_TRUE(versions.ok());
    ASSERT_GE(versions->size(), seen);
    for (size_t i = 0; i < versions->size(); ++i) {
      ASSERT_EQ((*versions)[i], i + 1) << "versions are contiguous";
    }
    for (uint64_t v = seen + 1; v <= versions->size(); ++v) {
      auto a = (*reg)->Read("site-1", v1::ARTIFACT_KIND_SITE, "", v);
      ASSERT_TRUE(a.ok()) << "version " << v << ": " << a.status();
    }
    seen = versions->size();
  }
  EXPECT_GE(seen, static_cast<uint64_t>(kKills));  // each writer published before its kill
  std::printf("%d kills, %llu versions published, all complete\n", kKills,
              static_cast<unsigned long long>(seen));
}

void SetAge(const std::string& path, std::chrono::seconds age) {
  const timespec when{::time(nullptr) - age.count(), 0};
  const timespec times[2] = {when, when};
  ASSERT_EQ(::utimensat(AT_FDCWD, path.c_str(), times, 0), 0) << path;
}

std::string VersionPath(const std::string& root, const std::string& kind, const std::string& sensor,
                        int version) {
  char name[32];
  std::snprintf(name, sizeof(name), "v%020d.rca", version);
  return root + "/sites/site-1/" + kind + "/" + sensor + "/" + name;
}

v1::ArtifactRef Ref(v1::ArtifactKind kind, const std::string& sensor, uint64_t version) {
  v1::ArtifactRef r;
  r.set_kind(kind);
  r.set_sensor_id(sensor);
  r.set_version(version);
  return r;
}

// Five site configurations, four intrinsics, three road models and four mappers, each mapper
// naming its own pixel table; the current mapper (v4) was trained on intrinsics v2 and road v1.
TEST_F(RegistryTest, PruneKeepsTheNewestVersionsWhatTheyCameFromAndTheirTables) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok());
  for (int i = 1; i <= 5; ++i) {
    ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("s")).ok());
  }
  for (int i = 1; i <= 4; ++i) {
    v1::StoredArtifact a;
    a.mutable_intrinsics()->set_image_width_px(1000 + i);
    ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_INTRINSICS, "cam-1", a).ok());
  }
  for (int i = 1; i <= 3; ++i) {
    v1::StoredArtifact a;
    a.mutable_road_model()->set_cell_size_m(0.1 * i);
    ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_ROAD_MODEL, "lidar-1", a).ok());
  }
  std::vector<std::string> tables;
  for (int i = 1; i <= 4; ++i) {
    auto sha = (*reg)->PutBlob("site-1", std::string(1000 * i, static_cast<char>('a' + i)));
    ASSERT_TRUE(sha.ok()) << sha.status();
    tables.push_back(*sha);
    v1::StoredArtifact a;
    a.mutable_mapper()->set_pixel_table_sha256(*sha);
    if (i == 4) {
      *a.mutable_metadata()->add_derived_from() = Ref(v1::ARTIFACT_KIND_INTRINSICS, "cam-1", 2);
      *a.mutable_metadata()->add_derived_from() = Ref(v1::ARTIFACT_KIND_ROAD_MODEL, "lidar-1", 1);
    }
    ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_MAPPER, "cam-1", a).ok());
  }
  // A table no version names yet (a TrainMapper between PutBlob and Publish), and old ones.
  auto pending = (*reg)->PutBlob("site-1", "pending table");
  ASSERT_TRUE(pending.ok());
  const std::string blobs = root_ + "/sites/site-1/blobs/";
  for (const std::string& t : tables) SetAge(blobs + t + ".bin", std::chrono::hours(2));

  Registry::PruneOptions options;
  options.keep_versions = 2;
  options.dry_run = true;
  auto dry = (*reg)->PruneSite("site-1", options);
  ASSERT_TRUE(dry.ok()) << dry.status();
  const std::vector<v1::ArtifactRef> expected = {
      Ref(v1::ARTIFACT_KIND_SITE, "", 1),        Ref(v1::ARTIFACT_KIND_SITE, "", 2),
      Ref(v1::ARTIFACT_KIND_SITE, "", 3),        Ref(v1::ARTIFACT_KIND_INTRINSICS, "cam-1", 1),
      Ref(v1::ARTIFACT_KIND_MAPPER, "cam-1", 1), Ref(v1::ARTIFACT_KIND_MAPPER, "cam-1", 2)};
  auto names = [](const std::vector<v1::ArtifactRef>& refs) {
    std::vector<std::string> out;
    for (const v1::ArtifactRef& r : refs) {
      out.push_back(std::string(ArtifactKindName(r.kind())) + "/" + r.sensor_id() + "/v" +
                    std::to_string(r.version()));
    }
    return out;
  };
  EXPECT_EQ(names(dry->removed_versions), names(expected));
  EXPECT_EQ(dry->kept_versions, 2u + 3u + 3u + 2u);  // intrinsics v2 and road v1 are pinned
  EXPECT_EQ(std::set<std::string>(dry->removed_blobs.begin(), dry->removed_blobs.end()),
            (std::set<std::string>{tables[0], tables[1]}));
  EXPECT_GT(dry->freed_bytes, 3000u);
  EXPECT_TRUE(dry->blobs_kept_reason.empty());
  // A dry run removes nothing.
  EXPECT_TRUE(fs::exists(VersionPath(root_, "site", "_", 1)));
  EXPECT_TRUE(fs::exists(blobs + tables[0] + ".bin"));

  options.dry_run = false;
  auto pruned = (*reg)->PruneSite("site-1", options);
  ASSERT_TRUE(pruned.ok()) << pruned.status();
  EXPECT_EQ(names(pruned->removed_versions), names(expected));
  EXPECT_EQ(pruned->freed_bytes, dry->freed_bytes);
  EXPECT_TRUE(absl::IsNotFound((*reg)->Read("site-1", v1::ARTIFACT_KIND_SITE, "", 3).status()));
  EXPECT_TRUE((*reg)->Read("site-1", v1::ARTIFACT_KIND_INTRINSICS, "cam-1", 2).ok());
  EXPECT_TRUE((*reg)->Read("site-1", v1::ARTIFACT_KIND_ROAD_MODEL, "lidar-1", 1).ok());
  EXPECT_FALSE(fs::exists(blobs + tables[0] + ".bin"));
  EXPECT_FALSE(fs::exists(blobs + tables[1] + ".bin"));
  for (const std::string& t : {tables[2], tables[3], *pending}) {
    EXPECT_TRUE((*reg)->MapBlob("site-1", t).ok()) << t;
  }
  // The current versions stay current, and numbers go on growing.
  auto latest = (*reg)->LatestVersion("site-1", v1::ARTIFACT_KIND_SITE, "");
  ASSERT_TRUE(latest.ok());
  EXPECT_EQ(*latest, 5u);
  auto next = (*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("s"));
  ASSERT_TRUE(next.ok());
  EXPECT_EQ(next->ref().version(), 6u);
  // Pruning again removes only what the new version pushed out.
  auto again = (*reg)->PruneSite("site-1", options);
  ASSERT_TRUE(again.ok());
  EXPECT_EQ(names(again->removed_versions), names({Ref(v1::ARTIFACT_KIND_SITE, "", 4)}));
  EXPECT_TRUE(again->removed_blobs.empty());

  // Once the pending table is an hour old and still named by nothing, it goes; putting the same
  // bytes again (the step that wrote it, retried) renews it.
  SetAge(blobs + *pending + ".bin", std::chrono::hours(2));
  ASSERT_TRUE((*reg)->PutBlob("site-1", "pending table").ok());
  again = (*reg)->PruneSite("site-1", options);
  ASSERT_TRUE(again.ok());
  EXPECT_TRUE(again->removed_blobs.empty());
  SetAge(blobs + *pending + ".bin", std::chrono::hours(2));
  again = (*reg)->PruneSite("site-1", options);
  ASSERT_TRUE(again.ok());
  EXPECT_EQ(again->removed_blobs, std::vector<std::string>{*pending});

  // A writer whose table a prune took between its PutBlob and its publish puts it back.
  const std::string removed = blobs + tables[0] + ".bin";
  ASSERT_FALSE(fs::exists(removed));
  ASSERT_TRUE(
      (*reg)->EnsureBlob("site-1", tables[0], std::string(1000, static_cast<char>('a' + 1))).ok());
  EXPECT_TRUE((*reg)->MapBlob("site-1", tables[0]).ok());
  EXPECT_FALSE((*reg)->EnsureBlob("site-1", tables[1], "other bytes").ok());

  options.keep_versions = 0;
  EXPECT_EQ((*reg)->PruneSite("site-1", options).status().code(),
            absl::StatusCode::kInvalidArgument);
  options.keep_versions = 1;
  EXPECT_TRUE(absl::IsNotFound((*reg)->PruneSite("no-site", options).status()));
}

// Damaged versions stay and do not count, so the newest intact one stays too; while a kept
// mapper version cannot be read no table is removed (the one it names is unknown).
TEST_F(RegistryTest, PruneNeverTakesTheLastIntactVersion) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok());
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("s")).ok());
  // Mappers of `camera`, each naming a table of its own (`size` bytes of 'first' + i), aged past
  // PruneSite's hour; their tables' SHA-256s in version order.
  auto publish_mappers = [&](const std::string& camera, int count, size_t size, char first) {
    std::vector<std::string> shas;
    for (int i = 1; i <= count; ++i) {
      auto sha = (*reg)->PutBlob("site-1", std::string(size, static_cast<char>(first + i)));
      EXPECT_TRUE(sha.ok());
      if (!sha.ok()) break;
      shas.push_back(*sha);
      v1::StoredArtifact a;
      a.mutable_mapper()->set_pixel_table_sha256(*sha);
      EXPECT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_MAPPER, camera, a).ok());
      SetAge(root_ + "/sites/site-1/blobs/" + *sha + ".bin", std::chrono::hours(2));
    }
    return shas;
  };
  const std::vector<std::string> tables = publish_mappers("cam-1", 4, 100, 'a');
  ASSERT_EQ(tables.size(), 4u);
  FlipByteNearTheEnd(VersionPath(root_, "mapper", "cam-1", 4));
  FlipByteNearTheEnd(VersionPath(root_, "mapper", "cam-1", 3));
  Registry::PruneOptions options;
  options.keep_versions = 1;
  auto pruned = (*reg)->PruneSite("site-1", options);
  ASSERT_TRUE(pruned.ok()) << pruned.status();
  ASSERT_EQ(pruned->removed_versions.size(), 1u);
  EXPECT_EQ(pruned->removed_versions[0].version(), 1u);
  EXPECT_TRUE((*reg)->Read("site-1", v1::ARTIFACT_KIND_MAPPER, "cam-1", 2).ok());
  EXPECT_TRUE(pruned->removed_blobs.empty());
  EXPECT_NE(pruned->blobs_kept_reason.find("v00000000000000000004.rca"), std::string::npos)
      << pruned->blobs_kept_reason;
  for (const std::string& t : tables) {
    EXPECT_TRUE(fs::exists(root_ + "/sites/site-1/blobs/" + t + ".bin"));
  }

  // A mapper whose table is gone or damaged cannot locate: it does not count, so the version
  // before it (and its table) stays. Nor is a directory named like a version one.
  const std::vector<std::string> cam2 = publish_mappers("cam-2", 3, 200, 'k');
  ASSERT_EQ(cam2.size(), 3u);
  fs::remove(root_ + "/sites/site-1/blobs/" + cam2[2] + ".bin");
  FlipByteNearTheEnd(VersionPath(root_, "mapper", "cam-1", 4));  // mend cam-1's latest
  FlipByteNearTheEnd(VersionPath(root_, "mapper", "cam-1", 3));
  fs::create_directories(VersionPath(root_, "mapper", "cam-2", 9));
  auto listed = (*reg)->ListVersions("site-1", v1::ARTIFACT_KIND_MAPPER, "cam-2");
  ASSERT_TRUE(listed.ok());
  EXPECT_EQ(*listed, (std::vector<uint64_t>{1, 2, 3}));
  options.dry_run = true;
  auto planned = (*reg)->PruneSite("site-1", options);
  ASSERT_TRUE(planned.ok()) << planned.status();
  options.dry_run = false;
  pruned = (*reg)->PruneSite("site-1", options);
  ASSERT_TRUE(pruned.ok()) << pruned.status();
  auto refs = [](const Registry::PruneReport& r) {
    std::vector<std::string> out;
    for (const v1::ArtifactRef& ref : r.removed_versions) {
      out.push_back(ref.sensor_id() + "/v" + std::to_string(ref.version()));
    }
    return out;
  };
  // cam-1 keeps v4 alone; cam-2 keeps v3 (no table) and v2; v1 goes with its table.
  EXPECT_EQ(refs(*pruned), (std::vector<std::string>{"cam-1/v2", "cam-1/v3", "cam-2/v1"}));
  EXPECT_EQ(refs(*planned), refs(*pruned));
  EXPECT_EQ(std::set<std::string>(pruned->removed_blobs.begin(), pruned->removed_blobs.end()),
            (std::set<std::string>{tables[0], tables[1], tables[2], cam2[0]}));
  EXPECT_EQ(pruned->removed_blobs.size(), planned->removed_blobs.size());
  EXPECT_TRUE((*reg)->MapBlob("site-1", cam2[1]).ok());
  EXPECT_TRUE(fs::is_directory(VersionPath(root_, "mapper", "cam-2", 9)));  // not the registry's
  EXPECT_EQ(pruned->kept_versions, 1u + 1u + 2u);  // site, cam-1 v4, cam-2 v2 and v3

  // A sensor directory an operator replaced by a link to somewhere else: nothing in it goes.
  for (int i = 0; i < 2; ++i) {
    v1::StoredArtifact a;
    a.mutable_intrinsics()->set_image_width_px(640 + i);
    ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_INTRINSICS, "cam-9", a).ok());
  }
  const std::string cam9 = root_ + "/sites/site-1/intrinsics/cam-9";
  fs::rename(cam9, root_ + "/elsewhere");
  fs::create_directory_symlink(root_ + "/elsewhere", cam9);
  pruned = (*reg)->PruneSite("site-1", options);
  ASSERT_TRUE(pruned.ok()) << pruned.status();
  EXPECT_TRUE(pruned->removed_versions.empty()) << refs(*pruned)[0];
  EXPECT_TRUE(fs::exists(root_ + "/elsewhere/v00000000000000000001.rca"));
}

TEST_F(RegistryTest, PurgeTrashRemovesOnlyOldEntriesOfTheSitesItMay) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok());
  for (const char* site : {"site-1", "site-2"}) {
    v1::StoredArtifact a;
    a.mutable_site()->set_site_id(site);
    ASSERT_TRUE((*reg)->Publish(site, v1::ARTIFACT_KIND_SITE, "", a).ok());
    ASSERT_TRUE((*reg)->DeleteSite(site).ok());
  }
  // An old entry, an unfinished purge of another, and what is not DeleteSite's.
  const std::string trash = root_ + "/trash/";
  for (const std::string& d :
       {std::string("site-3.20200101T000000.000000Z.0123abcd"),
        std::string(".purging-site-4.20200102T000000.500000Z.89abcdef"),
        std::string(".purging-site-6.20200102T000000.500000Z.89abcdef"), std::string("notes"),
        std::string("site-5.yesterday.0123abcd"), std::string("site-7.20200101T000000Z.0123abcd"),
        std::string("site-8.20200101T000000.000000Z.0123ABCD")}) {
    fs::create_directories(trash + d + "/site");
    std::ofstream(trash + d + "/site/file") << std::string(500, 'x');
  }
  // Nested deeper than a site's history: put there by hand, not DeleteSite's.
  const std::string deep = "site-10.20200101T000000.000000Z.0123abcd";
  fs::create_directories(trash + deep + "/a/b/c/d/e/f/g/h/i/j/k");
  // site-4's purge was cut short an hour ago; site-6's is another replica's, running now.
  SetAge(trash + ".purging-site-4.20200102T000000.500000Z.89abcdef", std::chrono::hours(2));
  // Named like DeleteSite's entries, but a file and a link.
  std::ofstream(trash + "site-9.20200101T000000.000000Z.0123abcd") << "a note";
  fs::create_directories(root_ + "/elsewhere");
  std::ofstream(root_ + "/elsewhere/keep") << "x";
  fs::create_directory_symlink(root_ + "/elsewhere",
                               trash + "site-9.20200102T000000.000000Z.0123abcd");
  auto all = [](const std::string&) { return true; };
  auto dry = (*reg)->PurgeTrash(absl::Now() - absl::Hours(1), all, true);
  ASSERT_TRUE(dry.ok()) << dry.status();
  ASSERT_EQ(dry->removed.size(), 2u);
  EXPECT_EQ(dry->removed[0].site_id, "site-4");
  EXPECT_EQ(dry->removed[1].name, "site-3.20200101T000000.000000Z.0123abcd");
  EXPECT_EQ(dry->removed[1].deleted_at,
            absl::FromCivil(absl::CivilSecond(2020, 1, 1, 0, 0, 0), absl::UTCTimeZone()));
  EXPECT_EQ(dry->freed_bytes, 1000u);
  EXPECT_EQ(dry->kept.size(), 2u);  // site-1 and site-2, deleted just now
  EXPECT_TRUE(fs::exists(trash + "site-3.20200101T000000.000000Z.0123abcd"));

  auto purged = (*reg)->PurgeTrash(absl::Now() - absl::Hours(1), all, false);
  ASSERT_TRUE(purged.ok()) << purged.status();
  EXPECT_EQ(purged->removed.size(), 2u);
  EXPECT_FALSE(fs::exists(trash + "site-3.20200101T000000.000000Z.0123abcd"));
  EXPECT_FALSE(fs::exists(trash + ".purging-site-4.20200102T000000.500000Z.89abcdef"));
  for (const char* untouched :
       {".purging-site-6.20200102T000000.500000Z.89abcdef", "notes/site/file",
        "site-5.yesterday.0123abcd", "site-7.20200101T000000Z.0123abcd",
        "site-8.20200101T000000.000000Z.0123ABCD", "site-9.20200101T000000.000000Z.0123abcd",
        "site-9.20200102T000000.000000Z.0123abcd",
        "site-10.20200101T000000.000000Z.0123abcd/a/b/c/d/e/f/g/h/i/j/k"}) {
    EXPECT_TRUE(fs::exists(trash + untouched)) << untouched;
  }
  EXPECT_TRUE((*reg)->ListTrash(all)->size() == 2u);  // site-1 and site-2, not the deep one
  EXPECT_TRUE(fs::exists(root_ + "/elsewhere/keep"));

  // Only the sites it may: site-2's entry stays, unlisted.
  auto only_1 = (*reg)->PurgeTrash(
      absl::Now() + absl::Seconds(1), [](const std::string& s) { return s == "site-1"; }, false);
  ASSERT_TRUE(only_1.ok()) << only_1.status();
  ASSERT_EQ(only_1->removed.size(), 1u);
  EXPECT_EQ(only_1->removed[0].site_id, "site-1");
  EXPECT_TRUE(only_1->kept.empty());
  EXPECT_FALSE(fs::exists(trash + only_1->removed[0].name));
  size_t left = 0;
  for (const auto& e : fs::directory_iterator(trash))
    left += absl::StartsWith(e.path().filename().string(), "site-2.");
  EXPECT_EQ(left, 1u);
}

// DeleteSite's undo: back under its id with its history; never over a site created since.
TEST_F(RegistryTest, UndeleteSitePutsADeletedSiteBackButNeverOverAnother) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok());
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("first")).ok());
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("second")).ok());
  auto first = (*reg)->DeleteSite("site-1");
  ASSERT_TRUE(first.ok());
  ASSERT_TRUE((*reg)->Publish("site-1", v1::ARTIFACT_KIND_SITE, "", SiteArtifact("other")).ok());
  auto taken = (*reg)->UndeleteSite(*first);
  EXPECT_EQ(taken.status().code(), absl::StatusCode::kAlreadyExists) << taken.status();
  auto other = (*reg)->DeleteSite("site-1");
  ASSERT_TRUE(other.ok());
  auto all = [](const std::string&) { return true; };
  auto listed = (*reg)->ListTrash(all);
  ASSERT_TRUE(listed.ok()) << listed.status();
  ASSERT_EQ(listed->size(), 2u);
  EXPECT_EQ((*listed)[0].name, *other);  // newest first
  EXPECT_EQ((*listed)[1].name, *first);
  EXPECT_GT((*listed)[1].bytes, 0u);
  EXPECT_TRUE((*reg)->ListTrash([](const std::string& s) { return s == "site-2"; })->empty());

  auto back = (*reg)->UndeleteSite(*first);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(*back, "site-1");
  auto latest = (*reg)->ReadLatest("site-1", v1::ARTIFACT_KIND_SITE, "");
  ASSERT_TRUE(latest.ok()) << latest.status();
  EXPECT_EQ(latest->site().name(), "second");
  EXPECT_EQ((*reg)->ListVersions("site-1", v1::ARTIFACT_KIND_SITE, "")->size(), 2u);
  EXPECT_EQ((*reg)->ListTrash(all)->size(), 1u);

  EXPECT_TRUE(absl::IsNotFound((*reg)->UndeleteSite(*first).status()));
  for (const std::string& bad : {std::string("../sites/site-1"), std::string("site-1"),
                                 std::string("notes"), std::string("")}) {
    EXPECT_EQ((*reg)->UndeleteSite(bad).status().code(), absl::StatusCode::kInvalidArgument) << bad;
  }
  // A site renamed by hand in the trash is not put back as another.
  auto renamed = (*reg)->DeleteSite("site-1");
  ASSERT_TRUE(renamed.ok());
  const std::string as_other = "site-4" + renamed->substr(renamed->find('.'));
  fs::rename(root_ + "/trash/" + *renamed, root_ + "/trash/" + as_other);
  auto wrong = (*reg)->UndeleteSite(as_other);
  EXPECT_EQ(wrong.status().code(), absl::StatusCode::kFailedPrecondition) << wrong.status();
  EXPECT_NE(wrong.status().message().find("holds site 'site-1'"), std::string::npos)
      << wrong.status();
  EXPECT_FALSE(fs::exists(root_ + "/sites/site-4"));
  const std::string empty = "site-3.20200101T000000.000000Z.0123abcd";
  fs::create_directories(root_ + "/trash/" + empty + "/intrinsics");
  EXPECT_EQ((*reg)->UndeleteSite(empty).status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_FALSE(fs::exists(root_ + "/sites/site-3"));
}

TEST_F(RegistryTest, ListSitesPagesInOrder) {
  auto reg = Registry::Open(root_, true);
  ASSERT_TRUE(reg.ok());
  for (const char* s : {"c-site", "a-site", "b-site"}) {
    v1::StoredArtifact a;
    a.mutable_site()->set_site_id(s);
    ASSERT_TRUE((*reg)->Publish(s, v1::ARTIFACT_KIND_SITE, "", a).ok());
  }
  auto first = (*reg)->ListSites("", 2);
  ASSERT_TRUE(first.ok());
  EXPECT_EQ(*first, (std::vector<std::string>{"a-site", "b-site"}));
  auto rest = (*reg)->ListSites("b-site", 2);
  ASSERT_TRUE(rest.ok());
  EXPECT_EQ(*rest, (std::vector<std::string>{"c-site"}));
}

}  // namespace
}  // namespace roadcalib::server
