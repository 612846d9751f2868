#include "server/auth.h"

#include <fcntl.h>
#include <openssl/crypto.h>
#include <openssl/sha.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"
#include "server/registry.h"

namespace roadcalib::server {
namespace {

std::string Digest(absl::string_view s) {
  unsigned char d[SHA256_DIGEST_LENGTH];
  SHA256(reinterpret_cast<const unsigned char*>(s.data()), s.size(), d);
  return std::string(reinterpret_cast<const char*>(d), sizeof(d));
}

}  // namespace

absl::string_view RequiredScope(absl::string_view rpc) {
  for (absl::string_view r : {"PutSite", "CalibrateIntrinsics", "PutIntrinsics", "SolveExtrinsics",
                              "PutExtrinsics", "Georeference", "FitRoad", "TrainMapper",
                              "RestoreVersion"}) {
    if (rpc == r) return "calibrate";
  }
  for (absl::string_view r :
       {"PixelToWGS84", "WGS84ToPixel", "GetSite", "GetCalibration", "ListSites", "ListVersions"}) {
    if (rpc == r) return "query";
  }
  for (absl::string_view r :
       {"DeleteSite", "PruneSite", "PurgeTrash", "ListTrash", "UndeleteSite"}) {
    if (rpc == r) return "admin";
  }
  return "";
}

absl::StatusOr<std::shared_ptr<const TokenTable>> TokenTable::Load(const std::string& path) {
  // O_NONBLOCK and a regular file only: the watch re-reads a failing file each second, and a
  // FIFO or a device there would block it (and readiness with it) or read without end.
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NONBLOCK);
  if (fd < 0) {
    const int err = errno;
    const std::string what =
        absl::StrCat("tokens file ", path, ": cannot open: ", std::strerror(err));
    if (err == ENOENT || err == ENOTDIR) return absl::NotFoundError(what);
    if (err == EACCES || err == EPERM) return absl::PermissionDeniedError(what);
    return absl::UnavailableError(what);
  }
  const std::unique_ptr<int, void (*)(int*)> closer(new int(fd), [](int* f) {
    ::close(*f);
    delete f;
  });
  struct stat st;
  if (::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
    return absl::InvalidArgumentError(absl::StrCat("tokens file ", path, ": not a regular file"));
  }
  if (st.st_size > kMaxTokensFileBytes) {
    return absl::InvalidArgumentError(absl::StrCat("tokens file ", path, ": ", st.st_size,
                                                   " bytes, more than ", kMaxTokensFileBytes));
  }
  // read(2) rather than a stream: a read error part way must fail the load, not parse the part
  // read as a smaller table (which would revoke the tokens beyond it).
  std::string text;
  char buf[8192];
  while (text.size() <= static_cast<size_t>(kMaxTokensFileBytes)) {
    const ssize_t n = ::read(fd, buf, sizeof(buf));
    if (n == 0) break;
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) {
      return absl::UnavailableError(
          absl::StrCat("tokens file ", path, ": read failed: ", std::strerror(errno)));
    }
    text.append(buf, static_cast<size_t>(n));
  }
  if (text.size() > static_cast<size_t>(kMaxTokensFileBytes)) {  // grew while read
    return absl::InvalidArgumentError(
        absl::StrCat("tokens file ", path, ": more than ", kMaxTokensFileBytes, " bytes"));
  }
  absl::StatusOr<std::shared_ptr<const TokenTable>> t = Parse(text);
  if (!t.ok()) {
    return absl::InvalidArgumentError(
        absl::StrCat("tokens file ", path, ": ", t.status().message()));
  }
  return t;
}

absl::StatusOr<std::shared_ptr<const TokenTable>> TokenTable::Parse(absl::string_view text) {
  auto table = std::make_shared<TokenTable>();
  int line_no = 0;
  for (absl::string_view raw : absl::StrSplit(text, '\n')) {
    ++line_no;
    const absl::string_view line = absl::StripAsciiWhitespace(raw);
    if (line.empty() || line[0] == '#') continue;
    std::vector<absl::string_view> f = absl::StrSplit(line, ' ', absl::SkipWhitespace());
    if (f.size() < 2 || f.size() > 3) {
      return absl::InvalidArgumentError(
          absl::StrCat("line ", line_no, ": expected '<token> <scopes> [<sites>]'"));
    }
    if (f[0].size() < 16) {
      return absl::InvalidArgumentError(
          absl::StrCat("line ", line_no, ": a token must have at least 16 characters"));
    }
    Entry e;
    e.sha256 = Digest(f[0]);
    e.principal.name = absl::StrCat("token#", line_no);
    for (absl::string_view scope : absl::StrSplit(f[1], ',', absl::SkipEmpty())) {
      if (scope == "calibrate") {
        e.principal.calibrate = true;
      } else if (scope == "query") {
        e.principal.query = true;
      } else if (scope == "admin") {
        e.principal.admin = true;
      } else {
        return absl::InvalidArgumentError(absl::StrCat("line ", line_no, ": unknown scope '", scope,
                                                       "' (calibrate, query, admin)"));
      }
    }
    if (f.size() == 3 && f[2] != "*") {
      e.principal.all_sites = false;
      for (absl::string_view site : absl::StrSplit(f[2], ',', absl::SkipEmpty())) {
        if (absl::Status s = ValidateId(site, "site"); !s.ok()) {
          return absl::InvalidArgumentError(absl::StrCat("line ", line_no, ": ", s.message()));
        }
        e.principal.sites.insert(std::string(site));
      }
    }
    for (const Entry& other : table->entries_) {
      if (other.sha256 == e.sha256) {
        return absl::InvalidArgumentError(absl::StrCat("line ", line_no, ": duplicate token"));
      }
    }
    table->entries_.push_back(std::move(e));
  }
  if (table->entries_.empty()) return absl::InvalidArgumentError("no tokens");
  return std::shared_ptr<const TokenTable>(std::move(table));
}

absl::StatusOr<const Principal*> TokenTable::Authorize(
    const std::optional<absl::string_view>& authorization, absl::string_view rpc,
    const std::string& site_id) const {
  if (!authorization) {
    return absl::UnauthenticatedError("no credentials: send 'authorization: Bearer <token>'");
  }
  absl::string_view value = *authorization;
  // The scheme's name is case-insensitive (RFC 9110, 11.1).
  if (value.size() < 7 || !absl::EqualsIgnoreCase(value.substr(0, 7), "Bearer ")) {
    return absl::UnauthenticatedError("authorization: expected 'Bearer <token>'");
  }
  value.remove_prefix(7);
  const std::string digest = Digest(absl::StripAsciiWhitespace(value));
  const Principal* who = nullptr;
  for (const Entry& e : entries_) {
    // Every entry is compared, in constant time, whatever matched before.
    if (CRYPTO_memcmp(e.sha256.data(), digest.data(), digest.size()) == 0) who = &e.principal;
  }
  if (who == nullptr) return absl::UnauthenticatedError("unknown token");
  const absl::string_view scope = RequiredScope(rpc);
  if (scope.empty()) {
    return absl::PermissionDeniedError(absl::StrCat(rpc, ": not an authorised method"));
  }
  // ListSites is also an admin's: retention walks every site it is given (roadcalib prune).
  const bool admin_lists = rpc == "ListSites" && who->admin;
  if ((scope == "calibrate" && !who->calibrate) ||
      (scope == "query" && !who->query && !admin_lists) || (scope == "admin" && !who->admin)) {
    return absl::PermissionDeniedError(
        absl::StrCat(rpc, " needs the '", scope, "' scope, which ", who->name, " lacks"));
  }
  if (!site_id.empty() && !who->MaySee(site_id)) {
    return absl::PermissionDeniedError(
        absl::StrCat(who->name, " is not allowed site '", site_id, "'"));
  }
  return who;
}

std::optional<FileStamp> StampOf(const std::string& path) {
  struct stat st;
  if (::stat(path.c_str(), &st) != 0) return std::nullopt;
  return FileStamp{st.st_dev, st.st_ino, st.st_size,
                   static_cast<int64_t>(st.st_mtim.tv_sec) * 1000000000 + st.st_mtim.tv_nsec};
}

TokensFileWatch::TokensFileWatch(std::string path, std::optional<FileStamp> loaded, Replace replace,
                                 Hooks hooks)
    : path_(std::move(path)),
      loaded_(loaded),
      pending_(loaded),
      replace_(std::move(replace)),
      hooks_(std::move(hooks)) {}

std::optional<TokensFileWatch::Report> TokensFileWatch::Tick(bool hangup) {
  const std::optional<FileStamp> stamp = hooks_.stamp(path_);
  const bool settled = stamp != loaded_ && stamp == pending_;
  // A retry holds to the settle rule too: a stamp that moved and came back (an mtime restored
  // in place, cp -p) waits a tick as any change does.
  const bool retry = !failure_.empty() && stamp == loaded_ && stamp == pending_;
  pending_ = stamp;
  if (!hangup && !settled && !retry) return std::nullopt;
  loaded_ = stamp;
  absl::StatusOr<std::shared_ptr<const TokenTable>> tokens = hooks_.load(path_);
  const absl::Status replaced = tokens.ok() ? replace_(*tokens) : tokens.status();
  if (replaced.ok()) {
    failure_.clear();
    return Report{true, absl::StrCat("tokens file ", path_, " reloaded", hangup ? " on SIGHUP" : "",
                                     ": ", (*tokens)->size(), " token(s)")};
  }
  const bool is_new = !retry || hangup || replaced.ToString() != failure_;  // than the last try's
  failure_ = replaced.ToString();
  if (!is_new) return std::nullopt;
  return Report{false, absl::StrCat("tokens file ", path_,
                                    " not reloaded, the previous tokens stay in force (tried "
                                    "again each second): ",
                                    failure_)};
}

}  // namespace roadcalib::server
