// BundleDigest, the key by which `roadcalib batch` skips a site already calibrated from the same
// inputs: checked against coreutils' sha256sum of the byte stream it is defined over, so that
// digests recorded before an option existed stay valid while the option is unset, and every
// option that changes the result changes the digest.
#include "client/batch.h"

#include <stdio.h>

#include <filesystem>
#include <fstream>
#include <set>
#include <sstream>
#include <string>

#include "absl/strings/str_cat.h"
#include "gtest/gtest.h"

namespace roadcalib::client {
namespace {

namespace fs = std::filesystem;

std::string Sha256sum(const fs::path& file) {
  FILE* p = popen(("sha256sum '" + file.string() + "'").c_str(), "r");
  if (p == nullptr) return "";
  char hex[65] = {};
  const size_t n = fread(hex, 1, 64, p);
  pclose(p);
  return std::string(hex, n);
}

TEST(BundleDigestTest, DefaultsKeepTheOldStreamAndEveryOptionCounts) {
  char tmpl[] = "/tmp/rc_batch_test_XXXXXX";
  const fs::path dir = mkdtemp(tmpl);
  std::ofstream(dir / "site.yaml") << "format: 1\nsite_id: s\n";
  fs::create_directories(dir / "lidars/lidar-1");
  std::ofstream(dir / "lidars/lidar-1/scan.pcd") << "not a real scan";

  // The stream: the options' line, then each file's path relative to the bundle and its bytes,
  // in path order.
  const fs::path stream = dir.string() + ".stream";
  std::ofstream(stream) << "mode=0;mapper=0;pnp=0\n"
                        << "lidars/lidar-1/scan.pcd\nnot a real scan"
                        << "site.yaml\nformat: 1\nsite_id: s\n";
  const std::string expected = Sha256sum(stream);
  ASSERT_EQ(expected.size(), 64u);
  absl::StatusOr<std::string> plain = BundleDigest(dir.string(), CalibrateOptions());
  ASSERT_TRUE(plain.ok()) << plain.status();
  EXPECT_EQ(*plain, expected);

  std::set<std::string> digests = {*plain};
  auto with = [&](auto edit) {
    CalibrateOptions o;
    edit(&o);
    absl::StatusOr<std::string> d = BundleDigest(dir.string(), o);
    EXPECT_TRUE(d.ok()) << d.status();
    return d.ok() ? *d : std::string();
  };
  for (const std::string& d :
       {with([](CalibrateOptions* o) { o->mode = v1::MODE_PAPER; }),
        with([](CalibrateOptions* o) { o->mapper = v1::MAPPER_METHOD_DECISION_TREE; }),
        with([](CalibrateOptions* o) { o->quadric_patches = true; }),
        with([](CalibrateOptions* o) { o->disable_ring_interpolation = true; }),
        with([](CalibrateOptions* o) { o->fit_sampling_seed = 3; }),
        with([](CalibrateOptions* o) { o->disable_minor_levels = true; })}) {
    EXPECT_TRUE(digests.insert(d).second) << "an option left the digest unchanged";
  }
  EXPECT_EQ(with([](CalibrateOptions* o) { o->fit_sampling_seed = 0; }), *plain);

  std::ofstream(dir / "site.yaml", std::ios::app) << "# edited\n";
  absl::StatusOr<std::string> edited = BundleDigest(dir.string(), CalibrateOptions());
  ASSERT_TRUE(edited.ok());
  EXPECT_NE(*edited, *plain);
  fs::remove_all(dir);
  fs::remove(stream);
}

// A directory of bundles lists every subdirectory but hidden ones: one without site.yaml (a
// misnamed site.yml) fails in the report instead of never being calibrated unseen. A list file's
// comments may follow a path. No server: every site fails, with the reason, and a report exists.
TEST(RunBatchTest, ListsWhatItCannotRunAndReportsAnUnreachableServer) {
  char tmpl[] = "/tmp/rc_batch_list_XXXXXX";
  const fs::path dir = mkdtemp(tmpl);
  for (const char* sub : {"good", "typo", ".git", "archive", "half/lidars"}) {
    fs::create_directories(dir / sub);
  }
  std::ofstream(dir / "good/site.yaml") << "format: 1\nsite_id: good\n";
  std::ofstream(dir / "typo/site.yml") << "format: 1\nsite_id: typo\n";
  std::ofstream(dir / "archive/notes.txt") << "last year's bundles\n";
  std::vector<std::string> not_bundles;
  absl::StatusOr<std::vector<std::string>> listed = ListBundles(dir.string(), &not_bundles);
  ASSERT_TRUE(listed.ok()) << listed.status();
  EXPECT_EQ(*listed, (std::vector<std::string>{(dir / "good").string(), (dir / "half").string(),
                                               (dir / "typo").string()}));
  EXPECT_EQ(not_bundles, std::vector<std::string>{(dir / "archive").string()});
  fs::remove_all(dir / "half");

  std::ofstream(dir / "list.txt") << "# the north corner\n"
                                  << "good   # calibrated weekly\n"
                                  << "\n"
                                  << "typo#1\n";
  listed = ListBundles((dir / "list.txt").string());
  ASSERT_TRUE(listed.ok()) << listed.status();
  EXPECT_EQ(*listed,
            (std::vector<std::string>{(dir / "good").string(), (dir / "typo#1").string()}));

  // A link to a bundle that was moved away fails in the report, as does a site.yaml that is a
  // directory; with no server, each says its own fault and the good bundle the server's.
  fs::create_directory_symlink("/nonexistent/moved-away", dir / "gone");
  fs::create_directories(dir / "dirsite/site.yaml");
  BatchOptions o;
  o.server = "127.0.0.1:1";
  o.bundles = dir.string();
  o.progress = false;
  std::ostringstream progress;
  absl::StatusOr<std::vector<BatchSite>> sites = RunBatch(o, progress);
  ASSERT_TRUE(sites.ok()) << sites.status();
  ASSERT_EQ(sites->size(), 4u);
  for (const BatchSite& site : *sites) EXPECT_EQ(site.status, "failed");
  EXPECT_EQ((*sites)[0].reason, absl::StrCat("INVALID_ARGUMENT: ", (dir / "dirsite").string(),
                                             "/site.yaml: is a directory, not a file"));
  EXPECT_EQ((*sites)[1].reason,
            absl::StrCat("NOT_FOUND: ", (dir / "gone").string(),
                         ": a link to '/nonexistent/moved-away', which is not a directory"));
  EXPECT_EQ((*sites)[2].site_id, "good");
  EXPECT_NE((*sites)[2].reason.find("UNAVAILABLE: cannot reach 127.0.0.1:1"), std::string::npos)
      << (*sites)[2].reason;
  EXPECT_EQ((*sites)[3].reason,
            absl::StrCat("NOT_FOUND: ", (dir / "typo").string(), "/site.yaml: no such file"));
  const std::string json = BatchReportJson(*sites);
  EXPECT_NE(json.find("\"failed\":4"), std::string::npos) << json;
  const std::string table = FormatBatchTable(*sites);
  EXPECT_NE(table.find("typo"), std::string::npos) << table;
  // The bundle column names each below the common parent (the reasons may name whole paths).
  EXPECT_EQ(table.find((dir / "good").string()), std::string::npos) << table;
  EXPECT_NE(table.find(" good "), std::string::npos) << table;
  // A site that calibrated with warnings shows the first in the table, all in the report.
  BatchSite warned;
  warned.bundle = (dir / "good").string();
  warned.site_id = "good";
  warned.status = "ok";
  warned.warnings = {"cameras/cam-9: not read, site.yaml lists no such camera", "Queries: x"};
  EXPECT_NE(FormatBatchTable({warned}).find(
                "2 warning(s): cameras/cam-9: not read, site.yaml lists no such camera"),
            std::string::npos)
      << FormatBatchTable({warned});
  EXPECT_NE(BatchReportJson({warned}).find(
                "\"warnings\":[\"cameras/cam-9: not read, site.yaml lists no such camera\","
                "\"Queries: x\"]"),
            std::string::npos)
      << BatchReportJson({warned});
  EXPECT_NE(progress.str().find("skipped " + (dir / "archive").string() + ": not a bundle"),
            std::string::npos)
      << progress.str();
  fs::remove_all(dir);
}

}  // namespace
}  // namespace roadcalib::client
