#include "client/batch.h"

#include <openssl/evp.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <random>
#include <sstream>
#include <thread>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/strip.h"
#include "client/bundle.h"
#include "core/json.h"
#include "google/protobuf/io/coded_stream.h"
#include "google/protobuf/io/zero_copy_stream_impl_lite.h"
#include "google/protobuf/util/message_differencer.h"

namespace roadcalib::client {
namespace {

namespace fs = std::filesystem;

std::string HexOf(const unsigned char* digest, unsigned int len) {
  std::string hex;
  for (unsigned int i = 0; i < len; ++i) hex += absl::StrFormat("%02x", digest[i]);
  return hex;
}

std::string HexSha256Of(const std::string& text) {
  unsigned char d[EVP_MAX_MD_SIZE];
  unsigned int len = 0;
  EVP_Digest(text.data(), text.size(), d, &len, EVP_sha256(), nullptr);
  return HexOf(d, len);
}

// What the site's calibration is now, by content: its configuration but for its name and labels
// (a mode, origin or sensor changed since counts; a platform's label does not), and each current
// artifact's kind, sensor and content digest (its version number where it predates digests).
std::string CalibrationFingerprint(const v1::GetSiteResponse& site) {
  std::vector<std::string> lines;
  v1::SiteConfig config = site.site();
  config.clear_name();
  config.mutable_labels()->clear();
  std::string config_bytes;
  {
    google::protobuf::io::StringOutputStream raw(&config_bytes);
    google::protobuf::io::CodedOutputStream coded(&raw);
    coded.SetSerializationDeterministic(true);
    config.SerializeToCodedStream(&coded);
  }
  lines.push_back("config/" + HexSha256Of(config_bytes));
  for (const v1::CurrentArtifact& a : site.artifacts()) {
    const v1::ArtifactRef& ref = a.metadata().ref();
    if (ref.kind() == v1::ARTIFACT_KIND_SITE) continue;
    lines.push_back(absl::StrCat(
        ref.kind(), "/", ref.sensor_id(), "/",
        ref.content_sha256().empty() ? absl::StrCat("v", ref.version()) : ref.content_sha256()));
  }
  std::sort(lines.begin(), lines.end());
  return HexSha256Of(absl::StrJoin(lines, "\n"));
}

// The site is up to date: calibrated from the same digest, its artifacts those that calibration
// left (a restored configuration or another bundle's run since would differ), a mapper per
// camera, nothing stale or damaged, and (unless keep_outdated) nothing the server's algorithms
// would now compute differently. The pixel tables are read whole too: a damaged one is otherwise
// seen only by the locate that maps it, and a skip would leave the camera broken.
// A token that may not read the site (GetSite needs the 'query' scope) is an error: batch would
// otherwise recalibrate and publish every run, then fail reading what it published.
absl::StatusOr<bool> UpToDate(Client& client, const Bundle& b, const std::string& digest,
                              bool keep_outdated, double* reproj) {
  v1::GetSiteRequest get;
  get.set_site_id(b.site.site_id());
  get.set_verify_pixel_tables(true);
  absl::StatusOr<v1::GetSiteResponse> site = client.GetSite(get);
  if (absl::IsPermissionDenied(site.status()) || absl::IsUnauthenticated(site.status())) {
    return site.status();
  }
  if (!site.ok() || site->damaged_artifacts_size() > 0) return false;
  auto it = site->site().labels().find(kBatchDigestLabel);
  if (it == site->site().labels().end() || it->second != digest) return false;
  auto fp = site->site().labels().find(kBatchCalibrationLabel);
  if (fp == site->site().labels().end() || fp->second != CalibrationFingerprint(*site)) {
    return false;
  }
  // The origin the bundle reader derives (the centroid of several LiDARs' control points) is in
  // no file's bytes: a site calibrated before the reader set it still differs here.
  if (site->site().has_origin() != b.site.has_origin() ||
      (b.site.has_origin() && !google::protobuf::util::MessageDifferencer::Equals(
                                  site->site().origin(), b.site.origin()))) {
    return false;
  }
  int mappers = 0;
  for (const v1::CurrentArtifact& a : site->artifacts()) {
    if (a.stale() || (a.outdated() && !keep_outdated)) return false;
    mappers += a.metadata().ref().kind() == v1::ARTIFACT_KIND_MAPPER;
    if (a.metadata().ref().kind() == v1::ARTIFACT_KIND_EXTRINSICS && *reproj < 0) {
      if (auto m = a.metadata().metrics().find("mean_reprojection_error_px");
          m != a.metadata().metrics().end()) {
        *reproj = m->second;
      }
    }
  }
  return mappers >= b.site.cameras_size();
}

// Until the server answers its health check SERVING (a connection alone may be a proxy's, or a
// server's still starting or draining), or UNAVAILABLE after `seconds`.
absl::Status WaitUntilServing(Client& client, double seconds) {
  const auto deadline =
      std::chrono::steady_clock::now() + std::chrono::duration<double>(std::max(seconds, 0.0));
  for (;;) {
    const double left =
        std::chrono::duration<double>(deadline - std::chrono::steady_clock::now()).count();
    if (left <= 0) return absl::UnavailableError("the server did not serve again");
    if (client.WaitForReady(left).ok()) {
      absl::StatusOr<bool> serving = client.Healthy();
      if (serving.ok() && *serving) return absl::OkStatus();
    }
    std::this_thread::sleep_for(std::chrono::duration<double>(std::min(0.2, std::max(left, 0.0))));
  }
}

// server_gone: shared by the run's workers, set once a server that went away did not come back.
BatchSite RunOne(Client& client, const std::string& dir, const BatchOptions& options,
                 std::atomic<bool>* server_gone) {
  BatchSite out;
  out.bundle = dir;
  const auto t0 = std::chrono::steady_clock::now();
  auto done = [&](std::string status, std::string reason) {
    out.status = std::move(status);
    out.reason = std::move(reason);
    out.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    return out;
  };
  // Every reason names its status code, as the CLI's error lines do.
  const auto reason_of = [](const absl::Status& s) {
    return absl::StrCat(absl::StatusCodeToString(s.code()), ": ", s.message());
  };
  absl::StatusOr<Bundle> bundle = ReadBundle(dir);
  if (!bundle.ok()) {
    // The site, where site.yaml reads though another file does not.
    if (absl::StatusOr<std::string> id = ReadBundleSiteId(dir); id.ok()) out.site_id = *id;
    return done("failed", reason_of(bundle.status()));
  }
  out.site_id = bundle->site.site_id();
  out.warnings = bundle->warnings;
  absl::StatusOr<std::string> digest = BundleDigest(dir, options.calibrate);
  if (!digest.ok()) return done("failed", reason_of(digest.status()));
  absl::StatusOr<bool> up_to_date =
      UpToDate(client, *bundle, *digest, options.keep_outdated, &out.mean_reprojection_error_px);
  if (!up_to_date.ok()) {
    return done(
        "failed",
        absl::StrCat("reading the site before calibrating it: ", reason_of(up_to_date.status()),
                     " (batch reads each site to skip it when up to date and locates the "
                     "bundle's queries: its token needs the 'calibrate' and 'query' "
                     "scopes, for this site); nothing was published"));
  }
  if (*up_to_date) return done("skipped", "already calibrated from the same inputs");
  // The chain republishes the configuration without the labels first (an empty value removes a
  // kept label), so an interrupted run is not mistaken for a finished one.
  (*bundle->site.mutable_labels())[kBatchDigestLabel] = "";
  (*bundle->site.mutable_labels())[kBatchCalibrationLabel] = "";
  for (int busy_attempt = 0, restarts = 0;;) {
    std::ostringstream log;
    absl::Status s = CalibrateBundle(client, *bundle, options.calibrate, log);
    if (s.ok()) break;
    const std::string reason = reason_of(s);
    // A server that went away (a restart, a rolling update) cut the chain: once it serves again,
    // the site runs again from the start, which is safe (each step publishes what the same inputs
    // give). A refused input, or the registry's own storage error (from a server that is up),
    // would only fail again.
    const v1::ErrorKind kind = ErrorKindOf(s);
    const bool busy = kind == v1::ERROR_KIND_SERVER_BUSY;
    const bool storage = kind == v1::ERROR_KIND_REGISTRY_STORAGE;
    if (!busy && !storage && (absl::IsUnavailable(s) || absl::IsCancelled(s))) {
      if (restarts >= options.restart_retries || server_gone->load()) {
        return done("failed", reason);
      }
      ++restarts;
      if (absl::Status up = WaitUntilServing(client, options.restart_wait_s); !up.ok()) {
        server_gone->store(true);
        return done("failed", absl::StrFormat("%s (the server did not serve again within %g s)",
                                              reason, options.restart_wait_s));
      }
      out.reruns.push_back(
          absl::StrCat("cut by ", reason, "; run again once the server served again"));
      continue;
    }
    // A busy server (its queue of calibration steps full) is worth waiting for, with a back-off.
    if (!busy || busy_attempt >= options.busy_retries) return done("failed", reason);
    // Jittered, so that sites refused together do not come back together.
    thread_local std::mt19937_64 rng(std::random_device{}());
    const double wait_s =
        std::min(60.0, options.busy_backoff_s * (1 << std::min(busy_attempt, 5))) *
        std::uniform_real_distribution<double>(0.5, 1.0)(rng);
    ++busy_attempt;
    std::this_thread::sleep_for(std::chrono::duration<double>(wait_s));
  }
  v1::GetSiteRequest get;
  get.set_site_id(out.site_id);
  absl::StatusOr<v1::GetSiteResponse> calibrated = client.GetSite(get);
  if (!calibrated.ok()) {
    return done("failed",
                absl::StrCat("reading the calibrated site: ", reason_of(calibrated.status())));
  }
  v1::PutSiteRequest put;
  *put.mutable_site() = bundle->site;
  put.set_keep_labels_and_mode(true);
  (*put.mutable_site()->mutable_labels())[kBatchDigestLabel] = *digest;
  (*put.mutable_site()->mutable_labels())[kBatchCalibrationLabel] =
      CalibrationFingerprint(*calibrated);
  if (absl::StatusOr<v1::PutSiteResponse> r = client.PutSite(put); !r.ok()) {
    return done("failed", absl::StrCat("recording the inputs digest: ", reason_of(r.status())));
  }
  double reproj = -1;
  (void)UpToDate(client, *bundle, *digest, /*keep_outdated=*/true, &reproj);  // for its figure
  out.mean_reprojection_error_px = reproj;
  return done("ok", "");
}

}  // namespace

namespace {

// A directory that holds a bundle's parts (cameras/, lidars/, pairs/, or a site.* file such as a
// misnamed site.yml), with or without its site.yaml.
bool LooksLikeABundle(const fs::path& dir) {
  std::error_code ec;
  for (const char* sub : {"cameras", "lidars", "pairs"}) {
    if (fs::is_directory(dir / sub, ec)) return true;
  }
  for (const fs::directory_entry& e : fs::directory_iterator(dir, ec)) {
    if (absl::StartsWith(e.path().filename().string(), "site.")) return true;
  }
  return false;
}

}  // namespace

absl::StatusOr<std::vector<std::string>> ListBundles(const std::string& bundles,
                                                     std::vector<std::string>* not_bundles) {
  std::vector<std::string> out;
  std::error_code ec;
  if (fs::is_directory(bundles, ec)) {
    if (fs::exists(fs::path(bundles) / "site.yaml")) {
      out.push_back(bundles);  // a single bundle
    } else {
      // A subdirectory that holds a bundle's parts without its site.yaml (a misnamed site.yml, a
      // bundle half copied) is listed, and fails in the report rather than never being
      // calibrated unseen; hidden ones and others (archive/, reports/) are not bundles.
      for (const fs::directory_entry& e : fs::directory_iterator(bundles, ec)) {
        if (absl::StartsWith(e.path().filename().string(), ".")) continue;
        std::error_code link_ec;
        if (!e.is_directory(link_ec)) {
          // A link whose target is gone fails in the report: it was meant to be a bundle.
          if (e.is_symlink(link_ec) && !fs::exists(e.path(), link_ec)) out.push_back(e.path());
          continue;
        }
        if (fs::exists(e.path() / "site.yaml") || LooksLikeABundle(e.path())) {
          out.push_back(e.path());
        } else if (not_bundles != nullptr) {
          not_bundles->push_back(e.path());
        }
      }
      if (not_bundles != nullptr) std::sort(not_bundles->begin(), not_bundles->end());
    }
  } else if (fs::is_regular_file(bundles, ec)) {
    std::ifstream f(bundles);
    const fs::path base = fs::path(bundles).parent_path();
    std::string line;
    while (std::getline(f, line)) {
      // A '#' at the start or after a blank starts a comment ("site-7  # the north corner").
      for (size_t hash = line.find('#'); hash != std::string::npos;
           hash = line.find('#', hash + 1)) {
        if (hash == 0 || absl::ascii_isspace(static_cast<unsigned char>(line[hash - 1]))) {
          line.resize(hash);
          break;
        }
      }
      const std::string path(absl::StripAsciiWhitespace(line));
      if (path.empty()) continue;
      const fs::path p = fs::path(path).is_absolute() ? fs::path(path) : base / path;
      out.push_back(p.lexically_normal());
    }
  } else {
    return absl::InvalidArgumentError(
        absl::StrCat("--bundles: '", bundles, "' is neither a directory nor a list file"));
  }
  std::sort(out.begin(), out.end());
  out.erase(std::unique(out.begin(), out.end()), out.end());  // a list naming one twice
  if (out.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat("--bundles: no bundle (a directory holding site.yaml) in '", bundles, "'"));
  }
  return out;
}

absl::StatusOr<std::string> BundleDigest(const std::string& dir, const CalibrateOptions& options) {
  std::vector<fs::path> files = {fs::path(dir) / "site.yaml"};
  for (const char* sub : {"cameras", "lidars", "pairs"}) {
    std::error_code ec;
    const fs::path root = fs::path(dir) / sub;
    if (!fs::exists(root)) continue;
    for (const fs::directory_entry& e : fs::recursive_directory_iterator(root, ec)) {
      if (e.is_regular_file()) files.push_back(e.path());
    }
    if (ec) return absl::InternalError(absl::StrCat(root.string(), ": ", ec.message()));
  }
  std::sort(files.begin(), files.end());
  std::unique_ptr<EVP_MD_CTX, decltype(&EVP_MD_CTX_free)> ctx(EVP_MD_CTX_new(), EVP_MD_CTX_free);
  if (ctx == nullptr || EVP_DigestInit_ex(ctx.get(), EVP_sha256(), nullptr) != 1) {
    return absl::InternalError("SHA-256 unavailable");
  }
  // Options that change the result; quadric patches, planes only, a sampling seed and no minor
  // levels only when set, so that digests recorded before the options existed stay valid.
  const std::string opts = absl::StrCat(
      "mode=", options.mode, ";mapper=", options.mapper, ";pnp=", options.pnp,
      options.quadric_patches ? ";quadric=1" : "",
      options.disable_ring_interpolation ? ";planes=1" : "",
      options.fit_sampling_seed != 0 ? absl::StrCat(";fit_seed=", options.fit_sampling_seed)
                                     : std::string(),
      options.disable_minor_levels ? ";no_minor=1" : "", "\n");
  EVP_DigestUpdate(ctx.get(), opts.data(), opts.size());
  std::vector<char> buf(1 << 20);
  for (const fs::path& f : files) {
    const std::string rel = fs::relative(f, dir).string() + "\n";
    EVP_DigestUpdate(ctx.get(), rel.data(), rel.size());
    std::ifstream in(f, std::ios::binary);
    if (!in) return absl::NotFoundError(absl::StrCat(f.string(), ": cannot read"));
    while (in.read(buf.data(), static_cast<std::streamsize>(buf.size())) || in.gcount() > 0) {
      EVP_DigestUpdate(ctx.get(), buf.data(), static_cast<size_t>(in.gcount()));
    }
  }
  unsigned char d[EVP_MAX_MD_SIZE];
  unsigned int len = 0;
  EVP_DigestFinal_ex(ctx.get(), d, &len);
  return HexOf(d, len);
}

absl::StatusOr<std::vector<BatchSite>> RunBatch(const BatchOptions& options,
                                                std::ostream& progress_out) {
  if (options.parallel < 1 || options.parallel > 64) {
    return absl::InvalidArgumentError(
        absl::StrCat("--parallel: must be in [1, 64], got ", options.parallel));
  }
  std::vector<std::string> not_bundles;
  absl::StatusOr<std::vector<std::string>> dirs = ListBundles(options.bundles, &not_bundles);
  if (!dirs.ok()) return dirs.status();
  for (const std::string& d : not_bundles) {
    progress_out << "skipped " << d
                 << ": not a bundle (no site.yaml, cameras/, lidars/ or pairs/)\n";
  }
  // Bundles of one site: which would hold it depends on timing, and a later run would skip it
  // as up to date from either. None of them runs.
  std::vector<std::string> site_ids(dirs->size());  // empty where site.yaml does not read
  std::map<std::string, std::vector<size_t>> by_site;
  for (size_t i = 0; i < dirs->size(); ++i) {
    if (absl::StatusOr<std::string> id = ReadBundleSiteId((*dirs)[i]); id.ok()) {
      site_ids[i] = *id;
      by_site[*id].push_back(i);
    }
  }
  std::vector<std::string> shared_site(dirs->size());
  for (const auto& [id, indices] : by_site) {
    if (indices.size() < 2) continue;
    std::vector<std::string> names;
    for (size_t i : indices) names.push_back((*dirs)[i]);
    for (size_t i : indices) {
      shared_site[i] =
          absl::StrCat("site '", id, "' is in ", indices.size(), " bundles of this run (",
                       absl::StrJoin(names, ", "), "): one bundle per site");
    }
  }
  ClientOptions copt = options.client;
  copt.target = options.server;
  std::vector<BatchSite> results(dirs->size());
  std::atomic<size_t> next{0};
  std::mutex mu;
  size_t finished = 0, failed = 0;
  absl::Status connect_error;
  std::atomic<bool> server_gone{false};
  auto worker = [&] {
    absl::StatusOr<std::unique_ptr<Client>> client = Client::Connect(copt);
    if (client.ok()) {
      if (absl::Status s = (*client)->WaitForReady(10); !s.ok()) client = s;
    }
    if (!client.ok()) {
      std::lock_guard<std::mutex> lock(mu);
      connect_error = client.status();
      return;
    }
    for (size_t i; (i = next++) < dirs->size();) {
      if (!shared_site[i].empty()) {
        results[i].bundle = (*dirs)[i];
        results[i].site_id = site_ids[i];
        results[i].status = "failed";
        results[i].reason = shared_site[i];
      } else {
        results[i] = RunOne(**client, (*dirs)[i], options, &server_gone);
      }
      std::lock_guard<std::mutex> lock(mu);
      ++finished;
      failed += results[i].status == "failed";
      if (options.progress) {
        const int width = 30;
        const int filled = static_cast<int>(width * finished / dirs->size());
        progress_out << absl::StrFormat(
            "[%s%s] %d/%d sites, %d failed: %s %s%s\n", std::string(filled, '#'),
            std::string(width - filled, ' '), finished, dirs->size(), failed,
            results[i].site_id.empty() ? results[i].bundle : results[i].site_id, results[i].status,
            results[i].reruns.empty() ? ""
                                      : absl::StrCat(" (run again ", results[i].reruns.size(),
                                                     " time(s): the server went away)"));
      }
    }
  };
  std::vector<std::thread> threads;
  const int n = std::min<int>(options.parallel, static_cast<int>(dirs->size()));
  for (int t = 0; t < n; ++t) threads.emplace_back(worker);
  for (std::thread& t : threads) t.join();
  // No worker reached the server: every site failed, and says why in the report a cron job
  // watches (which an error alone would leave unwritten).
  if (!connect_error.ok() && finished == 0) {
    for (size_t i = 0; i < dirs->size(); ++i) {
      results[i].bundle = (*dirs)[i];
      results[i].site_id = site_ids[i];
      results[i].status = "failed";
      // A bundle whose own site.yaml does not read says so: that needs mending whatever the
      // server does.
      const absl::StatusOr<std::string> id = ReadBundleSiteId((*dirs)[i]);
      const absl::Status& fault = id.ok() ? connect_error : id.status();
      results[i].reason = absl::StrCat(
          absl::StatusCodeToString(fault.code()), ": ",
          id.ok() ? absl::StrCat("cannot reach ", options.server, ": ") : "", fault.message());
    }
  }
  return results;
}

namespace {

fs::path Normal(const std::string& dir) {
  fs::path p = fs::path(dir).lexically_normal();
  return p.filename().empty() ? p.parent_path() : p;
}

// The directory every bundle lies under, so that the table names each by its path below it
// ("north/site-1" and "south/site-1" from a list file, "site-31" from a directory of bundles).
fs::path CommonParent(const std::vector<BatchSite>& sites) {
  std::optional<fs::path> common;
  for (const BatchSite& s : sites) {
    const fs::path parent = Normal(s.bundle).parent_path();
    if (!common) {
      common = parent;
      continue;
    }
    fs::path shared;
    for (auto a = common->begin(), b = parent.begin();
         a != common->end() && b != parent.end() && *a == *b; ++a, ++b) {
      shared /= *a;
    }
    common = shared;
  }
  return common.value_or(fs::path());
}

}  // namespace

std::string FormatBatchTable(const std::vector<BatchSite>& sites) {
  std::string out = absl::StrFormat("%-24s %-24s %-8s %9s %10s  %s\n", "site", "bundle", "status",
                                    "seconds", "reproj_px", "reason");
  int ok = 0, skipped = 0, failed = 0;
  const fs::path common = CommonParent(sites);
  for (const BatchSite& s : sites) {
    const std::string bundle =
        common.empty() ? s.bundle : Normal(s.bundle).lexically_relative(common).string();
    out += absl::StrFormat("%-24s %-24s %-8s %9.1f %10s  %s\n", s.site_id.empty() ? "-" : s.site_id,
                           bundle, s.status, s.seconds,
                           s.mean_reprojection_error_px >= 0
                               ? absl::StrFormat("%.2f", s.mean_reprojection_error_px)
                               : "-",
                           // The bundle's warnings in full are in the JSON report.
                           !s.reason.empty() || s.warnings.empty()
                               ? s.reason
                               : absl::StrCat(s.warnings.size(), " warning(s): ", s.warnings[0]));
    ok += s.status == "ok";
    skipped += s.status == "skipped";
    failed += s.status == "failed";
  }
  out += absl::StrFormat("%d sites: %d calibrated, %d skipped (up to date), %d failed\n",
                         sites.size(), ok, skipped, failed);
  return out;
}

std::string BatchReportJson(const std::vector<BatchSite>& sites) {
  std::string out = "{\"sites\":[";
  int ok = 0, skipped = 0, failed = 0;
  for (size_t i = 0; i < sites.size(); ++i) {
    const BatchSite& s = sites[i];
    absl::StrAppend(&out, i ? "," : "", "\n  {\"bundle\":\"", JsonEscape(s.bundle),
                    "\",\"site_id\":\"", JsonEscape(s.site_id), "\",\"status\":\"", s.status,
                    "\",\"seconds\":", absl::StrFormat("%.3f", s.seconds), ",\"reason\":\"",
                    JsonEscape(s.reason), "\"");
    if (s.mean_reprojection_error_px >= 0) {
      absl::StrAppend(&out, ",\"mean_reprojection_error_px\":",
                      absl::StrFormat("%.4f", s.mean_reprojection_error_px));
    }
    if (!s.warnings.empty()) {
      out += ",\"warnings\":[";
      for (size_t w = 0; w < s.warnings.size(); ++w) {
        absl::StrAppend(&out, w ? "," : "", "\"", JsonEscape(s.warnings[w]), "\"");
      }
      out += "]";
    }
    if (!s.reruns.empty()) {
      out += ",\"reruns\":[";
      for (size_t r = 0; r < s.reruns.size(); ++r) {
        absl::StrAppend(&out, r ? "," : "", "\"", JsonEscape(s.reruns[r]), "\"");
      }
      out += "]";
    }
    out += "}";
    ok += s.status == "ok";
    skipped += s.status == "skipped";
    failed += s.status == "failed";
  }
  absl::StrAppend(&out, "\n],\"calibrated\":", ok, ",\"skipped\":", skipped, ",\"failed\":", failed,
                  "}\n");
  return out;
}

}  // namespace roadcalib::client
