#include "client/cli.h"

#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <optional>
#include <set>

#include "absl/strings/ascii.h"
#include "absl/strings/cord.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"
#include "absl/time/clock.h"
#include "absl/time/time.h"
#include "client/batch.h"
#include "client/csv.h"
#include "core/geodesy.h"
#include "core/pointcloud_io.h"
#include "server/convert.h"

namespace roadcalib::client {
namespace {

struct Command {
  const char* name;
  const char* usage;
  std::set<std::string> flags;  // accepted --flags (all take a value)
};

const Command kCommands[] = {
    {"calibrate",
     "roadcalib calibrate --server ADDR --bundle DIR [--mapper METHOD] [--mode best|paper]\n"
     "  Runs the whole chain for the site in bundle DIR (site-bundle format 1): site\n"
     "  configuration, intrinsics, georeference, road fit, extrinsics, mapper; prints each step's\n"
     "  figures. METHOD: raycast (default; random_forest in paper mode), random_forest,\n"
     "  decision_tree.\n"
     "  --deadline_s S   deadline of each calibration call (default 900)\n"
     "  --quadric_patches true   fit quadric road patches where the returns bend\n"
     "  --fit_sampling_seed N    seed of the road fit's plane sampling (default 0); another seed\n"
     "                           shows how much a site's surface depends on its samples\n",
     {"server", "bundle", "mapper", "mode", "deadline_s", "quadric_patches", "fit_sampling_seed"}},
    {"batch",
     "roadcalib batch --server ADDR --bundles DIR|LIST [--parallel N] [--report FILE.json]\n"
     "                [--mapper METHOD] [--mode best|paper] [--deadline_s S]\n"
     "                [--keep_outdated true] [--restart_wait_s S]\n"
     "  Recalibrates many sites: DIR holds one bundle per subdirectory (or is one bundle; one\n"
     "  with a bundle's parts but no site.yaml fails, one with none of them (archive/) is\n"
     "  skipped with a line, hidden ones unseen), LIST is a file of bundle paths (one a line,\n"
     "  '#' starts a comment, relative to the file). The token needs the\n"
     "  'calibrate' and 'query' scopes (batch reads each site first). N sites run at\n"
     "  once (default 2). A site already calibrated from the same inputs (its configuration\n"
     "  records their digest) with nothing stale is skipped, so a rerun resumes. Prints progress\n"
     "  to stderr and a summary table; writes the JSON report (default batch-report.json).\n"
     "  Exit 0 when no site failed, 1 otherwise (the reason per site is in both).\n"
     "  --quadric_patches, --fit_sampling_seed: as for calibrate (part of the inputs' digest)\n"
     "  --keep_outdated true: skip such a site even when the server's algorithms changed since\n"
     "                        (show's OUTDATED); by default it is recalibrated\n"
     "  A site whose chain a server's restart cut (UNAVAILABLE, or CANCELLED by its drain) runs\n"
     "  again from the start once the server serves again, waiting up to --restart_wait_s S\n"
     "  (default 30) once in the run: if it does not, that site fails, and later sites cut the\n"
     "  same way fail without waiting.\n",
     {"server", "bundles", "parallel", "report", "mapper", "mode", "deadline_s", "quadric_patches",
      "fit_sampling_seed", "keep_outdated", "restart_wait_s"}},
    {"locate",
     "roadcalib locate --server ADDR --site ID --camera ID --pixels FILE.csv [--out FILE.csv]\n"
     "                 [--batch_pixels N] [--deadline_s S]\n"
     "  Locates the pixels of FILE.csv (columns id,u,v) and writes\n"
     "  id,u,v,lat,lon,alt,x_lidar,y_lidar,z_lidar,status,range_m,extrapolated,\n"
     "  horizontal_error_95_m,cov_ee_m2,cov_en_m2,cov_nn_m2 to --out (or stdout) (the names\n"
     "  the site bundle format gives): u,v raw-image pixels; lat,lon WGS84 degrees; alt the\n"
     "  ellipsoidal height, metres; x/y/z_lidar metres in the LiDAR frame; range_m from the\n"
     "  LiDAR; the 95%\n"
     "  bound of the horizontal error (metres) and its covariance in ENU, m^2 (east-east,\n"
     "  east-north, north-north), empty where not estimated (learned mappers). Rows whose\n"
     "  status is not ok leave the position columns empty. The pixels are read, and rows\n"
     "  written, a batch at a time; a failed run (a malformed row: exit 2) leaves a file --out\n"
     "  as it was (stdout: the rows before it).\n"
     "  --batch_pixels N  pixels per PixelToWGS84 call (default 10000); halved while the server\n"
     "                    refuses a call as too large (its --max_pixels_per_request or\n"
     "                    --max_message_mb)\n"
     "  --deadline_s S    deadline of each of those calls, seconds (default 30; a smaller value\n"
     "                    keeps 30)\n",
     {"server", "site", "camera", "pixels", "out", "deadline_s", "batch_pixels"}},
    {"sites",
     "roadcalib sites --server ADDR [--page_size N]\n"
     "  Lists the registry's sites (all pages).\n",
     {"server", "page_size"}},
    {"delete",
     "roadcalib delete --server ADDR --site ID --confirm ID\n"
     "  Takes a site out of service (DeleteSite; needs a token with the admin scope): its whole\n"
     "  history moves to the registry's trash/ directory, whose entry is printed. --confirm\n"
     "  repeats the site id.\n",
     {"server", "site", "confirm"}},
    {"trash",
     "roadcalib trash --server ADDR\n"
     "  Lists the deleted sites in the registry's trash, newest first (ListTrash; needs a token\n"
     "  with the admin scope): the entry, its site, when it was deleted, its size.\n",
     {"server"}},
    {"undelete",
     "roadcalib undelete --server ADDR --trash_name NAME\n"
     "  Puts a deleted site back (UndeleteSite; the admin scope): trash/NAME serves again under\n"
     "  its site id with its whole history. Refused (ALREADY_EXISTS) when a site of that id was\n"
     "  created since.\n",
     {"server", "trash_name"}},
    {"prune",
     "roadcalib prune --server ADDR [--keep_versions N [--site ID]] [--trash_min_age_days D]\n"
     "                [--dry_run true]\n"
     "  Retention (PruneSite, PurgeTrash; needs a token with the admin scope).\n"
     "  --keep_versions N: removes the old versions of every site's artifacts (or --site's):\n"
     "    each keeps its newest N intact versions, every version a kept one was derived from,\n"
     "    and the pixel tables kept mappers name; the current version always stays.\n"
     "  --trash_min_age_days D: removes deleted sites from the registry's trash once deleted D\n"
     "    days ago or more (of the sites the token is given).\n"
     "  --dry_run true lists what would go and removes nothing. Exit 1 when any site failed\n"
     "  (the others are pruned).\n",
     {"server", "keep_versions", "site", "dry_run", "trash_min_age_days"}},
    {"versions",
     "roadcalib versions --server ADDR --site ID --kind KIND [--sensor ID]\n"
     "  Lists the versions of one artifact, newest first (ListVersions): when each was made, by\n"
     "  which step's algorithm, its content digest, what it was restored from, and the versions\n"
     "  whose file is damaged. KIND: site, intrinsics, extrinsics, mapper (--sensor a camera),\n"
     "  georeference, road_model (--sensor a LiDAR). To pick a version for restore.\n",
     {"server", "site", "kind", "sensor"}},
    {"restore",
     "roadcalib restore --server ADDR --site ID --kind KIND [--sensor ID] --version N\n"
     "  Makes version N of an artifact current again (RestoreVersion: republished as the newest\n"
     "  version, nothing deleted); KIND as for versions. What was built from the artifact is\n"
     "  then stale (show says so) until its steps run again.\n",
     {"server", "site", "kind", "sensor", "version"}},
    {"show",
     "roadcalib show --server ADDR --site ID\n"
     "  Describes a site: its sensors and the current version of each artifact, with stale\n"
     "  flags, outdated ones (the server's algorithm for that step changed since: still served,\n"
     "  but the step would now give another result; batch recalibrates them), and what is\n"
     "  damaged (version files; each mapper's pixel table, read whole). Exit 1 when anything is\n"
     "  damaged.\n",
     {"server", "site"}},
    {"health",
     "roadcalib health --server ADDR [--timeout_s S] [--service NAME]\n"
     "  grpc.health.v1 check of the server: prints SERVING / NOT_SERVING; exit 0 only when\n"
     "  serving (for container and orchestrator health checks). --service \"\" (the default)\n"
     "  is liveness: the process answers. --service roadcalib.v1.CalibrationService is\n"
     "  readiness: NOT_SERVING while the registry's volume is gone.\n",
     {"server", "timeout_s", "service"}},
    {"report",
     "roadcalib report --server ADDR --site ID --out DIR [--camera ID] [--bundle DIR]\n"
     "                 [--image FILE] [--grid_px N]\n"
     "  Writes a calibration report of the site (every camera, or --camera) into DIR: PNG\n"
     "  figures (the LiDAR scan projected onto the image, cone reprojection arrows, the road's\n"
     "  residual map, error against range) and index.html. --bundle DIR supplies the scans\n"
     "  (lidars/<id>/road.pcd), --image FILE a scene image of the camera (PNG/JPEG; otherwise\n"
     "  a dark canvas of the image's size). The server locates a grid of pixels every N px\n"
     "  (default 40) for the error-against-range figure. --scan FILE (PCD or .xyzi) gives the\n"
     "  camera's LiDAR scan without a bundle. --max_figure_px N scales figures down.\n",
     {"server", "site", "camera", "out", "bundle", "scan", "image", "grid_px", "max_figure_px",
      "deadline_s"}},
    {"import",
     "roadcalib import --server ADDR --site ID --camera ID --format FMT --in FILE[,FILE2]\n"
     "                 [--image FILE] [--lidar ID] [--camera_name N] [--lidar_name N]\n"
     "                 [--width PX --height PX] [--tumtraf_camera file|projection]\n"
     "  Publishes a calibration made elsewhere as the camera's intrinsics (PutIntrinsics) and,\n"
     "  when the file(s) hold them, its extrinsics (PutExtrinsics). FMT: opencv, ros, kitti,\n"
     "  opencalib (intrinsic JSON[,extrinsic JSON]), tumtraf (camera JSON[,LiDAR JSON]). The\n"
     "  file is validated first: rotation orthonormal, projection matrices consistent with\n"
     "  K[R|t], the image size that of --image. A site that does not exist is created with\n"
     "  this camera and LiDAR --lidar (default lidar-1); that needs a token with the query\n"
     "  scope (a calibrate-only token cannot read the site to see it is missing).\n",
     {"server", "site", "camera", "format", "in", "image", "lidar", "camera_name", "lidar_name",
      "width", "height", "tumtraf_camera"}},
    {"export",
     "roadcalib export --server ADDR --site ID --camera ID --format FMT --out DIR\n"
     "                 [--drop_distortion true]\n"
     "  Writes the camera's current calibration in FMT (opencv, ros, kitti, opencalib,\n"
     "  tumtraf) into DIR. KITTI has no distortion model: refused unless --drop_distortion.\n",
     {"server", "site", "camera", "format", "out", "drop_distortion"}},
    {"convert",
     "roadcalib convert --from FMT --in FILE[,FILE2] --to FMT --out DIR [--image FILE]\n"
     "                  [--camera_name N] [--lidar_name N] [--width PX --height PX]\n"
     "                  [--tumtraf_camera file|projection] [--drop_distortion true]\n"
     "  Converts a calibration between formats without a server, validating it on the way.\n",
     {"from", "in", "to", "out", "image", "camera_name", "lidar_name", "width", "height",
      "tumtraf_camera", "drop_distortion"}},
    {"compare",
     "roadcalib compare --answers FILE.csv --truth FILE.csv\n"
     "  Horizontal error of located answers (roadcalib locate output) against ground truth\n"
     "  (columns id,lat,lon,range_m), overall and by range band, in metres.\n",
     {"answers", "truth"}},
};

constexpr char kTopUsage[] =
    "roadcalib: client of the roadcalib calibration service\n"
    "usage: roadcalib COMMAND [--flag value ...]; roadcalib COMMAND --help\n"
    "commands: calibrate, batch, locate, sites, show, versions, restore, delete, trash, undelete,\n"
    "prune, report, import, export, convert, health, compare\n"
    "--server defaults to $ROADCALIB_SERVER, else 127.0.0.1:50051. Commands that talk to a\n"
    "server also take --tls_ca FILE (TLS), --tls_cert FILE --tls_key FILE (mTLS, with --tls_ca)\n"
    "and --token T (or $ROADCALIB_TLS_CA_FILE, $ROADCALIB_TLS_CLIENT_CERT_FILE,\n"
    "$ROADCALIB_TLS_CLIENT_KEY_FILE, $ROADCALIB_TOKEN).\n";

using Flags = std::map<std::string, std::string>;

absl::StatusOr<Flags> ParseFlags(const Command& cmd, int argc, char** argv) {
  Flags flags;
  for (int i = 2; i < argc; ++i) {
    std::string arg = argv[i];
    if (arg.rfind("--", 0) != 0) {
      return absl::InvalidArgumentError(absl::StrCat("unexpected argument '", arg, "'"));
    }
    arg = arg.substr(2);
    std::string value;
    if (size_t eq = arg.find('='); eq != std::string::npos) {
      value = arg.substr(eq + 1);
      arg = arg.substr(0, eq);
    } else {
      if (i + 1 >= argc)
        return absl::InvalidArgumentError(absl::StrCat("--", arg, " needs a value"));
      value = argv[++i];
    }
    const bool security = cmd.flags.count("server") && (arg == "token" || arg == "tls_ca" ||
                                                        arg == "tls_cert" || arg == "tls_key");
    if (!cmd.flags.count(arg) && !security) {
      return absl::InvalidArgumentError(absl::StrCat("unknown flag --", arg, " for ", cmd.name));
    }
    flags[arg] = value;
  }
  return flags;
}

struct PruneFlags {
  std::optional<uint32_t> keep_versions;
  bool dry_run = false;
  std::optional<double> trash_days;
};

absl::StatusOr<PruneFlags> ParsePruneFlags(const Flags& flags) {
  PruneFlags out;
  if (auto it = flags.find("keep_versions"); it != flags.end()) {
    uint32_t n = 0;
    if (!absl::SimpleAtoi(it->second, &n) || n < 1) {
      return absl::InvalidArgumentError(
          absl::StrCat("--keep_versions: '", it->second,
                       "' is not a count >= 1 (each artifact keeps at least its current version)"));
    }
    out.keep_versions = n;
  }
  if (auto it = flags.find("dry_run");
      it != flags.end() && !absl::SimpleAtob(it->second, &out.dry_run)) {
    return absl::InvalidArgumentError("--dry_run: true or false");
  }
  if (auto it = flags.find("trash_min_age_days"); it != flags.end()) {
    double d = 0;
    if (!absl::SimpleAtod(it->second, &d) || !(d > 0 && d <= 36500)) {
      return absl::InvalidArgumentError(absl::StrCat("--trash_min_age_days: '", it->second,
                                                     "' is not a number of days in (0, 36500]"));
    }
    out.trash_days = d;
  }
  if (!out.keep_versions && !out.trash_days) {
    return absl::InvalidArgumentError(
        "--keep_versions N (old versions), --trash_min_age_days D (deleted sites), or both: say "
        "what to prune");
  }
  if (!out.keep_versions && flags.count("site")) {
    return absl::InvalidArgumentError(
        "--site: only with --keep_versions (the trash is purged for every site the token is "
        "given)");
  }
  return out;
}

// versions' and restore's --kind (site, intrinsics, ..., mapper; any case).
absl::StatusOr<v1::ArtifactKind> KindFlag(const Flags& flags) {
  const std::string& name = flags.at("kind");
  v1::ArtifactKind kind = v1::ARTIFACT_KIND_UNSPECIFIED;
  if (!v1::ArtifactKind_Parse("ARTIFACT_KIND_" + absl::AsciiStrToUpper(name), &kind) ||
      kind == v1::ARTIFACT_KIND_UNSPECIFIED) {
    return absl::InvalidArgumentError(
        absl::StrCat("--kind: '", name,
                     "' is not one of site, intrinsics, extrinsics, georeference, road_model, "
                     "mapper"));
  }
  return kind;
}

// The flags the first line of a command's usage names outside brackets ("--site ID" in
// "roadcalib show --server ADDR --site ID"; not "[--camera ID]").
std::vector<std::string> RequiredFlags(const Command& cmd) {
  absl::string_view line(cmd.usage);
  line = line.substr(0, line.find('\n'));
  std::vector<std::string> out;
  int depth = 0;
  for (size_t i = 0; i < line.size(); ++i) {
    if (line[i] == '[') ++depth;
    if (line[i] == ']') --depth;
    if (depth == 0 && line.substr(i, 2) == "--" && (i == 0 || line[i - 1] == ' ')) {
      size_t end = i + 2;
      while (end < line.size() && line[end] != ' ' && line[end] != '[') ++end;
      out.emplace_back(line.substr(i + 2, end - i - 2));
    }
  }
  return out;
}

absl::StatusOr<std::string> Need(const Flags& f, const std::string& name) {
  auto it = f.find(name);
  if (it == f.end() || it->second.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("--", name, " is required"));
  }
  return it->second;
}

std::string ServerOf(const Flags& f) {
  if (auto it = f.find("server"); it != f.end()) return it->second;
  if (const char* env = std::getenv("ROADCALIB_SERVER")) return env;
  return "127.0.0.1:50051";
}

// TLS and token options: --tls_ca/--tls_cert/--tls_key/--token, else ROADCALIB_TLS_CA_FILE,
// ROADCALIB_TLS_CLIENT_CERT_FILE, ROADCALIB_TLS_CLIENT_KEY_FILE, ROADCALIB_TOKEN. Not the
// server's ROADCALIB_TLS_CERT_FILE / _KEY_FILE: a health probe run inside the server's container
// would present the server's own certificate.
void ApplySecurity(const Flags& f, ClientOptions* o) {
  auto pick = [&](const char* flag, const char* env, std::string* out) {
    if (auto it = f.find(flag); it != f.end()) {
      *out = it->second;
    } else if (const char* v = std::getenv(env)) {
      *out = v;
    }
  };
  pick("tls_ca", "ROADCALIB_TLS_CA_FILE", &o->tls_ca_file);
  pick("tls_cert", "ROADCALIB_TLS_CLIENT_CERT_FILE", &o->tls_cert_file);
  pick("tls_key", "ROADCALIB_TLS_CLIENT_KEY_FILE", &o->tls_key_file);
  pick("token", "ROADCALIB_TOKEN", &o->token);
  // A token read from a file written on Windows ends in "\r", which gRPC refuses in a header (an
  // assertion, not an error). The server trims its own tokens file the same way.
  o->token = std::string(absl::StripAsciiWhitespace(o->token));
}

absl::StatusOr<std::unique_ptr<Client>> ConnectFrom(const Flags& f) {
  ClientOptions o;
  o.target = ServerOf(f);
  ApplySecurity(f, &o);
  if (auto it = f.find("deadline_s"); it != f.end()) {
    o.calibrate_deadline_s = std::atof(it->second.c_str());
    o.locate_deadline_s = std::max(o.locate_deadline_s, o.calibrate_deadline_s);
  }
  absl::StatusOr<std::unique_ptr<Client>> c = Client::Connect(o);
  if (!c.ok()) return c.status();
  if (absl::Status s = (*c)->WaitForReady(10); !s.ok()) return s;
  return c;
}

std::string VersionOf(const v1::ArtifactMetadata& m) {
  return absl::StrCat(m.ref().sensor_id().empty() ? "" : m.ref().sensor_id() + " ", "v",
                      m.ref().version());
}

// The step's answer after its name. The status keeps the step's code, which the error line names
// once ("roadcalib calibrate: INVALID_ARGUMENT: lidars/lidar-1/control_points.csv: Georeference:
// control_points[1].id (id 'gcp-2'): ..."), and its payloads (the server's ErrorKind, which
// batch decides by, rides in one).
// A step's refusal after the bundle file (or sensor) it came from, as the bundle's own check
// words it ("pairs/cam-2__lidar-1/cones.csv: SolveExtrinsics: ..."): a site of several cameras
// says which one. Where the server names a row by its index ("correspondences[5]"), the row's
// id follows it.
absl::Status PrefixedFrom(const absl::Status& s, absl::string_view where, absl::string_view step,
                          absl::string_view field = "", const std::vector<std::string>& ids = {}) {
  const std::string message =
      field.empty() ? std::string(s.message()) : WithRowIds(s.message(), field, ids);
  // A refusal of the inputs names where they came from; a busy or unreachable server (any other
  // code) is not the file's fault, and keeps "Step: message".
  const bool inputs = absl::IsInvalidArgument(s) || absl::IsFailedPrecondition(s);
  return server::WithMessage(
      s, absl::StrCat(inputs ? absl::StrCat(where, ": ") : "", step, ": ", message));
}

}  // namespace

std::string LocationStatusName(v1::LocationStatus s) {
  switch (s) {
    case v1::LOCATION_STATUS_OK:
      return "ok";
    case v1::LOCATION_STATUS_INVALID_PIXEL:
      return "invalid_pixel";
    case v1::LOCATION_STATUS_OUTSIDE_IMAGE:
      return "outside_image";
    case v1::LOCATION_STATUS_UNDISTORT_FAILED:
      return "undistort_failed";
    case v1::LOCATION_STATUS_ABOVE_HORIZON:
      return "above_horizon";
    case v1::LOCATION_STATUS_OFF_ROAD:
      return "off_road";
    default:
      return "unknown";
  }
}

namespace {

// The chain of steps; what each publishes goes to `published`, in order.
absl::Status RunChain(Client& client, const Bundle& b, const CalibrateOptions& opt,
                      std::ostream& out, std::vector<v1::ArtifactRef>* published) {
  const std::string& site = b.site.site_id();
  v1::PutSiteRequest put;
  *put.mutable_site() = b.site;
  put.set_keep_labels_and_mode(true);  // the bundle carries neither
  absl::StatusOr<v1::PutSiteResponse> ps = client.PutSite(put);
  if (!ps.ok()) return PrefixedFrom(ps.status(), "site.yaml", "PutSite");
  published->push_back(ps->metadata().ref());
  out << absl::StrFormat("site %s: %d camera(s), %d lidar(s), configuration %s\n", site,
                         b.site.cameras_size(), b.site.lidars_size(), VersionOf(ps->metadata()));

  for (const BundleCamera& cam : b.cameras) {
    if (cam.intrinsics) {
      v1::PutIntrinsicsRequest req;
      req.set_site_id(site);
      req.set_camera_id(cam.id);
      *req.mutable_intrinsics() = *cam.intrinsics;
      absl::StatusOr<v1::PutIntrinsicsResponse> r = client.PutIntrinsics(req);
      if (!r.ok()) {
        return PrefixedFrom(r.status(), absl::StrCat("cameras/", cam.id, "/intrinsics.yaml"),
                            "PutIntrinsics");
      }
      published->push_back(r->metadata().ref());
      out << absl::StrFormat(
          "[intrinsics] %s: from intrinsics.yaml, %ux%u px, fx %.2f fy %.2f (%s)\n", cam.id,
          cam.intrinsics->image_width_px(), cam.intrinsics->image_height_px(),
          cam.intrinsics->fx_px(), cam.intrinsics->fy_px(), VersionOf(r->metadata()));
    } else {
      v1::CalibrateIntrinsicsRequest req = *cam.checkerboard;
      req.set_site_id(site);
      req.set_camera_id(cam.id);
      absl::StatusOr<v1::CalibrateIntrinsicsResponse> r = client.CalibrateIntrinsics(req);
      if (!r.ok()) {
        return PrefixedFrom(r.status(), absl::StrCat("cameras/", cam.id, "/checkerboard"),
                            "CalibrateIntrinsics");
      }
      published->push_back(r->metadata().ref());
      out << absl::StrFormat(
          "[intrinsics] %s: Zhang, %d view(s) used, %d skipped, RMS reprojection %.4f px, fx %.2f "
          "fy %.2f cx %.2f cy %.2f (%s)\n",
          cam.id, r->used_views_size(), r->skipped_views_size(), r->rms_reprojection_error_px(),
          r->intrinsics().fx_px(), r->intrinsics().fy_px(), r->intrinsics().cx_px(),
          r->intrinsics().cy_px(), VersionOf(r->metadata()));
      for (int i = 0; i < r->skipped_views_size(); ++i) {
        out << "             skipped " << r->skipped_views(i) << ": " << r->skipped_reasons(i)
            << "\n";
      }
      for (const std::string& w : r->warnings()) out << "             warning: " << w << "\n";
    }
  }

  for (const BundleLidar& lidar : b.lidars) {
    v1::GeoreferenceRequest greq;
    greq.set_site_id(site);
    greq.set_lidar_id(lidar.id);
    greq.set_mode(opt.mode);
    for (const v1::ControlPoint& cp : lidar.control_points) *greq.add_control_points() = cp;
    absl::StatusOr<v1::GeoreferenceResponse> g = client.Georeference(greq);
    if (!g.ok()) {
      return PrefixedFrom(g.status(), absl::StrCat("lidars/", lidar.id, "/control_points.csv"),
                          "Georeference", "control_points", IdsOf(lidar.control_points));
    }
    published->push_back(g->metadata().ref());
    out << absl::StrFormat(
        "[georeference] %s: %d control points, %s/%s, RMS horizontal %.4f m, vertical %.4f m, "
        "max horizontal %.4f m (%s)\n",
        lidar.id, lidar.control_points.size(), v1::GeoreferenceMethod_Name(g->method()),
        v1::EnuModel_Name(g->enu_model()), g->rms_horizontal_m(), g->rms_vertical_m(),
        g->max_horizontal_m(), VersionOf(g->metadata()));
    if (!g->note().empty()) out << "             note: " << g->note() << "\n";

    absl::StatusOr<std::string> packed = ReadLidarCloud(lidar);
    if (!packed.ok()) return packed.status();
    v1::FitRoadRequest freq;
    freq.set_site_id(site);
    freq.set_lidar_id(lidar.id);
    freq.set_mode(opt.mode);
    freq.mutable_options()->set_quadric_patches(opt.quadric_patches);
    freq.mutable_options()->set_disable_ring_interpolation(opt.disable_ring_interpolation);
    freq.mutable_options()->set_sampling_seed(opt.fit_sampling_seed);
    freq.mutable_options()->set_disable_minor_levels(opt.disable_minor_levels);
    freq.set_points_xyzi(*std::move(packed));
    absl::StatusOr<v1::FitRoadResponse> f = client.FitRoad(freq);
    if (!f.ok()) {
      return PrefixedFrom(f.status(),
                          absl::StrCat("lidars/", lidar.id, "/",
                                       std::filesystem::path(lidar.cloud_path).filename().string()),
                          "FitRoad");
    }
    published->push_back(f->metadata().ref());
    out << absl::StrFormat(
        "[road] %s: %u points in, %u road points, %d regions, RMS residual %.4f m, observed "
        "%.0f m2, filled %.0f m2, coverage %.3f (%s)\n",
        lidar.id, f->input_points(), f->road_points(), f->regions_size(), f->rms_residual_m(),
        f->observed_area_m2(), f->filled_area_m2(), f->coverage(), VersionOf(f->metadata()));
  }

  for (const BundleCamera& cam : b.cameras) {
    v1::SolveExtrinsicsRequest ereq;
    ereq.set_site_id(site);
    ereq.set_camera_id(cam.id);
    ereq.set_lidar_id(cam.lidar_id);
    ereq.set_mode(opt.mode);
    if (opt.pnp != v1::PNP_METHOD_UNSPECIFIED) ereq.mutable_options()->set_method(opt.pnp);
    for (const v1::Correspondence& c : cam.cones) *ereq.add_correspondences() = c;
    absl::StatusOr<v1::SolveExtrinsicsResponse> e = client.SolveExtrinsics(ereq);
    if (!e.ok()) {
      return PrefixedFrom(e.status(),
                          absl::StrCat("pairs/", cam.id, "__", cam.lidar_id, "/cones.csv"),
                          "SolveExtrinsics", "correspondences", IdsOf(cam.cones));
    }
    published->push_back(e->metadata().ref());
    std::vector<std::string> outliers;
    for (const v1::PointResidual& r : e->residuals()) {
      if (!r.inlier()) outliers.push_back(absl::StrFormat("%s (%.1f px)", r.id(), r.residual_px()));
    }
    out << absl::StrFormat(
        "[extrinsics] %s <- %s: %s, %u/%d inliers, reprojection mean %.3f px, median %.3f px, "
        "max %.3f px, rotation sigma %.4f deg, translation sigma %.4f m (%s)\n",
        cam.id, cam.lidar_id, e->solver(), e->num_inliers(), e->residuals_size(),
        e->mean_reprojection_error_px(), e->median_reprojection_error_px(),
        e->max_reprojection_error_px(), e->rotation_sigma_deg(), e->translation_sigma_m(),
        VersionOf(e->metadata()));
    if (!outliers.empty()) {
      out << "             outliers: " << absl::StrJoin(outliers, ", ") << "\n";
    }
    if (e->near_degenerate()) out << "             warning: " << e->degeneracy_note() << "\n";

    v1::TrainMapperRequest mreq;
    mreq.set_site_id(site);
    mreq.set_camera_id(cam.id);
    mreq.set_method(opt.mapper);
    mreq.set_mode(opt.mode);
    absl::StatusOr<v1::TrainMapperResponse> m = client.TrainMapper(mreq);
    if (!m.ok()) {
      return PrefixedFrom(m.status(), absl::StrCat("camera ", cam.id), "TrainMapper");
    }
    published->push_back(m->metadata().ref());
    out << absl::StrFormat("[mapper] %s: %s", cam.id, v1::MapperMethod_Name(m->method()));
    if (m->method() != v1::MAPPER_METHOD_RAYCAST) {
      out << absl::StrFormat(
          ", %u pairs (%u train, %u hold-out), hold-out error mean %.3f m, p95 %.3f m, max "
          "%.3f m; rejected %u behind camera, %u past the distortion radius",
          m->pairs(), m->train_pairs(), m->holdout_pairs(), m->holdout_mean_error_m(),
          m->holdout_p95_error_m(), m->holdout_max_error_m(), m->rejected_behind_camera(),
          m->rejected_past_distortion_radius());
    }
    out << " (" << VersionOf(m->metadata()) << ")\n";

    if (!cam.queries.empty()) {
      absl::StatusOr<std::vector<LocatedRow>> rows =
          LocatePixels(client, site, cam.id, cam.queries);
      if (!rows.ok()) {
        return PrefixedFrom(rows.status(), absl::StrCat("queries/", cam.id, ".csv"),
                            "PixelToWGS84");
      }
      std::map<std::string, int> counts;
      for (const LocatedRow& r : *rows) ++counts[LocationStatusName(r.location.status())];
      std::vector<std::string> parts;
      for (const auto& [k, v] : counts) parts.push_back(absl::StrCat(k, " ", v));
      out << absl::StrFormat("[locate] %s: %d query pixels: %s\n", cam.id, rows->size(),
                             absl::StrJoin(parts, ", "));
    }
  }
  return absl::OkStatus();
}

// "intrinsics", "road_model", ...
std::string KindName(v1::ArtifactKind kind) {
  return absl::AsciiStrToLower(absl::StripPrefix(v1::ArtifactKind_Name(kind), "ARTIFACT_KIND_"));
}

// "intrinsics cam-1", "site".
std::string ArtifactName(const v1::ArtifactRef& ref) {
  return absl::StrCat(KindName(ref.kind()), ref.sensor_id().empty() ? "" : " " + ref.sensor_id());
}

// A local file the CLI cannot write, coded by its cause: the caller's path (INVALID_ARGUMENT), its
// permissions (PERMISSION_DENIED), a full disk (RESOURCE_EXHAUSTED); INTERNAL is left for what
// has no other name (an I/O error), as in the README's table of codes. `err` is 0 when the
// failure set no errno (a stream).
absl::Status LocalWriteError(const std::string& path, absl::string_view what, int err) {
  const std::string message = err == 0 ? absl::StrCat(path, ": ", what)
                                       : absl::StrCat(path, ": ", what, ": ", std::strerror(err));
  switch (err) {
    case ENOENT:
    case ENOTDIR:
    case EISDIR:
    case ENAMETOOLONG:
    case ELOOP:
      return absl::InvalidArgumentError(message);
    case EACCES:
    case EPERM:
    case EROFS:
      return absl::PermissionDeniedError(message);
    case ENOSPC:
    case EDQUOT:
    case EFBIG:
      return absl::ResourceExhaustedError(message);
    default:
      return absl::InternalError(message);
  }
}

// Where locate writes its rows: stdout, or --out. An --out that is a regular file (or new) is
// written to a temporary file beside it (mkstemp) renamed by Finish, so that a failed call (a
// recalibration between batches, a lost server) leaves no half-written answer and an earlier one
// as it was; any other --out (/dev/stdout, a pipe, a symlink) is written in place, and stdout
// keeps the rows written before a failure.
class LocateOutput {
 public:
  explicit LocateOutput(std::ostream* stdout_stream) : stdout_(stdout_stream) {}
  LocateOutput(const LocateOutput&) = delete;
  LocateOutput& operator=(const LocateOutput&) = delete;
  ~LocateOutput() {  // not finished: the temporary file goes
    if (file_ != nullptr) std::fclose(file_);
    if (!tmp_path_.empty()) std::remove(tmp_path_.c_str());
  }

  absl::Status Open(const std::string& path) {
    path_ = path;
    std::error_code ec;
    const std::filesystem::file_type type = std::filesystem::symlink_status(path, ec).type();
    if (type == std::filesystem::file_type::not_found ||
        type == std::filesystem::file_type::regular) {
      std::string tmp = path + ".XXXXXX";
      const int fd = ::mkstemp(tmp.data());
      if (fd < 0) return LocalWriteError(path, "cannot write beside it", errno);
      tmp_path_ = tmp;
      const mode_t mask = ::umask(0);
      ::umask(mask);
      ::fchmod(fd, 0666 & ~mask);  // as a file the shell would create; mkstemp gives 0600
      file_ = ::fdopen(fd, "wb");
      if (file_ == nullptr) {
        const int err = errno;  // before close(), which may set its own
        ::close(fd);
        return CannotWrite(err);
      }
    } else {
      file_ = std::fopen(path.c_str(), "wb");
    }
    return file_ != nullptr ? absl::OkStatus() : CannotWrite(errno);
  }

  absl::Status Write(const std::string& text) {
    errno = 0;  // a stream's failure need not set it: no stale cause in the message
    const bool ok = file_ == nullptr
                        ? static_cast<bool>(*stdout_ << text)
                        : std::fwrite(text.data(), 1, text.size(), file_) == text.size();
    return ok ? absl::OkStatus() : CannotWrite(errno);
  }

  // Closes the file and, for a temporary one, renames it onto --out.
  absl::Status Finish() {
    if (file_ == nullptr) {
      // The last rows may still sit in the stream's buffer: a redirect to a full disk would fail
      // at exit, unseen, with the exit code 0.
      errno = 0;
      return stdout_->flush() ? absl::OkStatus() : CannotWrite(errno);
    }
    const bool closed = std::fclose(file_) == 0;
    file_ = nullptr;
    if (!closed) return CannotWrite(errno);
    if (tmp_path_.empty()) return absl::OkStatus();
    if (std::rename(tmp_path_.c_str(), path_.c_str()) != 0) {
      return LocalWriteError(path_, absl::StrCat("cannot rename ", tmp_path_, " to it"), errno);
    }
    tmp_path_.clear();
    return absl::OkStatus();
  }

 private:
  absl::Status CannotWrite(int err) const {
    return LocalWriteError(path_.empty() ? "stdout" : path_, "cannot write", err);
  }

  std::ostream* stdout_;
  std::string path_;      // empty: stdout
  std::string tmp_path_;  // the temporary file until Finish renames it
  FILE* file_ = nullptr;
};

// Makes current again, newest first, the version before each one this run published: its
// predecessor was current when the run published it (calibrate assumes no other writer of the
// site meanwhile). A restored copy has the same content digest, so nothing built from it turns
// stale. A first version has no predecessor and stays. Says what it did, for the error message.
std::string RestoreEarlier(Client& client, const std::string& site,
                           const std::vector<v1::ArtifactRef>& published, std::ostream& out) {
  std::vector<std::string> kept, failed;
  int restored = 0;
  for (auto it = published.rbegin(); it != published.rend(); ++it) {
    const std::string what = ArtifactName(*it);
    if (it->version() <= 1) {
      kept.push_back(absl::StrCat(what, " v1"));
      continue;
    }
    v1::RestoreVersionRequest req;
    req.set_site_id(site);
    req.set_kind(it->kind());
    req.set_sensor_id(it->sensor_id());
    req.set_version(it->version() - 1);
    absl::StatusOr<v1::RestoreVersionResponse> r = client.RestoreVersion(req);
    if (!r.ok()) {
      failed.push_back(absl::StrCat(what, " v", it->version() - 1, ": ", r.status().message()));
      continue;
    }
    ++restored;
    out << absl::StrFormat("[restore] %s: v%d current again (as v%d)\n", what, it->version() - 1,
                           r->metadata().ref().version());
  }
  std::vector<std::string> said;
  if (restored > 0) {
    said.push_back(absl::StrCat(restored, " earlier version(s) made current again"));
  }
  if (!kept.empty()) {
    said.push_back(absl::StrCat("kept, having no earlier version: ", absl::StrJoin(kept, ", ")));
  }
  if (!failed.empty()) {
    said.push_back(absl::StrCat("could not restore ", absl::StrJoin(failed, "; "),
                                " (`roadcalib show --site ", site, "` tells what is current)"));
  }
  return absl::StrJoin(said, "; ");
}

}  // namespace

absl::Status CalibrateBundle(Client& client, const Bundle& b, const CalibrateOptions& opt,
                             std::ostream& out) {
  // First, so that they are seen whatever follows.
  for (const std::string& w : b.warnings) out << "warning: " << w << "\n";
  // What the server would refuse half way, refused before the first call: it must not leave the
  // site with new intrinsics and stale extrinsics. Each scan is read again for its FitRoad.
  if (absl::Status s = CheckBundleForCalibration(b); !s.ok()) {
    absl::Status refused =
        server::WithMessage(s, absl::StrCat(s.message(), " (nothing was published)"));
    refused.SetPayload(kBundleRefusedPayload, absl::Cord("bundle"));
    return refused;
  }
  // The bundle's queries are located at the end, which takes the 'query' scope: a token without
  // it would otherwise publish the whole chain and then fail (each run a new pixel table).
  bool queries = false;
  for (const BundleCamera& cam : b.cameras) queries = queries || !cam.queries.empty();
  if (queries) {
    v1::GetSiteRequest get;
    get.set_site_id(b.site.site_id());
    absl::StatusOr<v1::GetSiteResponse> site = client.GetSite(get);
    if (absl::IsPermissionDenied(site.status()) || absl::IsUnauthenticated(site.status())) {
      return server::WithMessage(
          site.status(), absl::StrCat(site.status().message(),
                                      " (the bundle's queries are located after the chain, which "
                                      "needs the 'query' scope as well as 'calibrate'); nothing "
                                      "was published"));
    }
  }
  // What only a step's computation can refuse (no road found, no pose explains the cones), or a
  // failed call, leaves the site as it was before the run: the earlier versions are restored.
  std::vector<v1::ArtifactRef> published;
  absl::Status s = RunChain(client, b, opt, out, &published);
  if (s.ok() || published.empty()) return s;
  return server::WithMessage(
      s, absl::StrCat(s.message(), " (", RestoreEarlier(client, b.site.site_id(), published, out),
                      ")"));
}

absl::Status LocatePixelsInBatches(Client& client, const std::string& site_id,
                                   const std::string& camera_id, const QueryBatchSource& source,
                                   bool include_covariance, size_t batch_size,
                                   const LocatedBatchSink& sink, LocateAnswer* answer) {
  LocateAnswer got;
  std::vector<QueryPixel> read, batch;
  size_t start = 0;
  for (;;) {
    if (absl::Status s = source(batch_size, &read); !s.ok()) return s;
    if (read.empty()) break;
    for (size_t offset = 0; offset < read.size(); offset += batch.size(), start += batch.size()) {
      batch.assign(read.begin() + offset,
                   read.begin() + offset + std::min(batch_size, read.size() - offset));
      v1::PixelToWGS84Request req;
      req.set_site_id(site_id);
      req.set_camera_id(camera_id);
      req.set_include_horizontal_covariance(include_covariance);
      for (const QueryPixel& q : batch) {
        v1::Pixel* p = req.add_pixels();
        p->set_u_px(q.u_px);
        p->set_v_px(q.v_px);
      }
      absl::StatusOr<v1::PixelToWGS84Response> resp = client.PixelToWGS84(req);
      // A server that takes fewer pixels a call (--max_pixels_per_request, --max_message_mb) says
      // RESOURCE_EXHAUSTED: the same pixels go again in halves, and the rest in batches that size.
      if (absl::IsResourceExhausted(resp.status()) && batch.size() > 1) {
        batch_size = batch.size() / 2;
        batch.clear();
        continue;
      }
      if (!resp.ok()) return resp.status();
      if (static_cast<size_t>(resp->locations_size()) != batch.size()) {
        return absl::InternalError("PixelToWGS84 answered a different number of pixels");
      }
      if (start == 0) {
        got.mapper_version = resp->mapper_version();
        got.georeference_version = resp->georeference_version();
      } else if (resp->mapper_version() != got.mapper_version ||
                 resp->georeference_version() != got.georeference_version) {
        return absl::AbortedError(absl::StrFormat(
            "site '%s' camera '%s' was recalibrated during the call: pixels 0-%d were answered by "
            "mapper v%d and georeference v%d, pixels from %d by mapper v%d and georeference v%d; "
            "locate again",
            site_id, camera_id, start - 1, got.mapper_version, got.georeference_version, start,
            resp->mapper_version(), resp->georeference_version()));
      }
      got.mapper_stale = got.mapper_stale || resp->mapper_stale();
      if (absl::Status s = sink(batch, *resp); !s.ok()) return s;
    }
  }
  if (answer != nullptr) *answer = got;
  return absl::OkStatus();
}

absl::StatusOr<std::vector<LocatedRow>> LocatePixels(Client& client, const std::string& site_id,
                                                     const std::string& camera_id,
                                                     const std::vector<QueryPixel>& pixels,
                                                     bool include_covariance, size_t batch_size,
                                                     LocateAnswer* answer) {
  std::vector<LocatedRow> rows;
  rows.reserve(pixels.size());
  size_t next = 0;
  absl::Status s = LocatePixelsInBatches(
      client, site_id, camera_id,
      [&](size_t max, std::vector<QueryPixel>* batch) {
        const size_t end = next + std::min(max, pixels.size() - next);
        batch->assign(pixels.begin() + next, pixels.begin() + end);
        next = end;
        return absl::OkStatus();
      },
      include_covariance, batch_size,
      [&](const std::vector<QueryPixel>& batch, const v1::PixelToWGS84Response& resp) {
        for (int i = 0; i < resp.locations_size(); ++i)
          rows.push_back({batch[i], resp.locations(i)});
        return absl::OkStatus();
      },
      answer);
  if (!s.ok()) return s;
  return rows;
}

const char kLocateCsvHeader[] =
    "id,u,v,lat,lon,alt,x_lidar,y_lidar,z_lidar,status,range_m,extrapolated,"
    "horizontal_error_95_m,cov_ee_m2,cov_en_m2,cov_nn_m2\n";

std::string FormatLocateCsv(const std::vector<LocatedRow>& rows) {
  std::string out = kLocateCsvHeader;
  for (const LocatedRow& r : rows) AppendLocateCsvRow(r.query, r.location, &out);
  return out;
}

void AppendLocateCsvRow(const QueryPixel& query, const v1::Location& l, std::string* out) {
  // The query's own u, v, in the shortest form that reads back as the same double: a caller
  // joins the answers to its queries on them (982.082415 must not come back as 982.082).
  const auto coord = [](double x) {
    char buf[32];
    const std::to_chars_result r = std::to_chars(buf, buf + sizeof(buf), x);
    return std::string(buf, r.ptr);
  };
  // Quoted as the reader takes it, so that an id holding a comma keeps the row's columns.
  absl::StrAppend(out, CsvField(query.id), ",", coord(query.u_px), ",", coord(query.v_px), ",");
  if (l.status() != v1::LOCATION_STATUS_OK) {
    absl::StrAppend(out, ",,,,,,", LocationStatusName(l.status()), ",,,,,,\n");
    return;
  }
  absl::StrAppendFormat(out, "%.10f,%.10f,%.4f,%.4f,%.4f,%.4f,ok,%.3f,%d,", l.wgs84().lat_deg(),
                        l.wgs84().lon_deg(), l.wgs84().alt_m(), l.point_lidar().x_m(),
                        l.point_lidar().y_m(), l.point_lidar().z_m(), l.range_m(),
                        l.extrapolated() ? 1 : 0);
  // 0 on the wire is "not estimated" (learned mappers): an empty field, not a zero error.
  if (l.horizontal_error_95_m() != 0) absl::StrAppendFormat(out, "%.3f", l.horizontal_error_95_m());
  *out += ",";
  if (l.has_horizontal_covariance_enu()) {
    const v1::HorizontalCovariance& c = l.horizontal_covariance_enu();
    absl::StrAppendFormat(out, "%.6g,%.6g,%.6g\n", c.east_east_m2(), c.east_north_m2(),
                          c.north_north_m2());
  } else {
    *out += ",,\n";
  }
}

absl::StatusOr<ErrorTable> CompareToTruth(const std::string& answers_path,
                                          const std::string& truth_path) {
  absl::StatusOr<CsvTable> ans = CsvTable::Read(answers_path);
  if (!ans.ok()) return ans.status();
  absl::StatusOr<CsvTable> truth = CsvTable::Read(truth_path);
  if (!truth.ok()) return truth.status();
  if (absl::Status s = ans->Require({"id", "status", "lat", "lon"}); !s.ok()) return s;
  if (absl::Status s = truth->Require({"id", "lat", "lon", "range_m"}); !s.ok()) return s;
  std::map<std::string, size_t> answer_row;
  for (size_t r = 0; r < ans->rows(); ++r) answer_row[*ans->Str(r, "id")] = r;

  const double edges[] = {0, 20, 40, 60, 80, 1e9};
  std::vector<std::vector<double>> errors(6);
  std::vector<int> totals(6, 0);
  for (size_t r = 0; r < truth->rows(); ++r) {
    const std::string id = *truth->Str(r, "id");
    absl::StatusOr<double> range = truth->Num(r, "range_m");
    absl::StatusOr<double> tlat = truth->Num(r, "lat");
    absl::StatusOr<double> tlon = truth->Num(r, "lon");
    if (!range.ok()) return range.status();
    if (!tlat.ok()) return tlat.status();
    if (!tlon.ok()) return tlon.status();
    int band = 1;
    while (band < 5 && *range >= edges[band]) ++band;
    ++totals[0];
    ++totals[band];
    auto it = answer_row.find(id);
    if (it == answer_row.end() || *ans->Str(it->second, "status") != "ok") continue;
    absl::StatusOr<double> lat = ans->Num(it->second, "lat");
    absl::StatusOr<double> lon = ans->Num(it->second, "lon");
    if (!lat.ok()) return lat.status();
    if (!lon.ok()) return lon.status();
    absl::StatusOr<EnuConverter> enu =
        EnuConverter::Create({*tlat, *tlon, 0}, EnuModel::kEllipsoid);
    if (!enu.ok()) return enu.status();
    const Eigen::Vector3d d = enu->ToEnu({*lat, *lon, 0});
    const double h = std::hypot(d.x(), d.y());
    errors[0].push_back(h);
    errors[band].push_back(h);
  }
  const char* labels[] = {"all", "0-20 m", "20-40 m", "40-60 m", "60-80 m", "80+ m"};
  ErrorTable table;
  for (int b = 0; b < 6; ++b) {
    ErrorBand band;
    band.label = labels[b];
    band.total = totals[b];
    std::vector<double>& e = errors[b];
    band.located = static_cast<int>(e.size());
    if (!e.empty()) {
      std::sort(e.begin(), e.end());
      double sum = 0, sq = 0;
      for (double v : e) sum += v;
      band.mean_m = sum / e.size();
      for (double v : e) sq += (v - band.mean_m) * (v - band.mean_m);
      band.std_m = std::sqrt(sq / e.size());
      band.median_m = e[e.size() / 2];
      band.p95_m = e[std::min(e.size() - 1, static_cast<size_t>(std::ceil(0.95 * e.size())) - 1)];
      band.max_m = e.back();
      band.min_m = e.front();
    }
    table.bands.push_back(band);
  }
  return table;
}

std::string FormatErrorTable(const ErrorTable& t) {
  std::string out = absl::StrFormat("%-9s %9s %8s %8s %8s %8s %8s %8s\n", "range", "located",
                                    "mean_m", "median_m", "p95_m", "max_m", "min_m", "std_m");
  for (const ErrorBand& b : t.bands) {
    if (b.total == 0) continue;
    if (b.located == 0) {  // no error to state: "-", not a zero error a reader would trust
      absl::StrAppendFormat(&out, "%-9s %4d/%-4d %8s %8s %8s %8s %8s %8s\n", b.label, b.located,
                            b.total, "-", "-", "-", "-", "-", "-");
      continue;
    }
    absl::StrAppendFormat(&out, "%-9s %4d/%-4d %8.3f %8.3f %8.3f %8.3f %8.3f %8.3f\n", b.label,
                          b.located, b.total, b.mean_m, b.median_m, b.p95_m, b.max_m, b.min_m,
                          b.std_m);
  }
  return out;
}

namespace {

absl::StatusOr<std::string> ReadFileBytes(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  if (!f) return absl::NotFoundError(absl::StrCat(path, ": cannot read"));
  return std::string(std::istreambuf_iterator<char>(f), {});
}

// The import options common to `import` and `convert`.
absl::StatusOr<ImportOptions> ImportOptionsFrom(const Flags& f) {
  ImportOptions o;
  if (auto it = f.find("image"); it != f.end()) {
    absl::StatusOr<std::string> bytes = ReadFileBytes(it->second);
    if (!bytes.ok()) return bytes.status();
    o.image_bytes = *std::move(bytes);
    o.image_name = it->second;
  }
  if (auto it = f.find("camera_name"); it != f.end()) o.camera_name = it->second;
  if (auto it = f.find("lidar_name"); it != f.end()) o.lidar_name = it->second;
  for (auto [flag, out] :
       {std::pair<const char*, int*>{"width", &o.image_width_px}, {"height", &o.image_height_px}}) {
    if (auto it = f.find(flag); it != f.end() && !absl::SimpleAtoi(it->second, out)) {
      return absl::InvalidArgumentError(absl::StrCat("--", flag, ": an integer"));
    }
  }
  if (auto it = f.find("tumtraf_camera"); it != f.end()) {
    if (it->second == "file") {
      o.tumtraf_camera = TumProjectionCamera::kCameraFile;
    } else if (it->second == "projection") {
      o.tumtraf_camera = TumProjectionCamera::kFromProjection;
    } else {
      return absl::InvalidArgumentError("--tumtraf_camera: file or projection");
    }
  }
  if (absl::Status s = o.Validate(); !s.ok()) return s;
  return o;
}

absl::StatusOr<ExportOptions> ExportOptionsFrom(const Flags& f) {
  ExportOptions o;
  if (auto it = f.find("drop_distortion"); it != f.end()) {
    if (!absl::SimpleAtob(it->second, &o.drop_distortion)) {
      return absl::InvalidArgumentError("--drop_distortion: true or false");
    }
  }
  return o;
}

std::vector<std::string> SplitPaths(const std::string& s) {
  std::vector<std::string> out;
  for (absl::string_view p : absl::StrSplit(s, ',', absl::SkipEmpty())) out.emplace_back(p);
  return out;
}

std::string DescribeCalibration(const CameraCalibration& c) {
  const CameraIntrinsics& k = c.intrinsics;
  std::string out = absl::StrFormat(
      "camera %s: %dx%d px, fx %.3f fy %.3f cx %.3f cy %.3f, %d distortion coefficients",
      c.camera_name.empty() ? "(unnamed)" : c.camera_name, k.image_width_px, k.image_height_px,
      k.K(0, 0), k.K(1, 1), k.K(0, 2), k.K(1, 2), k.distortion.size());
  if (c.has_extrinsics) {
    const Eigen::Vector3d t = c.T_camera_lidar.translation();
    absl::StrAppendFormat(&out, "; T_camera_lidar from %s: t = (%.4f, %.4f, %.4f) m",
                          c.lidar_name.empty() ? "(unnamed LiDAR)" : c.lidar_name, t.x(), t.y(),
                          t.z());
  } else {
    out += "; no extrinsics";
  }
  return out;
}

}  // namespace

absl::Status ImportToServer(Client& client, const std::string& site_id,
                            const std::string& camera_id, const std::string& lidar_id,
                            CalibFormat format, const std::vector<std::string>& paths,
                            const CameraCalibration& cal, const ImportOptions& options,
                            std::ostream& out) {
  out << DescribeCalibration(cal) << "\n";
  v1::GetSiteRequest gs;
  gs.set_site_id(site_id);
  absl::StatusOr<v1::GetSiteResponse> site = client.GetSite(gs);
  if (absl::IsNotFound(site.status())) {
    v1::PutSiteRequest put;
    put.mutable_site()->set_site_id(site_id);
    const std::string lidar = lidar_id.empty() ? "lidar-1" : lidar_id;
    put.mutable_site()->add_lidars()->set_id(lidar);
    v1::CameraConfig* c = put.mutable_site()->add_cameras();
    c->set_id(camera_id);
    c->set_lidar_id(lidar);
    absl::StatusOr<v1::PutSiteResponse> ps = client.PutSite(put);
    if (!ps.ok()) return ps.status();
    out << "created site " << site_id << " (camera " << camera_id << " -> lidar " << lidar << ")\n";
  } else if (site.ok()) {
    // Refuse before publishing anything what PutExtrinsics would refuse after PutIntrinsics.
    const v1::CameraConfig* cam = nullptr;
    for (const v1::CameraConfig& c : site->site().cameras()) {
      if (c.id() == camera_id) cam = &c;
    }
    if (cam == nullptr) {
      return absl::NotFoundError(
          absl::StrCat("camera '", camera_id, "' is not in site '", site_id, "'"));
    }
    if (cal.has_extrinsics && !lidar_id.empty() && lidar_id != cam->lidar_id()) {
      return absl::InvalidArgumentError(
          absl::StrCat("--lidar: camera '", camera_id, "' is paired with lidar '", cam->lidar_id(),
                       "' in site '", site_id, "', not '", lidar_id, "'"));
    }
  } else if (!absl::IsPermissionDenied(site.status())) {
    // A calibrate-only token may not read the site: the server still checks every step.
    return site.status();
  }
  // The files' names (not their paths) fit the server's 1 KiB limit on the source.
  std::vector<std::string> names;
  for (const std::string& p : paths) names.push_back(std::filesystem::path(p).filename().string());
  std::string source = absl::StrCat(CalibFormatName(format), ":", absl::StrJoin(names, ","));
  if (source.size() > 1024) {
    // Cut at a UTF-8 character boundary (proto3 strings must stay valid UTF-8).
    size_t n = 1024;
    while (n > 0 && (static_cast<unsigned char>(source[n]) & 0xC0) == 0x80) --n;
    source.resize(n);
  }
  v1::PutIntrinsicsRequest pi;
  pi.set_site_id(site_id);
  pi.set_camera_id(camera_id);
  *pi.mutable_intrinsics() = server::ToProto(cal.intrinsics);
  if (!options.image_bytes.empty()) {
    pi.mutable_reference_image()->set_name(options.image_name);
    pi.mutable_reference_image()->set_data(options.image_bytes);
  }
  absl::StatusOr<v1::PutIntrinsicsResponse> ir = client.PutIntrinsics(pi);
  if (!ir.ok()) return ir.status();
  out << "intrinsics: " << VersionOf(ir->metadata()) << "\n";
  if (cal.has_extrinsics) {
    v1::PutExtrinsicsRequest pe;
    pe.set_site_id(site_id);
    pe.set_camera_id(camera_id);
    pe.set_lidar_id(lidar_id);
    *pe.mutable_t_camera_lidar() = server::ToProto(cal.T_camera_lidar);
    pe.set_source(source);
    absl::StatusOr<v1::PutExtrinsicsResponse> er = client.PutExtrinsics(pe);
    if (!er.ok()) {
      return absl::Status(
          er.status().code(),
          absl::StrCat("PutExtrinsics: ", er.status().message(), " (intrinsics ",
                       VersionOf(ir->metadata()), " were published; the extrinsics were not)"));
    }
    out << "extrinsics: " << VersionOf(er->metadata()) << "\n";
  }
  return absl::OkStatus();
}

absl::StatusOr<std::vector<std::string>> ExportFromServer(
    Client& client, const std::string& site_id, const std::string& camera_id, CalibFormat format,
    const std::string& out_dir, const ExportOptions& options) {
  v1::GetCalibrationRequest req;
  req.set_site_id(site_id);
  req.set_camera_id(camera_id);
  absl::StatusOr<v1::GetCalibrationResponse> g = client.GetCalibration(req);
  if (!g.ok()) return g.status();
  CameraCalibration cal;
  cal.camera_name = camera_id;
  cal.lidar_name = g->lidar_id();
  absl::StatusOr<CameraIntrinsics> intr = server::FromProto(g->intrinsics(), "intrinsics");
  if (!intr.ok()) return intr.status();
  cal.intrinsics = *intr;
  if (g->has_extrinsics()) {
    if (g->extrinsics_stale()) {
      return absl::FailedPreconditionError(absl::StrCat(
          "camera '", camera_id, "': the extrinsics do not pair with the current calibration: ",
          g->extrinsics_stale_reason()));
    }
    absl::StatusOr<Eigen::Isometry3d> T = server::IsometryFromRowMajor(
        g->extrinsics().t_camera_lidar().matrix_row_major(), "extrinsics.T_camera_lidar");
    if (!T.ok()) return T.status();
    cal.has_extrinsics = true;
    cal.T_camera_lidar = *T;
  }
  return ExportCalibration(format, cal, out_dir, options);
}

absl::StatusOr<ReportSummary> ReportSite(Client& client, const SiteReportRequest& r) {
  if (r.grid_step_px < 4) return absl::InvalidArgumentError("grid_px: must be >= 4");
  if (r.out_dir.empty()) return absl::InvalidArgumentError("out: is required");
  v1::GetSiteRequest gs;
  gs.set_site_id(r.site_id);
  absl::StatusOr<v1::GetSiteResponse> site = client.GetSite(gs);
  if (!site.ok()) return site.status();
  std::vector<std::string> cameras;
  for (const v1::CameraConfig& c : site->site().cameras()) {
    if (r.camera_id.empty() || c.id() == r.camera_id) cameras.push_back(c.id());
  }
  if (cameras.empty()) {
    return absl::NotFoundError(
        absl::StrCat("camera '", r.camera_id, "' is not in site '", r.site_id, "'"));
  }
  if ((!r.image_path.empty() || !r.scan_path.empty()) && cameras.size() > 1) {
    return absl::InvalidArgumentError(
        "image, scan: the site has several cameras: name one (--camera)");
  }
  std::optional<Bundle> bundle;
  if (!r.bundle_dir.empty()) {
    absl::StatusOr<Bundle> b = ReadBundle(r.bundle_dir);
    if (!b.ok()) return b.status();
    // Another site's scans drawn over this site's calibration would look like a bad pose.
    if (b->site.site_id() != r.site_id) {
      return absl::InvalidArgumentError(absl::StrCat("--bundle: ", r.bundle_dir, " holds site '",
                                                     b->site.site_id(), "', not '", r.site_id,
                                                     "'"));
    }
    bundle = *std::move(b);
  }
  std::vector<CameraReportInputs> inputs;
  for (const std::string& camera : cameras) {
    CameraReportInputs in;
    v1::GetCalibrationRequest gc;
    gc.set_site_id(r.site_id);
    gc.set_camera_id(camera);
    absl::StatusOr<v1::GetCalibrationResponse> cal = client.GetCalibration(gc);
    if (!cal.ok()) return cal.status();
    in.calibration = *std::move(cal);
    if (!r.image_path.empty()) {
      std::ifstream f(r.image_path, std::ios::binary);
      if (!f) return absl::NotFoundError(absl::StrCat(r.image_path, ": cannot read"));
      in.image_bytes.assign(std::istreambuf_iterator<char>(f), {});
      in.image_name = r.image_path;
    }
    // --scan, else the bundle's scan of the camera's LiDAR.
    std::string scan_path = r.scan_path;
    if (scan_path.empty() && bundle) {
      for (const BundleLidar& l : bundle->lidars) {
        if (l.id == in.calibration.lidar_id()) scan_path = l.cloud_path;
      }
    }
    if (!scan_path.empty()) {
      absl::StatusOr<PointCloud> cloud = ReadCloud(scan_path);
      if (!cloud.ok()) return cloud.status();
      in.scan_lidar = *std::move(cloud);
    }
    if (in.calibration.has_mapper() && !in.calibration.has_georeference()) {
      in.notes.push_back(
          "No georeference of the camera's LiDAR: no located grid (run Georeference).");
    } else if (in.calibration.has_mapper()) {
      std::vector<QueryPixel> grid;
      const v1::CameraIntrinsics& k = in.calibration.intrinsics();
      for (uint32_t v = r.grid_step_px / 2; v < k.image_height_px(); v += r.grid_step_px) {
        for (uint32_t u = r.grid_step_px / 2; u < k.image_width_px(); u += r.grid_step_px) {
          grid.push_back({absl::StrCat(u, "_", v), static_cast<double>(u), static_cast<double>(v)});
        }
      }
      absl::StatusOr<std::vector<LocatedRow>> rows = LocatePixels(client, r.site_id, camera, grid);
      if (absl::IsFailedPrecondition(rows.status())) {
        in.notes.push_back(absl::StrCat("No located grid: ", rows.status().message()));
      } else if (!rows.ok()) {
        return rows.status();
      } else {
        for (const LocatedRow& row : *rows) {
          in.located.push_back({row.query.u_px, row.query.v_px, row.location});
        }
      }
    }
    inputs.push_back(std::move(in));
  }
  return WriteSiteReport(r.site_id, inputs, r.out_dir, r.options);
}

std::string FormatSite(const v1::GetSiteResponse& r) {
  const v1::SiteConfig& s = r.site();
  std::string out =
      absl::StrCat("site ", s.site_id(), s.name().empty() ? "" : " (" + s.name() + ")", "\n");
  if (s.has_origin()) {
    absl::StrAppendFormat(&out, "  origin: lat %.9f lon %.9f h %.3f m\n", s.origin().lat_deg(),
                          s.origin().lon_deg(), s.origin().alt_m());
  }
  // What a camera still lacks to locate pixels: a site part calibrated (a failed first
  // calibration of its second camera) says so here, not only in `sites`' count.
  std::set<std::pair<int, std::string>> current;  // (kind, sensor)
  for (const v1::CurrentArtifact& a : r.artifacts()) {
    current.insert({a.metadata().ref().kind(), a.metadata().ref().sensor_id()});
  }
  for (const v1::CameraConfig& c : s.cameras()) {
    std::vector<std::string> missing;
    for (const auto& [kind, sensor] : std::vector<std::pair<v1::ArtifactKind, std::string>>{
             {v1::ARTIFACT_KIND_INTRINSICS, c.id()},
             {v1::ARTIFACT_KIND_EXTRINSICS, c.id()},
             {v1::ARTIFACT_KIND_MAPPER, c.id()},
             {v1::ARTIFACT_KIND_GEOREFERENCE, c.lidar_id()}}) {
      if (current.count({kind, sensor}) == 0) {
        missing.push_back(kind == v1::ARTIFACT_KIND_GEOREFERENCE
                              ? absl::StrCat("georeference of ", sensor)
                              : KindName(kind));
      }
    }
    absl::StrAppend(
        &out, "  camera ", c.id(), " -> lidar ", c.lidar_id(),
        missing.empty()
            ? ""
            : absl::StrCat(" (to locate it still needs: ", absl::StrJoin(missing, ", "), ")"),
        "\n");
  }
  for (const v1::LidarConfig& l : s.lidars()) absl::StrAppend(&out, "  lidar ", l.id(), "\n");
  auto sensor = [](const v1::ArtifactRef& ref) {
    return ref.sensor_id().empty() ? std::string("-") : ref.sensor_id();
  };
  auto version = [](const v1::ArtifactRef& ref) { return absl::StrCat("v", ref.version()); };
  // Each column as wide as its longest entry: sensor ids are the site's own (center_camera).
  size_t kind_w = 8, sensor_w = 6, current_w = 7, count_w = 8;  // the headers' widths
  auto widen = [&](const v1::ArtifactRef& ref) {
    kind_w = std::max(kind_w, KindName(ref.kind()).size());
    sensor_w = std::max(sensor_w, sensor(ref).size());
    current_w = std::max(current_w, version(ref).size());
  };
  for (const v1::CurrentArtifact& a : r.artifacts()) {
    widen(a.metadata().ref());
    count_w = std::max(count_w, absl::StrCat(a.version_count()).size());
  }
  for (const v1::DamagedVersion& d : r.damaged_artifacts()) widen(d.ref());
  const int kw = static_cast<int>(kind_w), sw = static_cast<int>(sensor_w),
            cw = static_cast<int>(current_w), nw = static_cast<int>(count_w);
  absl::StrAppendFormat(&out, "  %-*s %-*s %*s %*s  %s\n", kw, "artifact", sw, "sensor", cw,
                        "current", nw, "versions", "metrics");
  const std::string under_sensor(2 + kind_w + 1, ' ');
  for (const v1::CurrentArtifact& a : r.artifacts()) {
    const v1::ArtifactMetadata& m = a.metadata();
    std::vector<std::string> metrics;
    for (const auto& [k, v] :
         std::map<std::string, double>(m.metrics().begin(), m.metrics().end())) {
      metrics.push_back(absl::StrFormat("%s=%.4g", k, v));
    }
    const std::string row = absl::StrFormat("  %-*s %-*s %*s %*u  %s", kw, KindName(m.ref().kind()),
                                            sw, sensor(m.ref()), cw, version(m.ref()), nw,
                                            a.version_count(), absl::StrJoin(metrics, " "));
    absl::StrAppend(&out, absl::StripTrailingAsciiWhitespace(row), "\n");  // no metrics: no blanks
    if (a.stale()) absl::StrAppend(&out, under_sensor, "STALE: ", a.stale_reason(), "\n");
    if (a.outdated()) {
      absl::StrAppend(&out, under_sensor, "OUTDATED: ", a.outdated_reason(), "\n");
    }
  }
  for (const v1::DamagedVersion& d : r.damaged_artifacts()) {
    // A damaged pixel table is mended by training the mapper again (the registry then writes the
    // table afresh); a damaged version file by restoring an intact version.
    const bool table = absl::StartsWith(d.error(), "pixel table: ");
    absl::StrAppendFormat(&out, "  %-*s %-*s %*s  DAMAGED: %s (%s)\n", kw, KindName(d.ref().kind()),
                          sw, sensor(d.ref()), cw, version(d.ref()), d.error(),
                          table ? "run TrainMapper again: roadcalib calibrate or batch"
                                : "restore an intact version");
  }
  return out;
}

int RunCli(int argc, char** argv, std::ostream& out, std::ostream& err) {
  if (argc < 2 || std::string(argv[1]) == "--help" || std::string(argv[1]) == "-h" ||
      std::string(argv[1]) == "help") {
    (argc < 2 ? err : out) << kTopUsage;
    return argc < 2 ? 2 : 0;
  }
  const std::string name = argv[1];
  const Command* cmd = nullptr;
  for (const Command& c : kCommands) {
    if (name == c.name) cmd = &c;
  }
  if (cmd == nullptr) {
    err << "roadcalib: unknown command '" << name << "'\n" << kTopUsage;
    return 2;
  }
  for (int i = 2; i < argc; ++i) {
    if (std::string(argv[i]) == "--help" || std::string(argv[i]) == "-h") {
      out << cmd->usage;
      return 0;
    }
  }
  // Every error line is "roadcalib COMMAND: CODE: message": the code tells a script (or a person)
  // a missing site from a missing step or a refused input without parsing the server's words.
  // calibrate's message quotes the failed step's answer after its name ("Georeference: ..."): the
  // code, the step's, is the line's.
  auto error_line = [&](const absl::Status& s) {
    return absl::StrCat("roadcalib ", name, ": ", absl::StatusCodeToString(s.code()), ": ",
                        s.message(), "\n");
  };
  absl::StatusOr<Flags> flags = ParseFlags(*cmd, argc, argv);
  if (!flags.ok()) {
    err << error_line(flags.status()) << cmd->usage;
    return 2;
  }
  if (auto it = flags->find("deadline_s"); it != flags->end()) {
    double seconds = 0;
    if (!absl::SimpleAtod(it->second, &seconds) || !(seconds > 0 && seconds <= 86400)) {
      err << error_line(absl::InvalidArgumentError(absl::StrCat(
                 "--deadline_s: '", it->second, "' is not a number of seconds in (0, 86400]")))
          << cmd->usage;
      return 2;
    }
  }
  // A flag's error (a message naming the flag, "--site is required") is a usage error: the
  // command's usage follows it, as for an unknown flag.
  auto fail = [&](const absl::Status& s, int code = 1) {
    err << error_line(s);
    if (code == 2 && absl::StartsWith(s.message(), "--")) err << cmd->usage;
    return code;
  };

  // The flags the usage names outside [ ] (but --server, which ROADCALIB_SERVER may give) are
  // checked here, before any connection is tried: a usage error is one at once.
  for (const std::string& required : RequiredFlags(*cmd)) {
    if (required == "server") continue;
    if (absl::StatusOr<std::string> v = Need(*flags, required); !v.ok()) return fail(v.status(), 2);
  }
  // What the flags alone decide, also before connecting.
  if (name == "prune") {
    if (absl::StatusOr<PruneFlags> pf = ParsePruneFlags(*flags); !pf.ok()) {
      return fail(pf.status(), 2);
    }
  }
  if (name == "delete" && flags->at("confirm") != flags->at("site")) {
    return fail(absl::InvalidArgumentError(absl::StrCat(
                    "--confirm: '", flags->at("confirm"), "' is not the --site '",
                    flags->at("site"), "' (give the site's id again to confirm its deletion)")),
                2);
  }
  if (name == "health" && flags->count("timeout_s")) {
    double t = 0;
    if (!absl::SimpleAtod(flags->at("timeout_s"), &t) || !(t > 0 && t <= 3600)) {
      return fail(absl::InvalidArgumentError(absl::StrCat("--timeout_s: '", flags->at("timeout_s"),
                                                          "' is not seconds in (0, 3600]")),
                  2);
    }
  }
  if (name == "versions" || name == "restore") {
    absl::StatusOr<v1::ArtifactKind> kind = KindFlag(*flags);
    if (!kind.ok()) return fail(kind.status(), 2);
    if (*kind != v1::ARTIFACT_KIND_SITE &&
        (!flags->count("sensor") || flags->at("sensor").empty())) {
      return fail(absl::InvalidArgumentError(absl::StrCat(
                      "--sensor is required for --kind ", absl::AsciiStrToLower(flags->at("kind")),
                      " (the camera's id, or for georeference and road_model the LiDAR's)")),
                  2);
    }
  }

  if (name == "compare") {
    absl::StatusOr<std::string> a = Need(*flags, "answers");
    absl::StatusOr<std::string> t = Need(*flags, "truth");
    if (!a.ok()) return fail(a.status(), 2);
    if (!t.ok()) return fail(t.status(), 2);
    absl::StatusOr<ErrorTable> table = CompareToTruth(*a, *t);
    if (!table.ok()) return fail(table.status());
    out << "horizontal error against ground truth (metres; range from the LiDAR)\n"
        << FormatErrorTable(*table);
    return 0;
  }

  if (name == "convert") {
    absl::StatusOr<std::string> from = Need(*flags, "from");
    absl::StatusOr<std::string> to = Need(*flags, "to");
    absl::StatusOr<std::string> in = Need(*flags, "in");
    absl::StatusOr<std::string> dir = Need(*flags, "out");
    for (const auto* s : {&from, &to, &in, &dir}) {
      if (!s->ok()) return fail(s->status(), 2);
    }
    absl::StatusOr<CalibFormat> ff = CalibFormatFromName(*from);
    absl::StatusOr<CalibFormat> tf = CalibFormatFromName(*to);
    if (!ff.ok()) return fail(ff.status(), 2);
    if (!tf.ok()) return fail(tf.status(), 2);
    absl::StatusOr<ImportOptions> io = ImportOptionsFrom(*flags);
    if (!io.ok()) return fail(io.status(), 2);
    absl::StatusOr<ExportOptions> eo = ExportOptionsFrom(*flags);
    if (!eo.ok()) return fail(eo.status(), 2);
    absl::StatusOr<CameraCalibration> cal = ImportCalibration(*ff, SplitPaths(*in), *io);
    if (!cal.ok()) return fail(cal.status());
    out << DescribeCalibration(*cal) << "\n";
    absl::StatusOr<std::vector<std::string>> files = ExportCalibration(*tf, *cal, *dir, *eo);
    if (!files.ok()) return fail(files.status());
    for (const std::string& f : *files) out << "wrote " << f << "\n";
    return 0;
  }

  if (name == "calibrate" || name == "batch") {
    CalibrateOptions opt;
    if (auto it = flags->find("mapper"); it != flags->end()) {
      const std::string& m = it->second;
      if (m == "raycast")
        opt.mapper = v1::MAPPER_METHOD_RAYCAST;
      else if (m == "random_forest" || m == "rf")
        opt.mapper = v1::MAPPER_METHOD_RANDOM_FOREST;
      else if (m == "decision_tree" || m == "dt")
        opt.mapper = v1::MAPPER_METHOD_DECISION_TREE;
      else
        return fail(absl::InvalidArgumentError("--mapper: raycast, random_forest or decision_tree"),
                    2);
    }
    if (auto it = flags->find("quadric_patches"); it != flags->end()) {
      if (!absl::SimpleAtob(it->second, &opt.quadric_patches)) {
        return fail(absl::InvalidArgumentError("--quadric_patches: true or false"), 2);
      }
    }
    if (auto it = flags->find("fit_sampling_seed"); it != flags->end()) {
      if (!absl::SimpleAtoi(it->second, &opt.fit_sampling_seed)) {
        return fail(absl::InvalidArgumentError("--fit_sampling_seed: a non-negative integer"), 2);
      }
    }
    if (auto it = flags->find("mode"); it != flags->end()) {
      if (it->second == "paper")
        opt.mode = v1::MODE_PAPER;
      else if (it->second == "best")
        opt.mode = v1::MODE_BEST;
      else
        return fail(absl::InvalidArgumentError("--mode: best or paper"), 2);
    }
    if (name == "batch") {
      absl::StatusOr<std::string> bundles = Need(*flags, "bundles");
      if (!bundles.ok()) return fail(bundles.status(), 2);
      BatchOptions bo;
      bo.server = ServerOf(*flags);
      ApplySecurity(*flags, &bo.client);
      bo.bundles = *bundles;
      bo.calibrate = opt;
      if (auto it = flags->find("parallel"); it != flags->end()) {
        if (!absl::SimpleAtoi(it->second, &bo.parallel)) {
          return fail(absl::InvalidArgumentError("--parallel: an integer"), 2);
        }
      }
      if (auto it = flags->find("deadline_s"); it != flags->end()) {
        bo.client.calibrate_deadline_s = std::atof(it->second.c_str());
      }
      if (auto it = flags->find("restart_wait_s"); it != flags->end()) {
        if (!absl::SimpleAtod(it->second, &bo.restart_wait_s) || !(bo.restart_wait_s >= 0) ||
            bo.restart_wait_s > 3600) {
          return fail(absl::InvalidArgumentError("--restart_wait_s: seconds in [0, 3600]"), 2);
        }
      }
      if (auto it = flags->find("keep_outdated"); it != flags->end()) {
        if (!absl::SimpleAtob(it->second, &bo.keep_outdated)) {
          return fail(absl::InvalidArgumentError("--keep_outdated: true or false"), 2);
        }
      }
      absl::StatusOr<std::vector<BatchSite>> sites = RunBatch(bo, err);
      if (!sites.ok()) {
        return fail(sites.status(), absl::IsInvalidArgument(sites.status()) ? 2 : 1);
      }
      out << FormatBatchTable(*sites);
      const std::string report =
          flags->count("report") ? flags->at("report") : std::string("batch-report.json");
      std::ofstream f(report, std::ios::binary);
      f << BatchReportJson(*sites);
      if (!f) return fail(absl::InternalError(absl::StrCat(report, ": cannot write")));
      out << "report: " << report << "\n";
      for (const BatchSite& s : *sites) {
        if (s.status == "failed") return 1;
      }
      return 0;
    }
    absl::StatusOr<std::string> dir = Need(*flags, "bundle");
    if (!dir.ok()) return fail(dir.status(), 2);
    absl::StatusOr<Bundle> bundle = ReadBundle(*dir);
    if (!bundle.ok()) return fail(bundle.status(), 2);
    absl::StatusOr<std::unique_ptr<Client>> client = ConnectFrom(*flags);
    if (!client.ok()) return fail(client.status());
    if (absl::Status s = CalibrateBundle(**client, *bundle, opt, out); !s.ok()) {
      return fail(s, s.GetPayload(kBundleRefusedPayload).has_value() ? 2 : 1);
    }
    return 0;
  }

  if (name == "locate") {
    absl::StatusOr<std::string> site = Need(*flags, "site");
    absl::StatusOr<std::string> camera = Need(*flags, "camera");
    absl::StatusOr<std::string> pixels = Need(*flags, "pixels");
    for (const auto* s : {&site, &camera, &pixels}) {
      if (!s->ok()) return fail(s->status(), 2);
    }
    int64_t batch_pixels = 10000;
    if (auto it = flags->find("batch_pixels"); it != flags->end()) {
      if (!absl::SimpleAtoi(it->second, &batch_pixels) || batch_pixels < 1) {
        return fail(absl::InvalidArgumentError("--batch_pixels: a positive integer"), 2);
      }
    }
    // The queries are read a batch at a time and each batch's rows written as it is answered:
    // millions of pixels need no more memory than a batch. A malformed row is found when its
    // batch is read: the call stops there (exit 2), as for a server's refusal of a batch.
    absl::StatusOr<QueryReader> queries = QueryReader::Open(*pixels);
    if (!queries.ok()) return fail(queries.status(), 2);
    absl::StatusOr<std::unique_ptr<Client>> client = ConnectFrom(*flags);
    if (!client.ok()) return fail(client.status());
    LocateOutput output(&out);
    std::string out_path;
    if (auto it = flags->find("out"); it != flags->end()) {
      out_path = it->second;
      if (out_path.empty()) return fail(absl::InvalidArgumentError("--out: an empty path"), 2);
      if (absl::Status s = output.Open(out_path); !s.ok()) return fail(s);
    }
    bool header_written = false;  // with the first answered batch: an error alone prints nothing
    int64_t located = 0, total = 0;
    bool bad_query = false;  // the queries' file, not the call, failed: a usage error (exit 2)
    std::string chunk;
    LocateAnswer answer;
    absl::Status s = LocatePixelsInBatches(
        **client, *site, *camera,
        [&](size_t max, std::vector<QueryPixel>* batch) {
          absl::Status read = queries->Next(max, batch);
          bad_query = !read.ok();
          total += batch->size();
          return read;
        },
        /*include_covariance=*/true, static_cast<size_t>(batch_pixels),
        [&](const std::vector<QueryPixel>& batch, const v1::PixelToWGS84Response& resp) {
          chunk.clear();
          if (!header_written) chunk = kLocateCsvHeader;
          header_written = true;
          for (int i = 0; i < resp.locations_size(); ++i) {
            AppendLocateCsvRow(batch[i], resp.locations(i), &chunk);
            located += resp.locations(i).status() == v1::LOCATION_STATUS_OK;
          }
          return output.Write(chunk);
        },
        &answer);
    if (s.ok() && !header_written) s = output.Write(kLocateCsvHeader);  // no pixels
    if (s.ok()) s = output.Finish();
    if (!s.ok()) return fail(s, bad_query ? 2 : 1);
    if (answer.mapper_stale) {
      err << absl::StrFormat(
          "warning: the mapper of site '%s' camera '%s' (v%d) is stale: an input it was built "
          "from has changed since; `roadcalib show --site %s` says which, run TrainMapper again "
          "(`roadcalib calibrate`)\n",
          *site, *camera, answer.mapper_version, *site);
    }
    if (!out_path.empty()) {
      err << absl::StrFormat("located %d of %d pixels -> %s\n", located, total, out_path);
    }
    return 0;
  }

  if (name == "health") {
    ClientOptions o;
    o.target = ServerOf(*flags);
    ApplySecurity(*flags, &o);
    if (auto it = flags->find("timeout_s"); it != flags->end()) {
      o.read_deadline_s = std::atof(it->second.c_str());
    }
    absl::StatusOr<std::unique_ptr<Client>> c = Client::Connect(o);
    if (!c.ok()) return fail(c.status());
    absl::StatusOr<bool> healthy =
        (*c)->Healthy(flags->count("service") ? flags->at("service") : std::string());
    if (!healthy.ok()) return fail(healthy.status());
    out << (*healthy ? "SERVING" : "NOT_SERVING") << "\n";
    return *healthy ? 0 : 1;
  }

  // import/export: the format, its options and (import) the files are read before connecting, so
  // that a bad file or flag is reported without a server.
  std::optional<CalibFormat> calib_format;
  std::optional<CameraCalibration> imported;
  ImportOptions import_options;
  ExportOptions export_options;
  if (name == "import" || name == "export") {
    absl::StatusOr<CalibFormat> fmt = CalibFormatFromName(flags->at("format"));
    if (!fmt.ok()) {
      return fail(absl::InvalidArgumentError(absl::StrCat("--format: ", fmt.status().message())),
                  2);
    }
    calib_format = *fmt;
    if (name == "import") {
      absl::StatusOr<ImportOptions> io = ImportOptionsFrom(*flags);
      if (!io.ok()) return fail(io.status(), 2);
      import_options = *std::move(io);
      absl::StatusOr<CameraCalibration> cal =
          ImportCalibration(*fmt, SplitPaths(flags->at("in")), import_options);
      if (!cal.ok()) return fail(cal.status());
      imported = *std::move(cal);
    } else {
      absl::StatusOr<ExportOptions> eo = ExportOptionsFrom(*flags);
      if (!eo.ok()) return fail(eo.status(), 2);
      export_options = *std::move(eo);
    }
  }

  absl::StatusOr<std::unique_ptr<Client>> client = ConnectFrom(*flags);
  if (!client.ok()) return fail(client.status());

  if (name == "import") {
    const std::string lidar = flags->count("lidar") ? flags->at("lidar") : "";
    if (absl::Status s =
            ImportToServer(**client, flags->at("site"), flags->at("camera"), lidar, *calib_format,
                           SplitPaths(flags->at("in")), *imported, import_options, out);
        !s.ok()) {
      return fail(s);
    }
    return 0;
  }
  if (name == "export") {
    absl::StatusOr<std::vector<std::string>> files =
        ExportFromServer(**client, flags->at("site"), flags->at("camera"), *calib_format,
                         flags->at("out"), export_options);
    if (!files.ok()) return fail(files.status());
    for (const std::string& f : *files) out << "wrote " << f << "\n";
    return 0;
  }

  if (name == "report") {
    SiteReportRequest req;
    absl::StatusOr<std::string> site = Need(*flags, "site");
    absl::StatusOr<std::string> dir = Need(*flags, "out");
    if (!site.ok()) return fail(site.status(), 2);
    if (!dir.ok()) return fail(dir.status(), 2);
    req.site_id = *site;
    req.out_dir = *dir;
    if (auto it = flags->find("camera"); it != flags->end()) req.camera_id = it->second;
    if (auto it = flags->find("bundle"); it != flags->end()) req.bundle_dir = it->second;
    if (auto it = flags->find("scan"); it != flags->end()) req.scan_path = it->second;
    if (auto it = flags->find("image"); it != flags->end()) req.image_path = it->second;
    if (auto it = flags->find("grid_px"); it != flags->end()) {
      if (!absl::SimpleAtoi(it->second, &req.grid_step_px)) {
        return fail(absl::InvalidArgumentError("--grid_px: an integer"), 2);
      }
    }
    if (auto it = flags->find("max_figure_px"); it != flags->end()) {
      if (!absl::SimpleAtoi(it->second, &req.options.max_figure_px)) {
        return fail(absl::InvalidArgumentError("--max_figure_px: an integer"), 2);
      }
    }
    absl::StatusOr<ReportSummary> report = ReportSite(**client, req);
    if (!report.ok()) return fail(report.status());
    for (const CameraReportSummary& c : report->cameras) {
      double sum = 0;
      int n = 0;
      for (const ConeResidual& k : c.cones) {
        if (k.projected && k.inlier) {
          sum += k.residual_px;
          ++n;
        }
      }
      out << absl::StrFormat(
          "camera %s: %d figures, %d scan points on the image, %d cones "
          "(inlier mean %.3f px), %d located grid pixels\n",
          c.camera_id, c.figures.size(), c.scan_points_drawn, c.cones.size(), n ? sum / n : 0.0,
          c.located_ok);
      for (const std::string& note : c.notes)
        err << "camera " << c.camera_id << ": " << note << "\n";
    }
    out << "report: " << report->html_path << "\n";
    return 0;
  }

  if (name == "sites") {
    v1::ListSitesRequest req;
    req.set_count_mappers(true);
    if (auto it = flags->find("page_size"); it != flags->end()) {
      uint32_t page_size = 0;
      if (!absl::SimpleAtoi(it->second, &page_size) || page_size < 1 || page_size > 1000) {
        return fail(absl::InvalidArgumentError("--page_size: an integer in 1..1000"), 2);
      }
      req.set_page_size(page_size);
    }
    bool header = false;  // after the first answer: a refused call prints the error alone
    do {
      absl::StatusOr<v1::ListSitesResponse> r = (*client)->ListSites(req);
      if (!r.ok()) return fail(r.status());
      if (!header) {
        out << absl::StrFormat("%-32s %7s %6s %7s  %s\n", "site", "cameras", "lidars", "mapped",
                               "name");
        header = true;
      }
      for (const v1::SiteSummary& s : r->sites()) {
        // "mapped": cameras with a mapper; fewer than cameras after a first calibration that
        // stopped part way.
        out << absl::StrFormat("%-32s %7u %6u %7s  %s\n", s.site_id(), s.cameras(), s.lidars(),
                               !s.error().empty() ? "-"
                               : s.has_cameras_with_mapper()
                                   ? absl::StrCat(s.cameras_with_mapper(), "/", s.cameras())
                                   : "?",
                               s.error().empty() ? s.name() : "unreadable: " + s.error());
      }
      req.set_page_token(r->next_page_token());
    } while (!req.page_token().empty());
    return 0;
  }

  if (name == "delete") {
    absl::StatusOr<std::string> site = Need(*flags, "site");
    absl::StatusOr<std::string> confirm = Need(*flags, "confirm");
    if (!site.ok()) return fail(site.status(), 2);
    if (!confirm.ok()) return fail(confirm.status(), 2);
    v1::DeleteSiteRequest req;
    req.set_site_id(*site);
    req.set_confirm_site_id(*confirm);
    absl::StatusOr<v1::DeleteSiteResponse> r = (*client)->DeleteSite(req);
    if (!r.ok()) return fail(r.status());
    out << "deleted site " << *site << ": its history is in the registry's trash/"
        << r->trash_name() << "\n";
    return 0;
  }

  if (name == "trash") {
    absl::StatusOr<v1::ListTrashResponse> r = (*client)->ListTrash(v1::ListTrashRequest());
    if (!r.ok()) return fail(r.status());
    out << absl::StrFormat("%-64s %-24s %-20s %10s\n", "trash entry", "site", "deleted (UTC)",
                           "size");
    for (const v1::TrashEntry& e : r->entries()) {
      out << absl::StrFormat(
          "%-64s %-24s %-20s %7.1f MB\n", e.trash_name(), e.site_id(),
          absl::FormatTime("%Y-%m-%d %H:%M:%S", absl::FromUnixSeconds(e.deleted_at().seconds()),
                           absl::UTCTimeZone()),
          e.bytes() / 1e6);
    }
    return 0;
  }

  if (name == "undelete") {
    absl::StatusOr<std::string> trash_name = Need(*flags, "trash_name");
    if (!trash_name.ok()) return fail(trash_name.status(), 2);
    v1::UndeleteSiteRequest req;
    req.set_trash_name(*trash_name);
    absl::StatusOr<v1::UndeleteSiteResponse> r = (*client)->UndeleteSite(req);
    if (!r.ok()) return fail(r.status());
    out << "site " << r->site_id() << " is back from trash/" << *trash_name << "\n";
    return 0;
  }

  if (name == "prune") {
    absl::StatusOr<PruneFlags> pf = ParsePruneFlags(*flags);
    if (!pf.ok()) return fail(pf.status(), 2);  // checked before connecting: cannot fail here
    const std::optional<uint32_t> keep_versions = pf->keep_versions;
    const bool dry_run = pf->dry_run;
    const std::optional<double> trash_days = pf->trash_days;
    auto mb = [](uint64_t bytes) { return absl::StrFormat("%.1f MB", bytes / 1e6); };
    const char* verb = dry_run ? "would remove" : "removed";
    int failed = 0;
    if (keep_versions) {
      std::vector<std::string> sites;
      if (auto it = flags->find("site"); it != flags->end()) {
        sites.push_back(it->second);
      } else {
        v1::ListSitesRequest ls;
        ls.set_page_size(1000);
        do {
          absl::StatusOr<v1::ListSitesResponse> r = (*client)->ListSites(ls);
          if (!r.ok()) {
            // The trash below is purged all the same.
            err << error_line(server::WithMessage(
                r.status(), absl::StrCat("listing the sites: ", r.status().message())));
            ++failed;
            break;
          }
          for (const v1::SiteSummary& s : r->sites()) sites.push_back(s.site_id());
          ls.set_page_token(r->next_page_token());
        } while (!ls.page_token().empty());
      }
      bool header = false;  // after the first answer: a refused call prints the error alone
      uint64_t versions = 0, tables = 0, freed = 0, pruned = 0;
      for (const std::string& site : sites) {
        v1::PruneSiteRequest req;
        req.set_site_id(site);
        req.set_keep_versions(*keep_versions);
        req.set_dry_run(dry_run);
        absl::StatusOr<v1::PruneSiteResponse> r = (*client)->PruneSite(req);
        if (!r.ok()) {
          ++failed;
          err << error_line(
              server::WithMessage(r.status(), absl::StrCat(site, ": ", r.status().message())));
          continue;
        }
        if (!header) {
          out << absl::StrFormat("%-32s %9s %6s %7s %10s\n", "site", "versions", "kept", "tables",
                                 "freed");
          header = true;
        }
        out << absl::StrFormat("%-32s %9d %6d %7d %10s\n", site, r->removed_versions_size(),
                               r->kept_versions(), r->removed_blob_sha256_size(),
                               mb(r->freed_bytes()));
        if (dry_run) {
          for (const v1::ArtifactRef& ref : r->removed_versions()) {
            out << absl::StrFormat("  would remove %s%s v%d\n", KindName(ref.kind()),
                                   ref.sensor_id().empty() ? "" : " of " + ref.sensor_id(),
                                   ref.version());
          }
          for (const std::string& sha : r->removed_blob_sha256()) {
            out << "  would remove pixel table " << sha << "\n";
          }
        }
        if (!r->blobs_kept_reason().empty()) {
          out << "  " << site << ": " << r->blobs_kept_reason() << "\n";
        }
        versions += r->removed_versions_size();
        tables += r->removed_blob_sha256_size();
        freed += r->freed_bytes();
        ++pruned;
      }
      out << absl::StrFormat("%s %d versions and %d pixel tables of %d sites: %s\n", verb, versions,
                             tables, pruned, mb(freed));
    }
    if (trash_days) {
      v1::PurgeTrashRequest req;
      req.set_min_age_days(*trash_days);
      req.set_dry_run(dry_run);
      absl::StatusOr<v1::PurgeTrashResponse> r = (*client)->PurgeTrash(req);
      if (!r.ok()) {
        err << error_line(
            server::WithMessage(r.status(), absl::StrCat("trash: ", r.status().message())));
        return 1;
      }
      for (const v1::TrashEntry& e : r->removed()) {
        out << absl::StrFormat("trash: %s %s (%s)\n", verb, e.trash_name(), mb(e.bytes()));
      }
      for (const std::string& e : r->errors()) {
        err << error_line(absl::InternalError(absl::StrCat("trash: ", e)));
        ++failed;
      }
      out << absl::StrFormat(
          "trash: %s %d deleted sites, %s; kept %d deleted less than %g days ago\n", verb,
          r->removed_size(), mb(r->freed_bytes()), r->kept_size(), *trash_days);
    }
    return failed == 0 ? 0 : 1;
  }

  if (name == "versions" || name == "restore") {
    absl::StatusOr<std::string> site = Need(*flags, "site");
    absl::StatusOr<std::string> kind_name = Need(*flags, "kind");
    if (!site.ok()) return fail(site.status(), 2);
    if (!kind_name.ok()) return fail(kind_name.status(), 2);
    absl::StatusOr<v1::ArtifactKind> parsed = KindFlag(*flags);  // checked before connecting
    if (!parsed.ok()) return fail(parsed.status(), 2);
    const v1::ArtifactKind kind = *parsed;
    const std::string sensor = flags->count("sensor") ? flags->at("sensor") : "";
    if (name == "restore") {
      absl::StatusOr<std::string> version = Need(*flags, "version");
      if (!version.ok()) return fail(version.status(), 2);
      v1::RestoreVersionRequest req;
      uint64_t n = 0;
      if (!absl::SimpleAtoi(*version, &n) || n == 0) {
        return fail(absl::InvalidArgumentError("--version: a version number (1, 2, ...)"), 2);
      }
      req.set_site_id(*site);
      req.set_kind(kind);
      req.set_sensor_id(sensor);
      req.set_version(n);
      absl::StatusOr<v1::RestoreVersionResponse> r = (*client)->RestoreVersion(req);
      if (!r.ok()) return fail(r.status());
      out << absl::StrFormat("restored %s%s of site %s: v%d is current again, as v%d\n", *kind_name,
                             sensor.empty() ? "" : " of '" + sensor + "'", *site, n,
                             r->metadata().ref().version());
      return 0;
    }
    v1::ListVersionsRequest req;
    req.set_site_id(*site);
    req.set_kind(kind);
    req.set_sensor_id(sensor);
    bool header = false;
    do {
      absl::StatusOr<v1::ListVersionsResponse> r = (*client)->ListVersions(req);
      if (!r.ok()) return fail(r.status());
      if (!header) {
        out << absl::StrFormat("%-8s %-24s %-20s %-16s %s\n", "version", "created (UTC)",
                               "algorithm", "content", "note");
        header = true;
      }
      for (const v1::ArtifactMetadata& m : r->versions()) {
        const absl::Time t = absl::FromUnixSeconds(m.created_at().seconds());
        out << absl::StrFormat("%-8s %-24s %-20s %-16s %s\n", absl::StrCat("v", m.ref().version()),
                               absl::FormatTime("%Y-%m-%d %H:%M:%S", t, absl::UTCTimeZone()),
                               m.algorithm().empty() ? "-" : m.algorithm(),
                               m.ref().content_sha256().substr(0, 16),
                               m.restored_from_version() != 0
                                   ? absl::StrCat("restored from v", m.restored_from_version())
                                   : "");
      }
      for (const v1::DamagedVersion& d : r->damaged_versions()) {
        out << absl::StrFormat("%-8s DAMAGED: %s\n", absl::StrCat("v", d.ref().version()),
                               d.error());
      }
      req.set_page_token(r->next_page_token());
    } while (!req.page_token().empty());
    return 0;
  }

  if (name == "show") {
    absl::StatusOr<std::string> site = Need(*flags, "site");
    if (!site.ok()) return fail(site.status(), 2);
    v1::GetSiteRequest req;
    req.set_site_id(*site);
    // Without it a flipped byte in a pixel table goes unseen until a locate maps the table.
    req.set_verify_pixel_tables(true);
    absl::StatusOr<v1::GetSiteResponse> r = (*client)->GetSite(req);
    if (!r.ok()) return fail(r.status());
    out << FormatSite(*r);
    // A damaged artifact is a site that does not serve as it should: exit 1, like an error.
    return r->damaged_artifacts_size() > 0 ? 1 : 0;
  }
  return fail(absl::InternalError("unhandled command"), 2);
}

}  // namespace roadcalib::client
