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
// changes (CalibrationService::ReplaceTokens).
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

}  // namespace roadcalib::server
