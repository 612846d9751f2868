#pragma once
// Token authentication and authorisation of RPCs.
//
// A tokens file holds one token a line: `<token> <scopes> [<sites>]`, blank lines and # comments
// ignored. <scopes> is a comma list of `calibrate` (the steps that write: PutSite, the calibration
// RPCs, PutExtrinsics, RestoreVersion) and `query` (PixelToWGS84, WGS84ToPixel, GetSite,
// GetCalibration, ListSites, ListVersions) and `admin` (DeleteSite, UndeleteSite, ListTrash,
// PruneSite, PurgeTrash, and ListSites, which retention walks); no scope implies another. <sites>
// is a comma list of site ids the token may touch, or `*` (the default) for all. Clients send
// `authorization: Bearer <token>`. No or an unknown token: UNAUTHENTICATED; a token without the
// RPC's scope, or naming a site it is not given: PERMISSION_DENIED. Tokens are compared by their
// SHA-256 in constant time. A table is immutable; the server swaps in a new one when its file
// changes (TokensFileWatch, CalibrationService::ReplaceTokens).
#include <sys/types.h>

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <set>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"

namespace roadcalib::server {

struct Principal {
  std::string name;  // "token#<line>" for the log, never the secret
  bool calibrate = false;
  bool query = false;
  bool admin = false;  // DeleteSite, UndeleteSite, ListTrash, PruneSite, PurgeTrash
  bool all_sites = true;
  std::set<std::string> sites;
  bool MaySee(const std::string& site_id) const { return all_sites || sites.count(site_id) > 0; }
};

class TokenTable {
 public:
  static constexpr off_t kMaxTokensFileBytes = 1 << 20;  // ~10^4 tokens

  // NOT_FOUND when there is no such file, PERMISSION_DENIED when it may not be read, UNAVAILABLE
  // when an open or a read fails otherwise, INVALID_ARGUMENT when it is not a regular file, is
  // larger than kMaxTokensFileBytes or does not parse (naming the line where there is one).
  static absl::StatusOr<std::shared_ptr<const TokenTable>> Load(const std::string& path);
  static absl::StatusOr<std::shared_ptr<const TokenTable>> Parse(absl::string_view text);

  // `authorization` is the metadata value (or nullopt when absent); `rpc` the method name;
  // `site_id` the site the request names ("" for none, e.g. ListSites).
  absl::StatusOr<const Principal*> Authorize(const std::optional<absl::string_view>& authorization,
                                             absl::string_view rpc,
                                             const std::string& site_id) const;
  size_t size() const { return entries_.size(); }  // tokens

 private:
  struct Entry {
    std::string sha256;  // raw digest of the token
    Principal principal;
  };
  std::vector<Entry> entries_;
};

// Which scope an RPC needs: "calibrate", "query", "admin", or "" for an unknown method (refused).
absl::string_view RequiredScope(absl::string_view rpc);

// A file as stat(2) sees it through links (a Kubernetes Secret's update swaps a symlink): a change
// to any of these is a new file to load. nullopt: it cannot be stat'ed.
struct FileStamp {
  dev_t dev = 0;
  ino_t ino = 0;
  off_t size = 0;
  int64_t mtime_ns = 0;
  bool operator==(const FileStamp&) const = default;
};
std::optional<FileStamp> StampOf(const std::string& path);

// The file system as TokensFileWatch sees it, replaceable in tests.
struct TokensFileHooks {
  std::function<std::optional<FileStamp>(const std::string&)> stamp = StampOf;
  std::function<absl::StatusOr<std::shared_ptr<const TokenTable>>(const std::string&)> load =
      TokenTable::Load;
};

// Rotates tokens without a restart: the server's watch calls Tick() about once a second.
// - A change of the file's stamp is loaded once it has held for a tick, so that an editor's write
//   in place is not read half done. SIGHUP (`hangup`) loads it at once, changed or not.
// - A loaded table goes to `replace` (CalibrationService::ReplaceTokens).
// - A file that does not load, or a table `replace` refuses, leaves the tokens in force. It is
//   tried again at every tick until it loads: a read error can pass, and a typo costs one small
//   read a second. A retry reports only a reason that differs from the last try's.
// Not thread-safe: one thread (the server's watch) ticks it.
class TokensFileWatch {
 public:
  using Replace = std::function<absl::Status(std::shared_ptr<const TokenTable>)>;
  using Hooks = TokensFileHooks;
  // `loaded` is the stamp taken before the start's own load, so that a change while it read is
  // seen by the first tick.
  TokensFileWatch(std::string path, std::optional<FileStamp> loaded, Replace replace,
                  Hooks hooks = {});

  struct Report {
    bool reloaded = false;  // true: "info" (a new table is in force); false: "error"
    std::string message;
  };
  // What to log, if anything.
  std::optional<Report> Tick(bool hangup);

 private:
  std::string path_;
  std::optional<FileStamp> loaded_;   // the stamp of the last load tried
  std::optional<FileStamp> pending_;  // the stamp the last tick saw
  std::string failure_;               // why the last load failed ("": it did not)
  Replace replace_;
  Hooks hooks_;
};

}  // namespace roadcalib::server
