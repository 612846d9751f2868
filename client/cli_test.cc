#include "client/cli.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <sstream>
#include <string>
#include <vector>

#include "absl/strings/str_split.h"
#include "client/csv.h"
#include "gtest/gtest.h"

namespace roadcalib::client {
namespace {

std::vector<std::string> Fields(const std::string& line) { return absl::StrSplit(line, ','); }

// The locate CSV: the bundle spec's columns first, then the range, the flag, the bound and the
// covariance. A bound of 0 on the wire means "not estimated" (learned mappers) and is written as
// an empty field, never as a zero error a tracker would trust.
TEST(FormatLocateCsvTest, BoundIsEmptyWhereNotEstimated) {
  std::vector<LocatedRow> rows(4);
  for (size_t i = 0; i < rows.size(); ++i) {
    rows[i].query = {"q" + std::to_string(i), 10.0 + i, 20.0};
    v1::Location& l = rows[i].location;
    l.set_status(v1::LOCATION_STATUS_OK);
    l.mutable_wgs84()->set_lat_deg(48.1);
    l.mutable_wgs84()->set_lon_deg(11.6);
    l.mutable_wgs84()->set_alt_m(520);
    l.set_range_m(30);
  }
  rows[0].location.set_horizontal_error_95_m(0.25);
  v1::HorizontalCovariance* c = rows[0].location.mutable_horizontal_covariance_enu();
  c->set_east_east_m2(0.01);
  c->set_east_north_m2(-0.002);
  c->set_north_north_m2(0.004);
  rows[1].location.set_horizontal_error_95_m(0);  // a learned mapper's answer
  rows[2].location.set_horizontal_error_95_m(std::numeric_limits<double>::infinity());
  rows[3].location.set_status(v1::LOCATION_STATUS_OFF_ROAD);

  const std::vector<std::string> lines = absl::StrSplit(FormatLocateCsv(rows), '\n');
  ASSERT_EQ(lines.size(), 6u);  // header, four rows, the empty string after the last newline
  const std::vector<std::string> header = Fields(lines[0]);
  const size_t bound = 12;
  ASSERT_EQ(header[bound], "horizontal_error_95_m");
  for (int r = 1; r <= 4; ++r) ASSERT_EQ(Fields(lines[r]).size(), header.size()) << lines[r];
  EXPECT_EQ(Fields(lines[1])[bound], "0.250");
  EXPECT_EQ(Fields(lines[1])[bound + 1], "0.01");
  EXPECT_EQ(Fields(lines[1])[bound + 2], "-0.002");
  EXPECT_EQ(Fields(lines[2])[9], "ok");
  EXPECT_EQ(Fields(lines[2])[bound], "");
  EXPECT_EQ(Fields(lines[2])[bound + 1], "");
  EXPECT_EQ(Fields(lines[3])[bound], "inf");
  EXPECT_EQ(Fields(lines[4])[9], "off_road");
  EXPECT_EQ(Fields(lines[4])[bound], "");
}

// The pixel columns echo the query exactly (the shortest text that reads back as the same
// double), so that a caller can join answers to queries on u, v; a pixel far outside any image
// (1e300, a unit mix-up) keeps a short field instead of 300 digits.
TEST(FormatLocateCsvTest, PixelsEchoTheQueryExactlyAndShort) {
  std::vector<LocatedRow> rows(3);
  rows[0].query = {"a", 1e300, -2.5e12};
  rows[1].query = {"b", 1919.25, 999999999.0};
  rows[2].query = {"c", 982.082415, 0.1 + 0.2};
  for (LocatedRow& r : rows) r.location.set_status(v1::LOCATION_STATUS_OUTSIDE_IMAGE);
  const std::vector<std::string> lines = absl::StrSplit(FormatLocateCsv(rows), '\n');
  ASSERT_EQ(lines.size(), 5u);
  EXPECT_EQ(Fields(lines[1])[1], "1e+300");
  EXPECT_EQ(Fields(lines[1])[2], "-2.5e+12");
  EXPECT_EQ(Fields(lines[2])[1], "1919.25");
  EXPECT_EQ(Fields(lines[2])[2], "999999999");
  EXPECT_EQ(Fields(lines[3])[1], "982.082415");
  EXPECT_EQ(std::stod(Fields(lines[3])[2]), 0.1 + 0.2);
  EXPECT_EQ(Fields(lines[1])[9], "outside_image");
}

// show's table: every column as wide as its longest entry, so that a 13-character sensor id
// (center_camera) or a long version number does not push a row's later columns out of line.
TEST(FormatSiteTest, ColumnsFitTheirLongestEntry) {
  v1::GetSiteResponse site;
  site.mutable_site()->set_site_id("s");
  auto add = [&](v1::ArtifactKind kind, const std::string& sensor, uint64_t version,
                 uint64_t count) {
    v1::CurrentArtifact* a = site.add_artifacts();
    a->mutable_metadata()->mutable_ref()->set_kind(kind);
    a->mutable_metadata()->mutable_ref()->set_sensor_id(sensor);
    a->mutable_metadata()->mutable_ref()->set_version(version);
    (*a->mutable_metadata()->mutable_metrics())["m"] = 1;
    a->set_version_count(count);
    return a;
  };
  add(v1::ARTIFACT_KIND_SITE, "", 3, 3);
  add(v1::ARTIFACT_KIND_INTRINSICS, "center_camera", 12, 12);
  add(v1::ARTIFACT_KIND_GEOREFERENCE, "lidar-1", 1, 1);
  add(v1::ARTIFACT_KIND_MAPPER, "center_camera", 1234567890, 1234567890)->set_stale(true);
  v1::DamagedVersion* d = site.add_damaged_artifacts();
  d->mutable_ref()->set_kind(v1::ARTIFACT_KIND_EXTRINSICS);
  d->mutable_ref()->set_sensor_id("a_camera_with_a_long_name");
  d->mutable_ref()->set_version(2);
  d->set_error("bad");

  const std::vector<std::string> lines = absl::StrSplit(FormatSite(site), '\n');
  size_t header = 0;
  while (header < lines.size() && lines[header].find("artifact") == std::string::npos) ++header;
  ASSERT_LT(header, lines.size());
  const std::string& h = lines[header];
  // Left-aligned columns start, right-aligned ones end, where their header does.
  const size_t sensor = h.find("sensor"), current_end = h.find("current") + 7,
               count_end = h.find("versions") + 8, metrics = h.find("metrics");
  int rows = 0, damaged = 0;
  for (size_t i = header + 1; i < lines.size(); ++i) {
    const std::string& l = lines[i];
    if (l.empty()) continue;
    if (l.find("STALE") != std::string::npos) {
      EXPECT_EQ(l.find("STALE"), sensor) << l;
      continue;
    }
    const std::vector<std::string> f = absl::StrSplit(l, ' ', absl::SkipEmpty());
    ASSERT_GE(f.size(), 4u) << l;
    EXPECT_EQ(l.find(" " + f[1] + " "), sensor - 1) << l;
    EXPECT_EQ(l.find(" " + f[2] + " ") + 1 + f[2].size(), current_end) << l;
    if (f[3] == "DAMAGED:") {
      ++damaged;
      continue;
    }
    ++rows;
    EXPECT_EQ(l.find(" " + f[3] + " ") + 1 + f[3].size(), count_end) << l;
    EXPECT_EQ(l.find("m=1"), metrics) << l;
  }
  EXPECT_EQ(rows, 4);
  EXPECT_EQ(damaged, 1);
}

// A camera that lacks what locating needs says what, beside its LiDAR; a ready one says nothing.
TEST(FormatSiteTest, ACameraSaysWhatItStillNeedsToLocate) {
  v1::GetSiteResponse site;
  site.mutable_site()->set_site_id("s");
  for (const char* cam : {"cam-1", "cam-2"}) {
    v1::CameraConfig* c = site.mutable_site()->add_cameras();
    c->set_id(cam);
    c->set_lidar_id("lidar-1");
  }
  auto add = [&](v1::ArtifactKind kind, const std::string& sensor) {
    v1::CurrentArtifact* a = site.add_artifacts();
    a->mutable_metadata()->mutable_ref()->set_kind(kind);
    a->mutable_metadata()->mutable_ref()->set_sensor_id(sensor);
    a->mutable_metadata()->mutable_ref()->set_version(1);
  };
  for (v1::ArtifactKind kind :
       {v1::ARTIFACT_KIND_INTRINSICS, v1::ARTIFACT_KIND_EXTRINSICS, v1::ARTIFACT_KIND_MAPPER}) {
    add(kind, "cam-1");
  }
  add(v1::ARTIFACT_KIND_INTRINSICS, "cam-2");
  std::string text = FormatSite(site);
  EXPECT_NE(text.find("  camera cam-1 -> lidar lidar-1 (to locate it still needs: georeference of "
                      "lidar-1)\n"),
            std::string::npos)
      << text;
  EXPECT_NE(text.find("  camera cam-2 -> lidar lidar-1 (to locate it still needs: extrinsics, "
                      "mapper, georeference of lidar-1)\n"),
            std::string::npos)
      << text;
  add(v1::ARTIFACT_KIND_GEOREFERENCE, "lidar-1");
  text = FormatSite(site);
  EXPECT_NE(text.find("  camera cam-1 -> lidar lidar-1\n"), std::string::npos) << text;
}

// What mends a damaged artifact: a pixel table is written afresh by training again; restoring the
// same mapper version would name the same damaged table.
TEST(FormatSiteTest, ADamagedPixelTableSaysToTrainAgain) {
  v1::GetSiteResponse site;
  for (const char* error :
       {"pixel table: blob x.bin does not match its checksum", "bad envelope"}) {
    v1::DamagedVersion* d = site.add_damaged_artifacts();
    d->mutable_ref()->set_kind(v1::ARTIFACT_KIND_MAPPER);
    d->mutable_ref()->set_sensor_id("cam-1");
    d->mutable_ref()->set_version(1);
    d->set_error(error);
  }
  const std::string text = FormatSite(site);
  EXPECT_NE(text.find("does not match its checksum (run TrainMapper again"), std::string::npos)
      << text;
  EXPECT_NE(text.find("bad envelope (restore an intact version)"), std::string::npos) << text;
}

struct CliResult {
  int exit_code;
  std::string out, err;
};
CliResult RunRoadcalib(std::vector<std::string> args) {
  args.insert(args.begin(), "roadcalib");
  std::vector<char*> argv;
  for (std::string& a : args) argv.push_back(a.data());
  std::ostringstream out, err;
  const int code = RunCli(static_cast<int>(argv.size()), argv.data(), out, err);
  return {code, out.str(), err.str()};
}

// Every error line names the status code after the command, so that a script can tell a missing
// input from a refused one; usage errors exit 2, the others 1.
TEST(RunCliTest, ErrorsNameTheirStatusCode) {
  CliResult missing =
      RunRoadcalib({"locate", "--server", "127.0.0.1:1", "--camera", "c", "--pixels", "p"});
  EXPECT_EQ(missing.exit_code, 2);
  // A flag's error is a usage error: the command's usage follows, as for an unknown flag.
  EXPECT_EQ(missing.err.rfind("roadcalib locate: INVALID_ARGUMENT: --site is required\n"
                              "roadcalib locate --server",
                              0),
            0u)
      << missing.err;
  CliResult sensorless = RunRoadcalib(
      {"restore", "--server", "127.0.0.1:1", "--site", "s", "--kind", "mapper", "--version", "1"});
  EXPECT_EQ(sensorless.exit_code, 2);
  EXPECT_NE(sensorless.err.find("--sensor is required for --kind mapper"), std::string::npos)
      << sensorless.err;
  // What the flags alone decide is decided before connecting (no server listens on port 1).
  for (const auto& [args, error] : std::vector<std::pair<std::vector<std::string>, std::string>>{
           {{"delete", "--server", "127.0.0.1:1", "--site", "a", "--confirm", "b"},
            "--confirm: 'b' is not the --site 'a'"},
           {{"versions", "--server", "127.0.0.1:1", "--site", "a", "--kind", "lens"},
            "--kind: 'lens' is not one of site"},
           {{"prune", "--server", "127.0.0.1:1", "--keep_versions", "abc"},
            "--keep_versions: 'abc' is not a count"},
           {{"prune", "--server", "127.0.0.1:1"}, "say what to prune"},
           {{"health", "--server", "127.0.0.1:1", "--timeout_s", "0"},
            "--timeout_s: '0' is not seconds"},
           {{"import", "--server", "127.0.0.1:1", "--site", "a", "--camera", "c", "--format",
             "matlab", "--in", "x.yaml"},
            "--format: unknown calibration format \"matlab\""},
           {{"export", "--server", "127.0.0.1:1", "--site", "a", "--camera", "c", "--format",
             "matlab", "--out", "d"},
            "--format: unknown calibration format \"matlab\""}}) {
    CliResult r = RunRoadcalib(args);
    EXPECT_EQ(r.exit_code, 2) << args[0];
    EXPECT_NE(r.err.find(error), std::string::npos) << r.err;
    EXPECT_NE(r.err.find("roadcalib " + args[0] + " --server"), std::string::npos) << r.err;
  }
  // import reads its files before connecting too: the file's fault, not an unreachable server.
  CliResult unread = RunRoadcalib({"import", "--server", "127.0.0.1:1", "--site", "a", "--camera",
                                   "c", "--format", "opencv", "--in", "/nonexistent/c.yaml"});
  EXPECT_EQ(unread.exit_code, 1);
  EXPECT_NE(unread.err.find("roadcalib import: NOT_FOUND: "), std::string::npos) << unread.err;
  EXPECT_NE(unread.err.find("/nonexistent/c.yaml"), std::string::npos) << unread.err;
  CliResult unknown = RunRoadcalib({"show", "--nosuch", "1"});
  EXPECT_EQ(unknown.exit_code, 2);
  EXPECT_EQ(
      unknown.err.rfind("roadcalib show: INVALID_ARGUMENT: unknown flag --nosuch for show\n", 0),
      0u)
      << unknown.err;
  CliResult absent =
      RunRoadcalib({"compare", "--answers", "/nonexistent/a.csv", "--truth", "/nonexistent/t.csv"});
  EXPECT_EQ(absent.exit_code, 1);
  EXPECT_EQ(absent.err, "roadcalib compare: NOT_FOUND: /nonexistent/a.csv: no such file\n");
  // A malformed --deadline_s is a usage error naming the flag, before any connection is tried.
  for (const char* bad : {"abc", "0", "-5", "nan", "1e9"}) {
    CliResult deadline = RunRoadcalib({"locate", "--server", "127.0.0.1:1", "--site", "s",
                                       "--camera", "c", "--pixels", "p", "--deadline_s", bad});
    EXPECT_EQ(deadline.exit_code, 2) << bad;
    EXPECT_EQ(deadline.err.rfind(absl::StrCat("roadcalib locate: INVALID_ARGUMENT: --deadline_s: '",
                                              bad, "' is not a number of seconds in (0, 86400]\n"),
                                 0),
              0u)
        << deadline.err;
  }
}

// An id the reader took from a quoted field (a comma, a quote, a leading '#', blanks at an end)
// is written back so that the answer reads back with its columns and its id as they were.
TEST(FormatLocateCsvTest, IdsReadBackAsTheyWere) {
  const std::vector<std::string> ids = {"a,b", "say \"hi\"", "#3", " padded ", "plain"};
  std::vector<LocatedRow> rows(ids.size());
  for (size_t i = 0; i < ids.size(); ++i) {
    rows[i].query = {ids[i], 960.0, 900.0 + static_cast<double>(i)};
    rows[i].location.set_status(v1::LOCATION_STATUS_OFF_ROAD);
  }
  absl::StatusOr<CsvTable> back = CsvTable::Parse(FormatLocateCsv(rows), "answers.csv");
  ASSERT_TRUE(back.ok()) << back.status();
  ASSERT_EQ(back->rows(), ids.size());
  for (size_t i = 0; i < ids.size(); ++i) {
    EXPECT_EQ(*back->Str(i, "id"), ids[i]);
    EXPECT_DOUBLE_EQ(*back->Num(i, "v"), 900.0 + static_cast<double>(i));
    EXPECT_EQ(*back->Str(i, "status"), "off_road");
  }
  EXPECT_EQ(CsvField("plain"), "plain");
  EXPECT_EQ(CsvField("a,b"), "\"a,b\"");
  EXPECT_EQ(CsvField("say \"hi\""), "\"say \"\"hi\"\"\"");
}

// compare's table: a band with pixels but none located states no error ("-"), not 0.000 m; a
// band with no pixels is left out.
TEST(FormatErrorTableTest, ABandWithNothingLocatedStatesNoError) {
  ErrorTable t;
  ErrorBand all{"all", 2, 70};
  all.mean_m = 0.125;
  t.bands = {all, ErrorBand{"0-20", 2, 2}, ErrorBand{"80+", 0, 68}, ErrorBand{"20-40", 0, 0}};
  const std::vector<std::string> lines = absl::StrSplit(FormatErrorTable(t), '\n');
  ASSERT_EQ(lines.size(), 5u) << FormatErrorTable(t);  // header, 3 bands, ""
  EXPECT_NE(lines[1].find("0.125"), std::string::npos) << lines[1];
  EXPECT_NE(lines[2].find("0.000"), std::string::npos) << lines[2];  // located: a real zero
  EXPECT_EQ(lines[3].find("0.000"), std::string::npos) << lines[3];
  EXPECT_NE(lines[3].find("0/68"), std::string::npos) << lines[3];
  EXPECT_EQ(std::count(lines[3].begin(), lines[3].end(), '-'), 6) << lines[3];
}

}  // namespace
}  // namespace roadcalib::client
