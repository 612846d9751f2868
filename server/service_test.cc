// CalibrationService without the transport: validation, registry views, staleness, corruption.
#include "server/service.h"

#include <chrono>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <limits>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/georeference.h"
#include "gtest/gtest.h"
#include "server/convert.h"

namespace roadcalib::server {
namespace {

namespace fs = std::filesystem;

// A byte of a stored file flipped in place, as damage found later would be. Flipped, not set:
// a byte set to 0x7f was no damage where it was 0x7f already (1 in 256: these tests failed about
// one run in 80). Later: its mtime moves on, because the registry knows a file it has read by
// its inode and mtime, and a write within the mtime's tick (a few ms) of the file's own
// publication would go unseen.
void DamageInPlace(const std::string& path, std::streamoff offset) {
  {
    std::fstream f(path, std::ios::in | std::ios::out | std::ios::binary);
    ASSERT_TRUE(f.good()) << path;
    f.seekg(offset);
    char c = 0;
    ASSERT_TRUE(f.read(&c, 1)) << path;
    f.seekp(offset);
    f.put(static_cast<char>(c ^ 0x20));
  }
  fs::last_write_time(path, fs::last_write_time(path) + std::chrono::seconds(1));
}

class ServiceTest : public ::testing::Test {
 protected:
  void SetUp() override {
    char tmpl[] = "/tmp/rc_service_test_XXXXXX";
    root_ = mkdtemp(tmpl);
    registry_ = *Registry::Open(root_, true);
    service_ = std::make_unique<CalibrationService>(registry_.get(), ServiceOptions{});
  }
  void TearDown() override {
    service_.reset();
    fs::remove_all(root_);
  }
  void PutSite(const std::string& id) {
    v1::PutSiteRequest req;
    req.mutable_site()->set_site_id(id);
    req.mutable_site()->set_name("Site " + id);
    req.mutable_site()->add_lidars()->set_id("lidar-1");
    auto* c = req.mutable_site()->add_cameras();
    c->set_id("cam-1");
    c->set_lidar_id("lidar-1");
    v1::PutSiteResponse resp;
    ASSERT_TRUE(service_->DoPutSite(req, &resp).ok());
  }
  // PutIntrinsics of cam-1 at 1920x1080.
  v1::PutIntrinsicsRequest IntrinsicsOfCam1(const std::string& site) {
    v1::PutIntrinsicsRequest req;
    req.set_site_id(site);
    req.set_camera_id("cam-1");
    *req.mutable_intrinsics() = Intrinsics(1920, 1080);
    return req;
  }
  v1::CameraIntrinsics Intrinsics(uint32_t w, uint32_t h) {
    v1::CameraIntrinsics k;
    k.set_image_width_px(w);
    k.set_image_height_px(h);
    k.set_fx_px(1000);
    k.set_fy_px(1000);
    k.set_cx_px(w / 2.0);
    k.set_cy_px(h / 2.0);
    for (double d : {-0.1, 0.05, 0.0, 0.0}) k.add_distortion(d);
    return k;
  }
  std::string root_;
  std::unique_ptr<Registry> registry_;
  std::unique_ptr<CalibrationService> service_;
};

// A reload swaps one token table for another; it cannot turn authentication on or off.
TEST_F(ServiceTest, ReplaceTokensSwapsATableForATable) {
  EXPECT_EQ(service_->ReplaceTokens(nullptr).code(), absl::StatusCode::kInvalidArgument);
  absl::StatusOr<std::shared_ptr<const TokenTable>> table =
      TokenTable::Parse("reader-0123456789abcdef query\n");
  ASSERT_TRUE(table.ok()) << table.status();
  const absl::Status off = service_->ReplaceTokens(*table);  // started without tokens
  EXPECT_EQ(off.code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(off.message().find("--tokens_file"), std::string::npos) << off;
  ServiceOptions with_tokens;
  with_tokens.tokens = *table;
  CalibrationService guarded(registry_.get(), with_tokens);
  EXPECT_TRUE(guarded.ReplaceTokens(*table).ok());
  EXPECT_EQ(guarded.ReplaceTokens(nullptr).code(), absl::StatusCode::kInvalidArgument);
}

TEST_F(ServiceTest, PutSiteValidates) {
  v1::PutSiteRequest req;
  v1::PutSiteResponse resp;
  req.mutable_site()->set_site_id("Bad Id");
  absl::Status s = service_->DoPutSite(req, &resp);
  EXPECT_TRUE(absl::IsInvalidArgument(s));
  EXPECT_NE(s.message().find("site.site_id"), std::string::npos) << s;

  req.mutable_site()->set_site_id("ok-site");
  req.mutable_site()->add_lidars()->set_id("lidar-1");
  auto* c = req.mutable_site()->add_cameras();
  c->set_id("cam-1");
  c->set_lidar_id("lidar-9");
  s = service_->DoPutSite(req, &resp);
  EXPECT_TRUE(absl::IsInvalidArgument(s));
  EXPECT_NE(s.message().find("site.cameras[0].lidar_id"), std::string::npos) << s;

  c->set_lidar_id("lidar-1");
  req.mutable_site()->mutable_origin()->set_lat_deg(std::nan(""));
  s = service_->DoPutSite(req, &resp);
  EXPECT_NE(s.message().find("site.origin.lat_deg"), std::string::npos) << s;
}

TEST_F(ServiceTest, UnknownSiteAndCamera) {
  v1::GetSiteRequest get;
  get.set_site_id("nowhere");
  v1::GetSiteResponse resp;
  EXPECT_TRUE(absl::IsNotFound(service_->DoGetSite(get, &resp)));
  PutSite("s1");
  v1::PutIntrinsicsRequest put;
  put.set_site_id("s1");
  put.set_camera_id("cam-9");
  *put.mutable_intrinsics() = Intrinsics(640, 480);
  v1::PutIntrinsicsResponse presp;
  absl::Status s = service_->DoPutIntrinsics(put, &presp);
  EXPECT_TRUE(absl::IsNotFound(s));
  EXPECT_NE(s.message().find("cam-9"), std::string::npos);
}

// OpenCV's calibration tutorial: a 9x6 board, 8 views of 640x480, corners as published.
v1::CalibrateIntrinsicsRequest TutorialCalibration() {
  const char* dir = std::getenv("ROADCALIB_SOURCE_DIR");
  cv::FileStorage fs(std::string(dir != nullptr ? dir : ".") +
                         "/tests/data/opencv-tutorial-calib/out_camera_data.yml",
                     cv::FileStorage::READ);
  EXPECT_TRUE(fs.isOpened());
  v1::CalibrateIntrinsicsRequest req;
  req.set_site_id("s1");
  req.set_camera_id("cam-1");
  req.mutable_board()->set_inner_corners_cols(9);
  req.mutable_board()->set_inner_corners_rows(6);
  req.mutable_board()->set_square_size_m(0.05);
  req.mutable_options()->set_opencv_flags(14);  // as the tutorial
  req.mutable_corners()->set_image_width_px(640);
  req.mutable_corners()->set_image_height_px(480);
  cv::Mat points;
  fs["Image_points"] >> points;
  for (int v = 0; v < points.rows; ++v) {
    v1::CornerView* view = req.mutable_corners()->add_views();
    for (int i = 0; i < points.cols; ++i) {
      view->add_corners_uv_px(points.at<cv::Vec2f>(v, i)[0]);
      view->add_corners_uv_px(points.at<cv::Vec2f>(v, i)[1]);
    }
  }
  return req;
}

TEST_F(ServiceTest, CalibrateIntrinsicsPublishesOnlyWhatTheViewsDetermine) {
  PutSite("s1");
  const v1::CalibrateIntrinsicsRequest tutorial = TutorialCalibration();
  ASSERT_EQ(tutorial.corners().views_size(), 8);
  auto published = [&] {
    return registry_->ReadLatest("s1", v1::ARTIFACT_KIND_INTRINSICS, "cam-1").status().code() !=
           absl::StatusCode::kNotFound;
  };
  v1::CalibrateIntrinsicsResponse resp;
  {
    // The user's report: five identical views (OpenCV: fx 4.2e6 px, RMS 0).
    v1::CalibrateIntrinsicsRequest req = tutorial;
    req.mutable_corners()->clear_views();
    for (int i = 0; i < 5; ++i) *req.mutable_corners()->add_views() = tutorial.corners().views(0);
    const absl::Status s = service_->DoCalibrateIntrinsics(req, &resp);
    EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
    EXPECT_NE(s.message().find("views 0-4 show the board in the same pose"), std::string::npos)
        << s;
    EXPECT_FALSE(published());
  }
  {
    // The user's report: corners 5000 px outside a 1920x1080 image (OpenCV: fx 1.48e7 px).
    v1::CalibrateIntrinsicsRequest req = tutorial;
    req.mutable_corners()->set_image_width_px(1920);
    req.mutable_corners()->set_image_height_px(1080);
    auto* uv = req.mutable_corners()->mutable_views(2)->mutable_corners_uv_px();
    for (int k = 0; k < uv->size(); k += 2) uv->Set(k, uv->Get(k) + 5000);
    const absl::Status s = service_->DoCalibrateIntrinsics(req, &resp);
    EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
    EXPECT_NE(s.message().find("corners.views[2].corners_uv_px[0], [1]: corner 0 at ("),
              std::string::npos)
        << s;
    EXPECT_NE(s.message().find("outside the 1920x1080 image"), std::string::npos) << s;
    EXPECT_FALSE(published());
  }
  {
    v1::CalibrateIntrinsicsRequest req = tutorial;
    req.mutable_corners()->mutable_views(4)->set_corners_uv_px(2 * 17 + 1, -0.6f);
    const absl::Status s = service_->DoCalibrateIntrinsics(req, &resp);
    EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
    EXPECT_NE(s.message().find("corners.views[4].corners_uv_px[34], [35]: corner 17"),
              std::string::npos)
        << s;
  }
  {
    v1::CalibrateIntrinsicsRequest req = tutorial;
    req.mutable_corners()->set_image_width_px(0);
    const absl::Status s = service_->DoCalibrateIntrinsics(req, &resp);
    EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
    EXPECT_NE(s.message().find("corners.image_width_px"), std::string::npos) << s;
  }
  EXPECT_FALSE(published());
  // The tutorial's own views calibrate as published and are published, with fx's uncertainty.
  const absl::Status s = service_->DoCalibrateIntrinsics(tutorial, &resp);
  ASSERT_TRUE(s.ok()) << s;
  EXPECT_NEAR(resp.intrinsics().fx_px(), 657.467, 0.01);
  EXPECT_GT(resp.metadata().metrics().at("fx_std_px"), 0);
  auto cur = registry_->ReadLatest("s1", v1::ARTIFACT_KIND_INTRINSICS, "cam-1");
  ASSERT_TRUE(cur.ok()) << cur.status();
  EXPECT_NEAR(cur->intrinsics().fx_px(), 657.467, 0.01);
}

TEST_F(ServiceTest, PutIntrinsicsNoticesAnImageOfAnotherSize) {
  PutSite("s1");
  v1::PutIntrinsicsRequest put;
  put.set_site_id("s1");
  put.set_camera_id("cam-1");
  // As in OpenCalib's real data: the intrinsics say 1920x1080, the image is 1920x1200.
  *put.mutable_intrinsics() = Intrinsics(1920, 1080);
  std::vector<uchar> png;
  cv::imencode(".png", cv::Mat(1200, 1920, CV_8UC1, cv::Scalar(80)), png);
  put.mutable_reference_image()->set_name("0.png");
  put.mutable_reference_image()->set_data(std::string(png.begin(), png.end()));
  v1::PutIntrinsicsResponse resp;
  absl::Status s = service_->DoPutIntrinsics(put, &resp);
  ASSERT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_NE(s.message().find("1920x1200"), std::string::npos) << s;
  EXPECT_NE(s.message().find("1920x1080"), std::string::npos) << s;
  *put.mutable_intrinsics() = Intrinsics(1920, 1200);
  EXPECT_TRUE(service_->DoPutIntrinsics(put, &resp).ok());
  EXPECT_EQ(resp.metadata().ref().version(), 1u);

  put.mutable_intrinsics()->set_fx_px(std::nan(""));
  s = service_->DoPutIntrinsics(put, &resp);
  EXPECT_TRUE(absl::IsInvalidArgument(s));
  EXPECT_NE(s.message().find("intrinsics.fx_px"), std::string::npos) << s;
}

TEST_F(ServiceTest, StepsNameWhatToRunFirst) {
  PutSite("s1");
  v1::SolveExtrinsicsRequest ext;
  ext.set_site_id("s1");
  ext.set_camera_id("cam-1");
  v1::SolveExtrinsicsResponse eresp;
  absl::Status s = service_->DoSolveExtrinsics(ext, &eresp);
  EXPECT_TRUE(absl::IsFailedPrecondition(s));
  EXPECT_NE(s.message().find("CalibrateIntrinsics or PutIntrinsics"), std::string::npos) << s;

  v1::PixelToWGS84Request loc;
  loc.set_site_id("s1");
  loc.set_camera_id("cam-1");
  v1::PixelToWGS84Response lresp;
  s = service_->DoPixelToWGS84(loc, &lresp);
  EXPECT_TRUE(absl::IsFailedPrecondition(s));
  EXPECT_NE(s.message().find("run TrainMapper first"), std::string::npos) << s;
}

TEST_F(ServiceTest, ImportedExtrinsicsComeBackFromGetCalibration) {
  PutSite("s1");
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = Eigen::AngleAxisd(0.3, Eigen::Vector3d(1, 2, 3).normalized()).toRotationMatrix();
  T.translation() = Eigen::Vector3d(0.5, -1.25, 2);
  v1::PutExtrinsicsRequest put;
  put.set_site_id("s1");
  put.set_camera_id("cam-1");
  put.set_source("kitti:calib.txt");
  for (int r = 0; r < 4; ++r) {
    for (int c = 0; c < 4; ++c)
      put.mutable_t_camera_lidar()->add_matrix_row_major(T.matrix()(r, c));
  }
  v1::PutExtrinsicsResponse presp;
  absl::Status s = service_->DoPutExtrinsics(put, &presp);
  EXPECT_TRUE(absl::IsFailedPrecondition(s)) << s;
  EXPECT_NE(s.message().find("PutIntrinsics"), std::string::npos) << s;
  v1::GetCalibrationRequest get;
  get.set_site_id("s1");
  get.set_camera_id("cam-1");
  v1::GetCalibrationResponse g;
  s = service_->DoGetCalibration(get, &g);
  EXPECT_TRUE(absl::IsFailedPrecondition(s)) << s;

  v1::PutIntrinsicsRequest intr = IntrinsicsOfCam1("s1");
  v1::PutIntrinsicsResponse iresp;
  ASSERT_TRUE(service_->DoPutIntrinsics(intr, &iresp).ok());
  ASSERT_TRUE(service_->DoPutExtrinsics(put, &presp).ok());
  EXPECT_EQ(presp.metadata().ref().version(), 1u);
  ASSERT_TRUE(service_->DoGetCalibration(get, &g).ok());
  EXPECT_EQ(g.lidar_id(), "lidar-1");
  EXPECT_EQ(g.intrinsics().fx_px(), 1000);
  ASSERT_TRUE(g.has_extrinsics());
  EXPECT_EQ(g.extrinsics().solver(), "imported");
  ASSERT_EQ(g.extrinsics().t_camera_lidar().matrix_row_major_size(), 16);
  for (int i = 0; i < 16; ++i) {
    EXPECT_DOUBLE_EQ(g.extrinsics().t_camera_lidar().matrix_row_major(i), T.matrix()(i / 4, i % 4));
  }
  EXPECT_NE(g.extrinsics().metadata().parameters_json().find("kitti:calib.txt"), std::string::npos);
  EXPECT_EQ(g.correspondences_size(), 0);
  EXPECT_FALSE(g.has_road());
  EXPECT_FALSE(g.has_mapper());
}

// What was built from an input stays current while the input's content does: a re-published or
// restored identical version is not a change; other values are.
TEST_F(ServiceTest, StalenessFollowsContentNotVersionNumbers) {
  PutSite("s1");
  v1::PutIntrinsicsRequest intr = IntrinsicsOfCam1("s1");
  v1::PutIntrinsicsResponse iresp;
  ASSERT_TRUE(service_->DoPutIntrinsics(intr, &iresp).ok());
  const std::string digest_v1 = iresp.metadata().ref().content_sha256();
  EXPECT_EQ(digest_v1.size(), 64u);
  v1::PutExtrinsicsRequest put;
  put.set_site_id("s1");
  put.set_camera_id("cam-1");
  put.set_source("test");
  for (int i = 0; i < 16; ++i) put.mutable_t_camera_lidar()->add_matrix_row_major(i % 5 == 0);
  v1::PutExtrinsicsResponse presp;
  ASSERT_TRUE(service_->DoPutExtrinsics(put, &presp).ok());

  v1::GetCalibrationRequest get;
  get.set_site_id("s1");
  get.set_camera_id("cam-1");
  v1::GetSiteRequest get_site;
  get_site.set_site_id("s1");
  auto extrinsics_stale = [&](std::string* reason) {
    v1::GetCalibrationResponse g;
    EXPECT_TRUE(service_->DoGetCalibration(get, &g).ok());
    v1::GetSiteResponse site;
    EXPECT_TRUE(service_->DoGetSite(get_site, &site).ok());
    bool site_says = false;
    for (const v1::CurrentArtifact& a : site.artifacts()) {
      if (a.metadata().ref().kind() == v1::ARTIFACT_KIND_EXTRINSICS) site_says = a.stale();
    }
    EXPECT_EQ(site_says, g.extrinsics_stale()) << g.extrinsics_stale_reason();
    *reason = g.extrinsics_stale_reason();
    return g.extrinsics_stale();
  };
  std::string reason;
  EXPECT_FALSE(extrinsics_stale(&reason)) << reason;

  // The same values again (version 2): the same digest, nothing stale.
  ASSERT_TRUE(service_->DoPutIntrinsics(intr, &iresp).ok());
  EXPECT_EQ(iresp.metadata().ref().version(), 2u);
  EXPECT_EQ(iresp.metadata().ref().content_sha256(), digest_v1);
  EXPECT_FALSE(extrinsics_stale(&reason)) << reason;

  // Other values (version 3): stale.
  intr.mutable_intrinsics()->set_fx_px(1010);
  ASSERT_TRUE(service_->DoPutIntrinsics(intr, &iresp).ok());
  EXPECT_NE(iresp.metadata().ref().content_sha256(), digest_v1);
  EXPECT_TRUE(extrinsics_stale(&reason));
  EXPECT_NE(reason.find("intrinsics version 1, the current intrinsics are version 3"),
            std::string::npos)
      << reason;

  // Version 1 restored as version 4: current again.
  v1::RestoreVersionRequest rr;
  rr.set_site_id("s1");
  rr.set_kind(v1::ARTIFACT_KIND_INTRINSICS);
  rr.set_sensor_id("cam-1");
  rr.set_version(1);
  v1::RestoreVersionResponse rresp;
  ASSERT_TRUE(service_->DoRestoreVersion(rr, &rresp).ok());
  EXPECT_EQ(rresp.metadata().ref().version(), 4u);
  EXPECT_EQ(rresp.metadata().ref().content_sha256(), digest_v1);
  EXPECT_FALSE(extrinsics_stale(&reason)) << reason;

  // Extrinsics stored before digests existed name their input by number alone: stale.
  absl::StatusOr<v1::StoredArtifact> old =
      registry_->ReadLatest("s1", v1::ARTIFACT_KIND_EXTRINSICS, "cam-1");
  ASSERT_TRUE(old.ok());
  for (v1::ArtifactRef& ref : *old->mutable_metadata()->mutable_derived_from()) {
    ref.clear_content_sha256();
  }
  ASSERT_TRUE(registry_->Publish("s1", v1::ARTIFACT_KIND_EXTRINSICS, "cam-1", *old).ok());
  EXPECT_TRUE(extrinsics_stale(&reason));

  // A damaged latest input: its reason names the remedy where the damage lies, and running the
  // extrinsics' own step again (which would read the damage) is not offered.
  ASSERT_TRUE(registry_
                  ->Publish("s1", v1::ARTIFACT_KIND_EXTRINSICS, "cam-1",
                            *registry_->Read("s1", v1::ARTIFACT_KIND_EXTRINSICS, "cam-1", 1))
                  .ok());
  std::ofstream(root_ + "/sites/s1/intrinsics/cam-1/v00000000000000000004.rca",
                std::ios::binary | std::ios::trunc)
      << "RCAL";
  v1::GetSiteResponse site;
  ASSERT_TRUE(service_->DoGetSite(get_site, &site).ok());
  std::string site_reason;
  for (const v1::CurrentArtifact& a : site.artifacts()) {
    if (a.metadata().ref().kind() == v1::ARTIFACT_KIND_EXTRINSICS) site_reason = a.stale_reason();
  }
  EXPECT_EQ(site_reason,
            "intrinsics of 'cam-1' has a damaged latest version (make an intact one current with "
            "RestoreVersion, or run CalibrateIntrinsics or PutIntrinsics again)");
}

// What a step computed records the algorithm version it ran; GetSite calls an artifact of an older
// version (or of none: computed before versions were recorded) outdated, and leaves a user's
// values and a newer replica's work alone.
TEST_F(ServiceTest, ArtifactsOfAnOlderAlgorithmAreOutdated) {
  PutSite("s1");
  v1::PutIntrinsicsRequest intr = IntrinsicsOfCam1("s1");
  v1::PutIntrinsicsResponse iresp;
  ASSERT_TRUE(service_->DoPutIntrinsics(intr, &iresp).ok());
  EXPECT_EQ(iresp.metadata().algorithm(), "");
  v1::GeoreferenceRequest geo;
  geo.set_site_id("s1");
  geo.set_lidar_id("lidar-1");
  for (int i = 0; i < 5; ++i) {
    v1::ControlPoint* p = geo.add_control_points();
    p->set_id("p" + std::to_string(i));
    // The LiDAR's axes east and north: 1e-4 degrees are 7.42 m east and 11.12 m north here.
    p->mutable_point_lidar()->set_x_m(7.42 * (i % 3));
    p->mutable_point_lidar()->set_y_m(11.12 * i);
    p->mutable_wgs84()->set_lat_deg(48.2 + 1e-4 * i);
    p->mutable_wgs84()->set_lon_deg(11.6 + 1e-4 * (i % 3));
    p->mutable_wgs84()->set_alt_m(540);
  }
  v1::GeoreferenceResponse gresp;
  ASSERT_TRUE(service_->DoGeoreference(geo, &gresp).ok());
  const std::string current = absl::StrCat("Georeference/", kGeoreferenceAlgorithm);
  EXPECT_EQ(gresp.metadata().algorithm(), current);

  // The georeference as GetSite sees it, after republishing it with `algorithm`.
  auto outdated = [&](const std::string& algorithm, std::string* reason) {
    absl::StatusOr<v1::StoredArtifact> art =
        registry_->ReadLatest("s1", v1::ARTIFACT_KIND_GEOREFERENCE, "lidar-1");
    EXPECT_TRUE(art.ok()) << art.status();
    art->mutable_metadata()->set_algorithm(algorithm);
    EXPECT_TRUE(registry_->Publish("s1", v1::ARTIFACT_KIND_GEOREFERENCE, "lidar-1", *art).ok());
    v1::GetSiteRequest get;
    get.set_site_id("s1");
    v1::GetSiteResponse site;
    EXPECT_TRUE(service_->DoGetSite(get, &site).ok());
    bool geo_outdated = false;
    for (const v1::CurrentArtifact& a : site.artifacts()) {
      const v1::ArtifactKind kind = a.metadata().ref().kind();
      if (kind == v1::ARTIFACT_KIND_GEOREFERENCE) {
        geo_outdated = a.outdated();
        *reason = a.outdated_reason();
        EXPECT_EQ(a.outdated(), !a.outdated_reason().empty());
        EXPECT_FALSE(a.stale());  // served as it is: nothing it was built from changed
      } else {
        EXPECT_FALSE(a.outdated()) << ArtifactKind_Name(kind) << ": " << a.outdated_reason();
      }
    }
    return geo_outdated;
  };
  std::string reason;
  EXPECT_FALSE(outdated(current, &reason)) << reason;
  EXPECT_FALSE(outdated(absl::StrCat("Georeference/", kGeoreferenceAlgorithm + 1), &reason))
      << reason;
  EXPECT_TRUE(outdated(absl::StrCat("Georeference/", kGeoreferenceAlgorithm - 1), &reason));
  EXPECT_EQ(reason, absl::StrCat("computed by Georeference/", kGeoreferenceAlgorithm - 1,
                                 ", this server runs ", current,
                                 ": run Georeference again to take its changes"));
  EXPECT_TRUE(outdated("", &reason));
  EXPECT_NE(reason.find("an older Georeference (before versions were recorded)"), std::string::npos)
      << reason;
  EXPECT_TRUE(outdated("FitRoad/99", &reason));  // another step's name is no version of this one
  EXPECT_TRUE(outdated("Georeference/x", &reason));
  EXPECT_TRUE(outdated("Georeference/", &reason));

  // A LiDAR since removed from the site keeps its history, but nothing would run its steps again:
  // not outdated (`roadcalib batch` would otherwise recalibrate the site on every run).
  v1::PutSiteRequest without;
  without.mutable_site()->set_site_id("s1");
  without.mutable_site()->add_lidars()->set_id("lidar-2");
  v1::CameraConfig* cam = without.mutable_site()->add_cameras();
  cam->set_id("cam-1");
  cam->set_lidar_id("lidar-2");
  v1::PutSiteResponse put;
  ASSERT_TRUE(service_->DoPutSite(without, &put).ok());
  EXPECT_FALSE(outdated("", &reason)) << reason;
}

// Retention through the service: what it refuses, and that the current versions serve after.
TEST_F(ServiceTest, PruneSiteKeepsTheCurrentVersionsAndPurgeTrashTheRecentlyDeleted) {
  PutSite("s1");
  PutSite("s1");
  PutSite("s1");
  v1::PruneSiteRequest prune;
  prune.set_site_id("s1");
  v1::PruneSiteResponse presp;
  absl::Status s = service_->DoPruneSite(prune, &presp);
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_NE(s.message().find("keep_versions"), std::string::npos) << s;
  prune.set_keep_versions(2);
  prune.set_dry_run(true);
  ASSERT_TRUE(service_->DoPruneSite(prune, &presp).ok());
  ASSERT_EQ(presp.removed_versions_size(), 1);
  EXPECT_EQ(presp.removed_versions(0).kind(), v1::ARTIFACT_KIND_SITE);
  EXPECT_EQ(presp.removed_versions(0).version(), 1u);
  prune.set_dry_run(false);
  presp.Clear();
  ASSERT_TRUE(service_->DoPruneSite(prune, &presp).ok());
  EXPECT_EQ(presp.kept_versions(), 2u);
  EXPECT_GT(presp.freed_bytes(), 0u);
  v1::ListVersionsRequest lv;
  lv.set_site_id("s1");
  lv.set_kind(v1::ARTIFACT_KIND_SITE);
  v1::ListVersionsResponse lvr;
  ASSERT_TRUE(service_->DoListVersions(lv, &lvr).ok());
  ASSERT_EQ(lvr.versions_size(), 2);
  EXPECT_EQ(lvr.versions(0).ref().version(), 3u);
  v1::GetSiteRequest get;
  get.set_site_id("s1");
  v1::GetSiteResponse site;
  ASSERT_TRUE(service_->DoGetSite(get, &site).ok());
  prune.set_site_id("no-such-site");
  EXPECT_TRUE(absl::IsNotFound(service_->DoPruneSite(prune, &presp)));

  v1::PurgeTrashRequest purge;
  v1::PurgeTrashResponse tresp;
  for (double days : {0.0, -1.0, std::nan(""), 1e9}) {
    purge.set_min_age_days(days);
    s = service_->DoPurgeTrash(purge, &tresp);
    EXPECT_TRUE(absl::IsInvalidArgument(s)) << days << ": " << s;
  }
  v1::DeleteSiteRequest del;
  del.set_site_id("s1");
  del.set_confirm_site_id("s1");
  v1::DeleteSiteResponse dresp;
  ASSERT_TRUE(service_->DoDeleteSite(del, &dresp).ok());
  purge.set_min_age_days(1);
  ASSERT_TRUE(service_->DoPurgeTrash(purge, &tresp).ok());
  EXPECT_EQ(tresp.removed_size(), 0);
  ASSERT_EQ(tresp.kept_size(), 1);
  EXPECT_EQ(tresp.kept(0).trash_name(), dresp.trash_name());
  EXPECT_EQ(tresp.kept(0).site_id(), "s1");
  EXPECT_GT(tresp.kept(0).bytes(), 0u);
  purge.set_min_age_days(1e-9);
  tresp.Clear();
  ASSERT_TRUE(service_->DoPurgeTrash(purge, &tresp).ok());
  ASSERT_EQ(tresp.removed_size(), 1);
  EXPECT_EQ(tresp.freed_bytes(), tresp.removed(0).bytes());
  EXPECT_FALSE(fs::exists(fs::path(root_) / "trash" / dresp.trash_name()));
}

// A deleted site's history goes to the trash whole; the id then names nothing, and a new site of
// that id is served its own configuration, not the cached one of the same version number.
TEST_F(ServiceTest, DeleteSiteMovesItsHistoryToTheTrash) {
  PutSite("old");
  PutSite("keep");
  v1::PutIntrinsicsRequest intr = IntrinsicsOfCam1("old");
  v1::PutIntrinsicsResponse iresp;
  ASSERT_TRUE(service_->DoPutIntrinsics(intr, &iresp).ok());
  v1::GetSiteRequest get;
  get.set_site_id("old");
  v1::GetSiteResponse before;
  ASSERT_TRUE(service_->DoGetSite(get, &before).ok());  // the configuration is now cached
  EXPECT_EQ(before.site().name(), "Site old");
  // Another replica, with its own registry handle and caches, has read it too.
  std::unique_ptr<Registry> other_registry = *Registry::Open(root_, false);
  CalibrationService replica(other_registry.get(), ServiceOptions{});
  ASSERT_TRUE(replica.DoGetSite(get, &before).ok());

  v1::DeleteSiteRequest del;
  del.set_site_id("old");
  del.set_confirm_site_id("keep");
  v1::DeleteSiteResponse dresp;
  absl::Status s = service_->DoDeleteSite(del, &dresp);
  EXPECT_TRUE(absl::IsInvalidArgument(s)) << s;
  EXPECT_NE(s.message().find("confirm_site_id"), std::string::npos) << s;
  del.set_confirm_site_id("old");
  ASSERT_TRUE(service_->DoDeleteSite(del, &dresp).ok());
  EXPECT_TRUE(absl::StartsWith(dresp.trash_name(), "old.")) << dresp.trash_name();
  const fs::path trashed = fs::path(root_) / "trash" / dresp.trash_name();
  EXPECT_TRUE(fs::exists(trashed / "intrinsics/cam-1/v00000000000000000001.rca"));
  EXPECT_TRUE(fs::exists(trashed / "site/_/v00000000000000000001.rca"));
  EXPECT_FALSE(fs::exists(fs::path(root_) / "sites/old"));

  v1::GetSiteResponse gone;
  s = service_->DoGetSite(get, &gone);
  EXPECT_TRUE(absl::IsNotFound(s)) << s;
  v1::ListSitesRequest ls;
  v1::ListSitesResponse lsr;
  ASSERT_TRUE(service_->DoListSites(ls, &lsr).ok());
  ASSERT_EQ(lsr.sites_size(), 1);
  EXPECT_EQ(lsr.sites(0).site_id(), "keep");
  s = service_->DoDeleteSite(del, &dresp);
  EXPECT_TRUE(absl::IsNotFound(s)) << s;
  v1::PutIntrinsicsResponse orphan;
  EXPECT_TRUE(absl::IsNotFound(service_->DoPutIntrinsics(intr, &orphan)));

  // A new site under the old id: version 1 again, with other content.
  v1::PutSiteRequest again;
  again.mutable_site()->set_site_id("old");
  again.mutable_site()->set_name("Rebuilt");
  again.mutable_site()->add_lidars()->set_id("lidar-9");
  v1::PutSiteResponse aresp;
  ASSERT_TRUE(service_->DoPutSite(again, &aresp).ok());
  EXPECT_EQ(aresp.metadata().ref().version(), 1u);
  v1::GetSiteResponse rebuilt;
  ASSERT_TRUE(service_->DoGetSite(get, &rebuilt).ok());
  EXPECT_EQ(rebuilt.site().name(), "Rebuilt");
  ASSERT_EQ(rebuilt.site().lidars_size(), 1);
  EXPECT_EQ(rebuilt.site().lidars(0).id(), "lidar-9");
  for (const v1::CurrentArtifact& a : rebuilt.artifacts()) {
    EXPECT_NE(a.metadata().ref().kind(), v1::ARTIFACT_KIND_INTRINSICS);  // none of the old ones
  }
  // The other replica, which did not see the delete, agrees.
  v1::GetSiteResponse seen;
  ASSERT_TRUE(replica.DoGetSite(get, &seen).ok());
  EXPECT_EQ(seen.site().name(), "Rebuilt");
}

// With its latest configuration damaged, a site still lists (with the reason), its history
// still shows, and restoring an intact configuration brings it back.
TEST_F(ServiceTest, ADamagedConfigurationCanBeSeenAndRestored) {
  PutSite("s1");
  PutSite("s1");
  DamageInPlace(root_ + "/sites/s1/site/_/v00000000000000000002.rca", 60);
  v1::ListSitesRequest ls;
  v1::ListSitesResponse lsr;
  ASSERT_TRUE(service_->DoListSites(ls, &lsr).ok());
  ASSERT_EQ(lsr.sites_size(), 1);
  EXPECT_NE(lsr.sites(0).error().find("DATA_LOSS"), std::string::npos) << lsr.sites(0).error();
  v1::ListVersionsRequest lv;
  lv.set_site_id("s1");
  lv.set_kind(v1::ARTIFACT_KIND_SITE);
  v1::ListVersionsResponse versions;
  ASSERT_TRUE(service_->DoListVersions(lv, &versions).ok());
  ASSERT_EQ(versions.versions_size(), 1);
  ASSERT_EQ(versions.damaged_versions_size(), 1);
  EXPECT_EQ(versions.damaged_versions(0).ref().version(), 2u);
  v1::RestoreVersionRequest rr;
  rr.set_site_id("s1");
  rr.set_kind(v1::ARTIFACT_KIND_SITE);
  rr.set_version(0);
  v1::RestoreVersionResponse rresp;
  EXPECT_TRUE(absl::IsInvalidArgument(service_->DoRestoreVersion(rr, &rresp)));
  rr.set_version(1);
  ASSERT_TRUE(service_->DoRestoreVersion(rr, &rresp).ok());
  v1::GetSiteRequest get;
  get.set_site_id("s1");
  v1::GetSiteResponse site;
  ASSERT_TRUE(service_->DoGetSite(get, &site).ok());
  EXPECT_EQ(site.site().name(), "Site s1");
  lsr.Clear();
  ASSERT_TRUE(service_->DoListSites(ls, &lsr).ok());
  EXPECT_TRUE(lsr.sites(0).error().empty());
  EXPECT_EQ(lsr.sites(0).cameras(), 1u);
}

// A fresh bundle heals a site whose configuration is damaged: PutSite's keep_labels_and_mode
// (what calibrate and batch send) merges from the newest intact version, or from nothing when
// the only version is damaged, instead of refusing with DATA_LOSS.
TEST_F(ServiceTest, AKeepingPutSiteHealsADamagedConfiguration) {
  v1::PutSiteRequest req;
  req.mutable_site()->set_site_id("s1");
  req.mutable_site()->add_lidars()->set_id("lidar-1");
  (*req.mutable_site()->mutable_labels())["owner"] = "north";
  req.set_keep_labels_and_mode(true);
  v1::PutSiteResponse resp;
  ASSERT_TRUE(service_->DoPutSite(req, &resp).ok());
  req.mutable_site()->clear_labels();
  ASSERT_TRUE(service_->DoPutSite(req, &resp).ok());  // v2, the label kept
  const auto damage = [&](int version) {
    DamageInPlace(absl::StrFormat("%s/sites/s1/site/_/v%020d.rca", root_, version), 30);
  };
  damage(2);
  v1::GetSiteRequest get;
  get.set_site_id("s1");
  v1::GetSiteResponse site;
  EXPECT_TRUE(absl::IsDataLoss(service_->DoGetSite(get, &site)));
  ASSERT_TRUE(service_->DoPutSite(req, &resp).ok());  // v3, merged from v1
  EXPECT_EQ(resp.metadata().ref().version(), 3u);
  ASSERT_TRUE(service_->DoGetSite(get, &site).ok());
  EXPECT_EQ(site.site().labels().at("owner"), "north");
  // Every version damaged: merged from nothing.
  damage(1);
  damage(3);
  ASSERT_TRUE(service_->DoPutSite(req, &resp).ok());
  EXPECT_EQ(resp.metadata().ref().version(), 4u);
  ASSERT_TRUE(service_->DoGetSite(get, &site).ok());
  EXPECT_TRUE(site.site().labels().empty());
}

// A read-modify-write of the configuration does not undo another writer's change.
TEST_F(ServiceTest, PutSiteWithAnExpectedVersionIsACompareAndSwap) {
  v1::PutSiteRequest req;
  req.mutable_site()->set_site_id("s1");
  req.mutable_site()->add_lidars()->set_id("lidar-1");
  req.set_expected_version(0);  // create only
  v1::PutSiteResponse resp;
  ASSERT_TRUE(service_->DoPutSite(req, &resp).ok());
  EXPECT_EQ(resp.metadata().ref().version(), 1u);
  absl::Status s = service_->DoPutSite(req, &resp);
  EXPECT_TRUE(absl::IsAborted(s)) << s;
  EXPECT_NE(s.message().find("changed since version 0 (another writer published version 1)"),
            std::string::npos)
      << s;
  (*req.mutable_site()->mutable_labels())["owner"] = "a";
  req.set_expected_version(1);
  ASSERT_TRUE(service_->DoPutSite(req, &resp).ok());
  EXPECT_EQ(resp.metadata().ref().version(), 2u);
  (*req.mutable_site()->mutable_labels())["owner"] = "b";  // a writer that read version 1 too
  EXPECT_TRUE(absl::IsAborted(service_->DoPutSite(req, &resp)));
  v1::GetSiteRequest get;
  get.set_site_id("s1");
  v1::GetSiteResponse site;
  ASSERT_TRUE(service_->DoGetSite(get, &site).ok());
  EXPECT_EQ(site.site().labels().at("owner"), "a");
  // With keep_labels_and_mode and a stale expected version: refused, not merged over.
  req.set_keep_labels_and_mode(true);
  EXPECT_TRUE(absl::IsAborted(service_->DoPutSite(req, &resp)));
  req.clear_expected_version();
  ASSERT_TRUE(service_->DoPutSite(req, &resp).ok());
  EXPECT_EQ(resp.metadata().ref().version(), 3u);
}

// A bundle carries neither labels nor the mode: a recalibration keeps the platform's.
TEST_F(ServiceTest, PutSiteCanKeepLabelsAndMode) {
  v1::PutSiteRequest req;
  req.mutable_site()->set_site_id("s1");
  req.mutable_site()->add_lidars()->set_id("lidar-1");
  req.mutable_site()->set_paper_mode(true);
  (*req.mutable_site()->mutable_labels())["owner"] = "city";
  (*req.mutable_site()->mutable_labels())["zone"] = "north";
  v1::PutSiteResponse resp;
  ASSERT_TRUE(service_->DoPutSite(req, &resp).ok());
  v1::PutSiteRequest bundle;
  bundle.mutable_site()->set_site_id("s1");
  bundle.mutable_site()->set_name("from the bundle");
  bundle.mutable_site()->add_lidars()->set_id("lidar-1");
  (*bundle.mutable_site()->mutable_labels())["zone"] = "";  // removed
  (*bundle.mutable_site()->mutable_labels())["run"] = "7";
  bundle.set_keep_labels_and_mode(true);
  ASSERT_TRUE(service_->DoPutSite(bundle, &resp).ok());
  v1::GetSiteRequest get;
  get.set_site_id("s1");
  v1::GetSiteResponse site;
  ASSERT_TRUE(service_->DoGetSite(get, &site).ok());
  EXPECT_EQ(site.site().name(), "from the bundle");
  EXPECT_TRUE(site.site().paper_mode());
  ASSERT_EQ(site.site().labels_size(), 2);
  EXPECT_EQ(site.site().labels().at("owner"), "city");
  EXPECT_EQ(site.site().labels().at("run"), "7");
  // Without the flag the request is the whole configuration.
  bundle.set_keep_labels_and_mode(false);
  ASSERT_TRUE(service_->DoPutSite(bundle, &resp).ok());
  ASSERT_TRUE(service_->DoGetSite(get, &site).ok());
  EXPECT_FALSE(site.site().paper_mode());
  EXPECT_EQ(site.site().labels().count("owner"), 0u);
}

TEST_F(ServiceTest, ListSitesPaginates) {
  for (int i = 0; i < 7; ++i) PutSite("site-" + std::to_string(i));
  v1::ListSitesRequest req;
  req.set_page_size(3);
  std::vector<std::string> seen;
  int pages = 0;
  do {
    v1::ListSitesResponse resp;
    ASSERT_TRUE(service_->DoListSites(req, &resp).ok());
    for (const auto& s : resp.sites()) {
      seen.push_back(s.site_id());
      EXPECT_EQ(s.cameras(), 1u);
      EXPECT_FALSE(s.has_cameras_with_mapper());  // not asked for
    }
    req.set_page_token(resp.next_page_token());
    ++pages;
  } while (!req.page_token().empty());
  EXPECT_EQ(pages, 3);
  ASSERT_EQ(seen.size(), 7u);
  v1::ListSitesRequest counted;
  counted.set_count_mappers(true);
  v1::ListSitesResponse with_counts;
  ASSERT_TRUE(service_->DoListSites(counted, &with_counts).ok());
  ASSERT_FALSE(with_counts.sites().empty());
  EXPECT_TRUE(with_counts.sites(0).has_cameras_with_mapper());
  EXPECT_EQ(with_counts.sites(0).cameras_with_mapper(), 0u);  // configured, never calibrated
  EXPECT_TRUE(std::is_sorted(seen.begin(), seen.end()));
}

TEST_F(ServiceTest, VersionsRestoreAndCorruption) {
  PutSite("s1");
  v1::PutIntrinsicsRequest put;
  put.set_site_id("s1");
  put.set_camera_id("cam-1");
  v1::PutIntrinsicsResponse presp;
  for (uint32_t w : {640u, 800u, 1024u}) {
    *put.mutable_intrinsics() = Intrinsics(w, 480);
    ASSERT_TRUE(service_->DoPutIntrinsics(put, &presp).ok());
  }
  v1::ListVersionsRequest lv;
  lv.set_site_id("s1");
  lv.set_kind(v1::ARTIFACT_KIND_INTRINSICS);
  lv.set_sensor_id("cam-1");
  lv.set_page_size(2);
  v1::ListVersionsResponse lresp;
  ASSERT_TRUE(service_->DoListVersions(lv, &lresp).ok());
  ASSERT_EQ(lresp.versions_size(), 2);
  EXPECT_EQ(lresp.versions(0).ref().version(), 3u);
  EXPECT_EQ(lresp.versions(1).ref().version(), 2u);
  {
    // A sensor the site does not have: NOT_FOUND, not an empty history; one it has, never
    // calibrated: empty.
    v1::ListVersionsRequest other = lv;
    other.set_sensor_id("cam-9");
    v1::ListVersionsResponse none;
    const absl::Status unknown = service_->DoListVersions(other, &none);
    EXPECT_TRUE(absl::IsNotFound(unknown)) << unknown;
    EXPECT_NE(unknown.message().find("camera 'cam-9' is not in site 's1'"), std::string::npos)
        << unknown;
    other.set_kind(v1::ARTIFACT_KIND_ROAD_MODEL);
    other.set_sensor_id("cam-1");  // a camera's id, for a LiDAR's kind
    EXPECT_TRUE(absl::IsNotFound(service_->DoListVersions(other, &none)));
    other.set_sensor_id("lidar-1");
    ASSERT_TRUE(service_->DoListVersions(other, &none).ok());
    EXPECT_EQ(none.versions_size(), 0);
  }
  lv.set_page_token(lresp.next_page_token());
  v1::ListVersionsResponse lresp2;
  ASSERT_TRUE(service_->DoListVersions(lv, &lresp2).ok());
  ASSERT_EQ(lresp2.versions_size(), 1);
  EXPECT_EQ(lresp2.versions(0).ref().version(), 1u);
  EXPECT_TRUE(lresp2.next_page_token().empty());

  // Restore version 1 as the newest (4); its payload is version 1's.
  v1::RestoreVersionRequest rr;
  rr.set_site_id("s1");
  rr.set_kind(v1::ARTIFACT_KIND_INTRINSICS);
  rr.set_sensor_id("cam-1");
  rr.set_version(1);
  v1::RestoreVersionResponse rresp;
  ASSERT_TRUE(service_->DoRestoreVersion(rr, &rresp).ok());
  EXPECT_EQ(rresp.metadata().ref().version(), 4u);
  EXPECT_EQ(rresp.metadata().restored_from_version(), 1u);
  auto cur = registry_->ReadLatest("s1", v1::ARTIFACT_KIND_INTRINSICS, "cam-1");
  ASSERT_TRUE(cur.ok());
  EXPECT_EQ(cur->intrinsics().image_width_px(), 640u);

  // A flipped byte: DATA_LOSS naming the artifact; other artifacts keep serving.
  const std::string path = root_ + "/sites/s1/intrinsics/cam-1/v00000000000000000004.rca";
  DamageInPlace(path, 60);
  // GetSite shows the rest of the site, and the damaged version apart, naming the file.
  v1::GetSiteRequest get;
  get.set_site_id("s1");
  v1::GetSiteResponse gresp;
  absl::Status s = service_->DoGetSite(get, &gresp);
  ASSERT_TRUE(s.ok()) << s;
  for (const v1::CurrentArtifact& a : gresp.artifacts()) {
    EXPECT_NE(a.metadata().ref().kind(), v1::ARTIFACT_KIND_INTRINSICS);
  }
  ASSERT_EQ(gresp.damaged_artifacts_size(), 1);
  EXPECT_EQ(gresp.damaged_artifacts(0).ref().kind(), v1::ARTIFACT_KIND_INTRINSICS);
  EXPECT_EQ(gresp.damaged_artifacts(0).ref().version(), 4u);
  EXPECT_NE(gresp.damaged_artifacts(0).error().find("intrinsics/cam-1/v00000000000000000004.rca"),
            std::string::npos)
      << gresp.damaged_artifacts(0).error();
  // What needs the damaged version still says so.
  v1::GetCalibrationRequest gc;
  gc.set_site_id("s1");
  gc.set_camera_id("cam-1");
  v1::GetCalibrationResponse gcr;
  EXPECT_TRUE(absl::IsDataLoss(service_->DoGetCalibration(gc, &gcr)));
  v1::ListSitesRequest ls;
  v1::ListSitesResponse lsr;
  EXPECT_TRUE(service_->DoListSites(ls, &lsr).ok());
  // ListVersions still shows the intact history, and the damaged version apart with its reason,
  // so the operator can pick one to restore. Pages count both.
  lv.set_page_size(2);
  lv.clear_page_token();
  v1::ListVersionsResponse damaged;
  ASSERT_TRUE(service_->DoListVersions(lv, &damaged).ok());
  ASSERT_EQ(damaged.versions_size(), 1);
  EXPECT_EQ(damaged.versions(0).ref().version(), 3u);
  EXPECT_EQ(damaged.versions(0).ref().sensor_id(), "cam-1");
  ASSERT_EQ(damaged.damaged_versions_size(), 1);
  EXPECT_EQ(damaged.damaged_versions(0).ref().version(), 4u);
  EXPECT_EQ(damaged.damaged_versions(0).ref().kind(), v1::ARTIFACT_KIND_INTRINSICS);
  EXPECT_EQ(damaged.damaged_versions(0).ref().sensor_id(), "cam-1");
  EXPECT_NE(damaged.damaged_versions(0).error().find("v00000000000000000004.rca"),
            std::string::npos)
      << damaged.damaged_versions(0).error();
  lv.set_page_token(damaged.next_page_token());
  v1::ListVersionsResponse rest;
  ASSERT_TRUE(service_->DoListVersions(lv, &rest).ok());
  ASSERT_EQ(rest.versions_size(), 2);
  EXPECT_EQ(rest.versions(0).ref().version(), 2u);
  EXPECT_EQ(rest.versions(1).ref().version(), 1u);
  EXPECT_EQ(rest.damaged_versions_size(), 0);
  EXPECT_TRUE(rest.next_page_token().empty());
  // The operator restores a good version; the site serves again.
  rr.set_version(3);
  ASSERT_TRUE(service_->DoRestoreVersion(rr, &rresp).ok());
  EXPECT_EQ(rresp.metadata().ref().version(), 5u);
}

// Bad requests for every RPC, each answered with its code and a message naming the problem,
// while the service keeps serving (a good request after each).
TEST_F(ServiceTest, BadRequestTable) {
  PutSite("s1");
  {
    v1::PutIntrinsicsRequest req;
    req.set_site_id("s1");
    req.set_camera_id("cam-1");
    *req.mutable_intrinsics() = Intrinsics(1920, 1080);
    v1::PutIntrinsicsResponse resp;
    ASSERT_TRUE(service_->DoPutIntrinsics(req, &resp).ok());
  }
  const double nan = std::nan(""), inf = std::numeric_limits<double>::infinity();
  struct Case {
    std::string name;
    std::function<absl::Status()> call;
    absl::StatusCode code;
    std::string message;  // a substring the message must hold
  };
  auto put_site = [&](std::function<void(v1::PutSiteRequest*)> edit) {
    return [this, edit] {
      v1::PutSiteRequest req;
      req.mutable_site()->set_site_id("s2");
      req.mutable_site()->add_lidars()->set_id("lidar-1");
      edit(&req);
      v1::PutSiteResponse resp;
      return service_->DoPutSite(req, &resp);
    };
  };
  auto put_intr = [&](std::function<void(v1::PutIntrinsicsRequest*)> edit) {
    return [this, edit] {
      v1::PutIntrinsicsRequest req;
      req.set_site_id("s1");
      req.set_camera_id("cam-1");
      *req.mutable_intrinsics() = Intrinsics(1920, 1080);
      edit(&req);
      v1::PutIntrinsicsResponse resp;
      return service_->DoPutIntrinsics(req, &resp);
    };
  };
  auto extr = [&](int n, std::function<void(v1::SolveExtrinsicsRequest*)> edit) {
    return [this, n, edit] {
      v1::SolveExtrinsicsRequest req;
      req.set_site_id("s1");
      req.set_camera_id("cam-1");
      for (int i = 0; i < n; ++i) {
        v1::Correspondence* c = req.add_correspondences();
        c->set_id("c" + std::to_string(i));
        c->mutable_point_lidar()->set_x_m(5 + i);
        c->mutable_point_lidar()->set_y_m(i % 3);
        c->mutable_point_lidar()->set_z_m(-2 + 0.1 * (i % 2));
        c->set_u_px(100 + 50 * i);
        c->set_v_px(600 + 10 * (i % 4));
      }
      edit(&req);
      v1::SolveExtrinsicsResponse resp;
      return service_->DoSolveExtrinsics(req, &resp);
    };
  };
  auto geo = [&](int n, std::function<void(v1::GeoreferenceRequest*)> edit) {
    return [this, n, edit] {
      v1::GeoreferenceRequest req;
      req.set_site_id("s1");
      req.set_lidar_id("lidar-1");
      for (int i = 0; i < n; ++i) {
        v1::ControlPoint* p = req.add_control_points();
        p->set_id("p" + std::to_string(i));
        p->mutable_point_lidar()->set_x_m(10 * i);
        p->mutable_point_lidar()->set_y_m(7 * (i % 3));
        p->mutable_point_lidar()->set_z_m(0.5 * (i % 2));
        p->mutable_wgs84()->set_lat_deg(48.2 + 1e-4 * i);
        p->mutable_wgs84()->set_lon_deg(11.6 + 1e-4 * (i % 3));
        p->mutable_wgs84()->set_alt_m(540);
      }
      edit(&req);
      v1::GeoreferenceResponse resp;
      return service_->DoGeoreference(req, &resp);
    };
  };
  auto fit = [&](std::string bytes) {
    return [this, bytes] {
      v1::FitRoadRequest req;
      req.set_site_id("s1");
      req.set_lidar_id("lidar-1");
      req.set_points_xyzi(bytes);
      v1::FitRoadResponse resp;
      return service_->DoFitRoad(req, &resp);
    };
  };
  // PutExtrinsics of cam-1 with these T_camera_lidar values (row-major) and LiDAR id.
  auto put = [&](std::vector<double> matrix, std::string lidar_id = "") {
    return [this, matrix, lidar_id] {
      v1::PutExtrinsicsRequest req;
      req.set_site_id("s1");
      req.set_camera_id("cam-1");
      if (!lidar_id.empty()) req.set_lidar_id(lidar_id);
      for (double v : matrix) req.mutable_t_camera_lidar()->add_matrix_row_major(v);
      v1::PutExtrinsicsResponse resp;
      return service_->DoPutExtrinsics(req, &resp);
    };
  };
  auto nan_cloud = [&] {
    std::string b(16 * 1000, '\0');
    const float v = std::nanf("");
    for (size_t i = 0; i < b.size(); i += 4) std::memcpy(&b[i], &v, 4);
    return b;
  };
  std::vector<Case> cases = {
      {"PutSite empty id", put_site([](auto* r) { r->mutable_site()->set_site_id(""); }),
       absl::StatusCode::kInvalidArgument, "site_id"},
      {"PutSite path escape", put_site([](auto* r) { r->mutable_site()->set_site_id("../etc"); }),
       absl::StatusCode::kInvalidArgument, "site_id"},
      {"PutSite unknown lidar", put_site([](auto* r) {
         auto* c = r->mutable_site()->add_cameras();
         c->set_id("cam-1");
         c->set_lidar_id("nope");
       }),
       absl::StatusCode::kInvalidArgument, "lidar_id"},
      {"PutSite NaN origin",
       put_site([nan](auto* r) { r->mutable_site()->mutable_origin()->set_lat_deg(nan); }),
       absl::StatusCode::kInvalidArgument, "origin"},
      {"PutSite huge label", put_site([](auto* r) {
         (*r->mutable_site()->mutable_labels())["k"] = std::string(300, 'x');
       }),
       absl::StatusCode::kInvalidArgument, "labels"},
      {"PutIntrinsics NaN fx",
       put_intr([nan](auto* r) { r->mutable_intrinsics()->set_fx_px(nan); }),
       absl::StatusCode::kInvalidArgument, "fx"},
      {"PutIntrinsics principal point far outside",
       put_intr([](auto* r) { r->mutable_intrinsics()->set_cx_px(-5000); }),
       absl::StatusCode::kInvalidArgument, "intrinsics.cx_px/cy_px: (-5000,"},
      {"PutIntrinsics zero width",
       put_intr([](auto* r) { r->mutable_intrinsics()->set_image_width_px(0); }),
       absl::StatusCode::kInvalidArgument, "width"},
      {"PutIntrinsics unknown camera", put_intr([](auto* r) { r->set_camera_id("cam-9"); }),
       absl::StatusCode::kNotFound, "cam-9"},
      {"PutIntrinsics unknown site", put_intr([](auto* r) { r->set_site_id("nowhere"); }),
       absl::StatusCode::kNotFound, "nowhere"},
      {"CalibrateIntrinsics no views",
       [this] {
         v1::CalibrateIntrinsicsRequest req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         req.mutable_board()->set_inner_corners_cols(9);
         req.mutable_board()->set_inner_corners_rows(6);
         req.mutable_board()->set_square_size_m(0.025);
         v1::CalibrateIntrinsicsResponse resp;
         return service_->DoCalibrateIntrinsics(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, ""},
      {"SolveExtrinsics too few", extr(3, [](auto*) {}), absl::StatusCode::kInvalidArgument,
       "correspondences: need at least 6"},
      {"SolveExtrinsics pixel outside the image",
       extr(10, [](auto* r) { r->mutable_correspondences(3)->set_u_px(5000); }),
       absl::StatusCode::kInvalidArgument, "correspondences[3].u_px/v_px: (5000.0"},
      {"SolveExtrinsics NaN point",
       extr(10,
            [nan](auto* r) { r->mutable_correspondences(2)->mutable_point_lidar()->set_y_m(nan); }),
       absl::StatusCode::kInvalidArgument, "[2]"},
      {"SolveExtrinsics Inf pixel",
       extr(10, [inf](auto* r) { r->mutable_correspondences(4)->set_u_px(inf); }),
       absl::StatusCode::kInvalidArgument, "[4]"},
      {"Georeference too few", geo(2, [](auto*) {}), absl::StatusCode::kInvalidArgument,
       "control_points: 2 control points given"},
      {"Georeference duplicate id",
       geo(6, [](auto* r) { r->mutable_control_points(4)->set_id("p1"); }),
       absl::StatusCode::kInvalidArgument, "control_points[4].id: 'p1' repeats control_points[1]"},
      {"SolveExtrinsics duplicate id",
       extr(10, [](auto* r) { r->mutable_correspondences(7)->set_id("c2"); }),
       absl::StatusCode::kInvalidArgument,
       "correspondences[7].id: 'c2' repeats correspondences[2]"},
      {"Georeference NaN latitude",
       geo(6, [nan](auto* r) { r->mutable_control_points(1)->mutable_wgs84()->set_lat_deg(nan); }),
       absl::StatusCode::kInvalidArgument, "control_points[1].wgs84.lat_deg: not finite"},
      {"Georeference latitude out of range",
       geo(6, [](auto* r) { r->mutable_control_points(1)->mutable_wgs84()->set_lat_deg(148.2); }),
       absl::StatusCode::kInvalidArgument,
       "control_points[1].wgs84.lat_deg: 148.2 not in [-90, 90]"},
      {"FitRoad empty cloud", fit(""), absl::StatusCode::kInvalidArgument, "points"},
      {"FitRoad ragged bytes", fit(std::string(17, 'x')), absl::StatusCode::kInvalidArgument, "16"},
      {"FitRoad all NaN", fit(nan_cloud()), absl::StatusCode::kInvalidArgument, ""},
      {"TrainMapper before SolveExtrinsics",
       [this] {
         v1::TrainMapperRequest req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         v1::TrainMapperResponse resp;
         return service_->DoTrainMapper(req, &resp);
       },
       absl::StatusCode::kFailedPrecondition, "SolveExtrinsics"},
      {"PixelToWGS84 NaN",
       [this, nan] {
         v1::PixelToWGS84Request req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         req.add_pixels()->set_u_px(nan);
         v1::PixelToWGS84Response resp;
         return service_->DoPixelToWGS84(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "pixels[0].u_px"},
      {"PixelToWGS84 u_px/v_px NaN",
       [this, nan] {
         v1::PixelToWGS84Request req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         req.add_u_px(1);
         req.add_v_px(2);
         req.add_u_px(3);
         req.add_v_px(nan);
         v1::PixelToWGS84Response resp;
         return service_->DoPixelToWGS84(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "v_px[1]: not finite"},
      {"PixelToWGS84 u_px and v_px of two lengths",
       [this] {
         v1::PixelToWGS84Request req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         req.add_u_px(1);
         v1::PixelToWGS84Response resp;
         return service_->DoPixelToWGS84(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "u_px, v_px: 1 and 0 values"},
      {"PixelToWGS84 pixels both ways",
       [this] {
         v1::PixelToWGS84Request req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         req.add_u_px(1);
         req.add_v_px(1);
         req.add_pixels();
         v1::PixelToWGS84Response resp;
         return service_->DoPixelToWGS84(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "not both"},
      {"PixelToWGS84 before TrainMapper",
       [this] {
         v1::PixelToWGS84Request req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         req.add_pixels()->set_u_px(10);
         v1::PixelToWGS84Response resp;
         return service_->DoPixelToWGS84(req, &resp);
       },
       absl::StatusCode::kFailedPrecondition, "TrainMapper"},
      {"WGS84ToPixel latitude 91",
       [this] {
         v1::WGS84ToPixelRequest req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         req.add_points()->set_lat_deg(91);
         v1::WGS84ToPixelResponse resp;
         return service_->DoWGS84ToPixel(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "points[0].lat_deg"},
      {"WGS84ToPixel longitude 411 (swapped or unwrapped)",
       [this] {
         v1::WGS84ToPixelRequest req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         req.add_points()->set_lat_deg(48.2);
         req.add_points()->set_lon_deg(411.6);
         v1::WGS84ToPixelResponse resp;
         return service_->DoWGS84ToPixel(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "points[1].lon_deg: 411.6 is outside [-180, 180]"},
      {"WGS84ToPixel lat_deg/lon_deg/alt_m NaN",
       [this, nan] {
         v1::WGS84ToPixelRequest req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         for (double alt : {4.0, nan}) {
           req.add_lat_deg(48.2);
           req.add_lon_deg(11.6);
           req.add_alt_m(alt);
         }
         v1::WGS84ToPixelResponse resp;
         return service_->DoWGS84ToPixel(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "alt_m[1]: not finite"},
      {"WGS84ToPixel lon_deg[0] outside",
       [this] {
         v1::WGS84ToPixelRequest req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         req.add_lat_deg(48.2);
         req.add_lon_deg(411.6);
         req.add_alt_m(0);
         v1::WGS84ToPixelResponse resp;
         return service_->DoWGS84ToPixel(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "lon_deg[0]: 411.6 is outside [-180, 180]"},
      {"WGS84ToPixel arrays of three lengths",
       [this] {
         v1::WGS84ToPixelRequest req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         req.add_lat_deg(48.2);
         req.add_lon_deg(11.6);
         v1::WGS84ToPixelResponse resp;
         return service_->DoWGS84ToPixel(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "lat_deg, lon_deg, alt_m: 1, 1 and 0 values"},
      {"WGS84ToPixel points both ways",
       [this] {
         v1::WGS84ToPixelRequest req;
         req.set_site_id("s1");
         req.set_camera_id("cam-1");
         req.add_lat_deg(48.2);
         req.add_lon_deg(11.6);
         req.add_alt_m(0);
         req.add_points();
         v1::WGS84ToPixelResponse resp;
         return service_->DoWGS84ToPixel(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "not both"},
      {"PutExtrinsics not a rotation",
       put({1.0, 0.1, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0}),
       absl::StatusCode::kInvalidArgument, "T_camera_lidar"},
      {"PutExtrinsics reflection",
       put({1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0}),
       absl::StatusCode::kInvalidArgument, "det"},
      {"PutExtrinsics last row",
       put({1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0}),
       absl::StatusCode::kInvalidArgument, "last row"},
      {"PutExtrinsics 12 values", put(std::vector<double>(12, 0.0)),
       absl::StatusCode::kInvalidArgument, "T_camera_lidar"},
      {"PutExtrinsics wrong lidar", put({}, "lidar-7"), absl::StatusCode::kInvalidArgument,
       "lidar_id"},
      {"GetCalibration unknown camera",
       [this] {
         v1::GetCalibrationRequest req;
         req.set_site_id("s1");
         req.set_camera_id("cam-9");
         v1::GetCalibrationResponse resp;
         return service_->DoGetCalibration(req, &resp);
       },
       absl::StatusCode::kNotFound, "cam-9"},
      {"GetSite unknown",
       [this] {
         v1::GetSiteRequest req;
         req.set_site_id("nowhere");
         v1::GetSiteResponse resp;
         return service_->DoGetSite(req, &resp);
       },
       absl::StatusCode::kNotFound, "nowhere"},
      {"ListSites page too large",
       [this] {
         v1::ListSitesRequest req;
         req.set_page_size(5000);
         v1::ListSitesResponse resp;
         return service_->DoListSites(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "page_size"},
      {"RestoreVersion missing version",
       [this] {
         v1::RestoreVersionRequest req;
         req.set_site_id("s1");
         req.set_kind(v1::ARTIFACT_KIND_INTRINSICS);
         req.set_sensor_id("cam-1");
         req.set_version(42);
         v1::RestoreVersionResponse resp;
         return service_->DoRestoreVersion(req, &resp);
       },
       absl::StatusCode::kNotFound, ""},
      {"RestoreVersion site configuration with a sensor",
       [this] {
         v1::RestoreVersionRequest req;
         req.set_site_id("s1");
         req.set_kind(v1::ARTIFACT_KIND_SITE);
         req.set_sensor_id("cam-1");
         req.set_version(1);
         v1::RestoreVersionResponse resp;
         return service_->DoRestoreVersion(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "sensor_id: must be empty for ARTIFACT_KIND_SITE"},
      {"RestoreVersion intrinsics without a camera",
       [this] {
         v1::RestoreVersionRequest req;
         req.set_site_id("s1");
         req.set_kind(v1::ARTIFACT_KIND_INTRINSICS);
         req.set_version(1);
         v1::RestoreVersionResponse resp;
         return service_->DoRestoreVersion(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "sensor_id"},
      {"ListVersions site configuration with a sensor",
       [this] {
         v1::ListVersionsRequest req;
         req.set_site_id("s1");
         req.set_kind(v1::ARTIFACT_KIND_SITE);
         req.set_sensor_id("lidar-1");
         v1::ListVersionsResponse resp;
         return service_->DoListVersions(req, &resp);
       },
       absl::StatusCode::kInvalidArgument, "sensor_id: must be empty"},
  };
  for (const Case& c : cases) {
    const absl::Status s = c.call();
    EXPECT_EQ(s.code(), c.code) << c.name << ": " << s;
    EXPECT_FALSE(s.message().empty()) << c.name;
    EXPECT_NE(s.message().find(c.message), std::string::npos) << c.name << ": " << s;
    // Still serving.
    v1::GetSiteRequest get;
    get.set_site_id("s1");
    v1::GetSiteResponse resp;
    ASSERT_TRUE(service_->DoGetSite(get, &resp).ok()) << "after " << c.name;
  }
  RecordProperty("bad_requests", static_cast<int>(cases.size()));
}

// Every per-request limit answers RESOURCE_EXHAUSTED naming itself.
TEST_F(ServiceTest, LimitsNameThemselves) {
  ServiceOptions small;
  small.max_pixels_per_request = 2;
  small.max_points_per_request = 10;
  small.max_images_per_request = 1;
  small.max_correspondences_per_request = 3;
  CalibrationService limited(registry_.get(), small);
  PutSite("s1");
  v1::PixelToWGS84Request px;
  px.set_site_id("s1");
  px.set_camera_id("cam-1");
  for (int i = 0; i < 3; ++i) px.add_pixels();
  v1::PixelToWGS84Response pr;
  v1::PixelToWGS84Request packed;  // the same limit for pixels sent as two arrays
  packed.set_site_id("s1");
  packed.set_camera_id("cam-1");
  for (int i = 0; i < 3; ++i) {
    packed.add_u_px(i);
    packed.add_v_px(i);
  }
  v1::PixelToWGS84Response packed_resp;
  v1::WGS84ToPixelRequest points;  // and for points, in either form
  points.set_site_id("s1");
  points.set_camera_id("cam-1");
  v1::WGS84ToPixelRequest packed_points = points;
  for (int i = 0; i < 3; ++i) {
    points.add_points();
    packed_points.add_lat_deg(0);
    packed_points.add_lon_deg(0);
    packed_points.add_alt_m(0);
  }
  v1::WGS84ToPixelResponse points_resp, packed_points_resp;
  v1::FitRoadRequest fit;
  fit.set_site_id("s1");
  fit.set_lidar_id("lidar-1");
  fit.set_points_xyzi(std::string(16 * 11, '\0'));
  v1::FitRoadResponse fr;
  v1::CalibrateIntrinsicsRequest ci;
  ci.set_site_id("s1");
  ci.set_camera_id("cam-1");
  ci.mutable_corners()->add_views();
  ci.mutable_corners()->add_views();
  v1::CalibrateIntrinsicsResponse cr;
  v1::SolveExtrinsicsRequest se;
  se.set_site_id("s1");
  se.set_camera_id("cam-1");
  for (int i = 0; i < 4; ++i) se.add_correspondences();
  v1::SolveExtrinsicsResponse sr;
  v1::GeoreferenceRequest ge;
  ge.set_site_id("s1");
  ge.set_lidar_id("lidar-1");
  for (int i = 0; i < 4; ++i) ge.add_control_points();
  v1::GeoreferenceResponse gr;
  const std::pair<absl::Status, const char*> cases[] = {
      {limited.DoPixelToWGS84(px, &pr), "max_pixels_per_request"},
      {limited.DoPixelToWGS84(packed, &packed_resp), "max_pixels_per_request"},
      {limited.DoWGS84ToPixel(points, &points_resp), "max_pixels_per_request"},
      {limited.DoWGS84ToPixel(packed_points, &packed_points_resp), "max_pixels_per_request"},
      {limited.DoFitRoad(fit, &fr), "max_points_per_request"},
      {limited.DoCalibrateIntrinsics(ci, &cr), "max_images_per_request"},
      {limited.DoSolveExtrinsics(se, &sr), "max_correspondences_per_request"},
      {limited.DoGeoreference(ge, &gr), "max_correspondences_per_request"},
  };
  for (const auto& [status, limit] : cases) {
    EXPECT_EQ(status.code(), absl::StatusCode::kResourceExhausted) << status;
    EXPECT_NE(status.message().find(limit), std::string::npos) << status;
  }
}

// A stored road model keeps the ring interpolation's offsets and level doubts exactly; one without
// them reads back without them; a truncated field is DATA_LOSS naming it.
TEST(ConvertTest, RoadModelKeepsItsRingOffsets) {
  RoadModel m;
  m.cell_size_m = 0.25;
  m.grid_cols = 3;
  m.grid_rows = 2;
  RoadRegion plane;
  plane.plane_abc_road = Eigen::Vector3d(0.01, -0.02, -5);
  m.regions = {plane};
  m.cell_region.assign(6, 0);
  m.cell_state.assign(6, static_cast<uint8_t>(CellState::kObserved));
  m.cell_offset_mm = {0, 12, -7, 0, 300, -1000};
  v1::StoredRoadModel stored = ToProto(m);
  // Little-endian int16, row-major: -7 mm is the third value.
  EXPECT_EQ(stored.cell_offset_mm_i16le().size(), 12u);
  EXPECT_EQ(stored.cell_offset_mm_i16le().substr(4, 2), std::string("\xF9\xFF", 2));
  absl::StatusOr<RoadModel> back = FromProto(stored);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(back->cell_offset_mm, m.cell_offset_mm);
  m.cell_offset_mm.clear();
  back = FromProto(ToProto(m));
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_TRUE(back->cell_offset_mm.empty());
  stored.mutable_cell_offset_mm_i16le()->resize(11);
  back = FromProto(stored);
  EXPECT_EQ(back.status().code(), absl::StatusCode::kDataLoss);
  EXPECT_NE(back.status().message().find("cell_offset_mm"), std::string::npos) << back.status();
  // The level doubts: bytes, row-major; absent in older models.
  m.cell_level_doubt_cm = {0, 0, 13, 0, 255, 4};
  stored = ToProto(m);
  EXPECT_EQ(stored.cell_level_doubt_cm_u8(), std::string("\0\0\x0D\0\xFF\x04", 6));
  back = FromProto(stored);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(back->cell_level_doubt_cm, m.cell_level_doubt_cm);
  stored.clear_cell_level_doubt_cm_u8();
  back = FromProto(stored);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_TRUE(back->cell_level_doubt_cm.empty());
  stored.set_cell_level_doubt_cm_u8(std::string(5, '\0'));
  back = FromProto(stored);
  EXPECT_EQ(back.status().code(), absl::StatusCode::kDataLoss);
  EXPECT_NE(back.status().message().find("cell_level_doubt_cm"), std::string::npos)
      << back.status();
}

}  // namespace
}  // namespace roadcalib::server
