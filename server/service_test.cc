// CalibrationService without the transport: validation, registry views, staleness, corruption.
#include "server/service.h"

#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>

#include "gtest/gtest.h"

namespace roadcalib::server {
namespace {

namespace fs = std::filesystem;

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
    }
    req.set_page_token(resp.next_page_token());
    ++pages;
  } while (!req.page_token().empty());
  EXPECT_EQ(pages, 3);
  ASSERT_EQ(seen.size(), 7u);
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
  const std::string path =
      root_ + "/sites/s1/intrinsics/cam-1/v00000000000000000004.rca";
  {
    std::fstream f(path, std::ios::in | std::ios::out | std::ios::binary);
    f.seekp(60);
    f.put('\x7f');
  }
  v1::GetSiteRequest get;
  get.set_site_id("s1");
  v1::GetSiteResponse gresp;
  absl::Status s = service_->DoGetSite(get, &gresp);
  EXPECT_TRUE(absl::IsDataLoss(s)) << s;
  EXPECT_NE(s.message().find("intrinsics/cam-1/v00000000000000000004.rca"), std::string::npos)
      << s;
  v1::ListSitesRequest ls;
  v1::ListSitesResponse lsr;
  EXPECT_TRUE(service_->DoListSites(ls, &lsr).ok());
  // The operator restores a good version; the site serves again.
  rr.set_version(3);
  ASSERT_TRUE(service_->DoRestoreVersion(rr, &rresp).ok());
  EXPECT_EQ(rresp.metadata().ref().version(), 5u);
}

}  // namespace
}  // namespace roadcalib::server
