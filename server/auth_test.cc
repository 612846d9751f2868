#include "server/auth.h"

#include <gtest/gtest.h>
#include <sys/stat.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>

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

// Load reads the whole of a regular file or fails: a read error is UNAVAILABLE, not a smaller
// table, and a FIFO is refused rather than waited on (the watch would stall).
TEST(AuthTest, LoadTellsAFileItCannotReadFromOneThatDoesNotParse) {
  std::string tmpl = (std::filesystem::temp_directory_path() / "rc_auth_load_XXXXXX").string();
  ASSERT_NE(::mkdtemp(tmpl.data()), nullptr);
  const std::filesystem::path dir = tmpl;
  struct Remove {
    std::filesystem::path dir;
    ~Remove() { std::filesystem::remove_all(dir); }
  } remove{dir};
  std::filesystem::create_directories(dir / "a-directory");
  std::ofstream(dir / "good") << "good-0123456789abcdef query\n";
  std::ofstream(dir / "typo") << "typo-0123456789abcdef qurey\n";
  std::ofstream(dir / "huge") << std::string(TokenTable::kMaxTokensFileBytes + 1, '#');
  ASSERT_EQ(::mkfifo((dir / "fifo").c_str(), 0600), 0);
  const auto good = TokenTable::Load((dir / "good").string());
  ASSERT_TRUE(good.ok()) << good.status();
  EXPECT_EQ((*good)->size(), 1u);
  const auto code = [&](const char* name) {
    return TokenTable::Load((dir / name).string()).status().code();
  };
  EXPECT_EQ(code("typo"), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(code("missing"), absl::StatusCode::kNotFound);
  EXPECT_EQ(code("huge"), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(code("fifo"), absl::StatusCode::kInvalidArgument);  // returns: no writer is waited for
  EXPECT_EQ(code("a-directory"), absl::StatusCode::kInvalidArgument);
}

// TokensFileWatch over a file system the test controls: the file's stamp, and what a load of it
// gives.
class TokensFileWatchTest : public ::testing::Test {
 protected:
  TokensFileWatchTest()
      : watch_(
            "/etc/tokens", FileStamp{1, 1, 10, 100},
            [this](std::shared_ptr<const TokenTable> t) {
              if (!refuse_.ok()) return refuse_;
              in_force_ = std::move(t);
              return absl::OkStatus();
            },
            TokensFileWatch::Hooks{
                [this](const std::string&) { return stamp_; },
                [this](const std::string&) -> absl::StatusOr<std::shared_ptr<const TokenTable>> {
                  ++loads_;
                  if (!read_.ok()) return read_;
                  return TokenTable::Parse(text_);
                }}) {}

  // Ticks once; the report's message, "" for none.
  std::string Tick(bool hangup = false) {
    const std::optional<TokensFileWatch::Report> r = watch_.Tick(hangup);
    if (!r.has_value()) return "";
    EXPECT_FALSE(r->message.empty());
    return (r->reloaded ? "info: " : "error: ") + r->message;
  }
  void Write(const std::string& text, int64_t mtime_ns) {
    text_ = text;
    stamp_ = FileStamp{1, 1, static_cast<off_t>(text.size()), mtime_ns};
  }

  std::optional<FileStamp> stamp_ = FileStamp{1, 1, 10, 100};  // as at the start's load
  std::string text_;
  absl::Status read_;
  absl::Status refuse_;
  int loads_ = 0;
  std::shared_ptr<const TokenTable> in_force_;
  TokensFileWatch watch_;
};

TEST_F(TokensFileWatchTest, AChangeIsLoadedOnceItHasHeldForATick) {
  EXPECT_EQ(Tick(), "");  // unchanged since the start's load
  EXPECT_EQ(loads_, 0);
  Write("new-0123456789abcdef query\n", 200);
  EXPECT_EQ(Tick(), "");  // an editor may still be writing
  Write("new-0123456789abcdef query\nmore-0123456789abcdef query\n", 300);
  EXPECT_EQ(Tick(), "");  // it was: wait again
  EXPECT_EQ(loads_, 0);
  EXPECT_EQ(Tick(), "info: tokens file /etc/tokens reloaded: 2 token(s)");
  ASSERT_NE(in_force_, nullptr);
  EXPECT_EQ(in_force_->size(), 2u);
  EXPECT_EQ(Tick(), "");
  EXPECT_EQ(loads_, 1);
  // SIGHUP loads at once, changed or not.
  EXPECT_EQ(Tick(/*hangup=*/true), "info: tokens file /etc/tokens reloaded on SIGHUP: 2 token(s)");
  EXPECT_EQ(loads_, 2);
  // A file that goes away is a change too: its load fails, and the tokens stay.
  stamp_ = std::nullopt;
  read_ = absl::NotFoundError("tokens file /etc/tokens: cannot read: No such file or directory");
  EXPECT_EQ(Tick(), "");
  EXPECT_NE(Tick().find("error: tokens file /etc/tokens not reloaded, the previous tokens stay in "
                        "force (tried again each second): NOT_FOUND"),
            std::string::npos);
  EXPECT_EQ(in_force_->size(), 2u);
}

// A load that fails is tried at every tick, and reported when its reason is new: a read error that
// passes (or a permission an operator mends, which leaves the stamp as it was) loads without a
// further change of the file.
// A file that goes away and comes back is loaded once it has held; a stamp that moved and came
// back (an mtime restored in place) waits a tick too, on a retry as on a first try.
TEST_F(TokensFileWatchTest, AFileThatComesBackIsLoadedOnceItHasHeld) {
  const std::optional<FileStamp> start = stamp_;
  text_ = "back-0123456789abcdef query\n";
  stamp_ = std::nullopt;
  EXPECT_EQ(Tick(), "");
  stamp_ = start;  // back before the absence held: nothing to load
  EXPECT_EQ(Tick(), "");
  EXPECT_EQ(loads_, 0);

  Write("back-0123456789abcdef query\n", 200);
  read_ = absl::UnavailableError("read failed: Input/output error");
  EXPECT_EQ(Tick(), "");
  EXPECT_NE(Tick().find("Input/output error"), std::string::npos);
  EXPECT_EQ(loads_, 1);
  Write("back-0123456789abcdef query\n", 250);  // touched: not a retry, a change
  read_ = absl::OkStatus();
  EXPECT_EQ(Tick(), "");
  Write("back-0123456789abcdef query\n", 200);  // and its mtime restored
  EXPECT_EQ(Tick(), "");
  EXPECT_EQ(loads_, 1);
  EXPECT_EQ(Tick(), "info: tokens file /etc/tokens reloaded: 1 token(s)");
}

TEST_F(TokensFileWatchTest, AFailedLoadIsTriedAgainEachTickAndReportedOnce) {
  Write("new-0123456789abcdef query\n", 200);
  read_ = absl::UnavailableError("tokens file /etc/tokens: read failed: Input/output error");
  EXPECT_EQ(Tick(), "");
  EXPECT_NE(Tick().find("read failed: Input/output error"), std::string::npos);
  EXPECT_EQ(in_force_, nullptr);
  EXPECT_EQ(Tick(), "");  // tried, same reason: not reported again
  EXPECT_EQ(Tick(), "");
  EXPECT_EQ(loads_, 3);
  read_ = absl::PermissionDeniedError("tokens file /etc/tokens: cannot open: Permission denied");
  EXPECT_NE(Tick().find("Permission denied"), std::string::npos);  // a new reason is
  EXPECT_EQ(Tick(), "");
  EXPECT_EQ(loads_, 5);
  read_ = absl::OkStatus();  // the permission mended: the stamp is as it was
  EXPECT_EQ(Tick(), "info: tokens file /etc/tokens reloaded: 1 token(s)");
  EXPECT_EQ(Tick(), "");  // loaded: no more tries
  EXPECT_EQ(loads_, 6);

  // A typo is reported once; a new typo (another write) and a SIGHUP are reported again.
  Write("new-0123456789abcdef qurey\n", 300);
  EXPECT_EQ(Tick(), "");
  EXPECT_NE(Tick().find("line 1: unknown scope 'qurey'"), std::string::npos);
  EXPECT_EQ(Tick(), "");
  EXPECT_NE(Tick(/*hangup=*/true).find("unknown scope 'qurey'"), std::string::npos);
  Write("new-0123456789abcdef calibrate,qurey\n", 400);
  EXPECT_EQ(Tick(), "");
  EXPECT_NE(Tick().find("unknown scope 'qurey'"), std::string::npos);
  EXPECT_EQ(in_force_->size(), 1u);
  EXPECT_TRUE(in_force_->Authorize("Bearer new-0123456789abcdef", "GetSite", "s").ok());

  // A table the service refuses is a failed load too.
  Write("new-0123456789abcdef calibrate\n", 500);
  refuse_ = absl::FailedPreconditionError("tokens: the server started without --tokens_file");
  EXPECT_EQ(Tick(), "");
  EXPECT_NE(Tick().find("FAILED_PRECONDITION"), std::string::npos);
  EXPECT_EQ(Tick(), "");
  refuse_ = absl::OkStatus();
  EXPECT_EQ(Tick(), "info: tokens file /etc/tokens reloaded: 1 token(s)");
  EXPECT_EQ(in_force_->Authorize("Bearer new-0123456789abcdef", "GetSite", "s").status().code(),
            absl::StatusCode::kPermissionDenied);  // the new table: calibrate only
}

}  // namespace
}  // namespace roadcalib::server
