#include "server/auth.h"

#include <gtest/gtest.h>

#include "roadcalib/v1/calibration.pb.h"

namespace roadcalib::server {
namespace {

TEST(AuthTest, ScopesSitesAndErrors) {
  auto t = TokenTable::Parse(
      "# comment\n\nadmin-0123456789abcdef calibrate,query\n"
      "reader-0123456789abcdef query *\nsites-0123456789abcdef calibrate a-1,b-2\n");
  ASSERT_TRUE(t.ok()) << t.status();
  auto ok = (*t)->Authorize("Bearer admin-0123456789abcdef", "TrainMapper", "x");
  ASSERT_TRUE(ok.ok());
  EXPECT_EQ((*ok)->name, "token#3");  // the line, never the secret
  EXPECT_TRUE((*t)->Authorize("Bearer reader-0123456789abcdef", "PixelToWGS84", "x").ok());
  EXPECT_EQ((*t)->Authorize("Bearer reader-0123456789abcdef", "FitRoad", "x").status().code(),
            absl::StatusCode::kPermissionDenied);
  // calibrate does not imply query.
  EXPECT_EQ((*t)->Authorize("Bearer sites-0123456789abcdef", "GetSite", "a-1").status().code(),
            absl::StatusCode::kPermissionDenied);
  EXPECT_TRUE((*t)->Authorize("Bearer sites-0123456789abcdef", "FitRoad", "b-2").ok());
  EXPECT_EQ((*t)->Authorize("Bearer sites-0123456789abcdef", "FitRoad", "c-3").status().code(),
            absl::StatusCode::kPermissionDenied);
  EXPECT_EQ((*t)->Authorize(std::nullopt, "GetSite", "a").status().code(),
            absl::StatusCode::kUnauthenticated);
  EXPECT_EQ((*t)->Authorize("admin-0123456789abcdef", "GetSite", "a").status().code(),
            absl::StatusCode::kUnauthenticated);  // no "Bearer "
  EXPECT_TRUE((*t)->Authorize("bearer reader-0123456789abcdef", "GetSite", "a").ok());
  EXPECT_TRUE((*t)->Authorize("BEARER reader-0123456789abcdef", "GetSite", "a").ok());
  EXPECT_EQ((*t)->Authorize("Bearer", "GetSite", "a").status().code(),
            absl::StatusCode::kUnauthenticated);
  EXPECT_EQ((*t)->Authorize("Bearer admin-0123456789abcdeX", "GetSite", "a").status().code(),
            absl::StatusCode::kUnauthenticated);
  EXPECT_EQ((*t)->Authorize("Bearer admin-0123456789abcdef", "Unknown", "a").status().code(),
            absl::StatusCode::kPermissionDenied);
  // Deleting a site, and removing history, take their own scope: calibrate and query together do
  // not give it.
  for (const char* rpc : {"DeleteSite", "UndeleteSite", "ListTrash", "PruneSite", "PurgeTrash"}) {
    auto denied = (*t)->Authorize("Bearer admin-0123456789abcdef", rpc, "a");
    EXPECT_EQ(denied.status().code(), absl::StatusCode::kPermissionDenied) << rpc;
    EXPECT_NE(denied.status().message().find("'admin' scope"), std::string::npos)
        << denied.status();
  }
  auto ops = TokenTable::Parse("ops-0123456789abcdefgh admin a-1\n");
  ASSERT_TRUE(ops.ok()) << ops.status();
  EXPECT_TRUE((*ops)->Authorize("Bearer ops-0123456789abcdefgh", "DeleteSite", "a-1").ok());
  EXPECT_EQ((*ops)->Authorize("Bearer ops-0123456789abcdefgh", "DeleteSite", "b-2").status().code(),
            absl::StatusCode::kPermissionDenied);
  EXPECT_EQ((*ops)->Authorize("Bearer ops-0123456789abcdefgh", "GetSite", "a-1").status().code(),
            absl::StatusCode::kPermissionDenied);
  // An admin lists the sites it is given (retention walks them), and reads nothing else.
  EXPECT_TRUE((*ops)->Authorize("Bearer ops-0123456789abcdefgh", "ListSites", "").ok());
  EXPECT_EQ(
      (*ops)->Authorize("Bearer ops-0123456789abcdefgh", "ListVersions", "a-1").status().code(),
      absl::StatusCode::kPermissionDenied);

  for (const char* bad :
       {"", "# only a comment\n", "short query\n", "token-0123456789abcdef write\n",
        "token-0123456789abcdef query ../x\n", "token-0123456789abcdef query a b c\n",
        "same-0123456789abcdefgh query\nsame-0123456789abcdefgh calibrate\n"}) {
    EXPECT_FALSE(TokenTable::Parse(bad).ok()) << bad;
  }
  EXPECT_EQ(TokenTable::Load("/nonexistent/tokens").status().code(), absl::StatusCode::kNotFound);
}

// A method added to the service without a scope would be refused to every token.
TEST(AuthTest, EveryMethodOfTheServiceHasAScope) {
  const google::protobuf::ServiceDescriptor* service =
      v1::PutSiteRequest::descriptor()->file()->FindServiceByName("CalibrationService");
  ASSERT_NE(service, nullptr);
  ASSERT_GE(service->method_count(), 16);
  for (int i = 0; i < service->method_count(); ++i) {
    EXPECT_FALSE(RequiredScope(service->method(i)->name()).empty()) << service->method(i)->name();
  }
}

}  // namespace
}  // namespace roadcalib::server
