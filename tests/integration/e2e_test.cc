// End to end: the real roadcalib-server binary on a free loopback port with a temporary
// registry; a simulated site bundle (with ground truth) driven through the C++ client and the
// roadcalib CLI; located positions checked against the simulator's truth.
#include <sys/stat.h>
#include <sys/wait.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iostream>
#include <map>
#include <regex>
#include <set>
#include <sstream>
#include <thread>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_replace.h"
#include "absl/strings/str_split.h"
#include "client/batch.h"
#include "client/bundle.h"
#include "client/cli.h"
#include "client/client.h"
#include "client/csv.h"
#include "core/calib_formats.h"
#include "core/geodesy.h"
#include "core/georeference.h"
#include "core/mapper.h"
#include "core/road.h"
#include "core/simulator.h"
#include "gtest/gtest.h"
#include "server/registry.h"
#include "tests/integration/server_process.h"

namespace roadcalib::testing {
namespace {

namespace fs = std::filesystem;
using client::Client;

class EndToEndTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new std::string(MakeTempDir("rc_e2e"));
    SimulatorOptions sim;
    sim.seed = 7;
    sim.site_id = "e2e-site";
    ASSERT_TRUE(WriteSimulatedSite(sim, *dir_ + "/bundle").ok());
    server_ = new ServerProcess();
    ASSERT_TRUE(server_->Start(*dir_ + "/registry", {"--drain_seconds", "120"})) << server_->log();
  }
  static void TearDownTestSuite() {
    delete server_;
    fs::remove_all(*dir_);
    delete dir_;
  }
  std::unique_ptr<Client> Connect() {
    client::ClientOptions o;
    o.target = server_->address();
    auto c = Client::Connect(o);
    EXPECT_TRUE(c.ok());
    EXPECT_TRUE((*c)->WaitForReady(10).ok());
    return std::move(*c);
  }
  // The registry, e2e-site cam-1's current mapper and the path of its pixel table.
  static void CurrentPixelTable(std::unique_ptr<server::Registry>* registry,
                                v1::StoredArtifact* mapper, fs::path* blob) {
    auto opened = server::Registry::Open(*dir_ + "/registry", false);
    ASSERT_TRUE(opened.ok()) << opened.status();
    *registry = *std::move(opened);
    auto read = (*registry)->ReadLatest("e2e-site", v1::ARTIFACT_KIND_MAPPER, "cam-1");
    ASSERT_TRUE(read.ok()) << read.status();
    *mapper = *std::move(read);
    const std::string sha = mapper->mapper().pixel_table_sha256();
    ASSERT_FALSE(sha.empty());
    *blob = fs::path(*dir_) / "registry/sites/e2e-site/blobs" / (sha + ".bin");
  }

  static std::string* dir_;
  static ServerProcess* server_;
};
std::string* EndToEndTest::dir_ = nullptr;
ServerProcess* EndToEndTest::server_ = nullptr;

// The site's current artifacts of one kind (one per sensor).
std::vector<v1::CurrentArtifact> ArtifactsOf(const v1::GetSiteResponse& site,
                                             v1::ArtifactKind kind) {
  std::vector<v1::CurrentArtifact> out;
  for (const v1::CurrentArtifact& a : site.artifacts()) {
    if (a.metadata().ref().kind() == kind) out.push_back(a);
  }
  return out;
}

// East and north (metres) of the second WGS84 point from the first, in the first's local ENU
// frame (exact).
Eigen::Vector2d HorizontalErrorEnu(double lat1, double lon1, double lat2, double lon2) {
  auto enu = EnuConverter::Create({lat1, lon1, 0}, EnuModel::kEllipsoid);
  return enu->ToEnu({lat2, lon2, 0}).head<2>();
}

// The whole file, bytes as they are ("" when it cannot be read).
std::string ReadWholeFile(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

int CountOf(const std::string& text, const std::string& part) {
  int n = 0;
  for (size_t at = text.find(part); at != std::string::npos; at = text.find(part, at + 1)) ++n;
  return n;
}

// Horizontal distance between two WGS84 points, metres.
// A copy of bundle `from` at `to` whose site.yaml names site `new_id` instead of `old_id`.
void CopyBundleAs(const std::string& from, const std::string& to, const std::string& old_id,
                  const std::string& new_id) {
  fs::copy(from, to, fs::copy_options::recursive);
  std::ifstream in(to + "/site.yaml");
  const std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  std::ofstream(to + "/site.yaml", std::ios::trunc)
      << absl::StrReplaceAll(text, {{old_id, new_id}});
}

// A copy of a bundle under another site id, calibrated through the client library.
void CalibrateCopyAs(Client& c, const std::string& from, const std::string& to,
                     const std::string& old_id, const std::string& new_id) {
  CopyBundleAs(from, to, old_id, new_id);
  auto bundle = client::ReadBundle(to);
  ASSERT_TRUE(bundle.ok()) << bundle.status();
  std::ostringstream log;
  ASSERT_TRUE(client::CalibrateBundle(c, *bundle, {}, log).ok()) << log.str();
}

// A site's current artifacts, one line each: kind, sensor, version (or with `digests` the
// content digest) and the stale reason if any; "GetSite: CODE: message" when GetSite fails.
std::string CurrentArtifacts(Client& c, const std::string& site, bool digests) {
  v1::GetSiteRequest get;
  get.set_site_id(site);
  const absl::StatusOr<v1::GetSiteResponse> s = c.GetSite(get);
  if (!s.ok()) {
    return absl::StrCat("GetSite: ", absl::StatusCodeToString(s.status().code()), ": ",
                        s.status().message());
  }
  std::string out;
  for (const v1::CurrentArtifact& a : s->artifacts()) {
    const v1::ArtifactRef& ref = a.metadata().ref();
    absl::StrAppend(&out, v1::ArtifactKind_Name(ref.kind()), " ", ref.sensor_id(), " ",
                    digests ? ref.content_sha256() : absl::StrCat("v", ref.version()),
                    a.stale() ? " stale: " + a.stale_reason() : "", "\n");
  }
  return out;
}

// Replaces the first match of `pattern` (ECMAScript) in a file.
void EditFile(const std::string& path, const std::string& pattern, const std::string& replacement) {
  std::ifstream in(path);
  const std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  const std::string edited = std::regex_replace(text, std::regex(pattern), replacement,
                                                std::regex_constants::format_first_only);
  ASSERT_NE(edited, text) << path << " has no " << pattern;
  std::ofstream(path, std::ios::trunc) << edited;
}

// Sets a cell of a CSV without comments: `row` 0 is the first after the header.
void EditCsvCell(const std::string& path, size_t row, const std::string& column,
                 const std::string& value) {
  std::ifstream in(path);
  std::vector<std::vector<std::string>> rows;
  for (std::string line; std::getline(in, line);) rows.push_back(absl::StrSplit(line, ','));
  ASSERT_GT(rows.size(), row + 1) << path;
  const auto col = std::find(rows[0].begin(), rows[0].end(), column);
  ASSERT_NE(col, rows[0].end()) << path << " has no column " << column;
  rows[row + 1][col - rows[0].begin()] = value;
  std::ofstream out(path, std::ios::trunc);
  for (const auto& r : rows) out << absl::StrJoin(r, ",") << "\n";
}

double HorizontalError(double lat1, double lon1, double lat2, double lon2) {
  return HorizontalErrorEnu(lat1, lon1, lat2, lon2).norm();
}

// The last line of a server's log that holds every one of `needles`, waited for up to
// `timeout_ms` (a call's line is written once its step notices the call ended); empty if none.
std::string AwaitLogLine(const std::function<std::string()>& log,
                         const std::vector<std::string>& needles, int timeout_ms = 10000) {
  for (int waited = 0;; waited += 100) {
    std::istringstream in(log());
    std::string line;
    for (std::string l; std::getline(in, l);) {
      if (std::all_of(needles.begin(), needles.end(),
                      [&](const std::string& n) { return l.find(n) != std::string::npos; })) {
        line = l;
      }
    }
    if (!line.empty() || waited >= timeout_ms) return line;
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
}

// A log line's duration_ms, or -1 if it has none.
double LoggedDurationMs(const std::string& line) {
  const std::string key = "\"duration_ms\":";
  const size_t at = line.find(key);
  return at == std::string::npos ? -1.0 : std::atof(line.c_str() + at + key.size());
}

TEST_F(EndToEndTest, ErrorPathsBeforeCalibration) {
  auto c = Connect();
  v1::GetSiteRequest get;
  get.set_site_id("no-such-site");
  EXPECT_EQ(c->GetSite(get).status().code(), absl::StatusCode::kNotFound);

  v1::PixelToWGS84Request loc;
  loc.set_site_id("no-such-site");
  loc.set_camera_id("cam-1");
  loc.add_pixels()->set_u_px(10);
  EXPECT_EQ(c->PixelToWGS84(loc).status().code(), absl::StatusCode::kNotFound);

  // A site without a mapper: FAILED_PRECONDITION naming the step to run first.
  v1::PutSiteRequest put;
  put.mutable_site()->set_site_id("bare-site");
  put.mutable_site()->add_lidars()->set_id("lidar-1");
  auto* cam = put.mutable_site()->add_cameras();
  cam->set_id("cam-1");
  cam->set_lidar_id("lidar-1");
  ASSERT_TRUE(c->PutSite(put).ok());
  loc.set_site_id("bare-site");
  auto r = c->PixelToWGS84(loc);
  EXPECT_EQ(r.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(r.status().message().find("TrainMapper"), std::string::npos) << r.status();

  v1::TrainMapperRequest train;
  train.set_site_id("bare-site");
  train.set_camera_id("cam-1");
  auto t = c->TrainMapper(train);
  EXPECT_EQ(t.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(t.status().message().find("PutIntrinsics"), std::string::npos) << t.status();

  // Invalid ids never reach the file system.
  get.set_site_id("../../etc");
  EXPECT_EQ(c->GetSite(get).status().code(), absl::StatusCode::kInvalidArgument);

  // The CLI names the status code before the server's message.
  const std::string pixels = *dir_ + "/one-pixel.csv";
  std::ofstream(pixels) << "id,u,v\nq1,10,20\n";
  auto locate = [&](const std::string& site) {
    return RunCommand({BinDir() + "/roadcalib", "locate", "--server", server_->address(), "--site",
                       site, "--camera", "cam-1", "--pixels", pixels});
  };
  CommandResult nosuch = locate("nosuch");
  EXPECT_EQ(nosuch.exit_code, 1);
  EXPECT_EQ(nosuch.err,
            "roadcalib locate: NOT_FOUND: site 'nosuch' not found (create it with PutSite)\n");
  CommandResult bare = locate("bare-site");
  EXPECT_EQ(bare.exit_code, 1);
  EXPECT_EQ(bare.err.rfind("roadcalib locate: FAILED_PRECONDITION: ", 0), 0u) << bare.err;
  EXPECT_NE(bare.err.find("has no mapper: run TrainMapper first"), std::string::npos) << bare.err;
  CommandResult show = RunCommand(
      {BinDir() + "/roadcalib", "show", "--server", server_->address(), "--site", "nosuch"});
  EXPECT_EQ(show.exit_code, 1);
  EXPECT_EQ(show.err,
            "roadcalib show: NOT_FOUND: site 'nosuch' not found (create it with PutSite)\n");
}

TEST_F(EndToEndTest, CalibratesTheBundleAndLocatesAgainstGroundTruth) {
  auto c = Connect();
  auto bundle = client::ReadBundle(*dir_ + "/bundle");
  ASSERT_TRUE(bundle.ok()) << bundle.status();
  std::ostringstream log;
  absl::Status s = client::CalibrateBundle(*c, *bundle, {}, log);
  std::cout << log.str();
  ASSERT_TRUE(s.ok()) << s << "\n" << server_->log();

  // The site now shows every artifact, none stale.
  v1::GetSiteRequest get;
  get.set_site_id("e2e-site");
  auto site = c->GetSite(get);
  ASSERT_TRUE(site.ok()) << site.status();
  std::set<v1::ArtifactKind> kinds;
  for (const auto& a : site->artifacts()) {
    kinds.insert(a.metadata().ref().kind());
    EXPECT_FALSE(a.stale()) << a.stale_reason();
    EXPECT_EQ(a.metadata().inputs_sha256().size(), 64u);
  }
  EXPECT_EQ(kinds.size(), 6u);

  // Locate the ground-truth queries through the C++ client.
  auto truth = client::CsvTable::Read(*dir_ + "/bundle/ground_truth/queries_truth.csv");
  ASSERT_TRUE(truth.ok()) << truth.status();
  std::vector<client::QueryPixel> queries;
  for (size_t r = 0; r < truth->rows(); ++r) {
    queries.push_back({*truth->Str(r, "id"), *truth->Num(r, "u"), *truth->Num(r, "v")});
  }
  ASSERT_GE(queries.size(), 100u);
  auto rows = client::LocatePixels(*c, "e2e-site", "cam-1", queries, /*include_covariance=*/true);
  ASSERT_TRUE(rows.ok()) << rows.status();
  std::vector<double> errors;
  int within_bound = 0, within_ellipse = 0;
  for (size_t r = 0; r < rows->size(); ++r) {
    const v1::Location& l = (*rows)[r].location;
    if (l.status() != v1::LOCATION_STATUS_OK) continue;
    const Eigen::Vector2d error_enu = HorizontalErrorEnu(
        *truth->Num(r, "lat"), *truth->Num(r, "lon"), l.wgs84().lat_deg(), l.wgs84().lon_deg());
    errors.push_back(error_enu.norm());
    EXPECT_GT(l.horizontal_error_95_m(), 0) << "row " << r;
    within_bound += errors.back() <= l.horizontal_error_95_m();
    // The covariance the bound is the 95% radius of, with its direction: the error lies within
    // its 95% ellipse (chi-square, 2 degrees of freedom) about as often as within the radius.
    ASSERT_TRUE(l.has_horizontal_covariance_enu()) << "row " << r;
    const v1::HorizontalCovariance& hc = l.horizontal_covariance_enu();
    Eigen::Matrix2d cov;
    cov << hc.east_east_m2(), hc.east_north_m2(), hc.east_north_m2(), hc.north_north_m2();
    ASSERT_GT(cov.determinant(), 0) << "row " << r;
    EXPECT_NEAR(RadialError95(cov), l.horizontal_error_95_m(), 1e-9 * l.horizontal_error_95_m())
        << "row " << r;
    within_ellipse += error_enu.dot(cov.ldlt().solve(error_enu)) <= 5.991464547107979;
  }
  // The 95% bound holds for about 95% of the pixels (the bench: 98% over four sites).
  const double coverage = static_cast<double>(within_bound) / std::max<size_t>(1, errors.size());
  std::cout << "within the 95% bound: " << within_bound << "/" << errors.size() << "\n";
  EXPECT_GE(coverage, 0.90);
  EXPECT_LE(coverage, 0.999);  // a bound that covers everything says nothing
  const double ellipse_coverage =
      static_cast<double>(within_ellipse) / std::max<size_t>(1, errors.size());
  std::cout << "within the 95% ellipse: " << within_ellipse << "/" << errors.size() << "\n";
  EXPECT_GE(ellipse_coverage, 0.90);
  // The covariance is asked for: without include_horizontal_covariance the same answers leave it
  // out (it adds about a third to a response).
  {
    auto plain = client::LocatePixels(*c, "e2e-site", "cam-1", queries);
    ASSERT_TRUE(plain.ok()) << plain.status();
    ASSERT_EQ(plain->size(), rows->size());
    size_t bytes_with = 0, bytes_without = 0;
    for (size_t r = 0; r < rows->size(); ++r) {
      const v1::Location& with = (*rows)[r].location;
      const v1::Location& without = (*plain)[r].location;
      bytes_with += with.ByteSizeLong();
      bytes_without += without.ByteSizeLong();
      EXPECT_FALSE(without.has_horizontal_covariance_enu()) << "row " << r;
      EXPECT_EQ(without.horizontal_error_95_m(), with.horizontal_error_95_m()) << "row " << r;
      v1::Location stripped = with;
      stripped.clear_horizontal_covariance_enu();
      EXPECT_EQ(stripped.SerializeAsString(), without.SerializeAsString()) << "row " << r;
    }
    std::cout << "locations' bytes: " << bytes_without << " without the covariance, " << bytes_with
              << " with it\n";
  }
  const double located = static_cast<double>(errors.size()) / rows->size();
  std::sort(errors.begin(), errors.end());
  double mean = 0;
  for (double e : errors) mean += e;
  mean /= std::max<size_t>(1, errors.size());
  const double p95 = errors[static_cast<size_t>(0.95 * (errors.size() - 1))];
  std::cout << "located " << errors.size() << "/" << rows->size() << ", mean " << mean << " m, p95 "
            << p95 << " m, max " << errors.back() << " m\n";
  EXPECT_GE(located, 0.90);
  EXPECT_LT(mean, 0.30);
  EXPECT_LT(p95, 1.0);

  // WGS84ToPixel: every located position projects back onto its pixel, and the true position
  // of a query projects near the query pixel (the calibration's own error).
  v1::WGS84ToPixelRequest back;
  back.set_site_id("e2e-site");
  back.set_camera_id("cam-1");
  std::vector<size_t> back_rows;
  for (size_t r = 0; r < rows->size(); ++r) {
    if ((*rows)[r].location.status() != v1::LOCATION_STATUS_OK) continue;
    *back.add_points() = (*rows)[r].location.wgs84();
    back_rows.push_back(r);
  }
  for (size_t r = 0; r < truth->rows(); ++r) {
    v1::GeodeticPoint* p = back.add_points();
    p->set_lat_deg(*truth->Num(r, "lat"));
    p->set_lon_deg(*truth->Num(r, "lon"));
    p->set_alt_m(*truth->Num(r, "alt"));
  }
  auto projected = c->WGS84ToPixel(back);
  ASSERT_TRUE(projected.ok()) << projected.status();
  ASSERT_EQ(projected->projections_size(), back.points_size());
  double worst_round_trip_px = 0;
  for (size_t i = 0; i < back_rows.size(); ++i) {
    const v1::Projection& p = projected->projections(static_cast<int>(i));
    ASSERT_EQ(p.status(), v1::PROJECTION_STATUS_OK) << i;
    const client::QueryPixel& q = (*rows)[back_rows[i]].query;
    worst_round_trip_px =
        std::max(worst_round_trip_px, std::hypot(p.u_px() - q.u_px, p.v_px() - q.v_px));
    EXPECT_GT(p.depth_m(), 0);
  }
  EXPECT_LT(worst_round_trip_px, 0.05);
  std::vector<double> truth_px;
  for (size_t r = 0; r < truth->rows(); ++r) {
    const v1::Projection& p = projected->projections(static_cast<int>(back_rows.size() + r));
    if (p.status() != v1::PROJECTION_STATUS_OK) continue;
    truth_px.push_back(std::hypot(p.u_px() - *truth->Num(r, "u"), p.v_px() - *truth->Num(r, "v")));
  }
  ASSERT_GE(truth_px.size(), truth->rows() * 9 / 10);
  std::sort(truth_px.begin(), truth_px.end());
  std::cout << "WGS84ToPixel: round trip worst " << worst_round_trip_px << " px; true positions "
            << "median " << truth_px[truth_px.size() / 2] << " px from their pixels\n";
  EXPECT_LT(truth_px[truth_px.size() / 2], 2.0);  // measured 0.64 px
  // A point behind the camera (the antipode of the first query) and a NaN height.
  v1::WGS84ToPixelRequest odd = back;
  odd.clear_points();
  v1::GeodeticPoint* anti = odd.add_points();
  anti->set_lat_deg(-*truth->Num(0, "lat"));
  anti->set_lon_deg(*truth->Num(0, "lon") - 180);
  anti->set_alt_m(0);
  auto odd_resp = c->WGS84ToPixel(odd);
  ASSERT_TRUE(odd_resp.ok()) << odd_resp.status();
  EXPECT_NE(odd_resp->projections(0).status(), v1::PROJECTION_STATUS_OK);
  odd.mutable_points(0)->set_alt_m(std::nan(""));
  auto nan_resp = c->WGS84ToPixel(odd);
  EXPECT_EQ(nan_resp.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(nan_resp.status().message().find("points[0].alt_m"), std::string::npos)
      << nan_resp.status();

  // A NaN coordinate is an INVALID_ARGUMENT naming the field.
  v1::PixelToWGS84Request bad;
  bad.set_site_id("e2e-site");
  bad.set_camera_id("cam-1");
  bad.add_pixels()->set_u_px(100);
  bad.add_pixels()->set_u_px(std::nan(""));
  auto b = c->PixelToWGS84(bad);
  EXPECT_EQ(b.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(b.status().message().find("pixels[1].u_px"), std::string::npos) << b.status();

  // Pixels outside the image get a per-pixel status, not an error.
  v1::PixelToWGS84Request outside;
  outside.set_site_id("e2e-site");
  outside.set_camera_id("cam-1");
  outside.add_pixels()->set_u_px(-50);
  outside.add_pixels()->set_u_px(5000);
  auto o = c->PixelToWGS84(outside);
  ASSERT_TRUE(o.ok());
  EXPECT_EQ(o->locations(0).status(), v1::LOCATION_STATUS_OUTSIDE_IMAGE);
  EXPECT_EQ(o->locations(1).status(), v1::LOCATION_STATUS_OUTSIDE_IMAGE);

  // The CLI: locate writes the bundle spec's columns; compare reads them against the truth.
  const std::string answers = *dir_ + "/answers.csv";
  CommandResult cli = RunCommand({BinDir() + "/roadcalib", "locate", "--server", server_->address(),
                                  "--site", "e2e-site", "--camera", "cam-1", "--pixels",
                                  *dir_ + "/bundle/queries/cam-1.csv", "--out", answers});
  ASSERT_EQ(cli.exit_code, 0) << cli.err;
  std::ifstream in(answers);
  std::string header;
  std::getline(in, header);
  EXPECT_EQ(header.rfind("id,u,v,lat,lon,alt,x_lidar,y_lidar,z_lidar,status", 0), 0u) << header;
  EXPECT_TRUE(absl::EndsWith(header, ",horizontal_error_95_m,cov_ee_m2,cov_en_m2,cov_nn_m2"))
      << header;
  // An ok row carries its covariance; a row that is not ok leaves every column after status
  // empty but keeps the header's count.
  {
    const size_t columns = std::vector<std::string>(absl::StrSplit(header, ',')).size();
    int ok_rows = 0;
    for (std::string line; std::getline(in, line);) {
      const std::vector<std::string> f = absl::StrSplit(line, ',');
      ASSERT_EQ(f.size(), columns) << line;
      if (f[9] != "ok") continue;
      ++ok_rows;
      for (size_t k = columns - 3; k < columns; ++k) EXPECT_FALSE(f[k].empty()) << line;
      EXPECT_GT(std::stod(f[columns - 3]), 0) << line;
    }
    EXPECT_GT(ok_rows, 100);
  }
  CommandResult cmp = RunCommand({BinDir() + "/roadcalib", "compare", "--answers", answers,
                                  "--truth", *dir_ + "/bundle/ground_truth/queries_truth.csv"});
  ASSERT_EQ(cmp.exit_code, 0) << cmp.err;
  std::cout << cmp.out;
  EXPECT_NE(cmp.out.find("all"), std::string::npos);

  CommandResult show = RunCommand(
      {BinDir() + "/roadcalib", "show", "--server", server_->address(), "--site", "e2e-site"});
  ASSERT_EQ(show.exit_code, 0) << show.err;
  EXPECT_NE(show.out.find("mapper"), std::string::npos);
  CommandResult sites =
      RunCommand({BinDir() + "/roadcalib", "sites", "--server", server_->address()});
  ASSERT_EQ(sites.exit_code, 0) << sites.err;
  EXPECT_NE(sites.out.find("e2e-site"), std::string::npos);
  // Its one camera can locate: "mapped 1/1".
  EXPECT_TRUE(std::regex_search(sites.out, std::regex("e2e-site +1 +1 +1/1 "))) << sites.out;

  // A pixel table built by an older uncertainty rule is not used: republished with the old rule's
  // number, the mapper answers as the same mapper without a table does (the ray cast), while
  // the current table answers some pixels by interpolation, a little differently.
  {
    auto registry = server::Registry::Open(*dir_ + "/registry", false);
    ASSERT_TRUE(registry.ok()) << registry.status();
    auto mapper = (*registry)->ReadLatest("e2e-site", v1::ARTIFACT_KIND_MAPPER, "cam-1");
    ASSERT_TRUE(mapper.ok()) << mapper.status();
    ASSERT_EQ(mapper->mapper().uncertainty_model(), kUncertaintyModel);
    ASSERT_FALSE(mapper->mapper().pixel_table_sha256().empty());
    auto answers = [&](v1::StoredArtifact art) {
      EXPECT_TRUE(
          (*registry)->Publish("e2e-site", v1::ARTIFACT_KIND_MAPPER, "cam-1", std::move(art)).ok());
      auto r = client::LocatePixels(*c, "e2e-site", "cam-1", queries);
      EXPECT_TRUE(r.ok()) << r.status();
      return r.ok() ? *r : std::vector<client::LocatedRow>{};
    };
    const std::vector<client::LocatedRow> with_table = answers(*mapper);
    v1::StoredArtifact old_rule = *mapper;
    old_rule.mutable_mapper()->set_uncertainty_model(kUncertaintyModel - 1);
    const std::vector<client::LocatedRow> old_table = answers(old_rule);
    // GetSite calls that mapper stale, so that a batch rerun rebuilds its table.
    auto old_site = c->GetSite(get);
    ASSERT_TRUE(old_site.ok()) << old_site.status();
    const std::vector<v1::CurrentArtifact> old_mappers =
        ArtifactsOf(*old_site, v1::ARTIFACT_KIND_MAPPER);
    EXPECT_EQ(old_mappers.size(), 1u);
    for (const v1::CurrentArtifact& a : old_mappers) {
      EXPECT_TRUE(a.stale());
      EXPECT_NE(a.stale_reason().find("pixel table predates uncertainty model"), std::string::npos)
          << a.stale_reason();
      EXPECT_NE(a.stale_reason().find("run TrainMapper again"), std::string::npos)
          << a.stale_reason();
    }
    v1::StoredArtifact no_table = *mapper;
    no_table.mutable_mapper()->clear_pixel_table_sha256();
    const std::vector<client::LocatedRow> exact = answers(no_table);
    ASSERT_EQ(with_table.size(), queries.size());
    ASSERT_EQ(old_table.size(), queries.size());
    ASSERT_EQ(exact.size(), queries.size());
    int differ = 0;
    for (size_t r = 0; r < queries.size(); ++r) {
      const v1::Location& a = old_table[r].location;
      const v1::Location& b = exact[r].location;
      EXPECT_EQ(a.status(), b.status()) << r;
      EXPECT_EQ(a.wgs84().lat_deg(), b.wgs84().lat_deg()) << r;
      EXPECT_EQ(a.wgs84().lon_deg(), b.wgs84().lon_deg()) << r;
      EXPECT_EQ(a.horizontal_error_95_m(), b.horizontal_error_95_m()) << r;
      differ += with_table[r].location.wgs84().lat_deg() != b.wgs84().lat_deg();
    }
    EXPECT_GT(differ, 0);  // the table was in use, so the comparison can tell
    // Without fine blocks the table is smaller and answers less of the image itself; the same
    // pixels locate.
    v1::TrainMapperRequest cells_only;
    cells_only.set_site_id("e2e-site");
    cells_only.set_camera_id("cam-1");
    cells_only.mutable_options()->set_pixel_table_cells_only(true);
    absl::StatusOr<v1::TrainMapperResponse> coarse = c->TrainMapper(cells_only);
    ASSERT_TRUE(coarse.ok()) << coarse.status();
    const v1::TrainMapperResponse& fine = mapper->mapper().report();
    EXPECT_GT(coarse->pixel_table_bytes(), 0u);
    EXPECT_LT(coarse->pixel_table_bytes(), fine.pixel_table_bytes() / 2);
    EXPECT_LT(coarse->pixel_table_interpolated_share() + 0.02,
              fine.pixel_table_interpolated_share());
    auto coarse_rows = client::LocatePixels(*c, "e2e-site", "cam-1", queries);
    ASSERT_TRUE(coarse_rows.ok()) << coarse_rows.status();
    ASSERT_EQ(coarse_rows->size(), queries.size());
    for (size_t r = 0; r < queries.size(); ++r) {
      EXPECT_EQ((*coarse_rows)[r].location.status(), with_table[r].location.status()) << r;
    }
    ASSERT_TRUE(
        (*registry)->Publish("e2e-site", v1::ARTIFACT_KIND_MAPPER, "cam-1", *std::move(mapper)).ok());
  }

  // Solving again from the same cones gives the same pose: a new version, but not a change, so
  // the mapper stays current. One cone fewer gives another pose: the mapper is stale.
  auto mapper_stale = [&](std::string* reason) {
    site = c->GetSite(get);
    EXPECT_TRUE(site.ok());
    bool stale = false;
    for (const auto& a : site->artifacts()) {
      if (a.metadata().ref().kind() == v1::ARTIFACT_KIND_MAPPER) {
        stale = a.stale();
        *reason = a.stale_reason();
      }
    }
    return stale;
  };
  v1::SolveExtrinsicsRequest ext;
  ext.set_site_id("e2e-site");
  ext.set_camera_id("cam-1");
  for (const auto& cone : bundle->cameras[0].cones) *ext.add_correspondences() = cone;
  auto same = c->SolveExtrinsics(ext);
  ASSERT_TRUE(same.ok()) << same.status();
  std::string reason;
  EXPECT_FALSE(mapper_stale(&reason)) << reason;
  ext.mutable_correspondences()->RemoveLast();
  auto other = c->SolveExtrinsics(ext);
  ASSERT_TRUE(other.ok()) << other.status();
  EXPECT_NE(other->metadata().ref().content_sha256(), same->metadata().ref().content_sha256());
  EXPECT_TRUE(mapper_stale(&reason));
  EXPECT_NE(reason.find("(other values)"), std::string::npos) << reason;
  v1::PixelToWGS84Request one;
  one.set_site_id("e2e-site");
  one.set_camera_id("cam-1");
  one.add_pixels()->set_u_px(queries[0].u_px);
  auto st = c->PixelToWGS84(one);
  ASSERT_TRUE(st.ok());
  EXPECT_TRUE(st->mapper_stale());
  v1::WGS84ToPixelRequest inverse;  // the inverse says so too
  inverse.set_site_id("e2e-site");
  inverse.set_camera_id("cam-1");
  *inverse.add_points() = st->locations(0).wgs84();
  auto inverse_answer = c->WGS84ToPixel(inverse);
  ASSERT_TRUE(inverse_answer.ok()) << inverse_answer.status();
  EXPECT_TRUE(inverse_answer->mapper_stale());
  // The CLI's locate warns on stderr (its answers stand: the mapper is consistent in itself).
  CommandResult stale_cli =
      RunCommand({BinDir() + "/roadcalib", "locate", "--server", server_->address(), "--site",
                  "e2e-site", "--camera", "cam-1", "--pixels", *dir_ + "/bundle/queries/cam-1.csv",
                  "--out", *dir_ + "/stale-answers.csv"});
  EXPECT_EQ(stale_cli.exit_code, 0) << stale_cli.err;
  EXPECT_NE(stale_cli.err.find("warning: the mapper of site 'e2e-site' camera 'cam-1'"),
            std::string::npos)
      << stale_cli.err;
  // Restoring the pose from every cone makes the mapper current again (and leaves the site as
  // the tests after this one expect it).
  v1::RestoreVersionRequest restore;
  restore.set_site_id("e2e-site");
  restore.set_kind(v1::ARTIFACT_KIND_EXTRINSICS);
  restore.set_sensor_id("cam-1");
  restore.set_version(same->metadata().ref().version());
  ASSERT_TRUE(c->RestoreVersion(restore).ok());
  EXPECT_FALSE(mapper_stale(&reason)) << reason;
  st = c->PixelToWGS84(one);
  ASSERT_TRUE(st.ok());
  EXPECT_FALSE(st->mapper_stale());
  CommandResult current_cli =
      RunCommand({BinDir() + "/roadcalib", "locate", "--server", server_->address(), "--site",
                  "e2e-site", "--camera", "cam-1", "--pixels", *dir_ + "/bundle/queries/cam-1.csv",
                  "--out", *dir_ + "/stale-answers.csv"});
  EXPECT_EQ(current_cli.exit_code, 0) << current_cli.err;
  EXPECT_EQ(current_cli.err.find("warning"), std::string::npos) << current_cli.err;
}

TEST_F(EndToEndTest, ReportOfTheCalibratedSite) {
  auto c = Connect();
  {
    // Normally calibrated by CalibratesTheBundleAndLocatesAgainstGroundTruth; alone (a filter,
    // shuffling), calibrate here.
    v1::GetSiteRequest get;
    get.set_site_id("e2e-site");
    auto site = c->GetSite(get);
    bool has_mapper = false;
    if (site.ok()) {
      for (const auto& a : site->artifacts()) {
        has_mapper |= a.metadata().ref().kind() == v1::ARTIFACT_KIND_MAPPER;
      }
    }
    if (!has_mapper) {
      auto bundle = client::ReadBundle(*dir_ + "/bundle");
      ASSERT_TRUE(bundle.ok()) << bundle.status();
      std::ostringstream log;
      ASSERT_TRUE(client::CalibrateBundle(*c, *bundle, {}, log).ok()) << log.str();
    }
  }
  const std::string out = *dir_ + "/report";
  CommandResult r = RunCommand({BinDir() + "/roadcalib", "report", "--server", server_->address(),
                                "--site", "e2e-site", "--bundle", *dir_ + "/bundle", "--out", out});
  ASSERT_EQ(r.exit_code, 0) << r.err;
  std::cout << r.out;
  EXPECT_NE(r.out.find("camera cam-1: 4 figures"), std::string::npos) << r.out;
  const std::string page = ReadWholeFile(out + "/index.html");
  for (const char* f : {"cam-1_lidar_on_image.png", "cam-1_reprojection.png",
                        "cam-1_road_residuals.png", "cam-1_error_vs_range.png"}) {
    EXPECT_NE(page.find(f), std::string::npos) << f;
    EXPECT_GT(fs::file_size(out + "/" + f), 20000u) << f;
  }

  // The report's residuals, recomputed with core/camera from the stored calibration, agree with
  // those the server's solver returned; the correspondences are the bundle's.
  client::SiteReportRequest req;
  req.site_id = "e2e-site";
  req.bundle_dir = *dir_ + "/bundle";
  req.out_dir = out;
  auto report = client::ReportSite(*c, req);
  ASSERT_TRUE(report.ok()) << report.status();
  ASSERT_EQ(report->cameras.size(), 1u);
  const client::CameraReportSummary& cam = report->cameras[0];
  v1::GetCalibrationRequest get;
  get.set_site_id("e2e-site");
  get.set_camera_id("cam-1");
  auto cal = c->GetCalibration(get);
  ASSERT_TRUE(cal.ok()) << cal.status();
  auto bundle = client::ReadBundle(*dir_ + "/bundle");
  ASSERT_TRUE(bundle.ok());
  ASSERT_EQ(cam.cones.size(), bundle->cameras[0].cones.size());
  ASSERT_EQ(cal->extrinsics().residuals_size(), static_cast<int>(cam.cones.size()));
  double worst = 0;
  for (size_t i = 0; i < cam.cones.size(); ++i) {
    EXPECT_EQ(cam.cones[i].id, cal->extrinsics().residuals(i).id());
    EXPECT_EQ(cam.cones[i].inlier, cal->extrinsics().residuals(i).inlier());
    worst = std::max(
        worst, std::abs(cam.cones[i].residual_px - cal->extrinsics().residuals(i).residual_px()));
  }
  std::printf(
      "report: %lld scan points on the image, %lld located grid pixels, residuals within "
      "%.2g px of the solver's\n",
      static_cast<long long>(cam.scan_points_drawn), static_cast<long long>(cam.located_ok), worst);
  EXPECT_LT(worst, 1e-6);
  EXPECT_GT(cam.scan_points_drawn, 10000);
  EXPECT_GT(cam.located_ok, 200);
  // The road's residual map came with the calibration.
  ASSERT_TRUE(cal->has_road_residual_map());
  const auto& map = cal->road_residual_map();
  EXPECT_EQ(map.cell_residual_rms_mm_u16le().size(),
            2 * static_cast<size_t>(map.grid_cols()) * map.grid_rows());

  CommandResult bad = RunCommand({BinDir() + "/roadcalib", "report", "--server", server_->address(),
                                  "--site", "e2e-site", "--camera", "cam-9", "--out", out});
  EXPECT_EQ(bad.exit_code, 1);
  EXPECT_NE(bad.err.find("cam-9"), std::string::npos) << bad.err;
  // Another site's bundle is refused: its scan over this calibration would look like a bad pose.
  const std::string other = *dir_ + "/bundle-of-another-site";
  CopyBundleAs(*dir_ + "/bundle", other, "e2e-site", "other-site");
  CommandResult other_site =
      RunCommand({BinDir() + "/roadcalib", "report", "--server", server_->address(), "--site",
                  "e2e-site", "--bundle", other, "--out", *dir_ + "/report-other"});
  EXPECT_EQ(other_site.exit_code, 1);
  EXPECT_NE(other_site.err.find("holds site 'other-site', not 'e2e-site'"), std::string::npos)
      << other_site.err;
  // What a report could not show is said on stderr too, not only inside the HTML.
  CommandResult no_scan =
      RunCommand({BinDir() + "/roadcalib", "report", "--server", server_->address(), "--site",
                  "e2e-site", "--out", *dir_ + "/report-no-scan"});
  EXPECT_EQ(no_scan.exit_code, 0) << no_scan.err;
  EXPECT_NE(no_scan.err.find("camera cam-1: No scan given (--bundle)"), std::string::npos)
      << no_scan.err;
}

// A real calibration (OpenCalib's sample) imported through the CLI, exported in every format and
// read back: each export holds the numbers of the file it came from.
TEST_F(EndToEndTest, ImportsAndExportsRealCalibrations) {
  const std::string data = "tests/data/opencalib-lidar2camera/";
  const std::string in = data + "center_camera-intrinsic.json," + data +
                         "top_center_lidar-to-center_camera-extrinsic.json";
  CommandResult imp = RunCommand({BinDir() + "/roadcalib", "import", "--server", server_->address(),
                                  "--site", "imported", "--camera", "center", "--lidar", "top",
                                  "--format", "opencalib", "--in", in});
  ASSERT_EQ(imp.exit_code, 0) << imp.err;
  std::cout << imp.out;
  EXPECT_NE(imp.out.find("created site imported"), std::string::npos);
  EXPECT_NE(imp.out.find("extrinsics: center v1"), std::string::npos);

  auto c = Connect();
  v1::GetCalibrationRequest get;
  get.set_site_id("imported");
  get.set_camera_id("center");
  auto cal = c->GetCalibration(get);
  ASSERT_TRUE(cal.ok()) << cal.status();
  // The file's own numbers (center_camera-intrinsic.json, ...-extrinsic.json).
  EXPECT_DOUBLE_EQ(cal->intrinsics().fx_px(), 2109.75);
  EXPECT_DOUBLE_EQ(cal->intrinsics().cy_px(), 576.237);
  EXPECT_EQ(cal->intrinsics().image_height_px(), 1080u);
  ASSERT_EQ(cal->intrinsics().distortion_size(), 4);
  EXPECT_DOUBLE_EQ(cal->intrinsics().distortion(0), -0.10814499855041504);
  const double file_T[12] = {0.0125908, -0.999895, -0.00713773, -0.0322306, 0.0119283, 0.00728786,
                             -0.999902, -0.352079, 0.99985,     0.0125045,  0.0120187, -0.574468};
  EXPECT_EQ(cal->extrinsics().solver(), "imported");
  for (int i = 0; i < 12; ++i) {
    // The stored rotation is the nearest to the file's 6-digit one.
    EXPECT_NEAR(cal->extrinsics().t_camera_lidar().matrix_row_major(i), file_T[i], 2e-5) << i;
  }

  for (const char* format : {"opencv", "ros", "kitti", "opencalib", "tumtraf"}) {
    const std::string out = *dir_ + "/export-" + format;
    std::vector<std::string> argv = {BinDir() + "/roadcalib",
                                     "export",
                                     "--server",
                                     server_->address(),
                                     "--site",
                                     "imported",
                                     "--camera",
                                     "center",
                                     "--format",
                                     format,
                                     "--out",
                                     out};
    const bool kitti = std::string(format) == "kitti";
    if (kitti) {
      CommandResult refused = RunCommand(argv);
      EXPECT_EQ(refused.exit_code, 1) << format;
      EXPECT_NE(refused.err.find("drop_distortion"), std::string::npos) << refused.err;
      argv.insert(argv.end(), {"--drop_distortion", "true"});
    }
    CommandResult exp = RunCommand(argv);
    ASSERT_EQ(exp.exit_code, 0) << format << ": " << exp.err;
    std::vector<std::string> files;
    std::istringstream lines(exp.out);
    for (std::string line; std::getline(lines, line);) {
      if (line.rfind("wrote ", 0) == 0) files.push_back(line.substr(6));
    }
    ASSERT_FALSE(files.empty()) << format;
    auto fmt = CalibFormatFromName(format);
    ASSERT_TRUE(fmt.ok());
    ImportOptions io;
    if (kitti) {
      io.image_width_px = 1920;  // calib.txt holds no image size
      io.image_height_px = 1080;
    }
    auto back = ImportCalibration(*fmt, files, io);
    ASSERT_TRUE(back.ok()) << format << ": " << back.status();
    EXPECT_NEAR(back->intrinsics.K(0, 0), 2109.75, 1e-9) << format;
    EXPECT_NEAR(back->intrinsics.K(1, 2), 576.237, 1e-9) << format;
    EXPECT_EQ(back->intrinsics.image_height_px, 1080) << format;
    if (!kitti) {
      ASSERT_GE(back->intrinsics.distortion.size(), 4u) << format;
      EXPECT_NEAR(back->intrinsics.distortion[0], -0.10814499855041504, 1e-15) << format;
    }
    if (std::string(format) == "ros") {
      EXPECT_FALSE(back->has_extrinsics);
      continue;
    }
    ASSERT_TRUE(back->has_extrinsics) << format;
    for (int i = 0; i < 12; ++i) {
      EXPECT_NEAR(back->T_camera_lidar.matrix()(i / 4, i % 4),
                  cal->extrinsics().t_camera_lidar().matrix_row_major(i), 1e-9)
          << format << " " << i;
    }
  }
  // A rotation that is not one is refused before anything is published.
  const std::string bad_dir = *dir_ + "/bad-extrinsic";
  fs::create_directories(bad_dir);
  {
    std::string text = ReadWholeFile(data + "top_center_lidar-to-center_camera-extrinsic.json");
    const size_t at = text.find("0.0125908");
    ASSERT_NE(at, std::string::npos);
    text.replace(at, 9, "0.2125908");
    std::ofstream(bad_dir + "/x-to-y-extrinsic.json") << text;
  }
  CommandResult bad =
      RunCommand({BinDir() + "/roadcalib", "import", "--server", server_->address(), "--site",
                  "imported", "--camera", "center", "--format", "opencalib", "--in",
                  data + "center_camera-intrinsic.json," + bad_dir + "/x-to-y-extrinsic.json"});
  EXPECT_EQ(bad.exit_code, 1);
  EXPECT_NE(bad.err.find("orthonormal"), std::string::npos) << bad.err;
  auto after = c->GetCalibration(get);
  ASSERT_TRUE(after.ok());
  EXPECT_EQ(after->extrinsics().metadata().ref().version(), 1u);
  EXPECT_EQ(after->intrinsics_metadata().ref().version(), 1u);
  EXPECT_FALSE(after->extrinsics_stale());

  // A LiDAR other than the camera's is refused before the intrinsics are published.
  CommandResult wrong_lidar = RunCommand(
      {BinDir() + "/roadcalib", "import", "--server", server_->address(), "--site", "imported",
       "--camera", "center", "--lidar", "other", "--format", "opencalib", "--in", in});
  EXPECT_EQ(wrong_lidar.exit_code, 1);
  EXPECT_NE(wrong_lidar.err.find("paired with lidar 'top'"), std::string::npos) << wrong_lidar.err;
  after = c->GetCalibration(get);
  ASSERT_TRUE(after.ok());
  EXPECT_EQ(after->intrinsics_metadata().ref().version(), 1u);

  // New intrinsics alone (a ROS file) leave the extrinsics solved with the old ones: stale, and
  // export refuses to pair them.
  CommandResult ros = RunCommand({BinDir() + "/roadcalib", "import", "--server", server_->address(),
                                  "--site", "imported", "--camera", "center", "--format", "ros",
                                  "--in", *dir_ + "/export-ros/center_camera_info.yaml"});
  ASSERT_EQ(ros.exit_code, 0) << ros.err;
  after = c->GetCalibration(get);
  ASSERT_TRUE(after.ok());
  EXPECT_EQ(after->intrinsics_metadata().ref().version(), 2u);
  EXPECT_TRUE(after->extrinsics_stale());
  EXPECT_NE(after->extrinsics_stale_reason().find("intrinsics version 1"), std::string::npos)
      << after->extrinsics_stale_reason();
  CommandResult stale = RunCommand({BinDir() + "/roadcalib", "export", "--server",
                                    server_->address(), "--site", "imported", "--camera", "center",
                                    "--format", "opencv", "--out", *dir_ + "/export-stale"});
  EXPECT_EQ(stale.exit_code, 1);
  EXPECT_NE(stale.err.find("do not pair"), std::string::npos) << stale.err;
}

// The columns form (the pixels as u_px/v_px, the answers as LocationColumns) answers what the
// messages do, field by field, NaN where a pixel is not located.
TEST_F(EndToEndTest, ColumnsAnswerWhatTheMessagesDo) {
  auto c = Connect();
  auto queries = client::ReadQueries(*dir_ + "/bundle/queries/cam-1.csv");
  ASSERT_TRUE(queries.ok()) << queries.status();
  v1::PixelToWGS84Request messages, columns;
  for (v1::PixelToWGS84Request* r : {&messages, &columns}) {
    r->set_site_id("e2e-site");
    r->set_camera_id("cam-1");
    r->set_include_horizontal_covariance(true);
  }
  columns.set_columns(true);
  for (const client::QueryPixel& q : *queries) {
    v1::Pixel* p = messages.add_pixels();
    p->set_u_px(q.u_px);
    p->set_v_px(q.v_px);
    columns.add_u_px(q.u_px);
    columns.add_v_px(q.v_px);
  }
  messages.add_pixels()->set_u_px(-50);  // outside the image
  columns.add_u_px(-50);
  columns.add_v_px(0);
  auto m = c->PixelToWGS84(messages);
  auto k = c->PixelToWGS84(columns);
  ASSERT_TRUE(m.ok()) << m.status()
                      << " (CalibratesTheBundleAndLocatesAgainstGroundTruth made the site)";
  ASSERT_TRUE(k.ok()) << k.status();
  EXPECT_EQ(k->locations_size(), 0);
  EXPECT_EQ(k->mapper_version(), m->mapper_version());
  const v1::LocationColumns& col = k->columns();
  const int n = m->locations_size();
  ASSERT_EQ(static_cast<int>(col.status().size()), n);
  ASSERT_EQ(static_cast<int>(col.extrapolated().size()), n);
  for (int len : {col.lat_deg_size(), col.lon_deg_size(), col.alt_m_size(), col.x_lidar_m_size(),
                  col.y_lidar_m_size(), col.z_lidar_m_size(), col.range_m_size(),
                  col.horizontal_error_95_m_size(), col.cov_east_east_m2_size(),
                  col.cov_east_north_m2_size(), col.cov_north_north_m2_size()}) {
    ASSERT_EQ(len, n);
  }
  int ok = 0, with_covariance = 0;
  for (int i = 0; i < n; ++i) {
    const v1::Location& l = m->locations(i);
    ASSERT_EQ(static_cast<int>(static_cast<uint8_t>(col.status()[i])), static_cast<int>(l.status()))
        << i;
    if (l.status() != v1::LOCATION_STATUS_OK) {
      EXPECT_TRUE(std::isnan(col.lat_deg(i)) && std::isnan(col.range_m(i)) &&
                  std::isnan(col.horizontal_error_95_m(i)) && std::isnan(col.cov_east_east_m2(i)))
          << i;
      EXPECT_EQ(col.extrapolated()[i], 0) << i;
      continue;
    }
    ++ok;
    EXPECT_EQ(col.lat_deg(i), l.wgs84().lat_deg()) << i;
    EXPECT_EQ(col.lon_deg(i), l.wgs84().lon_deg()) << i;
    EXPECT_EQ(col.alt_m(i), l.wgs84().alt_m()) << i;
    EXPECT_EQ(col.x_lidar_m(i), l.point_lidar().x_m()) << i;
    EXPECT_EQ(col.y_lidar_m(i), l.point_lidar().y_m()) << i;
    EXPECT_EQ(col.z_lidar_m(i), l.point_lidar().z_m()) << i;
    EXPECT_EQ(col.range_m(i), l.range_m()) << i;
    EXPECT_EQ(col.extrapolated()[i] != 0, l.extrapolated()) << i;
    EXPECT_EQ(col.horizontal_error_95_m(i), l.horizontal_error_95_m()) << i;
    if (l.has_horizontal_covariance_enu()) {
      ++with_covariance;
      EXPECT_EQ(col.cov_east_east_m2(i), l.horizontal_covariance_enu().east_east_m2()) << i;
      EXPECT_EQ(col.cov_east_north_m2(i), l.horizontal_covariance_enu().east_north_m2()) << i;
      EXPECT_EQ(col.cov_north_north_m2(i), l.horizontal_covariance_enu().north_north_m2()) << i;
    } else {
      EXPECT_TRUE(std::isnan(col.cov_east_east_m2(i))) << i;
    }
  }
  EXPECT_GT(ok, n / 2);
  EXPECT_GT(with_covariance, ok / 2);
  EXPECT_EQ(static_cast<int>(static_cast<uint8_t>(col.status()[n - 1])),
            static_cast<int>(v1::LOCATION_STATUS_OUTSIDE_IMAGE));
}

// WGS84ToPixel's columns form (the points as three arrays, the answers as ProjectionColumns)
// answers what its messages do, bit for bit; the located queries project back onto their pixels.
TEST_F(EndToEndTest, ProjectionColumnsAnswerWhatTheMessagesDo) {
  auto c = Connect();
  auto queries = client::ReadQueries(*dir_ + "/bundle/queries/cam-1.csv");
  ASSERT_TRUE(queries.ok()) << queries.status();
  v1::PixelToWGS84Request locate;
  locate.set_site_id("e2e-site");
  locate.set_camera_id("cam-1");
  for (const client::QueryPixel& q : *queries) {
    locate.add_pixels()->set_u_px(q.u_px);
    locate.mutable_pixels()->rbegin()->set_v_px(q.v_px);
  }
  auto located = c->PixelToWGS84(locate);
  ASSERT_TRUE(located.ok()) << located.status()
                            << " (CalibratesTheBundleAndLocatesAgainstGroundTruth made the site)";
  v1::WGS84ToPixelRequest messages, columns;
  for (v1::WGS84ToPixelRequest* r : {&messages, &columns}) {
    r->set_site_id("e2e-site");
    r->set_camera_id("cam-1");
  }
  columns.set_columns(true);
  std::vector<int> pixel_of;  // the query each point came from, -1 for the others
  auto add = [&](double lat, double lon, double alt, int query) {
    v1::GeodeticPoint* p = messages.add_points();
    p->set_lat_deg(lat);
    p->set_lon_deg(lon);
    p->set_alt_m(alt);
    columns.add_lat_deg(lat);
    columns.add_lon_deg(lon);
    columns.add_alt_m(alt);
    pixel_of.push_back(query);
  };
  for (int i = 0; i < located->locations_size(); ++i) {
    const v1::Location& l = located->locations(i);
    if (l.status() != v1::LOCATION_STATUS_OK) continue;
    add(l.wgs84().lat_deg(), l.wgs84().lon_deg(), l.wgs84().alt_m(), i);
    if (pixel_of.size() == 1) {
      // Straight above that point, 10 km up: above the camera, out of its view.
      add(l.wgs84().lat_deg(), l.wgs84().lon_deg(), l.wgs84().alt_m() + 10000, -1);
    }
  }
  add(0, 0, 0, -1);  // beyond the horizon
  auto m = c->WGS84ToPixel(messages);
  auto k = c->WGS84ToPixel(columns);
  ASSERT_TRUE(m.ok()) << m.status();
  ASSERT_TRUE(k.ok()) << k.status();
  EXPECT_EQ(k->projections_size(), 0);
  EXPECT_EQ(k->mapper_version(), m->mapper_version());
  EXPECT_EQ(k->georeference_version(), m->georeference_version());
  const v1::ProjectionColumns& col = k->columns();
  const int n = m->projections_size();
  ASSERT_EQ(n, static_cast<int>(pixel_of.size()));
  ASSERT_EQ(static_cast<int>(col.status().size()), n);
  ASSERT_EQ(col.u_px_size(), n);
  ASSERT_EQ(col.v_px_size(), n);
  ASSERT_EQ(col.depth_m_size(), n);
  int ok = 0;
  for (int i = 0; i < n; ++i) {
    const v1::Projection& p = m->projections(i);
    ASSERT_EQ(static_cast<int>(static_cast<uint8_t>(col.status()[i])), static_cast<int>(p.status()))
        << i;
    EXPECT_EQ(col.depth_m(i), p.depth_m()) << i;
    if (p.status() != v1::PROJECTION_STATUS_OK) {
      EXPECT_TRUE(std::isnan(col.u_px(i)) && std::isnan(col.v_px(i))) << i;
      continue;
    }
    EXPECT_EQ(col.u_px(i), p.u_px()) << i;
    EXPECT_EQ(col.v_px(i), p.v_px()) << i;
    if (pixel_of[i] >= 0) {
      ++ok;
      const v1::Pixel& q = locate.pixels(pixel_of[i]);
      EXPECT_LT(std::hypot(p.u_px() - q.u_px(), p.v_px() - q.v_px()), 25) << i;
    }
  }
  EXPECT_GT(ok, n / 2);
  EXPECT_NE(static_cast<uint8_t>(col.status()[1]), v1::PROJECTION_STATUS_OK);  // 10 km up
  EXPECT_EQ(static_cast<int>(static_cast<uint8_t>(col.status()[n - 1])),
            static_cast<int>(v1::PROJECTION_STATUS_BEYOND_HORIZON));
}

// A TrainMapper whose client gave up (its deadline passed while the pixel table was being
// built) stops, and publishes neither table nor mapper: `roadcalib calibrate` has rolled the site
// back by then, and a late mapper would become current over the older inputs.
TEST_F(EndToEndTest, ATrainMapperItsClientGaveUpOnPublishesNothing) {
  client::ClientOptions o;
  o.target = server_->address();
  o.calibrate_deadline_s = 0.3;  // the table alone takes seconds
  auto connected = Client::Connect(o);
  ASSERT_TRUE(connected.ok());
  std::unique_ptr<Client> c = std::move(*connected);
  ASSERT_TRUE(c->WaitForReady(10).ok());
  v1::ListVersionsRequest lv;
  lv.set_site_id("e2e-site");
  lv.set_kind(v1::ARTIFACT_KIND_MAPPER);
  lv.set_sensor_id("cam-1");
  auto before = c->ListVersions(lv);
  ASSERT_TRUE(before.ok()) << before.status()
                           << " (CalibratesTheBundleAndLocatesAgainstGroundTruth made the site)";
  const size_t blobs_before = [] {
    size_t n = 0;
    for (const auto& e :
         fs::recursive_directory_iterator(fs::path(*dir_) / "registry/sites/e2e-site")) {
      n += e.is_regular_file() && e.path().parent_path().filename() == "blobs";
    }
    return n;
  }();
  const size_t log_before = server_->log().size();
  v1::TrainMapperRequest train;
  train.set_site_id("e2e-site");
  train.set_camera_id("cam-1");
  // A stride no other test uses: its table would be a new blob, not one already stored.
  train.mutable_options()->set_pixel_table_stride_px(3);
  auto trained = c->TrainMapper(train);
  ASSERT_EQ(trained.status().code(), absl::StatusCode::kDeadlineExceeded) << trained.status();
  // The server's own line for the call says it stopped; wait for it (the table's rows poll).
  std::string line;
  for (int i = 0; i < 300 && line.empty(); ++i) {
    const std::string log = server_->log().substr(log_before);
    for (absl::string_view l : absl::StrSplit(log, '\n')) {
      if (absl::StrContains(l, "\"rpc\":\"TrainMapper\"")) line = std::string(l);
    }
    if (line.empty()) std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  ASSERT_FALSE(line.empty()) << server_->log().substr(log_before);
  EXPECT_TRUE(absl::StrContains(line, "\"code\":\"DEADLINE_EXCEEDED\"")) << line;
  EXPECT_FALSE(absl::StrContains(line, "stays published")) << line;
  const double duration_ms = LoggedDurationMs(line);
  EXPECT_GE(duration_ms, 0) << line;
  EXPECT_LT(duration_ms, 5000) << line;
  client::ClientOptions patient;
  patient.target = server_->address();
  auto reader = Client::Connect(patient);
  ASSERT_TRUE(reader.ok());
  auto after = (*reader)->ListVersions(lv);
  ASSERT_TRUE(after.ok()) << after.status();
  EXPECT_EQ(after->versions_size(), before->versions_size());
  size_t blobs_after = 0;
  for (const auto& e :
       fs::recursive_directory_iterator(fs::path(*dir_) / "registry/sites/e2e-site")) {
    blobs_after += e.is_regular_file() && e.path().parent_path().filename() == "blobs";
  }
  EXPECT_EQ(blobs_after, blobs_before);
}

TEST_F(EndToEndTest, CliNamesTheMissingFile) {
  const std::string copy = *dir_ + "/broken";
  fs::copy(*dir_ + "/bundle", copy, fs::copy_options::recursive);
  const std::string cones = copy + "/pairs/cam-1__lidar-1/cones.csv";
  ASSERT_TRUE(fs::remove(cones));
  CommandResult r = RunCommand(
      {BinDir() + "/roadcalib", "calibrate", "--server", server_->address(), "--bundle", copy});
  EXPECT_NE(r.exit_code, 0);
  EXPECT_NE(r.err.find("cones.csv"), std::string::npos) << r.err;

  // A bundle the server would refuse at its extrinsics (3 cones) publishes nothing at all: the
  // site's earlier calibration, if any, stays whole, with nothing stale.
  fs::remove_all(copy);
  fs::copy(*dir_ + "/bundle", copy, fs::copy_options::recursive);
  {
    std::ifstream in(cones);
    std::string text, line;
    for (int n = 0; n < 4 && std::getline(in, line); ++n) text += line + "\n";  // header + 3
    in.close();
    std::ofstream(cones) << text;
  }
  auto c = Connect();
  v1::GetSiteRequest get;
  get.set_site_id("e2e-site");
  const absl::StatusOr<v1::GetSiteResponse> before = c->GetSite(get);
  CommandResult few = RunCommand(
      {BinDir() + "/roadcalib", "calibrate", "--server", server_->address(), "--bundle", copy});
  EXPECT_EQ(few.exit_code, 2) << few.err;  // the bundle's fault, as one that does not read
  EXPECT_NE(few.err.find("cones.csv: 3 row(s); the format needs at least 6"), std::string::npos)
      << few.err;
  // A scan cut short (a copy interrupted): found before anything is published, exit 2 too.
  fs::remove_all(copy);
  fs::copy(*dir_ + "/bundle", copy, fs::copy_options::recursive);
  for (const auto& e : fs::directory_iterator(copy + "/lidars/lidar-1")) {
    if (e.path().filename().string().rfind("road.", 0) == 0) {
      fs::resize_file(e.path(), fs::file_size(e.path()) / 2);
    }
  }
  CommandResult cut = RunCommand(
      {BinDir() + "/roadcalib", "calibrate", "--server", server_->address(), "--bundle", copy});
  EXPECT_EQ(cut.exit_code, 2) << cut.err;
  EXPECT_NE(cut.err.find("road."), std::string::npos) << cut.err;
  EXPECT_NE(cut.err.find("(nothing was published)"), std::string::npos) << cut.err;
  const absl::StatusOr<v1::GetSiteResponse> after = c->GetSite(get);
  ASSERT_EQ(before.ok(), after.ok()) << after.status();
  if (before.ok()) {
    EXPECT_EQ(before->DebugString(), after->DebugString());
  }

  CommandResult help = RunCommand({BinDir() + "/roadcalib", "calibrate", "--help"});
  EXPECT_EQ(help.exit_code, 0);
  EXPECT_NE(help.out.find("--bundle"), std::string::npos);
  EXPECT_NE(help.out.find("--fit_sampling_seed"), std::string::npos);
  CommandResult seed =
      RunCommand({BinDir() + "/roadcalib", "calibrate", "--server", server_->address(), "--bundle",
                  copy, "--fit_sampling_seed", "-1"});
  EXPECT_EQ(seed.exit_code, 2);
  EXPECT_NE(seed.err.find("--fit_sampling_seed"), std::string::npos) << seed.err;
}

// What the server answers when `step` gets the bundle's request, on a scratch site (with the
// intrinsics SolveExtrinsics needs): "Georeference: control_points[1].id: ...", as calibrate
// reports it after the code its error line names once.
std::string ServerAnswer(Client& c, client::Bundle b, const std::string& step,
                         const std::string& scratch_site) {
  b.site.set_site_id(scratch_site);
  v1::PutSiteRequest put;
  *put.mutable_site() = b.site;
  EXPECT_TRUE(c.PutSite(put).ok());
  const client::BundleCamera& cam = b.cameras.at(0);
  const client::BundleLidar& lidar = b.lidars.at(0);
  auto intrinsics = [&]() -> absl::Status {
    if (cam.intrinsics) {
      v1::PutIntrinsicsRequest r;
      r.set_site_id(scratch_site);
      r.set_camera_id(cam.id);
      *r.mutable_intrinsics() = *cam.intrinsics;
      return c.PutIntrinsics(r).status();
    }
    v1::CalibrateIntrinsicsRequest r = *cam.checkerboard;
    r.set_site_id(scratch_site);
    r.set_camera_id(cam.id);
    return c.CalibrateIntrinsics(r).status();
  };
  absl::Status s;
  if (step == "PutIntrinsics") {
    s = intrinsics();
  } else if (step == "Georeference") {
    v1::GeoreferenceRequest r;
    r.set_site_id(scratch_site);
    r.set_lidar_id(lidar.id);
    for (const v1::ControlPoint& cp : lidar.control_points) *r.add_control_points() = cp;
    s = c.Georeference(r).status();
  } else if (step == "FitRoad") {
    v1::FitRoadRequest r;
    r.set_site_id(scratch_site);
    r.set_lidar_id(lidar.id);
    r.set_points_xyzi(client::ReadLidarCloud(lidar).value());
    s = c.FitRoad(r).status();
  } else if (step == "SolveExtrinsics") {
    EXPECT_TRUE(intrinsics().ok());
    v1::SolveExtrinsicsRequest r;
    r.set_site_id(scratch_site);
    r.set_camera_id(cam.id);
    for (const v1::Correspondence& cone : cam.cones) *r.add_correspondences() = cone;
    s = c.SolveExtrinsics(r).status();
  }
  EXPECT_FALSE(s.ok()) << step << " takes the request";
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  return absl::StrCat(step, ": ", s.message());
}

// A bundle the server would refuse at a later step than the first is refused before the first
// call, with the server's own words for the field at fault: the registry holds not one new version
// and the site's earlier calibration stays current, nothing stale.
TEST_F(EndToEndTest, CalibrateRefusesWhatALaterStepWouldRefuseAndPublishesNothing) {
  auto c = Connect();
  const std::string site = "e2e-refuse", base = *dir_ + "/refuse";
  ASSERT_NO_FATAL_FAILURE(CalibrateCopyAs(*c, *dir_ + "/bundle", base, "e2e-site", site));
  auto registry_files = [&](const std::string& id) {
    std::vector<std::string> out;
    std::error_code ec;
    for (auto it = fs::recursive_directory_iterator(*dir_ + "/registry/sites/" + id, ec);
         !ec && it != fs::recursive_directory_iterator(); it.increment(ec)) {
      if (it->is_regular_file()) out.push_back(it->path().filename().string());
    }
    std::sort(out.begin(), out.end());
    return absl::StrJoin(out, " ");
  };
  // Each current artifact's version, and whether it is stale.
  auto current = [&](const std::string& id) { return CurrentArtifacts(*c, id, false); };
  const std::string before = current(site), files_before = registry_files(site);
  ASSERT_EQ(before.find("stale"), std::string::npos) << before;

  const std::string cam = "/cameras/cam-1/intrinsics.yaml";
  const std::string cps = "/lidars/lidar-1/control_points.csv";
  const std::string cones = "/pairs/cam-1__lidar-1/cones.csv";
  struct Case {
    std::string name;
    std::function<void(const std::string& dir)> edit;
    std::string step, field;
  };
  const std::vector<Case> cases = {
      {"recalibrate with a new fx and a repeated control point id",
       [&](const std::string& d) {
         EditFile(d + cam, R"(data: \[ [^,]+,)", "data: [ 1.19e+03,");
         EditCsvCell(d + cps, 1, "id", "gcp-1");
       },
       "Georeference", "control_points[1].id: 'gcp-1' repeats control_points[0]"},
      {"a repeated cone id", [&](const std::string& d) { EditCsvCell(d + cones, 1, "id", "c01"); },
       "SolveExtrinsics", "correspondences[1].id: 'c01' repeats correspondences[0]"},
      {"a survey along one line",
       [&](const std::string& d) {
         for (size_t i = 0; i < 6; ++i) {
           EditCsvCell(d + cps, i, "lat", absl::StrCat(48.2370 + 1e-4 * i));
           EditCsvCell(d + cps, i, "lon", "11.6374");
           EditCsvCell(d + cps, i, "alt", "540");
         }
       },
       "Georeference", "control_points: the surveyed points are (nearly) collinear"},
      {"a latitude of 148.2",
       [&](const std::string& d) { EditCsvCell(d + cps, 2, "lat", "148.2"); }, "Georeference",
       "control_points[2].wgs84.lat_deg"},
      {"a sigma_h of -1", [&](const std::string& d) { EditCsvCell(d + cps, 2, "sigma_h", "-1"); },
       "Georeference", "control_points[2].sigma_h_m/sigma_v_m"},
      {"a scan of no points",
       [&](const std::string& d) {
         std::ofstream(d + "/lidars/lidar-1/road.pcd", std::ios::trunc)
             << "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
                "WIDTH 0\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 0\nDATA binary\n";
       },
       "FitRoad", "points_xyzi: empty"},
      {"cx = 96832",
       [&](const std::string& d) {
         EditFile(d + cam, R"((data: \[ [^,]+, [^,]+, )[^,]+,)", "$019.6832e+04,");
       },
       "PutIntrinsics", "intrinsics.cx_px/cy_px"},
  };
  // The CLI names a row the server numbers by its id as well ("correspondences[0].u_px/v_px (id
  // 'c01')"): the server's answer with the bundle's ids is what it must say.
  const auto with_ids = [](const std::string& answer, const client::Bundle& b) {
    return client::WithRowIds(
        client::WithRowIds(answer, "correspondences", client::IdsOf(b.cameras[0].cones)),
        "control_points", client::IdsOf(b.lidars[0].control_points));
  };
  int n = 0;
  for (const Case& k : cases) {
    SCOPED_TRACE(k.name);
    const std::string dir = absl::StrCat(base, "-", n);
    fs::copy(base, dir, fs::copy_options::recursive);
    k.edit(dir);
    auto bad = client::ReadBundle(dir);
    ASSERT_TRUE(bad.ok()) << bad.status();
    const std::string answer =
        with_ids(ServerAnswer(*c, *bad, k.step, absl::StrCat("e2e-scratch-", n++)), *bad);
    EXPECT_NE(answer.find(k.field), std::string::npos) << answer;
    CommandResult r = RunCommand(
        {BinDir() + "/roadcalib", "calibrate", "--server", server_->address(), "--bundle", dir});
    EXPECT_EQ(r.exit_code, 2);
    EXPECT_NE(r.err.find(answer), std::string::npos) << r.err << "\nthe server: " << answer;
    EXPECT_NE(r.err.find("(nothing was published)"), std::string::npos) << r.err;
    EXPECT_EQ(current(site), before);
    EXPECT_EQ(registry_files(site), files_before);
  }

  // A checkerboard camera: its cones are checked against corners.yaml's image size, before the
  // site exists.
  SimulatorOptions sim;
  sim.seed = 7;
  sim.site_id = "e2e-refuse-cb";
  sim.checkerboard_corners = true;
  const std::string cb = *dir_ + "/refuse-cb";
  ASSERT_TRUE(WriteSimulatedSite(sim, cb).ok());
  EditCsvCell(cb + cones, 0, "v", "2000");
  auto bad = client::ReadBundle(cb);
  ASSERT_TRUE(bad.ok()) << bad.status();
  ASSERT_TRUE(bad->cameras[0].checkerboard.has_value());
  const std::string answer =
      with_ids(ServerAnswer(*c, *bad, "SolveExtrinsics", "e2e-scratch-cb"), *bad);
  EXPECT_NE(answer.find("correspondences[0].u_px/v_px"), std::string::npos) << answer;
  CommandResult r = RunCommand(
      {BinDir() + "/roadcalib", "calibrate", "--server", server_->address(), "--bundle", cb});
  EXPECT_EQ(r.exit_code, 2);
  EXPECT_NE(r.err.find(answer), std::string::npos) << r.err << "\nthe server: " << answer;
  EXPECT_EQ(registry_files("e2e-refuse-cb"), "");
  v1::GetSiteRequest get;
  get.set_site_id("e2e-refuse-cb");
  EXPECT_TRUE(absl::IsNotFound(c->GetSite(get).status()));
}

// Retention through the CLI. A camera recalibrated on new intrinsics leaves its first versions
// and pixel table behind: `roadcalib prune` lists them in a dry run (removing nothing), then
// removes them, and the site locates from its current mapper as before. A deleted site then goes
// from the trash once old enough.
TEST_F(EndToEndTest, PruneRemovesWhatNothingCurrentNeedsAndTheTrashEmpties) {
  auto c = Connect();
  const std::string site = "e2e-refuse";
  v1::PixelToWGS84Request loc;
  loc.set_site_id(site);
  loc.set_camera_id("cam-1");
  for (double u : {800.0, 960.0, 1120.0}) {
    auto* p = loc.add_pixels();
    p->set_u_px(u);
    p->set_v_px(900);
  }
  ASSERT_TRUE(c->PixelToWGS84(loc).ok())
      << "(CalibrateRefusesWhatALaterStepWouldRefuseAndPublishesNothing made the site)";
  v1::GetCalibrationRequest gc;
  gc.set_site_id(site);
  gc.set_camera_id("cam-1");
  auto cal = c->GetCalibration(gc);
  ASSERT_TRUE(cal.ok()) << cal.status();
  v1::PutIntrinsicsRequest put;
  put.set_site_id(site);
  put.set_camera_id("cam-1");
  *put.mutable_intrinsics() = cal->intrinsics();
  put.mutable_intrinsics()->set_fx_px(cal->intrinsics().fx_px() + 0.5);
  ASSERT_TRUE(c->PutIntrinsics(put).ok());
  v1::SolveExtrinsicsRequest solve;
  solve.set_site_id(site);
  solve.set_camera_id("cam-1");
  for (const v1::Correspondence& cone : cal->correspondences()) *solve.add_correspondences() = cone;
  ASSERT_TRUE(c->SolveExtrinsics(solve).ok());
  v1::TrainMapperRequest train;
  train.set_site_id(site);
  train.set_camera_id("cam-1");
  auto trained = c->TrainMapper(train);
  ASSERT_TRUE(trained.ok()) << trained.status();
  const fs::path root = fs::path(*dir_) / "registry/sites" / site;
  auto tables = [&] {
    std::set<std::string> out;
    for (const auto& e : fs::directory_iterator(root / "blobs")) {
      out.insert(e.path().filename().string());
    }
    return out;
  };
  // Both tables older than the hour PruneSite leaves a table no version names yet.
  for (const std::string& t : tables()) {
    fs::last_write_time(root / "blobs" / t,
                        fs::file_time_type::clock::now() - std::chrono::hours(2));
  }
  ASSERT_EQ(tables().size(), 2u);
  const fs::path old_mapper = root / "mapper/cam-1/v00000000000000000001.rca";
  ASSERT_TRUE(fs::exists(old_mapper));
  auto prune = [&](const std::vector<std::string>& flags) {
    std::vector<std::string> argv = {BinDir() + "/roadcalib", "prune", "--server",
                                     server_->address()};
    argv.insert(argv.end(), flags.begin(), flags.end());
    return RunCommand(argv);
  };
  CommandResult dry = prune({"--site", site, "--keep_versions", "1", "--dry_run", "true"});
  ASSERT_EQ(dry.exit_code, 0) << dry.err;
  EXPECT_NE(dry.out.find("would remove 3 versions and 1 pixel tables of 1 sites"),
            std::string::npos)
      << dry.out;
  EXPECT_TRUE(fs::exists(old_mapper));
  EXPECT_EQ(tables().size(), 2u);

  CommandResult pruned = prune({"--site", site, "--keep_versions", "1"});
  ASSERT_EQ(pruned.exit_code, 0) << pruned.err;
  EXPECT_NE(pruned.out.find("removed 3 versions and 1 pixel tables of 1 sites"), std::string::npos)
      << pruned.out;  // intrinsics, extrinsics and mapper v1
  EXPECT_FALSE(fs::exists(old_mapper));
  EXPECT_EQ(tables().size(), 1u);
  auto after = c->PixelToWGS84(loc);
  ASSERT_TRUE(after.ok()) << after.status();
  EXPECT_EQ(after->mapper_version(), 2u);
  for (const v1::Location& l : after->locations()) {
    EXPECT_EQ(l.status(), v1::LOCATION_STATUS_OK);
  }
  v1::GetSiteRequest get;
  get.set_site_id(site);
  get.set_verify_pixel_tables(true);
  auto shown = c->GetSite(get);
  ASSERT_TRUE(shown.ok()) << shown.status();
  EXPECT_EQ(shown->damaged_artifacts_size(), 0);
  CommandResult again = prune({"--site", site, "--keep_versions", "1"});
  EXPECT_NE(again.out.find("removed 0 versions and 0 pixel tables of 1 sites"), std::string::npos)
      << again.out;
  for (const std::vector<std::string>& bad :
       {std::vector<std::string>{"--keep_versions", "0"}, std::vector<std::string>{},
        std::vector<std::string>{"--trash_min_age_days", "0"},
        std::vector<std::string>{"--site", site, "--trash_min_age_days", "1"}}) {
    CommandResult r = prune(bad);
    EXPECT_EQ(r.exit_code, 2) << absl::StrJoin(bad, " ") << ": " << r.err;
  }

  CommandResult del = RunCommand({BinDir() + "/roadcalib", "delete", "--server", server_->address(),
                                  "--site", site, "--confirm", site});
  ASSERT_EQ(del.exit_code, 0) << del.err;
  const size_t at = del.out.find("trash/");
  ASSERT_NE(at, std::string::npos) << del.out;
  const std::string entry = std::string(absl::StripTrailingAsciiWhitespace(del.out.substr(at + 6)));
  const fs::path trashed = fs::path(*dir_) / "registry/trash" / entry;
  ASSERT_TRUE(fs::exists(trashed)) << trashed;
  // Listed, put back (locating as before), deleted again.
  CommandResult listed =
      RunCommand({BinDir() + "/roadcalib", "trash", "--server", server_->address()});
  ASSERT_EQ(listed.exit_code, 0) << listed.err;
  EXPECT_NE(listed.out.find(entry), std::string::npos) << listed.out;
  CommandResult undeleted = RunCommand(
      {BinDir() + "/roadcalib", "undelete", "--server", server_->address(), "--trash_name", entry});
  ASSERT_EQ(undeleted.exit_code, 0) << undeleted.err;
  EXPECT_EQ(undeleted.out, "site " + site + " is back from trash/" + entry + "\n");
  auto back = c->PixelToWGS84(loc);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(back->mapper_version(), 2u);
  CommandResult again_gone = RunCommand(
      {BinDir() + "/roadcalib", "undelete", "--server", server_->address(), "--trash_name", entry});
  EXPECT_EQ(again_gone.exit_code, 1);
  EXPECT_NE(again_gone.err.find("NOT_FOUND"), std::string::npos) << again_gone.err;
  del = RunCommand({BinDir() + "/roadcalib", "delete", "--server", server_->address(), "--site",
                    site, "--confirm", site});
  ASSERT_EQ(del.exit_code, 0) << del.err;
  const size_t at2 = del.out.find("trash/");
  ASSERT_NE(at2, std::string::npos) << del.out;
  const std::string entry2 =
      std::string(absl::StripTrailingAsciiWhitespace(del.out.substr(at2 + 6)));
  const fs::path trashed2 = fs::path(*dir_) / "registry/trash" / entry2;
  ASSERT_TRUE(fs::exists(trashed2)) << trashed2;
  CommandResult young = prune({"--trash_min_age_days", "1"});
  ASSERT_EQ(young.exit_code, 0) << young.err;
  EXPECT_NE(young.out.find("trash: removed 0 deleted sites"), std::string::npos) << young.out;
  EXPECT_TRUE(fs::exists(trashed2));
  CommandResult purged = prune({"--trash_min_age_days", "0.00000001"});
  ASSERT_EQ(purged.exit_code, 0) << purged.err;
  EXPECT_NE(purged.out.find("trash: removed " + entry2), std::string::npos) << purged.out;
  EXPECT_FALSE(fs::exists(trashed2));
  // The server's log keeps what each removed, and at whose request (no tokens here: "-").
  const std::string log = server_->log();
  EXPECT_NE(log.find("PruneSite 'e2e-refuse' (keep 1) by -: removed 3 versions and 1 pixel tables"),
            std::string::npos);
  EXPECT_NE(log.find("PurgeTrash by -: removed trash/" + entry2), std::string::npos);
  EXPECT_NE(log.find("UndeleteSite by -: trash/" + entry + " is site '" + site + "' again"),
            std::string::npos);
}

// A bundle only a step's computation can refuse (cones whose pixels belong to other cones: no pose
// explains them) fails after the first steps published new versions; calibrate then makes the
// site's earlier versions current again, so its calibration is the one before the run, nothing
// stale.
TEST_F(EndToEndTest, CalibrateRestoresTheEarlierCalibrationWhenALaterStepFails) {
  auto c = Connect();
  const std::string site = "e2e-restore", base = *dir_ + "/restore";
  ASSERT_NO_FATAL_FAILURE(CalibrateCopyAs(*c, *dir_ + "/bundle", base, "e2e-site", site));
  // Each current artifact's content digest, and whether it is stale.
  auto current = [&]() { return CurrentArtifacts(*c, site, true); };
  const std::string before = current();
  ASSERT_EQ(before.rfind("GetSite: ", 0), std::string::npos) << before;
  ASSERT_EQ(before.find("stale"), std::string::npos) << before;

  const std::string bad = *dir_ + "/restore-bad";
  fs::copy(base, bad, fs::copy_options::recursive);
  EditFile(bad + "/cameras/cam-1/intrinsics.yaml", R"(data: \[ [^,]+,)", "data: [ 1.19e+03,");
  const std::string cones = bad + "/pairs/cam-1__lidar-1/cones.csv";
  auto table = client::CsvTable::Read(cones);
  ASSERT_TRUE(table.ok()) << table.status();
  for (size_t r = 0; r < table->rows(); ++r) {
    const size_t from = (r + 7) % table->rows();
    EditCsvCell(cones, r, "u", absl::StrCat(*table->Num(from, "u")));
    EditCsvCell(cones, r, "v", absl::StrCat(*table->Num(from, "v")));
  }
  CommandResult r = RunCommand(
      {BinDir() + "/roadcalib", "calibrate", "--server", server_->address(), "--bundle", bad});
  EXPECT_NE(r.exit_code, 0);
  // The pair's file is named: a site of several cameras says which one.
  EXPECT_NE(r.err.find("INVALID_ARGUMENT: pairs/cam-1__lidar-1/cones.csv: SolveExtrinsics: no pose "
                       "explains"),
            std::string::npos)
      << r.err;
  EXPECT_NE(r.err.find("(4 earlier version(s) made current again)"), std::string::npos) << r.err;
  EXPECT_NE(r.out.find("[restore] intrinsics cam-1: v1 current again (as v3)"), std::string::npos)
      << r.out;
  EXPECT_EQ(current(), before);
}

// roadcalib batch over three bundles, one broken: the others calibrate, the failure is named, the
// exit code says so; a rerun skips what is up to date; once repaired, only that site runs.
TEST_F(EndToEndTest, BatchCalibratesResumesAndReportsFailures) {
  const std::string root = *dir_ + "/batch";
  for (int seed : {31, 32, 33}) {
    SimulatorOptions sim;
    sim.seed = seed;
    sim.site_id = absl::StrCat("batch-", seed);
    ASSERT_TRUE(WriteSimulatedSite(sim, absl::StrCat(root, "/site-", seed)).ok());
  }
  const std::string cones = root + "/site-32/pairs/cam-1__lidar-1/cones.csv";
  const std::string saved = root + "/cones.csv.saved";
  fs::rename(cones, saved);
  const std::string report = *dir_ + "/batch-report.json";
  auto run = [&] {
    return RunCommand({BinDir() + "/roadcalib", "batch", "--server", server_->address(),
                       "--bundles", root, "--parallel", "2", "--report", report});
  };
  auto read_report = [&] {
    std::ifstream f(report);
    return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  };
  CommandResult first = run();
  EXPECT_EQ(first.exit_code, 1) << first.out << first.err;
  std::string json = read_report();
  EXPECT_NE(json.find("\"calibrated\":2,\"skipped\":0,\"failed\":1"), std::string::npos) << json;
  EXPECT_NE(json.find("cones.csv"), std::string::npos) << json;  // the reason names the file
  // ...its code, and the site, whose site.yaml reads though its cones do not.
  EXPECT_NE(json.find("\"site_id\":\"batch-32\",\"status\":\"failed\""), std::string::npos) << json;
  EXPECT_NE(json.find("\"reason\":\"NOT_FOUND: "), std::string::npos) << json;
  EXPECT_NE(first.out.find("batch-31"), std::string::npos) << first.out;
  EXPECT_NE(first.err.find("3/3 sites, 1 failed"), std::string::npos) << first.err;

  CommandResult second = run();
  EXPECT_EQ(second.exit_code, 1);
  json = read_report();
  EXPECT_NE(json.find("\"calibrated\":0,\"skipped\":2,\"failed\":1"), std::string::npos) << json;

  fs::rename(saved, cones);
  CommandResult third = run();
  EXPECT_EQ(third.exit_code, 0) << third.out << third.err;
  json = read_report();
  EXPECT_NE(json.find("\"calibrated\":1,\"skipped\":2,\"failed\":0"), std::string::npos) << json;
  std::cout << third.out;

  // A list file works too, and a bundle whose inputs changed is recalibrated.
  std::ofstream(root + "/list.txt") << "# two of them\nsite-31\nsite-33\n";
  std::ofstream(root + "/site-33/lidars/lidar-1/control_points.csv", std::ios::app) << "\n";
  CommandResult listed =
      RunCommand({BinDir() + "/roadcalib", "batch", "--server", server_->address(), "--bundles",
                  root + "/list.txt", "--report", report});
  EXPECT_EQ(listed.exit_code, 0) << listed.out << listed.err;
  json = read_report();
  EXPECT_NE(json.find("\"calibrated\":1,\"skipped\":1,\"failed\":0"), std::string::npos) << json;
  CommandResult none = RunCommand({BinDir() + "/roadcalib", "batch", "--server", server_->address(),
                                   "--bundles", *dir_ + "/nothing-here"});
  EXPECT_EQ(none.exit_code, 2);

  // The platform's labels and the site's mode survive a recalibration (the bundle has neither).
  auto c = Connect();
  v1::GetSiteRequest get;
  get.set_site_id("batch-31");
  auto site = c->GetSite(get);
  ASSERT_TRUE(site.ok()) << site.status();
  v1::PutSiteRequest labelled;
  *labelled.mutable_site() = site->site();
  (*labelled.mutable_site()->mutable_labels())["owner"] = "city-of-munich";
  ASSERT_TRUE(c->PutSite(labelled).ok());
  // Another pose solved since (from one cone fewer) and a mapper on it: the site no longer holds
  // what the batch left, so it runs again, although its inputs are the same and nothing is stale.
  v1::SolveExtrinsicsRequest fewer;
  fewer.set_site_id("batch-31");
  fewer.set_camera_id("cam-1");
  auto bundle31 = client::ReadBundle(root + "/site-31");
  ASSERT_TRUE(bundle31.ok()) << bundle31.status();
  for (size_t i = 0; i + 1 < bundle31->cameras[0].cones.size(); ++i) {
    *fewer.add_correspondences() = bundle31->cameras[0].cones[i];
  }
  ASSERT_TRUE(c->SolveExtrinsics(fewer).ok());
  v1::TrainMapperRequest retrain;  // so that nothing is stale: only the fingerprint can tell
  retrain.set_site_id("batch-31");
  retrain.set_camera_id("cam-1");
  ASSERT_TRUE(c->TrainMapper(retrain).ok());
  auto run31 = [&] {
    CommandResult r = RunCommand({BinDir() + "/roadcalib", "batch", "--server", server_->address(),
                                  "--bundles", root + "/site-31", "--report", report});
    EXPECT_EQ(r.exit_code, 0) << r.out << r.err;
    return read_report();
  };
  json = run31();
  EXPECT_NE(json.find("\"calibrated\":1,\"skipped\":0,\"failed\":0"), std::string::npos) << json;
  site = c->GetSite(get);
  ASSERT_TRUE(site.ok());
  EXPECT_EQ(site->site().labels().at("owner"), "city-of-munich");
  EXPECT_EQ(site->site().labels().count(client::kBatchDigestLabel), 1u);
  EXPECT_NE(run31().find("\"calibrated\":0,\"skipped\":1"), std::string::npos);
  // A platform's label changed: still up to date. The origin changed: not.
  site = c->GetSite(get);
  ASSERT_TRUE(site.ok());
  *labelled.mutable_site() = site->site();
  (*labelled.mutable_site()->mutable_labels())["owner"] = "city-of-munich, north";
  ASSERT_TRUE(c->PutSite(labelled).ok());
  EXPECT_NE(run31().find("\"calibrated\":0,\"skipped\":1"), std::string::npos);
  site = c->GetSite(get);
  ASSERT_TRUE(site.ok());
  *labelled.mutable_site() = site->site();
  labelled.mutable_site()->mutable_origin()->set_lat_deg(site->site().origin().lat_deg() + 1e-6);
  ASSERT_TRUE(c->PutSite(labelled).ok());
  EXPECT_NE(run31().find("\"calibrated\":1,\"skipped\":0"), std::string::npos);

  // A road model computed by an older FitRoad (here: before versions were recorded), the same
  // content: show calls it outdated, batch recalibrates the site unless told to keep it.
  {
    auto registry = server::Registry::Open(*dir_ + "/registry", false);
    ASSERT_TRUE(registry.ok()) << registry.status();
    auto road = (*registry)->ReadLatest("batch-31", v1::ARTIFACT_KIND_ROAD_MODEL, "lidar-1");
    ASSERT_TRUE(road.ok()) << road.status();
    EXPECT_EQ(road->metadata().algorithm(), absl::StrCat("FitRoad/", kRoadFitAlgorithm));
    road->mutable_metadata()->clear_algorithm();
    ASSERT_TRUE(
        (*registry)->Publish("batch-31", v1::ARTIFACT_KIND_ROAD_MODEL, "lidar-1", *road).ok());
  }
  CommandResult show = RunCommand(
      {BinDir() + "/roadcalib", "show", "--server", server_->address(), "--site", "batch-31"});
  EXPECT_EQ(show.exit_code, 0) << show.err;
  EXPECT_NE(show.out.find("OUTDATED: computed by an older FitRoad (before versions were "
                          "recorded), this server runs FitRoad/"),
            std::string::npos)
      << show.out;
  EXPECT_EQ(show.out.find("STALE"), std::string::npos) << show.out;
  CommandResult kept =
      RunCommand({BinDir() + "/roadcalib", "batch", "--server", server_->address(), "--bundles",
                  root + "/site-31", "--report", report, "--keep_outdated", "true"});
  EXPECT_EQ(kept.exit_code, 0) << kept.out << kept.err;
  EXPECT_NE(read_report().find("\"calibrated\":0,\"skipped\":1"), std::string::npos);
  EXPECT_NE(run31().find("\"calibrated\":1,\"skipped\":0"), std::string::npos);
  site = c->GetSite(get);
  ASSERT_TRUE(site.ok());
  for (const v1::CurrentArtifact& a : site->artifacts()) {
    EXPECT_FALSE(a.outdated()) << a.outdated_reason();
  }
  EXPECT_NE(run31().find("\"calibrated\":0,\"skipped\":1"), std::string::npos);

  // Two bundles of one site in one run: neither runs.
  const std::string dup = *dir_ + "/batch-dup";
  fs::create_directories(dup);
  fs::copy(root + "/site-31", dup + "/a", fs::copy_options::recursive);
  CopyBundleAs(root + "/site-33", dup + "/b", "batch-33", "batch-31");
  CommandResult shared = RunCommand({BinDir() + "/roadcalib", "batch", "--server",
                                     server_->address(), "--bundles", dup, "--report", report});
  EXPECT_EQ(shared.exit_code, 1);
  json = read_report();
  EXPECT_NE(json.find("\"calibrated\":0,\"skipped\":0,\"failed\":2"), std::string::npos) << json;
  EXPECT_NE(json.find("is in 2 bundles of this run"), std::string::npos) << json;
}

// A server restarted while `batch` runs (a rolling update) cuts the chain of the site in flight:
// batch runs that site again once the server answers, and every site ends calibrated. A server
// that does not come back fails the site in flight after the wait, and the rest at once.
TEST_F(EndToEndTest, BatchRidesOutAServerRestart) {
  const std::string root = *dir_ + "/batch-restart", registry = *dir_ + "/restart-registry";
  for (int seed : {41, 42, 43}) {
    SimulatorOptions sim;
    sim.seed = seed;
    sim.site_id = absl::StrCat("restart-", seed);
    ASSERT_TRUE(WriteSimulatedSite(sim, absl::StrCat(root, "/site-", seed)).ok());
  }
  ServerProcess replica;
  ASSERT_TRUE(replica.Start(registry)) << replica.log();
  const int port = replica.port();
  const std::string report = *dir_ + "/restart-report.json";
  CommandResult run;
  std::thread batch([&] {
    run = RunCommand({BinDir() + "/roadcalib", "batch", "--server", replica.address(), "--bundles",
                      root, "--parallel", "1", "--report", report});
  });
  // Restart once the first site's chain has begun (its configuration is published first).
  const auto t0 = std::chrono::steady_clock::now();
  while (!fs::exists(registry + "/sites/restart-41") &&
         std::chrono::steady_clock::now() - t0 < std::chrono::seconds(20)) {
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  EXPECT_EQ(replica.Stop(), 0);
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  ASSERT_TRUE(replica.Start(registry, {}, port)) << replica.log();
  batch.join();
  EXPECT_EQ(run.exit_code, 0) << run.out << run.err;
  const std::string json = ReadWholeFile(report);
  EXPECT_NE(json.find("\"calibrated\":3,\"skipped\":0,\"failed\":0"), std::string::npos) << json;
  // UNAVAILABLE once the server is gone, or CANCELLED for a step its drain cut.
  EXPECT_NE(json.find("\"reruns\":[\"cut by "), std::string::npos) << json;
  EXPECT_NE(run.err.find("restart-41 ok (run again 1 time(s): the server went away)"),
            std::string::npos)
      << run.err;

  // Gone for good: the site in flight fails after the wait, and the other two at once.
  ASSERT_TRUE(fs::remove_all(registry + "/sites") > 0);
  std::thread gone([&] {
    run = RunCommand({BinDir() + "/roadcalib", "batch", "--server", replica.address(), "--bundles",
                      root, "--parallel", "1", "--report", report, "--restart_wait_s", "2"});
  });
  const auto t1 = std::chrono::steady_clock::now();
  while (!fs::exists(registry + "/sites/restart-41") &&
         std::chrono::steady_clock::now() - t1 < std::chrono::seconds(20)) {
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  EXPECT_EQ(replica.Stop(), 0);
  gone.join();
  EXPECT_EQ(run.exit_code, 1);
  const std::string failed = ReadWholeFile(report);
  EXPECT_NE(failed.find("\"calibrated\":0,\"skipped\":0,\"failed\":3"), std::string::npos)
      << failed;
  EXPECT_EQ(CountOf(failed, "(the server did not serve again within 2 s)"), 1) << failed;
  std::cout << failed;
}

// A flipped byte in a calibrated site's pixel table: GetSite sees it only when asked to read the
// tables, as show and batch ask. show exits 1 naming it; batch recalibrates the site instead of
// skipping it as up to date, which writes the table afresh.
TEST_F(EndToEndTest, ShowAndBatchSeeADamagedPixelTable) {
  const std::string site = "e2e-damaged-table", bundle = *dir_ + "/damaged-table";
  SimulatorOptions sim;
  sim.seed = 34;
  sim.site_id = site;
  ASSERT_TRUE(WriteSimulatedSite(sim, bundle).ok());
  const std::string report = *dir_ + "/damaged-table-report.json";
  auto batch = [&] {
    CommandResult r = RunCommand({BinDir() + "/roadcalib", "batch", "--server", server_->address(),
                                  "--bundles", bundle, "--report", report});
    EXPECT_EQ(r.exit_code, 0) << r.out << r.err;
    std::ifstream f(report);
    return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  };
  auto show = [&] {
    return RunCommand(
        {BinDir() + "/roadcalib", "show", "--server", server_->address(), "--site", site});
  };
  ASSERT_NE(batch().find("\"calibrated\":1,\"skipped\":0"), std::string::npos);
  ASSERT_NE(batch().find("\"calibrated\":0,\"skipped\":1"), std::string::npos);
  CommandResult intact = show();
  EXPECT_EQ(intact.exit_code, 0) << intact.out << intact.err;

  auto registry = server::Registry::Open(*dir_ + "/registry", false);
  ASSERT_TRUE(registry.ok()) << registry.status();
  auto mapper = (*registry)->ReadLatest(site, v1::ARTIFACT_KIND_MAPPER, "cam-1");
  ASSERT_TRUE(mapper.ok()) << mapper.status();
  const std::string name = mapper->mapper().pixel_table_sha256() + ".bin";
  const fs::path blob = fs::path(*dir_) / "registry/sites" / site / "blobs" / name;
  {
    std::fstream f(blob, std::ios::in | std::ios::out | std::ios::binary);
    ASSERT_TRUE(f) << blob;
    f.seekg(static_cast<std::streamoff>(fs::file_size(blob) / 2));
    const char byte = static_cast<char>(f.peek() ^ 0x01);
    f.seekp(f.tellg());
    f.put(byte);
  }
  CommandResult damaged = show();
  EXPECT_EQ(damaged.exit_code, 1) << damaged.out << damaged.err;
  EXPECT_NE(damaged.out.find("DAMAGED: pixel table: "), std::string::npos) << damaged.out;
  EXPECT_NE(damaged.out.find(name), std::string::npos) << damaged.out;

  EXPECT_NE(batch().find("\"calibrated\":1,\"skipped\":0"), std::string::npos);
  CommandResult mended = show();
  EXPECT_EQ(mended.exit_code, 0) << mended.out << mended.err;
}

// A long fit whose client gives up stops at the fit's next stage: the log shows CANCELLED well
// before the fit could have finished (timed against the whole fit in the same run, so that a
// loaded machine slows both: 1.5 against 4.3 s here).
TEST_F(EndToEndTest, AbandonedFitStopsEarly) {
  auto bundle = client::ReadBundle(*dir_ + "/bundle");
  ASSERT_TRUE(bundle.ok());
  auto cloud = client::ReadLidarCloud(bundle->lidars[0]);
  ASSERT_TRUE(cloud.ok());
  std::string big;
  while (big.size() < 16u * 3000000) big += *cloud;  // ~3M points: seconds of fitting
  auto setup = Connect();
  v1::PutSiteRequest put;
  *put.mutable_site() = bundle->site;
  put.mutable_site()->set_site_id("e2e-cancel");
  ASSERT_TRUE(setup->PutSite(put).ok());
  client::ClientOptions o;
  o.target = server_->address();
  o.calibrate_deadline_s = 1.5;  // the upload takes a fraction of it
  auto impatient = Client::Connect(o);
  ASSERT_TRUE(impatient.ok());
  v1::FitRoadRequest fit;
  fit.set_site_id("e2e-cancel");
  fit.set_lidar_id(bundle->lidars[0].id);
  fit.set_points_xyzi(big);
  auto r = (*impatient)->FitRoad(fit);
  EXPECT_EQ(r.status().code(), absl::StatusCode::kDeadlineExceeded) << r.status();
  // The server's line for it, once the step has noticed: what the client got, and why.
  const std::string line =
      AwaitLogLine([&] { return server_->log(); }, {"\"rpc\":\"FitRoad\"", "e2e-cancel"});
  ASSERT_FALSE(line.empty()) << server_->log();
  EXPECT_NE(line.find("\"code\":\"DEADLINE_EXCEEDED\""), std::string::npos) << line;
  EXPECT_NE(line.find("the client's deadline passed before it finished"), std::string::npos)
      << line;
  const double ms = LoggedDurationMs(line);
  ASSERT_GE(ms, 0) << line;
  const auto start = std::chrono::steady_clock::now();
  auto whole = setup->FitRoad(fit);
  ASSERT_TRUE(whole.ok()) << whole.status();
  const double whole_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start).count();
  std::cout << "abandoned 3M-point FitRoad stopped after " << ms << " ms; the whole fit took "
            << whole_ms << " ms\n";
  EXPECT_LT(ms, 0.75 * whole_ms);
}

// A locate call whose deadline passes while the server computes it: the client gets
// DEADLINE_EXCEEDED, and the server's log says so (it had logged OK, sampled one in 100, for an
// answer no one received) and stops the work well before the call would have finished.
TEST_F(EndToEndTest, AbandonedLocateIsLoggedAsSuchAndStopsEarly) {
  ServerProcess replica;
  ASSERT_TRUE(replica.Start(*dir_ + "/registry")) << replica.log();
  v1::PixelToWGS84Request big;
  big.set_site_id("e2e-site");
  big.set_camera_id("cam-1");
  for (int i = 0; i < 1000000; ++i) {
    auto* p = big.add_pixels();
    p->set_u_px(200 + (i % 1500));
    p->set_v_px(600 + (i / 1500) % 450);
  }
  client::ClientOptions o;
  o.target = replica.address();
  auto patient = client::Client::Connect(o);
  ASSERT_TRUE(patient.ok()) << patient.status();
  v1::PixelToWGS84Request small = big;
  small.mutable_pixels()->DeleteSubrange(10, small.pixels_size() - 10);
  {
    auto first = (*patient)->PixelToWGS84(small);  // the first call maps the table
    ASSERT_TRUE(first.ok()) << first.status();
  }
  // OK calls are sampled one in 100: time the full call from the client's side.
  const auto t0 = std::chrono::steady_clock::now();
  ASSERT_TRUE((*patient)->PixelToWGS84(big).ok());
  const double full_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  o.locate_deadline_s = full_ms / 1000 / 3;
  auto impatient = client::Client::Connect(o);
  ASSERT_TRUE(impatient.ok()) << impatient.status();
  auto r = (*impatient)->PixelToWGS84(big);
  EXPECT_EQ(r.status().code(), absl::StatusCode::kDeadlineExceeded) << r.status();
  const std::string line = AwaitLogLine([&] { return replica.log(); },
                                        {"\"rpc\":\"PixelToWGS84\"", "DEADLINE_EXCEEDED"}, 30000);
  ASSERT_FALSE(line.empty()) << "no DEADLINE_EXCEEDED line for PixelToWGS84 in\n" << replica.log();
  EXPECT_NE(line.find("deadline passed before the answer was ready"), std::string::npos) << line;
  const double ms = LoggedDurationMs(line);
  ASSERT_GE(ms, 0) << line;
  std::cout << "1M-pixel locate: " << full_ms << " ms in full, abandoned at a third of that: " << ms
            << " ms\n";
  EXPECT_LT(ms, 0.7 * full_ms);
  EXPECT_EQ(replica.Stop(), 0);
}

// A site with two cameras and two LiDARs (two simulated rigs at the same site origin), each
// camera calibrated against its own LiDAR, each LiDAR georeferenced: every camera locates its
// own truth, and nothing of one pair leaks into the other.
// A replica answers a locate call from one stat() of the site's directory while that stays as it
// was more than a second ago (Registry::StampSite). Every publish moves it, so what another
// replica publishes is seen by the very next call; a version linked by hand, outside Publish, is
// seen once the replica's copy expires, within a second.
TEST_F(EndToEndTest, AReplicaSeesEveryPublishAtOnceWhileItReusesASettledSite) {
  ServerProcess replica;
  ASSERT_TRUE(replica.Start(*dir_ + "/registry")) << replica.log();
  client::ClientOptions o;
  o.target = replica.address();
  auto b = Client::Connect(o);
  ASSERT_TRUE(b.ok()) << b.status();
  auto a = Connect();
  v1::ListVersionsRequest lv;
  lv.set_site_id("e2e-site");
  lv.set_kind(v1::ARTIFACT_KIND_EXTRINSICS);
  lv.set_sensor_id("cam-1");
  auto versions = a->ListVersions(lv);
  ASSERT_TRUE(versions.ok()) << versions.status();
  ASSERT_GE(versions->versions_size(), 2);
  // The current pose, and one of other values (CalibratesTheBundle... solved one from a cone
  // fewer).
  const v1::ArtifactRef current = versions->versions(0).ref();
  std::optional<v1::ArtifactRef> other;
  for (const v1::ArtifactMetadata& m : versions->versions()) {
    if (m.ref().content_sha256() != current.content_sha256()) other = m.ref();
  }
  ASSERT_TRUE(other.has_value()) << "no extrinsics version of other values";
  v1::PixelToWGS84Request one;
  one.set_site_id("e2e-site");
  one.set_camera_id("cam-1");
  one.add_pixels()->set_u_px(960);
  one.mutable_pixels(0)->set_v_px(900);
  auto stale_on_b = [&] {
    auto r = (*b)->PixelToWGS84(one);
    EXPECT_TRUE(r.ok()) << r.status();
    return r.ok() && r->mapper_stale();
  };
  auto restore = [&](uint64_t version) {
    v1::RestoreVersionRequest rr;
    rr.set_site_id("e2e-site");
    rr.set_kind(v1::ARTIFACT_KIND_EXTRINSICS);
    rr.set_sensor_id("cam-1");
    rr.set_version(version);
    auto r = a->RestoreVersion(rr);
    EXPECT_TRUE(r.ok()) << r.status();
    return r.ok() ? r->metadata().ref().version() : 0;
  };
  for (int round = 0; round < 2; ++round) {
    // Settled: nothing published for more than a second; the second call reuses the first's
    // resolution.
    std::this_thread::sleep_for(std::chrono::milliseconds(1200));
    EXPECT_FALSE(stale_on_b()) << round;
    EXPECT_FALSE(stale_on_b()) << round;
    ASSERT_NE(restore(other->version()), 0u);
    EXPECT_TRUE(stale_on_b()) << round << ": the replica missed a publish";
    ASSERT_NE(restore(current.version()), 0u);
    EXPECT_FALSE(stale_on_b()) << round << ": the replica missed a publish";
  }

  // By hand: the other pose's file written as the next version, the site directory untouched.
  std::this_thread::sleep_for(std::chrono::milliseconds(1200));
  EXPECT_FALSE(stale_on_b());
  const fs::path sensor_dir = fs::path(*dir_) / "registry/sites/e2e-site/extrinsics/cam-1";
  auto latest = a->ListVersions(lv);
  ASSERT_TRUE(latest.ok()) << latest.status();
  const uint64_t next = latest->versions(0).ref().version() + 1;
  const std::string bytes =
      ReadWholeFile(sensor_dir / absl::StrFormat("v%020d.rca", other->version()));
  auto art = server::Registry::Decode(bytes, "extrinsics");
  ASSERT_TRUE(art.ok()) << art.status();
  art->mutable_metadata()->mutable_ref()->set_version(next);
  const fs::path tmp = fs::path(*dir_) / "by-hand.rca";  // whole, then renamed in
  std::ofstream(tmp, std::ios::binary) << server::Registry::Encode(*art);
  fs::rename(tmp, sensor_dir / absl::StrFormat("v%020d.rca", next));
  bool seen = false;
  const auto t0 = std::chrono::steady_clock::now();
  while (!seen && std::chrono::steady_clock::now() - t0 < std::chrono::seconds(3)) {
    seen = stale_on_b();
    if (!seen) std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  const double seen_after_s =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  EXPECT_TRUE(seen) << "a version linked by hand was not seen in 3 s";
  EXPECT_LT(seen_after_s, 2.0);  // 1 s, with room for a loaded machine
  std::cout << "a version linked by hand was seen by the replica after " << seen_after_s << " s\n";
  // The site as the tests after this one expect it.
  ASSERT_NE(restore(current.version()), 0u);
  EXPECT_FALSE(stale_on_b());
  EXPECT_EQ(replica.Stop(), 0);
}

TEST_F(EndToEndTest, SiteWithTwoCamerasAndTwoLidars) {
  const std::string a = *dir_ + "/multi-a", b = *dir_ + "/multi-b", both = *dir_ + "/multi";
  SimulatorOptions sa, sb;
  sa.seed = 21;
  sb.seed = 22;
  sa.site_id = sb.site_id = "e2e-multi";
  sb.camera_id = "cam-2";
  sb.lidar_id = "lidar-2";
  ASSERT_TRUE(WriteSimulatedSite(sa, a).ok());
  ASSERT_TRUE(WriteSimulatedSite(sb, b).ok());
  for (const char* sub : {"cameras", "lidars", "pairs", "queries"}) {
    fs::create_directories(both + "/" + sub);
    for (const std::string& src : {a, b}) {
      fs::copy(src + "/" + sub, both + "/" + sub, fs::copy_options::recursive);
    }
  }
  std::ofstream(both + "/site.yaml")
      << "format: 1\nsite_id: e2e-multi\nname: Two rigs\n"
         "origin: {lat: 48.2378000000, lon: 11.6374000000, h: 540.0000}\n"
         "cameras:\n  - {id: cam-1, lidar: lidar-1}\n  - {id: cam-2, lidar: lidar-2}\n"
         "lidars:\n  - {id: lidar-1}\n  - {id: lidar-2}\n";
  auto c = Connect();
  auto bundle = client::ReadBundle(both);
  ASSERT_TRUE(bundle.ok()) << bundle.status();
  ASSERT_EQ(bundle->cameras.size(), 2u);
  ASSERT_EQ(bundle->lidars.size(), 2u);
  std::ostringstream log;
  absl::Status s = client::CalibrateBundle(*c, *bundle, {}, log);
  ASSERT_TRUE(s.ok()) << s << "\n" << log.str();
  EXPECT_NE(log.str().find("cam-2 <- lidar-2"), std::string::npos) << log.str();

  v1::GetSiteRequest get;
  get.set_site_id("e2e-multi");
  auto site = c->GetSite(get);
  ASSERT_TRUE(site.ok()) << site.status();
  std::map<v1::ArtifactKind, std::set<std::string>> sensors;
  for (const auto& art : site->artifacts()) {
    sensors[art.metadata().ref().kind()].insert(art.metadata().ref().sensor_id());
    EXPECT_FALSE(art.stale()) << art.stale_reason();
  }
  EXPECT_EQ(sensors[v1::ARTIFACT_KIND_EXTRINSICS], (std::set<std::string>{"cam-1", "cam-2"}));
  EXPECT_EQ(sensors[v1::ARTIFACT_KIND_MAPPER], (std::set<std::string>{"cam-1", "cam-2"}));
  EXPECT_EQ(sensors[v1::ARTIFACT_KIND_GEOREFERENCE], (std::set<std::string>{"lidar-1", "lidar-2"}));
  EXPECT_EQ(sensors[v1::ARTIFACT_KIND_ROAD_MODEL], (std::set<std::string>{"lidar-1", "lidar-2"}));

  for (const auto& [cam, dir] :
       {std::pair{std::string("cam-1"), a}, std::pair{std::string("cam-2"), b}}) {
    auto truth = client::CsvTable::Read(dir + "/ground_truth/queries_truth.csv");
    ASSERT_TRUE(truth.ok());
    std::vector<client::QueryPixel> queries;
    for (size_t r = 0; r < truth->rows(); ++r) {
      queries.push_back({*truth->Str(r, "id"), *truth->Num(r, "u"), *truth->Num(r, "v")});
    }
    auto rows = client::LocatePixels(*c, "e2e-multi", cam, queries);
    ASSERT_TRUE(rows.ok()) << rows.status();
    std::vector<double> errors;
    for (size_t r = 0; r < rows->size(); ++r) {
      const v1::Location& l = (*rows)[r].location;
      if (l.status() != v1::LOCATION_STATUS_OK) continue;
      errors.push_back(HorizontalError(*truth->Num(r, "lat"), *truth->Num(r, "lon"),
                                       l.wgs84().lat_deg(), l.wgs84().lon_deg()));
    }
    double mean = 0;
    for (double e : errors) mean += e / errors.size();
    std::cout << cam << ": located " << errors.size() << "/" << rows->size() << ", mean " << mean
              << " m\n";
    EXPECT_GE(errors.size(), rows->size() * 8 / 10) << cam;
    EXPECT_LT(mean, 0.3) << cam;
  }

  // Re-pairing cam-1 with a LiDAR it was never calibrated against (lidar-2, cam-2's): GetSite
  // calls its pose and mapper stale, and locating names the pairing.
  v1::PutSiteRequest repair;
  *repair.mutable_site() = site->site();
  repair.mutable_site()->mutable_cameras(0)->set_lidar_id("lidar-2");
  ASSERT_TRUE(c->PutSite(repair).ok());
  site = c->GetSite(get);
  ASSERT_TRUE(site.ok()) << site.status();
  int stale_of_cam1 = 0;
  for (const auto& art : site->artifacts()) {
    const v1::ArtifactRef& ref = art.metadata().ref();
    if (ref.sensor_id() != "cam-1" ||
        (ref.kind() != v1::ARTIFACT_KIND_EXTRINSICS && ref.kind() != v1::ARTIFACT_KIND_MAPPER)) {
      EXPECT_FALSE(art.stale()) << art.stale_reason();
      continue;
    }
    EXPECT_TRUE(art.stale());
    EXPECT_NE(art.stale_reason().find("made with lidar 'lidar-1'"), std::string::npos)
        << art.stale_reason();
    ++stale_of_cam1;
  }
  EXPECT_EQ(stale_of_cam1, 2);
  auto moved = client::LocatePixels(*c, "e2e-multi", "cam-1", {{"q", 960, 900}});
  EXPECT_EQ(moved.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(moved.status().message().find("was built on lidar 'lidar-1'"), std::string::npos)
      << moved.status();
}

// Paper mode runs the chain as published (EPnP on all points with LM, 12-parameter georeference,
// the spherical ENU formula, a learner on the up-sampled planes) on clean data, as the paper had,
// and lands in the paper's regime (0.13-0.19 m mean).
TEST_F(EndToEndTest, PaperModeRunsThePublishedChain) {
  SimulatorOptions sim;
  sim.seed = 7;
  sim.site_id = "e2e-paper";
  sim.wrong_associations = 0;
  const std::string dir = *dir_ + "/paper-bundle";
  ASSERT_TRUE(WriteSimulatedSite(sim, dir).ok());
  auto c = Connect();
  auto bundle = client::ReadBundle(dir);
  ASSERT_TRUE(bundle.ok()) << bundle.status();
  client::CalibrateOptions opt;
  opt.mode = v1::MODE_PAPER;
  opt.mapper = v1::MAPPER_METHOD_DECISION_TREE;  // the faster of the paper's two learners
  std::ostringstream log;
  absl::Status s = client::CalibrateBundle(*c, *bundle, opt, log);
  std::cout << log.str();
  ASSERT_TRUE(s.ok()) << s;
  EXPECT_NE(log.str().find("GEOREFERENCE_METHOD_AFFINE12/ENU_MODEL_SPHERE"), std::string::npos);
  EXPECT_NE(log.str().find("] cam-1 <- lidar-1: epnp+lm,"), std::string::npos) << log.str();
  EXPECT_NE(log.str().find("MAPPER_METHOD_DECISION_TREE"), std::string::npos);
  // The road artifact records what paper mode fitted: planes only, whatever was asked.
  v1::GetSiteRequest get;
  get.set_site_id("e2e-paper");
  auto site = c->GetSite(get);
  ASSERT_TRUE(site.ok()) << site.status();
  const std::vector<v1::CurrentArtifact> roads = ArtifactsOf(*site, v1::ARTIFACT_KIND_ROAD_MODEL);
  EXPECT_EQ(roads.size(), 1u);
  for (const v1::CurrentArtifact& a : roads) {
    const std::string& params = a.metadata().parameters_json();
    EXPECT_NE(params.find("\"disableRingInterpolation\":true"), std::string::npos) << params;
    EXPECT_NE(params.find("\"disableMinorLevels\":true"), std::string::npos) << params;
  }

  auto truth = client::CsvTable::Read(dir + "/ground_truth/queries_truth.csv");
  ASSERT_TRUE(truth.ok());
  std::vector<client::QueryPixel> queries;
  for (size_t r = 0; r < truth->rows(); ++r) {
    queries.push_back({*truth->Str(r, "id"), *truth->Num(r, "u"), *truth->Num(r, "v")});
  }
  auto rows = client::LocatePixels(*c, "e2e-paper", "cam-1", queries);
  ASSERT_TRUE(rows.ok()) << rows.status();
  std::vector<double> near_errors;  // within 40 m of the LiDAR, where the paper measured
  for (size_t r = 0; r < rows->size(); ++r) {
    const v1::Location& l = (*rows)[r].location;
    if (l.status() != v1::LOCATION_STATUS_OK || *truth->Num(r, "range_m") > 40) continue;
    near_errors.push_back(HorizontalError(*truth->Num(r, "lat"), *truth->Num(r, "lon"),
                                          l.wgs84().lat_deg(), l.wgs84().lon_deg()));
  }
  ASSERT_GE(near_errors.size(), 50u);
  double mean = 0;
  for (double e : near_errors) mean += e / near_errors.size();
  std::cout << "paper mode within 40 m: " << near_errors.size() << " located, mean " << mean
            << " m\n";
  EXPECT_LT(mean, 0.25);  // measured 0.131 m (seed 7)
}

// Huge locate calls run on their own small pool with a bounded queue: a burst of them is partly
// refused (UNAVAILABLE, retry later) instead of holding every core and its responses' memory, and
// the replica keeps answering health checks. A second replica on the same registry serves them.
TEST_F(EndToEndTest, ABurstOfHugeLocateCallsIsBounded) {
  ServerProcess replica;
  ASSERT_TRUE(replica.Start(
      *dir_ + "/registry",
      {"--worker_threads=1", "--inline_locate_pixels=1000", "--max_queued_large_locates=1"}))
      << replica.log();
  client::ClientOptions o;
  o.target = replica.address();
  o.retry_unavailable_s = 0;  // the server's refusals themselves are measured
  auto c = client::Client::Connect(o);
  ASSERT_TRUE(c.ok()) << c.status();
  ASSERT_TRUE((*c)->WaitForReady(10).ok());
  v1::PixelToWGS84Request big;
  big.set_site_id("e2e-site");
  big.set_camera_id("cam-1");
  for (int i = 0; i < 400000; ++i) {
    auto* p = big.add_pixels();
    p->set_u_px(200 + (i % 1500));
    p->set_v_px(600 + (i / 1500) % 450);
  }
  constexpr int kCalls = 8;
  std::vector<absl::StatusCode> codes(kCalls);
  std::vector<std::string> messages(kCalls);
  std::vector<v1::ErrorKind> kinds(kCalls);
  std::atomic<int> finished{0}, refused{0};
  std::vector<std::thread> calls;
  for (int k = 0; k < kCalls; ++k) {
    calls.emplace_back([&, k] {
      auto r = (*c)->PixelToWGS84(big);
      codes[k] = r.status().code();
      messages[k] = std::string(r.status().message());
      kinds[k] = client::ErrorKindOf(r.status());
      refused += absl::IsUnavailable(r.status());
      ++finished;
    });
  }
  // Once the burst is being refused, a call is still running: health is answered meanwhile.
  for (int i = 0; i < 1000 && refused == 0; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  const int finished_before_health = finished;
  auto healthy = (*c)->Healthy();
  for (std::thread& t : calls) t.join();
  ASSERT_TRUE(healthy.ok()) << healthy.status();
  EXPECT_TRUE(*healthy);
  EXPECT_LT(finished_before_health, kCalls);
  int ok = 0, busy = 0;
  for (int k = 0; k < kCalls; ++k) {
    if (codes[k] == absl::StatusCode::kOk) ++ok;
    if (codes[k] == absl::StatusCode::kUnavailable) {
      ++busy;
      EXPECT_NE(messages[k].find("max_queued_large_locates"), std::string::npos) << messages[k];
      EXPECT_EQ(kinds[k], v1::ERROR_KIND_SERVER_BUSY) << messages[k];
    } else {
      EXPECT_EQ(kinds[k], v1::ERROR_KIND_UNSPECIFIED);
    }
  }
  EXPECT_GE(ok, 1);
  EXPECT_GE(busy, 1);
  EXPECT_EQ(ok + busy, kCalls);
  // A small call is answered inline as before.
  v1::PixelToWGS84Request small = big;
  small.mutable_pixels()->DeleteSubrange(10, small.pixels_size() - 10);
  EXPECT_TRUE((*c)->PixelToWGS84(small).ok());
  EXPECT_EQ(replica.Stop(), 0);
}

// An operator's history and rollback from the CLI: versions lists them (newest first, with the
// step's algorithm), restore republishes one as the newest; bad kinds and sensors are named.
TEST_F(EndToEndTest, VersionsAndRestoreFromTheCli) {
  const std::string cli = BinDir() + "/roadcalib";
  auto run = [&](std::vector<std::string> args) {
    args.insert(args.begin(), {cli});
    args.insert(args.begin() + 2, {"--server", server_->address(), "--site", "e2e-site"});
    return RunCommand(args);
  };
  CommandResult listed = run({"versions", "--kind", "road_model", "--sensor", "lidar-1"});
  ASSERT_EQ(listed.exit_code, 0) << listed.err;
  EXPECT_EQ(listed.out.rfind("version  created (UTC)", 0), 0u) << listed.out;
  const size_t first = listed.out.find("\nv");
  ASSERT_NE(first, std::string::npos) << listed.out;
  const std::string newest = listed.out.substr(first + 1, listed.out.find(' ', first) - first - 1);
  EXPECT_NE(listed.out.find(absl::StrCat("FitRoad/", kRoadFitAlgorithm)), std::string::npos)
      << listed.out;
  // Restoring the current version changes no content: nothing built on it goes stale.
  CommandResult restored = run(
      {"restore", "--kind", "road_model", "--sensor", "lidar-1", "--version", newest.substr(1)});
  ASSERT_EQ(restored.exit_code, 0) << restored.err;
  EXPECT_NE(restored.out.find("restored road_model of 'lidar-1' of site e2e-site: " + newest +
                              " is current again, as v"),
            std::string::npos)
      << restored.out;
  CommandResult after = run({"versions", "--kind", "road_model", "--sensor", "lidar-1"});
  EXPECT_NE(after.out.find("restored from " + newest), std::string::npos) << after.out;
  CommandResult show = run({"show"});
  EXPECT_EQ(show.out.find("STALE"), std::string::npos) << show.out;

  CommandResult bad_kind = run({"versions", "--kind", "lens"});
  EXPECT_EQ(bad_kind.exit_code, 2);
  EXPECT_NE(bad_kind.err.find("--kind: 'lens' is not one of site, intrinsics"), std::string::npos)
      << bad_kind.err;
  CommandResult typo = run({"versions", "--kind", "mapper", "--sensor", "cam-9"});
  EXPECT_EQ(typo.exit_code, 1);
  EXPECT_NE(typo.err.find("NOT_FOUND: camera 'cam-9' is not in site 'e2e-site'"), std::string::npos)
      << typo.err;
}

// A step refused by a busy server reaches the caller of the whole chain marked as such
// (ERROR_KIND_SERVER_BUSY), through calibrate's own wording of the failure: batch waits for a busy
// server and reruns after a restart by that mark alone.
TEST_F(EndToEndTest, ABusyServersRefusalKeepsItsKindThroughTheChain) {
  ServerProcess replica;
  ASSERT_TRUE(replica.Start(*dir_ + "/registry", {"--worker_threads=1", "--max_queued_steps=1"}))
      << replica.log();
  client::ClientOptions o;
  o.target = replica.address();
  auto c = client::Client::Connect(o);
  ASSERT_TRUE(c.ok()) << c.status();
  ASSERT_TRUE((*c)->WaitForReady(10).ok());
  auto bundle = client::ReadBundle(*dir_ + "/bundle");
  ASSERT_TRUE(bundle.ok()) << bundle.status();
  auto cloud = client::ReadLidarCloud(bundle->lidars[0]);
  ASSERT_TRUE(cloud.ok()) << cloud.status();
  v1::PutSiteRequest put;
  *put.mutable_site() = bundle->site;
  put.mutable_site()->set_site_id("busy-hold");
  ASSERT_TRUE((*c)->PutSite(put).ok());
  // Two fits of ~3M points (seconds each): one runs on the one worker, one waits in the queue.
  v1::FitRoadRequest fit;
  fit.set_site_id("busy-hold");
  fit.set_lidar_id(bundle->lidars[0].id);
  std::string big;
  while (big.size() < 16u * 3000000) big += *cloud;
  fit.set_points_xyzi(big);
  std::vector<std::thread> holds;
  for (int k = 0; k < 2; ++k) holds.emplace_back([&] { (void)(*c)->FitRoad(fit); });
  // Both must be in before the chain's own fit: 48 MB each, which took more than 1.5 s to arrive
  // on a loaded machine (the chain's fit got in first). Each runs ~8 s; the chain's fit comes
  // after 4 s, while the first still runs and the second waits.
  std::this_thread::sleep_for(std::chrono::milliseconds(4000));
  const std::string copy = *dir_ + "/busy-bundle";
  CopyBundleAs(*dir_ + "/bundle", copy, "e2e-site", "busy-site");
  auto busy_bundle = client::ReadBundle(copy);
  ASSERT_TRUE(busy_bundle.ok()) << busy_bundle.status();
  std::ostringstream log;
  const absl::Status s = client::CalibrateBundle(**c, *busy_bundle, {}, log);
  for (std::thread& t : holds) t.join();
  EXPECT_TRUE(absl::IsUnavailable(s)) << s;
  EXPECT_NE(s.message().find("FitRoad: server busy"), std::string::npos) << s;
  EXPECT_EQ(client::ErrorKindOf(s), v1::ERROR_KIND_SERVER_BUSY) << s;
  EXPECT_EQ(replica.Stop(), 0);
}

// A registry volume that fails under a server that is up reaches the client as such
// (ERROR_KIND_REGISTRY_STORAGE), which the caller's own errors are not.
TEST_F(EndToEndTest, ARegistryStorageErrorIsMarkedAsTheServers) {
  auto c = Connect();
  v1::PutSiteRequest put;
  put.mutable_site()->set_site_id("storage-site");
  put.mutable_site()->add_lidars()->set_id("lidar-1");
  ASSERT_TRUE(c->PutSite(put).ok());
  v1::GetSiteRequest get;
  get.set_site_id("storage-site");
  ASSERT_TRUE(c->GetSite(get).ok());
  // A file where a kind's directory belongs, as a broken volume can leave it: listing it fails.
  const fs::path kind_dir = fs::path(*dir_) / "registry/sites/storage-site/intrinsics";
  std::ofstream(kind_dir) << "not a directory\n";
  auto broken = c->GetSite(get);
  EXPECT_FALSE(broken.ok());
  EXPECT_EQ(client::ErrorKindOf(broken.status()), v1::ERROR_KIND_REGISTRY_STORAGE)
      << broken.status();
  EXPECT_NE(broken.status().message().find("registry: cannot list"), std::string::npos)
      << broken.status();
  get.set_site_id("no-such-site");
  auto unknown = c->GetSite(get);
  EXPECT_TRUE(absl::IsNotFound(unknown.status())) << unknown.status();
  EXPECT_EQ(client::ErrorKindOf(unknown.status()), v1::ERROR_KIND_UNSPECIFIED);
  fs::remove(kind_dir);
  v1::DeleteSiteRequest del;
  del.set_site_id("storage-site");
  del.set_confirm_site_id("storage-site");
  EXPECT_TRUE(c->DeleteSite(del).ok());
}

// A registry whose directory goes away under a running server (a volume unmounted, the
// directory moved): every call is UNAVAILABLE naming it, not NOT_FOUND for every site; health
// says NOT_SERVING; nothing is written where it was. Once it is back, the server serves again.
TEST_F(EndToEndTest, ARegistryThatGoesAwayIsUnavailableNotEmpty) {
  const std::string registry = *dir_ + "/vanishing-registry", moved = registry + ".moved";
  ServerProcess replica;
  ASSERT_TRUE(replica.Start(registry)) << replica.log();
  client::ClientOptions o;
  o.target = replica.address();
  o.retry_unavailable_s = 0;
  auto c = client::Client::Connect(o);
  ASSERT_TRUE(c.ok()) << c.status();
  ASSERT_TRUE((*c)->WaitForReady(10).ok());
  v1::PutSiteRequest put;
  put.mutable_site()->set_site_id("vanishing");
  put.mutable_site()->add_lidars()->set_id("lidar-1");
  ASSERT_TRUE((*c)->PutSite(put).ok());
  auto named = (*c)->Healthy(v1::CalibrationService::service_full_name());
  ASSERT_TRUE(named.ok()) << named.status();  // not NOT_FOUND for the service's own name
  EXPECT_TRUE(*named);

  fs::rename(registry, moved);
  v1::GetSiteRequest get;
  get.set_site_id("vanishing");
  auto gone = (*c)->GetSite(get);
  EXPECT_TRUE(absl::IsUnavailable(gone.status())) << gone.status();
  EXPECT_EQ(client::ErrorKindOf(gone.status()), v1::ERROR_KIND_REGISTRY_STORAGE);
  // Named under the registry: a client is not told where the server keeps it on its disks.
  EXPECT_NE(gone.status().message().find("<registry>/FORMAT is gone"), std::string::npos)
      << gone.status();
  EXPECT_EQ(gone.status().message().find(registry), std::string::npos) << gone.status();
  auto listed = (*c)->ListSites(v1::ListSitesRequest());
  EXPECT_TRUE(absl::IsUnavailable(listed.status())) << listed.status();
  put.mutable_site()->set_site_id("written-nowhere");
  EXPECT_TRUE(absl::IsUnavailable((*c)->PutSite(put).status()));
  EXPECT_FALSE(fs::exists(registry));  // not created again, not written beside it
  // Readiness (the service's name) drops; liveness ("", the process) stays, so that an
  // orchestrator does not restart the replica onto the bare mount point.
  const std::string service = v1::CalibrationService::service_full_name();
  bool not_serving = false;
  for (int i = 0; i < 50 && !not_serving; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
    auto h = (*c)->Healthy(service);
    not_serving = h.ok() && !*h;
  }
  EXPECT_TRUE(not_serving);
  auto alive = (*c)->Healthy();
  ASSERT_TRUE(alive.ok()) << alive.status();
  EXPECT_TRUE(*alive);
  // The CLI's health says the same for each name.
  CommandResult ready = RunCommand(
      {BinDir() + "/roadcalib", "health", "--server", replica.address(), "--service", service});
  EXPECT_EQ(ready.exit_code, 1);
  EXPECT_EQ(ready.out, "NOT_SERVING\n");
  EXPECT_EQ(RunCommand({BinDir() + "/roadcalib", "health", "--server", replica.address()}).out,
            "SERVING\n");
  // A client that retries reads on UNAVAILABLE does not retry this one: the server is up and
  // the same call fails until the volume is back.
  client::ClientOptions retrying = o;
  retrying.retry_unavailable_s = 5;
  auto r = client::Client::Connect(retrying);
  ASSERT_TRUE(r.ok()) << r.status();
  const auto t0 = std::chrono::steady_clock::now();
  EXPECT_TRUE(absl::IsUnavailable((*r)->GetSite(get).status()));
  EXPECT_LT(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count(), 1.0);

  fs::rename(moved, registry);
  EXPECT_TRUE((*c)->GetSite(get).ok());
  bool serving = false;
  for (int i = 0; i < 50 && !serving; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
    auto h = (*c)->Healthy(service);
    serving = h.ok() && *h;
  }
  EXPECT_TRUE(serving);
  EXPECT_EQ(replica.Stop(), 0);
  EXPECT_NE(replica.log().find("NOT_SERVING until it is back"), std::string::npos);
  EXPECT_NE(replica.log().find("registry back: serving again"), std::string::npos);
}

// An answer larger than the server's largest message is refused before it is sent, naming the
// limit and how many pixels a call fit (gRPC's own failure would say "Sent message larger than
// max" and be logged as OK); the C++ client's batches halve until they fit.
TEST_F(EndToEndTest, AnAnswerOverTheMessageLimitIsRefusedAndBatchesHalve) {
  ServerProcess replica;
  ASSERT_TRUE(replica.Start(*dir_ + "/registry", {"--max_message_mb=4"})) << replica.log();
  client::ClientOptions o;
  o.target = replica.address();
  absl::StatusOr<std::unique_ptr<Client>> c = Client::Connect(o);
  ASSERT_TRUE(c.ok()) << c.status();
  v1::PixelToWGS84Request req;
  req.set_site_id("e2e-site");
  req.set_camera_id("cam-1");
  req.set_columns(true);
  req.set_include_horizontal_covariance(true);
  std::vector<client::QueryPixel> pixels;
  for (int i = 0; i < 60000; ++i) {
    pixels.push_back({absl::StrCat("p", i), 200.0 + i % 1500, 700.0 + i / 1500});
    req.add_u_px(pixels.back().u_px);
    req.add_v_px(pixels.back().v_px);
  }
  absl::StatusOr<v1::PixelToWGS84Response> refused = (*c)->PixelToWGS84(req);
  ASSERT_EQ(refused.status().code(), absl::StatusCode::kResourceExhausted) << refused.status();
  EXPECT_NE(refused.status().message().find("over this server's largest message "
                                            "(--max_message_mb 4 MiB): split the call"),
            std::string::npos)
      << refused.status();
  EXPECT_NE(replica.log().find("\"rpc\":\"PixelToWGS84\""), std::string::npos);
  EXPECT_NE(replica.log().find("RESOURCE_EXHAUSTED"), std::string::npos) << replica.log();
  auto rows = client::LocatePixels(**c, "e2e-site", "cam-1", pixels,
                                   /*include_covariance=*/true, 60000);
  ASSERT_TRUE(rows.ok()) << rows.status();
  ASSERT_EQ(rows->size(), pixels.size());
  auto whole = client::LocatePixels(**c, "e2e-site", "cam-1", pixels,
                                    /*include_covariance=*/true, 20000);
  ASSERT_TRUE(whole.ok()) << whole.status();
  EXPECT_EQ(client::FormatLocateCsv(*rows), client::FormatLocateCsv(*whole));
}

// locate's batches fit a server that takes fewer pixels a call than the default batch: 6,000 rows
// against --max_pixels_per_request=5000 are refused in one call and answered in two halves, or in
// two batches of 5,000 when told.
TEST_F(EndToEndTest, LocateBatchesFitTheServersLimit) {
  ServerProcess replica;
  ASSERT_TRUE(replica.Start(*dir_ + "/registry", {"--max_pixels_per_request=5000"}))
      << replica.log();
  const std::string pixels = *dir_ + "/6000-pixels.csv", answers = *dir_ + "/6000-answers.csv";
  {
    std::ofstream f(pixels);
    f << "id,u,v\n";
    for (int i = 0; i < 6000; ++i)
      f << "p" << i << "," << 200 + i % 1500 << "," << 700 + i / 1500 << "\n";
  }
  const std::vector<std::string> locate_argv = {BinDir() + "/roadcalib",
                                                "locate",
                                                "--server",
                                                replica.address(),
                                                "--site",
                                                "e2e-site",
                                                "--camera",
                                                "cam-1",
                                                "--pixels",
                                                pixels};
  auto locate = [&](const std::vector<std::string>& extra) {
    std::vector<std::string> argv = locate_argv;
    argv.insert(argv.end(), {"--out", answers});
    argv.insert(argv.end(), extra.begin(), extra.end());
    return RunCommand(argv);
  };
  // No answer file, and no temporary one, from a refused call.
  const auto files_in_dir = [&] {
    std::set<std::string> names;
    for (const auto& e : fs::directory_iterator(*dir_)) names.insert(e.path().filename());
    return names;
  };
  const std::set<std::string> before = files_in_dir();
  std::vector<std::string> unknown_camera = locate_argv;
  unknown_camera[7] = "cam-9";
  unknown_camera.insert(unknown_camera.end(), {"--out", answers});
  CommandResult refused = RunCommand(unknown_camera);
  EXPECT_EQ(refused.exit_code, 1);
  EXPECT_EQ(refused.err.rfind("roadcalib locate: NOT_FOUND: ", 0), 0u) << refused.err;
  EXPECT_EQ(files_in_dir(), before);
  CommandResult one = locate({});  // 6,000 in one call: RESOURCE_EXHAUSTED, then 3,000 twice
  ASSERT_EQ(one.exit_code, 0) << one.err;
  const std::string halved = ReadWholeFile(answers);
  CommandResult two = locate({"--batch_pixels", "5000"});
  ASSERT_EQ(two.exit_code, 0) << two.err;
  const std::string written = ReadWholeFile(answers);
  EXPECT_EQ(halved, written);
  EXPECT_EQ(std::count(written.begin(), written.end(), '\n'), 6001);  // and the header
  // The rows, written batch by batch as they arrive, are what the library's LocatePixels and
  // FormatLocateCsv give for the same pixels; stdout gets the same.
  absl::StatusOr<std::vector<client::QueryPixel>> queries = client::ReadQueries(pixels);
  ASSERT_TRUE(queries.ok()) << queries.status();
  client::ClientOptions o;
  o.target = replica.address();
  absl::StatusOr<std::unique_ptr<Client>> c = Client::Connect(o);
  ASSERT_TRUE(c.ok()) << c.status();
  auto rows = client::LocatePixels(**c, "e2e-site", "cam-1", *queries,
                                   /*include_covariance=*/true, 5000);
  ASSERT_TRUE(rows.ok()) << rows.status();
  EXPECT_EQ(written, client::FormatLocateCsv(*rows));
  std::vector<std::string> to_stdout = locate_argv;
  to_stdout.insert(to_stdout.end(), {"--batch_pixels", "2500"});
  EXPECT_EQ(RunCommand(to_stdout).out, written);
  // A refused call leaves an earlier answer file as it was.
  CommandResult again = RunCommand(unknown_camera);
  EXPECT_EQ(again.exit_code, 1);
  EXPECT_EQ(ReadWholeFile(answers), written);
  EXPECT_EQ(files_in_dir().size(), before.size() + 1);
  // An --out that is no regular file is written in place; one that cannot take the rows fails.
  const auto to = [&](const std::string& out) {
    std::vector<std::string> argv = to_stdout;
    argv.insert(argv.end(), {"--out", out});
    return RunCommand(argv);
  };
  CommandResult dev = to("/dev/stdout");
  EXPECT_EQ(dev.exit_code, 0) << dev.err;
  EXPECT_EQ(dev.out, written);
  CommandResult full = to("/dev/full");
  EXPECT_EQ(full.exit_code, 1);
  EXPECT_NE(full.err.find("RESOURCE_EXHAUSTED: /dev/full: cannot write: No space left on device"),
            std::string::npos)
      << full.err;
  // A path the caller got wrong is its own error, not INTERNAL (the README's code of a defect).
  for (const auto& [out, error] : std::vector<std::pair<std::string, std::string>>{
           {*dir_ + "/no-such-dir/answers.csv",
            "INVALID_ARGUMENT: " + *dir_ +
                "/no-such-dir/answers.csv: cannot write beside it: No "
                "such file or directory"},
           {*dir_, "INVALID_ARGUMENT: " + *dir_ + ": cannot write: Is a directory"}}) {
    CommandResult wrong = to(out);
    EXPECT_EQ(wrong.exit_code, 1) << wrong.err;
    EXPECT_NE(wrong.err.find(error), std::string::npos) << wrong.err;
  }
  // A few rows to stdout redirected to a full disk: they sit in the stream's buffer until the end,
  // whose flush must fail the call (it exited 0, the rows lost).
  {
    const std::string scratch = MakeTempDir("rc_e2e_full");  // not among the counted files
    const std::string few = scratch + "/few-pixels.csv", err_path = scratch + "/few.err";
    std::ofstream(few) << "id,u,v\na,960,900\nb,961,900\n";
    std::vector<std::string> argv = locate_argv;
    argv.back() = few;  // --pixels
    const pid_t pid = Spawn(argv, "/dev/full", err_path);
    int st = 0;
    ASSERT_EQ(waitpid(pid, &st, 0), pid);
    const std::string err = ReadWholeFile(err_path);
    EXPECT_TRUE(WIFEXITED(st) && WEXITSTATUS(st) == 1) << st << ": " << err;
    EXPECT_NE(err.find("stdout: cannot write"), std::string::npos) << err;
    fs::remove_all(scratch);
  }
  CommandResult empty = to("");
  EXPECT_EQ(empty.exit_code, 2);
  EXPECT_NE(empty.err.find("--out: an empty path"), std::string::npos) << empty.err;
  EXPECT_EQ(files_in_dir().size(), before.size() + 1);
  // The queries are read a batch at a time: a malformed row in the second batch stops the call
  // there as a usage error (exit 2) naming its line. --out is left as it was; stdout has the
  // first batch's rows.
  const std::string broken = *dir_ + "/broken-pixels.csv";
  {
    std::ifstream in(pixels);
    std::ofstream f(broken);
    std::string line;
    for (int n = 0; std::getline(in, line); ++n) f << (n == 5500 ? "p5499,abc,700" : line) << "\n";
  }
  std::vector<std::string> from_broken = locate_argv;
  from_broken.back() = broken;
  from_broken.insert(from_broken.end(), {"--batch_pixels", "5000"});
  CommandResult cut = RunCommand(from_broken);
  EXPECT_EQ(cut.exit_code, 2);
  EXPECT_EQ(cut.err, absl::StrCat("roadcalib locate: INVALID_ARGUMENT: ", broken,
                                  ":5501: column 'u': 'abc' is not a number\n"));
  EXPECT_EQ(cut.out, written.substr(0, written.find("\np5000,") + 1));
  from_broken.insert(from_broken.end(), {"--out", answers});
  cut = RunCommand(from_broken);
  EXPECT_EQ(cut.exit_code, 2);
  EXPECT_EQ(ReadWholeFile(answers), written);
  EXPECT_EQ(files_in_dir().size(), before.size() + 2);  // and the broken queries
  for (const char* bad : {"0", "-5", "many"}) {
    CommandResult refused = locate({"--batch_pixels", bad});
    EXPECT_EQ(refused.exit_code, 2) << bad;
    EXPECT_NE(refused.err.find("--batch_pixels: a positive integer"), std::string::npos)
        << refused.err;
  }
  CommandResult help = RunCommand({BinDir() + "/roadcalib", "locate", "--help"});
  EXPECT_NE(help.out.find("--batch_pixels N"), std::string::npos) << help.out;
  EXPECT_NE(help.out.find("--deadline_s S"), std::string::npos) << help.out;
  EXPECT_EQ(replica.Stop(), 0);
}

// A mapper whose pixel table is gone cannot be restored: the camera would stop locating.
TEST_F(EndToEndTest, RestoringAMapperNeedsItsPixelTable) {
  std::unique_ptr<server::Registry> registry;
  v1::StoredArtifact mapper;
  fs::path blob;
  ASSERT_NO_FATAL_FAILURE(CurrentPixelTable(&registry, &mapper, &blob));
  const fs::path aside = fs::path(*dir_) / "blob-aside.bin";
  fs::rename(blob, aside);
  auto c = Connect();
  v1::RestoreVersionRequest rr;
  rr.set_site_id("e2e-site");
  rr.set_kind(v1::ARTIFACT_KIND_MAPPER);
  rr.set_sensor_id("cam-1");
  rr.set_version(mapper.metadata().ref().version());
  auto refused = c->RestoreVersion(rr);
  fs::rename(aside, blob);
  ASSERT_FALSE(refused.ok());
  EXPECT_NE(refused.status().message().find("run TrainMapper instead"), std::string::npos)
      << refused.status();
  auto latest = registry->LatestVersion("e2e-site", v1::ARTIFACT_KIND_MAPPER, "cam-1");
  ASSERT_TRUE(latest.ok());
  EXPECT_EQ(*latest, mapper.metadata().ref().version());   // nothing published
  EXPECT_TRUE(c->RestoreVersion(rr).ok());                 // with its table back, it can be
}

// A pixel table truncated in place while the server has it mapped (by hand: the registry never
// writes a blob in place) used to kill the server with SIGBUS. The call that reads past the new
// end gets DATA_LOSS naming the file, the server stays up, and once the file is back the camera
// locates again.
TEST_F(EndToEndTest, APixelTableTruncatedWhileServedIsDataLossNotACrash) {
  std::unique_ptr<server::Registry> registry;
  v1::StoredArtifact mapper;
  fs::path blob;
  ASSERT_NO_FATAL_FAILURE(CurrentPixelTable(&registry, &mapper, &blob));
  const fs::path copy = fs::path(*dir_) / "blob-copy.bin";
  fs::copy_file(blob, copy, fs::copy_options::overwrite_existing);
  auto c = Connect();
  v1::PixelToWGS84Request loc;
  loc.set_site_id("e2e-site");
  loc.set_camera_id("cam-1");
  for (double v = 300; v < 1080; v += 20) {
    for (double u = 0; u < 1920; u += 40) {
      auto* p = loc.add_pixels();
      p->set_u_px(u + 0.37);
      p->set_v_px(v + 0.61);
    }
  }
  auto before = c->PixelToWGS84(loc);
  ASSERT_TRUE(before.ok()) << before.status();

  fs::resize_file(blob, 4096);
  auto during = c->PixelToWGS84(loc);
  ASSERT_FALSE(during.ok());
  EXPECT_EQ(during.status().code(), absl::StatusCode::kDataLoss) << during.status();
  EXPECT_NE(during.status().message().find(blob.filename().string()), std::string::npos)
      << during.status();
  auto healthy = c->Healthy();
  EXPECT_TRUE(healthy.ok() && *healthy) << healthy.status();
  // Mapped again, the file's checksum says it is damaged.
  auto again = c->PixelToWGS84(loc);
  EXPECT_EQ(again.status().code(), absl::StatusCode::kDataLoss) << again.status();
  // GetSite sees it only when asked to read the tables (show and batch ask).
  v1::GetSiteRequest get;
  get.set_site_id("e2e-site");
  auto quick = c->GetSite(get);
  ASSERT_TRUE(quick.ok()) << quick.status();
  EXPECT_EQ(quick->damaged_artifacts_size(), 0);
  get.set_verify_pixel_tables(true);
  auto verified = c->GetSite(get);
  ASSERT_TRUE(verified.ok()) << verified.status();
  ASSERT_EQ(verified->damaged_artifacts_size(), 1);
  EXPECT_EQ(verified->damaged_artifacts(0).ref().kind(), v1::ARTIFACT_KIND_MAPPER);
  EXPECT_NE(verified->damaged_artifacts(0).error().find("pixel table"), std::string::npos);
  bool mapper_stale = false;
  for (const auto& a : verified->artifacts()) {
    if (a.metadata().ref().kind() == v1::ARTIFACT_KIND_MAPPER) mapper_stale = a.stale();
  }
  EXPECT_TRUE(mapper_stale);

  const fs::path tmp = blob.string() + ".restore";
  fs::copy_file(copy, tmp, fs::copy_options::overwrite_existing);
  fs::rename(tmp, blob);
  auto after = c->PixelToWGS84(loc);
  ASSERT_TRUE(after.ok()) << after.status();
  ASSERT_EQ(after->locations_size(), before->locations_size());
  for (int i = 0; i < after->locations_size(); ++i) {
    EXPECT_EQ(after->locations(i).wgs84().lat_deg(), before->locations(i).wgs84().lat_deg()) << i;
  }
  auto mended = c->GetSite(get);
  ASSERT_TRUE(mended.ok()) << mended.status();
  EXPECT_EQ(mended->damaged_artifacts_size(), 0);
}

// A site written again under the same id and version numbers (another replica deleted and
// recreated it, or an operator put back another copy) is served its new content: the server's
// caches go by the versions' content digests. Then DeleteSite through the CLI.
TEST_F(EndToEndTest, ASiteWrittenAgainIsServedAfreshAndDeleteSiteRetiresIt) {
  auto c = Connect();
  v1::PixelToWGS84Request loc;
  loc.set_site_id("e2e-paper");
  loc.set_camera_id("cam-1");
  for (double u : {800.0, 960.0, 1120.0}) {
    auto* p = loc.add_pixels();
    p->set_u_px(u);
    p->set_v_px(900);
  }
  auto before = c->PixelToWGS84(loc);
  ASSERT_TRUE(before.ok()) << before.status() << " (PaperModeRunsThePublishedChain made the site)";
  const int64_t geo_version = static_cast<int64_t>(before->georeference_version());

  // The same site with its georeference's origin 1e-4 degrees further north, swapped in whole.
  const fs::path site_dir = fs::path(*dir_) / "registry/sites/e2e-paper";
  const fs::path copy = fs::path(*dir_) / "e2e-paper-moved";
  fs::copy(site_dir, copy, fs::copy_options::recursive);
  const fs::path geo_file =
      copy / "georeference/lidar-1" / absl::StrFormat("v%020d.rca", geo_version);
  const std::string bytes = ReadWholeFile(geo_file);
  auto geo = server::Registry::Decode(bytes, geo_file.string());
  ASSERT_TRUE(geo.ok()) << geo.status();
  v1::GeodeticPoint* origin = geo->mutable_georeference()->mutable_result()->mutable_origin();
  origin->set_lat_deg(origin->lat_deg() + 1e-4);
  geo->mutable_metadata()->mutable_ref()->set_content_sha256(std::string(64, 'e'));
  std::ofstream(geo_file, std::ios::binary | std::ios::trunc) << server::Registry::Encode(*geo);
  fs::rename(site_dir, fs::path(*dir_) / "e2e-paper-old");
  fs::rename(copy, site_dir);

  auto after = c->PixelToWGS84(loc);
  ASSERT_TRUE(after.ok()) << after.status();
  EXPECT_EQ(after->georeference_version(), before->georeference_version());
  for (int i = 0; i < loc.pixels_size(); ++i) {
    ASSERT_EQ(before->locations(i).status(), v1::LOCATION_STATUS_OK) << i;
    EXPECT_NEAR(after->locations(i).wgs84().lat_deg() - before->locations(i).wgs84().lat_deg(),
                1e-4, 1e-6)
        << i;
  }

  // A damaged road model: the site still shows, the damage apart, and `show` exits 1.
  for (const auto& e : fs::directory_iterator(site_dir / "road_model/lidar-1")) {
    // Flipped, not set: a byte set to 0x7f is no damage where it was 0x7f already.
    std::fstream f(e.path(), std::ios::in | std::ios::out | std::ios::binary);
    f.seekg(60);
    char c = 0;
    ASSERT_TRUE(f.read(&c, 1));
    f.seekp(60);
    f.put(static_cast<char>(c ^ 0x20));
  }
  v1::GetSiteRequest get;
  get.set_site_id("e2e-paper");
  auto damaged = c->GetSite(get);
  ASSERT_TRUE(damaged.ok()) << damaged.status();
  ASSERT_GE(damaged->damaged_artifacts_size(), 1);
  EXPECT_EQ(damaged->damaged_artifacts(0).ref().kind(), v1::ARTIFACT_KIND_ROAD_MODEL);
  EXPECT_GE(damaged->artifacts_size(), 4);  // site, intrinsics, extrinsics, georeference, mapper
  CommandResult show = RunCommand(
      {BinDir() + "/roadcalib", "show", "--server", server_->address(), "--site", "e2e-paper"});
  EXPECT_EQ(show.exit_code, 1);
  EXPECT_NE(show.out.find("DAMAGED: "), std::string::npos) << show.out;
  EXPECT_NE(show.out.find("mapper"), std::string::npos) << show.out;

  CommandResult wrong = RunCommand({BinDir() + "/roadcalib", "delete", "--server",
                                    server_->address(), "--site", "e2e-paper", "--confirm", "e2e"});
  EXPECT_EQ(wrong.exit_code, 2);  // a usage error, found before any call
  EXPECT_NE(wrong.err.find("--confirm: 'e2e' is not the --site 'e2e-paper'"), std::string::npos)
      << wrong.err;
  CommandResult del = RunCommand({BinDir() + "/roadcalib", "delete", "--server", server_->address(),
                                  "--site", "e2e-paper", "--confirm", "e2e-paper"});
  ASSERT_EQ(del.exit_code, 0) << del.err;
  EXPECT_NE(del.out.find("trash/e2e-paper."), std::string::npos) << del.out;
  EXPECT_FALSE(fs::exists(site_dir));
  auto gone = c->PixelToWGS84(loc);
  EXPECT_EQ(gone.status().code(), absl::StatusCode::kNotFound) << gone.status();
  v1::ListSitesRequest list;
  auto sites = c->ListSites(list);
  ASSERT_TRUE(sites.ok());
  for (const v1::SiteSummary& s : sites->sites()) EXPECT_NE(s.site_id(), "e2e-paper");
}

TEST_F(EndToEndTest, LogsOneLinePerRpcAndStopsGracefully) {
  auto c = Connect();
  auto healthy = c->Healthy();
  ASSERT_TRUE(healthy.ok()) << healthy.status();
  EXPECT_TRUE(*healthy);
  CommandResult health =
      RunCommand({BinDir() + "/roadcalib", "health", "--server", server_->address()});
  EXPECT_EQ(health.exit_code, 0) << health.err;
  EXPECT_EQ(health.out, "SERVING\n");
  v1::ListSitesRequest list;
  ASSERT_TRUE(c->ListSites(list).ok());
  v1::GetSiteRequest unknown;
  unknown.set_site_id("unknown-site");
  EXPECT_FALSE(c->GetSite(unknown).ok());
  const std::string log = server_->log();
  EXPECT_NE(log.find("\"rpc\":\"ListSites\""), std::string::npos);
  EXPECT_NE(log.find("\"request_id\":"), std::string::npos);
  EXPECT_NE(log.find("\"code\":\"NOT_FOUND\""), std::string::npos);
  EXPECT_NE(log.find("\"duration_ms\":"), std::string::npos);
}

// A fusion client's reads ride out a restart of its server (a rolling update, a replica drained):
// PixelToWGS84 at a steady rate while a second replica on the same registry is stopped with
// SIGTERM and started again on the same port, until both clients have been answered by the new
// one. With the client's retries (a budget longer than the restart can take on a loaded machine)
// no call fails; without them (retry_unavailable_s 0) the calls of the gap fail UNAVAILABLE.
TEST_F(EndToEndTest, ReadsRideOutAServerRestart) {
  const std::string registry = *dir_ + "/registry";
  ServerProcess replica;
  ASSERT_TRUE(replica.Start(registry)) << replica.log();
  const int port = replica.port();
  struct Tally {
    int ok = 0;
    std::atomic<int> ok_after_restart{0};
    std::map<std::string, int> failed;  // code -> calls
  };
  std::atomic<bool> stop{false}, restarted{false};
  const auto locate = [&](double retry_s, Tally* tally) {
    client::ClientOptions o;
    o.target = "127.0.0.1:" + std::to_string(port);
    o.locate_deadline_s = 30;
    o.retry_unavailable_s = retry_s;
    absl::StatusOr<std::unique_ptr<Client>> c = Client::Connect(o);
    ASSERT_TRUE(c.ok()) << c.status();
    ASSERT_TRUE((*c)->WaitForReady(10).ok());
    v1::PixelToWGS84Request req;
    req.set_site_id("e2e-site");
    req.set_camera_id("cam-1");
    v1::Pixel* p = req.add_pixels();
    p->set_u_px(960);
    p->set_v_px(900);
    while (!stop) {
      const bool after = restarted;
      absl::StatusOr<v1::PixelToWGS84Response> r = (*c)->PixelToWGS84(req);
      if (r.ok()) {
        ++tally->ok;
        tally->ok_after_restart += after;
      } else {
        ++tally->failed[absl::StatusCodeToString(r.status().code())];
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
  };
  Tally retried, once;
  std::thread a(locate, 25.0, &retried), b(locate, 0.0, &once);
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  EXPECT_EQ(replica.Stop(), 0);
  ServerProcess again;
  ASSERT_TRUE(again.Start(registry, {}, port)) << again.log();
  restarted = true;
  for (int i = 0; i < 300 && (retried.ok_after_restart < 5 || once.ok_after_restart < 5); ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  stop = true;
  a.join();
  b.join();
  const auto describe = [](const Tally& t) {
    std::string failed;
    for (const auto& [code, n] : t.failed) absl::StrAppend(&failed, " ", code, " x", n);
    return absl::StrCat(t.ok, " ok (", t.ok_after_restart.load(),
                        " after the restart), failed:", failed.empty() ? " none" : failed);
  };
  std::cout << "with retries: " << describe(retried) << "\nwithout: " << describe(once) << "\n";
  EXPECT_TRUE(retried.failed.empty()) << describe(retried);
  EXPECT_GT(retried.ok_after_restart, 0);
  // The test sees the gap: the same calls without retries fail in it.
  EXPECT_GT(once.failed["UNAVAILABLE"], 0) << describe(once);
  EXPECT_GT(once.ok_after_restart, 0);
}

// SIGTERM while a calibration step runs: the server drains it (the call completes) and exits 0.
TEST_F(EndToEndTest, DrainsInFlightCallsOnSigterm) {
  v1::TrainMapperRequest train;
  train.set_site_id("e2e-site");
  train.set_camera_id("cam-1");
  train.set_method(v1::MAPPER_METHOD_RANDOM_FOREST);  // several seconds of work
  {
    // A drain shorter than the step cuts it, and the log says it was the drain, not the client.
    ServerProcess replica;
    ASSERT_TRUE(replica.Start(*dir_ + "/registry", {"--drain_seconds=0.3"})) << replica.log();
    client::ClientOptions o;
    o.target = replica.address();
    auto short_drain = client::Client::Connect(o);
    ASSERT_TRUE(short_drain.ok()) << short_drain.status();
    ASSERT_TRUE((*short_drain)->WaitForReady(10).ok());
    absl::StatusOr<v1::TrainMapperResponse> cut;
    std::thread call([&] { cut = (*short_drain)->TrainMapper(train); });
    std::this_thread::sleep_for(std::chrono::milliseconds(500));
    replica.Stop();
    call.join();
    EXPECT_FALSE(cut.ok());
    const std::string line =
        AwaitLogLine([&] { return replica.log(); }, {"\"rpc\":\"TrainMapper\""});
    EXPECT_NE(line.find("by the end of the server's drain"), std::string::npos) << replica.log();
  }
  auto c = Connect();
  absl::StatusOr<v1::TrainMapperResponse> result;
  std::thread call([&] { result = c->TrainMapper(train); });
  // Training takes seconds: half a second in, the call is running on the server.
  std::this_thread::sleep_for(std::chrono::milliseconds(500));
  const auto t0 = std::chrono::steady_clock::now();
  EXPECT_EQ(server_->Stop(), 0);
  call.join();
  EXPECT_TRUE(result.ok()) << result.status();
  EXPECT_NE(server_->log().find("draining"), std::string::npos);
  EXPECT_NE(server_->log().find("stopped"), std::string::npos);
  std::cout << "drained in "
            << std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count()
            << " s\n";
}

}  // namespace
}  // namespace roadcalib::testing
