#include "server/auth.h"

#include <gtest/gtest.h>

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
  EXPECT_EQ((*t)->Authorize("Bearer admin-0123456789abcdeX", "GetSite", "a").status().code(),
            absl::StatusCode::kUnauthenticated);
  EXPECT_EQ((*t)->Authorize("Bearer admin-0123456789abcdef", "Unknown", "a").status().code(),
            absl::StatusCode::kPermissionDenied);

  for (const char* bad :
       {"", "# only a comment\n", "short query\n", "token-0123456789abcdef write\n",
        "token-0123456789abcdef query ../x\n", "token-0123456789abcdef query a b c\n",
        "same-0123456789abcdefgh query\nsame-0123456789abcdefgh calibrate\n"}) {
    EXPECT_FALSE(TokenTable::Parse(bad).ok()) << bad;
  }
  EXPECT_EQ(TokenTable::Load("/nonexistent/tokens").status().code(), absl::StatusCode::kNotFound);
}

}  // namespace
}  // namespace roadcalib::server
