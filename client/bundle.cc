#include "client/bundle.h"

#include <sys/stat.h>
#include <yaml-cpp/yaml.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <optional>
#include <regex>
#include <set>
#include <sstream>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_replace.h"
#include "absl/strings/strip.h"
#include "client/csv.h"
#include "core/calib_io.h"
#include "core/camera.h"
#include "core/extrinsics.h"
#include "core/georeference.h"
#include "core/intrinsics.h"
#include "core/pointcloud_io.h"
#include "server/convert.h"

namespace roadcalib::client {
namespace {

namespace fs = std::filesystem;

bool IsFile(const std::string& p) {
  std::error_code ec;
  return fs::is_regular_file(p, ec);
}

absl::StatusOr<std::string> Slurp(const std::string& path) {
  if (absl::Status s = CheckReadableFile(path); !s.ok()) return s;
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::PermissionDeniedError(absl::StrCat(path, ": cannot be opened for reading"));
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

absl::StatusOr<YAML::Node> LoadYaml(const std::string& path) {
  if (absl::Status s = CheckReadableFile(path); !s.ok()) return s;
  try {
    return YAML::LoadFile(path);
  } catch (const YAML::ParserException& e) {
    // A file that does not parse is damaged, as a PCD row that is not numbers (README's codes).
    return absl::DataLossError(absl::StrCat(path, ": not valid YAML: ", e.what()));
  } catch (const YAML::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", e.what()));
  }
}

// A key the format does not have is refused, not ignored: a misspelt one (`orign:`) would
// otherwise silently take the default (the control points' centroid as the origin). So is a key
// given twice.
absl::Status OnlyKnownKeys(const YAML::Node& map, std::initializer_list<const char*> known,
                           const std::string& where) {
  if (!map.IsMap()) return absl::OkStatus();
  std::set<std::string> seen;
  for (const auto& entry : map) {
    const std::string key = entry.first.as<std::string>();
    // yaml-cpp keeps both of a repeated key and answers a lookup with one: the other, perhaps
    // the one meant (a second `cameras:` list), would be dropped unseen.
    if (!seen.insert(key).second) {
      return absl::InvalidArgumentError(
          absl::StrCat(where, ": key '", key.substr(0, 40), "' is given twice"));
    }
    if (std::find_if(known.begin(), known.end(), [&](const char* k) { return key == k; }) ==
        known.end()) {
      return absl::InvalidArgumentError(
          absl::StrCat(where, ": unknown key '", key.substr(0, 40),
                       "' (the format's keys here: ", absl::StrJoin(known, ", "), ")"));
    }
  }
  return absl::OkStatus();
}

template <typename T>
absl::StatusOr<T> YamlGet(const YAML::Node& node, const std::string& key, const std::string& path) {
  try {
    if (!node[key])
      return absl::InvalidArgumentError(absl::StrCat(path, ": missing key '", key, "'"));
    // yaml-cpp reads a blank value (`site_id:`) or `~` as the string "null".
    if (node[key].IsNull()) {
      return absl::InvalidArgumentError(absl::StrCat(
          path, ": key '", key, "' has no value (blank, ~ or null; for the text null, quote it)"));
    }
    return node[key].as<T>();
  } catch (const YAML::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": key '", key, "': ", e.what()));
  }
}

// " (cameras/ holds: cam-north, cam-south)": for a NOT_FOUND of a folder site.yaml names, what
// is there instead (most often a typo on one side).
std::string Holding(const fs::path& parent) {
  std::vector<std::string> names;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(parent, ec)) {
    const std::string name = e.path().filename().string();
    if (!absl::StartsWith(name, ".")) names.push_back(name);
  }
  if (names.empty()) return "";
  std::sort(names.begin(), names.end());
  if (names.size() > 8) names.resize(8), names.push_back("...");
  return absl::StrCat(" (", parent.filename().string(), "/ holds: ", absl::StrJoin(names, ", "),
                      ")");
}

// board.yaml's optional model keys, beyond the format's two (this reader's extension, for lenses
// that the default 5 free terms do not suit): `distortion_coeffs` (4, 5, 8, 12 or 14),
// `opencv_flags` (OpenCV's cv::CALIB_* names, `[CALIB_FIX_K3, CALIB_ZERO_TANGENT_DIST]`, or their
// OR as an integer, as OpenCV's calibration sample writes it) and `fixed_aspect_ratio` (with
// CALIB_FIX_ASPECT_RATIO). Checked here, so that a bundle's mistake names its file and key.
absl::Status ReadBoardOptions(const YAML::Node& board, const std::string& path,
                              v1::IntrinsicsOptions* out) {
  IntrinsicsOptions checked;
  try {
    if (const YAML::Node n = board["distortion_coeffs"]) {
      checked.num_distortion_coeffs = n.as<int>();
      out->set_num_distortion_coeffs(
          static_cast<uint32_t>(std::max(0, checked.num_distortion_coeffs)));
    }
    if (const YAML::Node n = board["opencv_flags"]) {
      // A name or an integer, alone or in a list.
      std::vector<std::string> items;
      if (n.IsSequence()) {
        for (const YAML::Node& e : n) items.push_back(e.as<std::string>());
      } else if (n.IsScalar()) {
        items.push_back(n.as<std::string>());
      } else {
        return absl::InvalidArgumentError(
            absl::StrCat(path, ": key 'opencv_flags': a list of cv::CALIB_* names or an integer"));
      }
      int flags = 0;
      for (const std::string& item : items) {
        int value = 0;
        if (!absl::SimpleAtoi(item, &value)) {
          absl::StatusOr<int> f = CalibFlagByName(item);
          if (!f.ok()) {
            return absl::InvalidArgumentError(
                absl::StrCat(path, ": key 'opencv_flags': ", f.status().message()));
          }
          value = *f;
        }
        flags |= value;
      }
      checked.opencv_flags = flags;
      out->set_opencv_flags(flags);
    }
    if (const YAML::Node n = board["fixed_aspect_ratio"]) {
      checked.fixed_aspect_ratio = n.as<double>();
      out->set_fixed_aspect_ratio(checked.fixed_aspect_ratio);
    }
  } catch (const YAML::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", e.what()));
  }
  if (absl::Status st = ValidateIntrinsicsOptions(checked); !st.ok()) {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": ",
        absl::StrReplaceAll(st.message(), {{"options.num_distortion_coeffs", "distortion_coeffs"},
                                           {"num_distortion_coeffs", "distortion_coeffs"},
                                           {"options.", ""}})));
  }
  return absl::OkStatus();
}

// `warnings`: what the folder holds that is not read (images beside corners.yaml).
absl::StatusOr<v1::CalibrateIntrinsicsRequest> ReadCheckerboard(
    const std::string& dir, const std::string& rel, std::vector<std::string>* warnings) {
  const std::string board_path = dir + "/board.yaml";
  absl::StatusOr<YAML::Node> board = LoadYaml(board_path);
  if (!board.ok()) return board.status();
  v1::CalibrateIntrinsicsRequest req;
  try {
    if (absl::Status st = OnlyKnownKeys(*board,
                                        {"inner_corners", "square_size_m", "distortion_coeffs",
                                         "opencv_flags", "fixed_aspect_ratio"},
                                        board_path);
        !st.ok()) {
      return st;
    }
    const YAML::Node corners = (*board)["inner_corners"];
    if (!corners || !corners.IsSequence() || corners.size() != 2) {
      return absl::InvalidArgumentError(
          absl::StrCat(board_path, ": inner_corners must be [cols, rows]"));
    }
    req.mutable_board()->set_inner_corners_cols(corners[0].as<uint32_t>());
    req.mutable_board()->set_inner_corners_rows(corners[1].as<uint32_t>());
  } catch (const YAML::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat(board_path, ": inner_corners: ", e.what()));
  }
  absl::StatusOr<double> square = YamlGet<double>(*board, "square_size_m", board_path);
  if (!square.ok()) return square.status();
  req.mutable_board()->set_square_size_m(*square);
  if (absl::Status st = ReadBoardOptions(*board, board_path, req.mutable_options()); !st.ok()) {
    return st;
  }

  const std::string corners_path = dir + "/corners.yaml";
  std::vector<std::string> images;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(dir, ec)) {
    const std::string ext = absl::AsciiStrToLower(e.path().extension().string());
    if (e.is_regular_file() && (ext == ".png" || ext == ".jpg" || ext == ".jpeg")) {
      images.push_back(e.path().string());
    }
  }
  std::sort(images.begin(), images.end());
  if (IsFile(corners_path) && !images.empty()) {
    // OpenCV's calibration sample writes its corners beside the images it read: a common layout,
    // so the corners are read (as before) and the images said not to be.
    warnings->push_back(absl::StrCat(rel, ": both corners.yaml and ", images.size(),
                                     " image(s); the format takes one of them: corners.yaml is "
                                     "read, the images are not"));
  }
  if (IsFile(corners_path)) {
    absl::StatusOr<CornerFile> cf = ReadCornersYaml(corners_path);
    if (!cf.ok()) return cf.status();
    v1::CornerSet* set = req.mutable_corners();
    set->set_image_width_px(static_cast<uint32_t>(cf->image_width_px));
    set->set_image_height_px(static_cast<uint32_t>(cf->image_height_px));
    for (const CornerView& v : cf->views) {
      v1::CornerView* o = set->add_views();
      o->set_name(v.name);
      for (const Eigen::Vector2f& p : v.corners_px) {
        o->add_corners_uv_px(p.x());
        o->add_corners_uv_px(p.y());
      }
    }
    return req;
  }
  if (images.empty()) {
    return absl::NotFoundError(
        absl::StrCat(dir, ": neither corners.yaml nor *.png/*.jpg checkerboard images"));
  }
  for (const std::string& p : images) {
    absl::StatusOr<std::string> data = Slurp(p);
    if (!data.ok()) return data.status();
    v1::EncodedImage* im = req.mutable_images()->add_images();
    im->set_name(fs::path(p).filename().string());
    im->set_data(std::move(*data));
  }
  return req;
}

// A row's id: the format gives every row one, and a blank id would be replaced by the row's
// index further on (which may repeat another row's real id).
absl::StatusOr<std::string> RowId(absl::StatusOr<std::string> id, const std::string& file,
                                  int line) {
  if (id.ok() && id->empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat(file, ":", line, ": column 'id' is empty (every row needs its own id)"));
  }
  return id;
}

absl::StatusOr<std::vector<v1::Correspondence>> ReadCones(const std::string& path) {
  absl::StatusOr<CsvTable> t = CsvTable::Read(path);
  if (!t.ok()) return t.status();
  if (absl::Status s = t->Require({"id", "x", "y", "z", "u", "v"}); !s.ok()) return s;
  std::vector<v1::Correspondence> out;
  for (size_t r = 0; r < t->rows(); ++r) {
    v1::Correspondence c;
    absl::StatusOr<std::string> id = RowId(t->Str(r, "id"), t->name(), t->Line(r));
    if (!id.ok()) return id.status();
    c.set_id(*id);
    absl::StatusOr<std::vector<double>> nums = t->Nums(r, {"x", "y", "z", "u", "v"});
    if (!nums.ok()) return nums.status();
    const std::vector<double>& vals = *nums;
    c.mutable_point_lidar()->set_x_m(vals[0]);
    c.mutable_point_lidar()->set_y_m(vals[1]);
    c.mutable_point_lidar()->set_z_m(vals[2]);
    c.set_u_px(vals[3]);
    c.set_v_px(vals[4]);
    out.push_back(std::move(c));
  }
  return out;
}

absl::StatusOr<std::vector<v1::ControlPoint>> ReadControlPoints(const std::string& path) {
  absl::StatusOr<CsvTable> t = CsvTable::Read(path);
  if (!t.ok()) return t.status();
  if (absl::Status s = t->Require({"id", "x", "y", "z", "lat", "lon", "alt"}); !s.ok()) return s;
  std::vector<v1::ControlPoint> out;
  for (size_t r = 0; r < t->rows(); ++r) {
    v1::ControlPoint c;
    absl::StatusOr<std::string> id = RowId(t->Str(r, "id"), t->name(), t->Line(r));
    if (!id.ok()) return id.status();
    c.set_id(*id);
    absl::StatusOr<std::vector<double>> nums = t->Nums(r, {"x", "y", "z", "lat", "lon", "alt"});
    if (!nums.ok()) return nums.status();
    const std::vector<double>& vals = *nums;
    c.mutable_point_lidar()->set_x_m(vals[0]);
    c.mutable_point_lidar()->set_y_m(vals[1]);
    c.mutable_point_lidar()->set_z_m(vals[2]);
    c.mutable_wgs84()->set_lat_deg(vals[3]);
    c.mutable_wgs84()->set_lon_deg(vals[4]);
    c.mutable_wgs84()->set_alt_m(vals[5]);
    if (t->Has("sigma_h")) {
      absl::StatusOr<double> v = t->Num(r, "sigma_h");
      if (!v.ok()) return v.status();
      c.set_sigma_h_m(*v);
    }
    if (t->Has("sigma_v")) {
      absl::StatusOr<double> v = t->Num(r, "sigma_v");
      if (!v.ok()) return v.status();
      c.set_sigma_v_m(*v);
    }
    out.push_back(std::move(c));
  }
  return out;
}

// Ids become path components of the bundle: the spec's pattern keeps them inside it.
absl::Status CheckId(const std::string& id, const std::string& where) {
  static const std::regex kId("[a-z0-9][a-z0-9_-]{0,62}");
  if (!std::regex_match(id, kId)) {
    return absl::InvalidArgumentError(
        absl::StrCat(where, ": '", id, "' is not a valid id ([a-z0-9][a-z0-9_-]{0,62})"));
  }
  return absl::OkStatus();
}

}  // namespace

absl::StatusOr<QueryReader> QueryReader::Open(const std::string& path) {
  absl::StatusOr<CsvReader> csv = CsvReader::Open(path);
  if (!csv.ok()) return csv.status();
  if (absl::Status s = csv->Require({"id", "u", "v"}); !s.ok()) return s;
  return QueryReader(*std::move(csv));
}

absl::Status QueryReader::Next(size_t max_rows, std::vector<QueryPixel>* out) {
  out->clear();
  while (out->size() < max_rows) {
    absl::StatusOr<bool> more = csv_.Next();
    if (!more.ok()) return more.status();
    if (!*more) break;
    absl::StatusOr<std::string> id = csv_.Str("id");
    absl::StatusOr<double> u = csv_.Num("u");
    absl::StatusOr<double> v = csv_.Num("v");
    if (!id.ok()) return id.status();
    if (!u.ok()) return u.status();
    if (!v.ok()) return v.status();
    if (!std::isfinite(*u) || !std::isfinite(*v)) {
      return absl::InvalidArgumentError(
          absl::StrCat(csv_.name(), ":", csv_.line(), " (id ", *id, "): u/v not finite"));
    }
    out->push_back({*std::move(id), *u, *v});
  }
  return absl::OkStatus();
}

absl::StatusOr<std::vector<QueryPixel>> ReadQueries(const std::string& path) {
  absl::StatusOr<QueryReader> reader = QueryReader::Open(path);
  if (!reader.ok()) return reader.status();
  std::vector<QueryPixel> out;
  if (absl::Status s = reader->Next(std::numeric_limits<size_t>::max(), &out); !s.ok()) return s;
  return out;
}

// NOT_FOUND unless `dir` is a directory (a link to one included), naming a dangling link's target.
absl::Status CheckBundleDirectory(const std::string& dir) {
  std::error_code ec;
  if (fs::is_directory(dir, ec)) return absl::OkStatus();
  if (fs::is_symlink(dir, ec)) {
    return absl::NotFoundError(absl::StrCat(
        dir, ": a link to '", fs::read_symlink(dir, ec).string(), "', which is not a directory"));
  }
  if (fs::exists(dir, ec)) {
    return absl::InvalidArgumentError(absl::StrCat(dir, ": not a directory (a bundle is one)"));
  }
  return absl::NotFoundError(absl::StrCat(dir, ": no such bundle directory"));
}

absl::StatusOr<std::string> ReadBundleSiteId(const std::string& dir) {
  if (absl::Status s = CheckBundleDirectory(dir); !s.ok()) return s;
  const std::string site_path = dir + "/site.yaml";
  absl::StatusOr<YAML::Node> site = LoadYaml(site_path);
  if (!site.ok()) return site.status();
  return YamlGet<std::string>(*site, "site_id", site_path);
}

absl::StatusOr<Bundle> ReadBundle(const std::string& dir) {
  Bundle b;
  b.dir = dir;
  if (absl::Status s = CheckBundleDirectory(dir); !s.ok()) return s;
  const std::string site_path = dir + "/site.yaml";
  absl::StatusOr<YAML::Node> site = LoadYaml(site_path);
  if (!site.ok()) return site.status();
  absl::StatusOr<int> format = YamlGet<int>(*site, "format", site_path);
  if (!format.ok()) return format.status();
  if (*format != 1) {
    return absl::InvalidArgumentError(
        absl::StrCat(site_path, ": format ", *format, " is not supported (this client reads 1)"));
  }
  absl::StatusOr<std::string> site_id = YamlGet<std::string>(*site, "site_id", site_path);
  if (!site_id.ok()) return site_id.status();
  if (absl::Status st = CheckId(*site_id, site_path + ": site_id"); !st.ok()) return st;
  b.site.set_site_id(*site_id);
  try {
    if (absl::Status st = OnlyKnownKeys(
            *site, {"format", "site_id", "name", "origin", "cameras", "lidars"}, site_path);
        !st.ok()) {
      return st;
    }
    // Optional: blank (or ~) is no name, not the name "null".
    if (const YAML::Node n = (*site)["name"]; n && !n.IsNull())
      b.site.set_name(n.as<std::string>());
    if (const YAML::Node o = (*site)["origin"]) {
      // {lat, lon, h}: degrees, and the ellipsoidal height in metres, all three.
      const std::string where = site_path + ": origin";
      if (!o.IsMap()) return absl::InvalidArgumentError(where + ": must be {lat: , lon: , h: }");
      if (absl::Status st = OnlyKnownKeys(o, {"lat", "lon", "h"}, where); !st.ok()) return st;
      absl::StatusOr<double> lat = YamlGet<double>(o, "lat", where);
      absl::StatusOr<double> lon = YamlGet<double>(o, "lon", where);
      absl::StatusOr<double> h = YamlGet<double>(o, "h", where);
      for (const absl::StatusOr<double>* v : {&lat, &lon, &h}) {
        if (!v->ok()) return v->status();
      }
      // Here, not later against the control points that would be blamed for it.
      if (!(std::abs(*lat) <= 90) || !(std::abs(*lon) <= 180) || !std::isfinite(*h)) {
        return absl::InvalidArgumentError(absl::StrFormat(
            "%s: {lat: %g, lon: %g, h: %g}: lat must be in [-90, 90], lon in [-180, 180] "
            "(degrees) and h finite (metres)",
            where, *lat, *lon, *h));
      }
      b.site.mutable_origin()->set_lat_deg(*lat);
      b.site.mutable_origin()->set_lon_deg(*lon);
      b.site.mutable_origin()->set_alt_m(*h);
    }
    const YAML::Node lidars = (*site)["lidars"];
    if (!lidars || !lidars.IsSequence() || lidars.size() == 0) {
      return absl::InvalidArgumentError(absl::StrCat(site_path, ": 'lidars' must list >= 1"));
    }
    for (size_t i = 0; i < lidars.size(); ++i) {
      const std::string where = absl::StrCat(site_path, ": lidars[", i, "].id");
      if (absl::Status st =
              OnlyKnownKeys(lidars[i], {"id"}, absl::StrCat(site_path, ": lidars[", i, "]"));
          !st.ok()) {
        return st;
      }
      absl::StatusOr<std::string> lidar_id =
          YamlGet<std::string>(lidars[i], "id", absl::StrCat(site_path, ": lidars[", i, "]"));
      if (!lidar_id.ok()) return lidar_id.status();
      const std::string id = *lidar_id;
      if (absl::Status st = CheckId(id, where); !st.ok()) return st;
      for (int j = 0; j < b.site.lidars_size(); ++j) {
        if (b.site.lidars(j).id() == id) {
          return absl::InvalidArgumentError(
              absl::StrCat(where, ": '", id, "' repeats lidars[", j, "]"));
        }
      }
      b.site.add_lidars()->set_id(id);
    }
    const YAML::Node cameras = (*site)["cameras"];
    if (!cameras || !cameras.IsSequence() || cameras.size() == 0) {
      return absl::InvalidArgumentError(absl::StrCat(site_path, ": 'cameras' must list >= 1"));
    }
    for (size_t i = 0; i < cameras.size(); ++i) {
      const std::string where = absl::StrCat(site_path, ": cameras[", i, "]");
      if (absl::Status st = OnlyKnownKeys(cameras[i], {"id", "lidar"}, where); !st.ok()) return st;
      absl::StatusOr<std::string> camera_id = YamlGet<std::string>(cameras[i], "id", where);
      if (!camera_id.ok()) return camera_id.status();
      absl::StatusOr<std::string> camera_lidar = YamlGet<std::string>(cameras[i], "lidar", where);
      if (!camera_lidar.ok()) return camera_lidar.status();
      const std::string id = *camera_id, lidar = *camera_lidar;
      if (absl::Status st = CheckId(id, where + ".id"); !st.ok()) return st;
      for (int j = 0; j < b.site.cameras_size(); ++j) {
        if (b.site.cameras(j).id() == id) {
          return absl::InvalidArgumentError(
              absl::StrCat(where, ".id: '", id, "' repeats cameras[", j, "]"));
        }
      }
      bool known = false;
      for (const v1::LidarConfig& l : b.site.lidars()) known |= l.id() == lidar;
      if (!known) {
        return absl::InvalidArgumentError(
            absl::StrCat(where, ".lidar: '", lidar, "' is not one of the lidars listed"));
      }
      v1::CameraConfig* cc = b.site.add_cameras();
      cc->set_id(id);
      cc->set_lidar_id(lidar);
    }
  } catch (const YAML::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat(site_path, ": ", e.what()));
  }

  for (const v1::LidarConfig& l : b.site.lidars()) {
    BundleLidar lidar;
    lidar.id = l.id();
    const std::string base = absl::StrCat(dir, "/lidars/", l.id());
    if (IsFile(base + "/road.pcd") && IsFile(base + "/road.xyzi")) {
      b.warnings.push_back(absl::StrCat("lidars/", l.id(),
                                        ": both road.pcd and road.xyzi; the format takes one of "
                                        "them: road.pcd is read, road.xyzi is not"));
    }
    if (IsFile(base + "/road.pcd")) {
      lidar.cloud_path = base + "/road.pcd";
    } else if (IsFile(base + "/road.xyzi")) {
      lidar.cloud_path = base + "/road.xyzi";
    } else {
      return absl::NotFoundError(
          absl::StrCat(base, "/road.pcd: no such file (nor road.xyzi)",
                       fs::is_directory(base) ? "" : Holding(fs::path(dir) / "lidars")));
    }
    absl::StatusOr<std::vector<v1::ControlPoint>> cps =
        ReadControlPoints(base + "/control_points.csv");
    if (!cps.ok()) return cps.status();
    lidar.control_points = std::move(*cps);
    b.lidars.push_back(std::move(lidar));
  }
  // The format's default origin is the centroid of the control points: of the site's, not of each
  // LiDAR's (which the service would take per georeference), so that several LiDARs' T_enu_lidar
  // share one ENU frame. Points that do not read are left for the bundle's check to name.
  if (!b.site.has_origin() && b.lidars.size() > 1) {
    std::vector<ControlPoint> all;  // each LiDAR's ids are its own: converted here, unchecked
    bool readable = true;
    for (const BundleLidar& l : b.lidars) {
      for (const v1::ControlPoint& cp : l.control_points) {
        ControlPoint p;
        p.wgs84 = {cp.wgs84().lat_deg(), cp.wgs84().lon_deg(), cp.wgs84().alt_m()};
        readable = readable && std::abs(p.wgs84.lat_deg) <= 90 &&
                   std::abs(p.wgs84.lon_deg) <= 180 && std::isfinite(p.wgs84.alt_m);
        all.push_back(p);
      }
    }
    if (readable && !all.empty()) {
      const GeodeticPoint o = MeanOrigin(all);
      b.site.mutable_origin()->set_lat_deg(o.lat_deg);
      b.site.mutable_origin()->set_lon_deg(o.lon_deg);
      b.site.mutable_origin()->set_alt_m(o.alt_m);
    }
  }
  for (const v1::CameraConfig& c : b.site.cameras()) {
    BundleCamera cam;
    cam.id = c.id();
    cam.lidar_id = c.lidar_id();
    const std::string base = absl::StrCat(dir, "/cameras/", c.id());
    const std::string intr_path = base + "/intrinsics.yaml";
    if (IsFile(intr_path) && IsFile(base + "/checkerboard/board.yaml")) {
      // Which one the user meant is not ours to guess: one would silently replace the other.
      return absl::InvalidArgumentError(absl::StrCat(
          base,
          ": both intrinsics.yaml and checkerboard/; the format takes one of them (remove "
          "the one that should not be used)"));
    }
    if (IsFile(intr_path)) {
      absl::StatusOr<CameraIntrinsics> intr = ReadOpenCvIntrinsics(intr_path);
      if (!intr.ok()) return intr.status();
      cam.intrinsics = server::ToProto(*intr);
    } else if (IsFile(base + "/checkerboard/board.yaml")) {
      absl::StatusOr<v1::CalibrateIntrinsicsRequest> req = ReadCheckerboard(
          base + "/checkerboard", absl::StrCat("cameras/", c.id(), "/checkerboard"), &b.warnings);
      if (!req.ok()) return req.status();
      cam.checkerboard = std::move(*req);
    } else {
      return absl::NotFoundError(
          absl::StrCat(intr_path, ": no such file (nor ", base, "/checkerboard/board.yaml)",
                       fs::is_directory(base) ? "" : Holding(fs::path(dir) / "cameras")));
    }
    absl::StatusOr<std::vector<v1::Correspondence>> cones =
        ReadCones(absl::StrCat(dir, "/pairs/", c.id(), "__", c.lidar_id(), "/cones.csv"));
    if (!cones.ok()) return cones.status();
    cam.cones = std::move(*cones);
    cam.queries_path = absl::StrCat(dir, "/queries/", c.id(), ".csv");
    if (IsFile(cam.queries_path)) {
      absl::StatusOr<std::vector<QueryPixel>> q = ReadQueries(cam.queries_path);
      if (!q.ok()) return q.status();
      cam.queries = std::move(*q);
    } else {
      cam.queries_path.clear();
    }
    b.cameras.push_back(std::move(cam));
  }
  std::set<std::string> listed;
  for (const v1::CameraConfig& c : b.site.cameras()) {
    listed.insert("cameras/" + c.id());
    listed.insert(absl::StrCat("pairs/", c.id(), "__", c.lidar_id()));
    listed.insert(absl::StrCat("queries/", c.id(), ".csv"));
  }
  for (const v1::LidarConfig& l : b.site.lidars()) listed.insert("lidars/" + l.id());
  // What the format does not read: each warning says why, most often a typo on one side. At the
  // top only near-misses of the format's names (Queries/, site.yml): a bundle may carry anything
  // else (a README, the simulator's ground_truth/).
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(fs::path(dir), ec)) {
    const std::string name = e.path().filename().string();
    const std::string lower = absl::AsciiStrToLower(name);
    const bool format_name = name == "site.yaml" || name == "cameras" || name == "lidars" ||
                             name == "pairs" || name == "queries";
    const bool near_miss = lower == "cameras" || lower == "lidars" || lower == "pairs" ||
                           lower == "queries" || lower == "camera" || lower == "lidar" ||
                           lower == "pair" || lower == "query" || absl::StartsWith(lower, "site.");
    if (format_name || !near_miss) continue;
    b.warnings.push_back(absl::StrCat(
        name, ": not read, the format has site.yaml, cameras/, lidars/, pairs/ and queries/"));
  }
  for (const char* sub : {"cameras", "lidars", "pairs", "queries"}) {
    const std::string_view kind(sub);
    for (const auto& e : fs::directory_iterator(fs::path(dir) / sub, ec)) {
      const std::string name = e.path().filename().string();
      const std::string rel = absl::StrCat(sub, "/", name);
      if (absl::StartsWith(name, ".") || listed.count(rel) > 0) continue;
      std::string why;
      if (kind == "queries" && !absl::EndsWith(name, ".csv")) {
        why = "the format's queries are queries/<camera>.csv";
      } else if (kind != "queries" && !e.is_directory()) {
        why = absl::StrCat("the format has a folder a ", kind == "pairs" ? "pair" : "sensor",
                           " here");
      } else {
        why = absl::StrCat("site.yaml lists no ", kind == "lidars"  ? "such lidar"
                                                  : kind == "pairs" ? "such camera and lidar pair"
                                                                    : "such camera");
      }
      b.warnings.push_back(absl::StrCat(rel, ": not read, ", why));
    }
  }
  std::sort(b.warnings.begin(), b.warnings.end());
  return b;
}

namespace {

// What a step's RPC would answer, as `roadcalib calibrate` reports a failed step, after the file
// it comes from. The refusal is INVALID_ARGUMENT; a check of another code says its own.
absl::Status Refused(const std::string& file, absl::string_view step, const absl::Status& s) {
  return absl::InvalidArgumentError(
      absl::StrCat(file, ": ", step, ": ",
                   s.code() == absl::StatusCode::kInvalidArgument
                       ? ""
                       : absl::StrCat(absl::StatusCodeToString(s.code()), ": "),
                   s.message()));
}

// PutIntrinsics' checks (ReadBundle has applied ValidateIntrinsics).
absl::Status CheckIntrinsics(const BundleCamera& cam) {
  absl::StatusOr<CameraIntrinsics> in = server::FromProto(*cam.intrinsics, "intrinsics");
  if (!in.ok()) return in.status();
  return server::CheckPrincipalPoint(*in);
}

// Georeference's checks: the service's per point, then core Georeference's.
absl::Status CheckControlPoints(const BundleLidar& lidar, const v1::SiteConfig& site) {
  absl::StatusOr<std::vector<ControlPoint>> points =
      server::ControlPointsFromProto(google::protobuf::RepeatedPtrField<v1::ControlPoint>(
          lidar.control_points.begin(), lidar.control_points.end()));
  if (!points.ok()) return points.status();
  std::optional<GeodeticPoint> origin;
  if (site.has_origin()) {
    origin = GeodeticPoint{site.origin().lat_deg(), site.origin().lon_deg(), site.origin().alt_m()};
  }
  // In the default (ellipsoid) ENU: the site's mode may pick the sphere, whose scale differs by
  // under 1%, so only a survey within 1% of the collinearity threshold could be judged otherwise.
  return server::InRequestTerms(ValidateGeoreferenceInputs(*points, origin, GeoreferenceOptions{}),
                                "points", "control_points", {{".p_lidar_m", ".point_lidar"}});
}

// SolveExtrinsics' checks: the service's per cone, then core SolveExtrinsics' with the camera's
// intrinsics, or for a checkerboard camera the size of its images (`images_size`, decoded here)
// or of corners.yaml (what CalibrateIntrinsics will give).
absl::Status CheckCones(const BundleCamera& cam, const std::optional<ImageSize>& images_size) {
  absl::StatusOr<std::vector<ConeObservation>> cones = server::ConesFromProto(
      google::protobuf::RepeatedPtrField<v1::Correspondence>(cam.cones.begin(), cam.cones.end()));
  if (!cones.ok()) return cones.status();
  CameraIntrinsics in;
  if (cam.intrinsics) {
    absl::StatusOr<CameraIntrinsics> read = server::FromProto(*cam.intrinsics, "intrinsics");
    if (!read.ok()) return read.status();
    in = *read;
  } else if (cam.checkerboard->has_corners() || images_size.has_value()) {
    if (images_size.has_value()) {
      in.image_width_px = images_size->width_px;
      in.image_height_px = images_size->height_px;
    } else {
      const v1::CornerSet& corners = cam.checkerboard->corners();
      if (absl::Status s = ValidateImageSize(corners.image_width_px(), corners.image_height_px(),
                                             "corners.image_width_px/image_height_px");
          !s.ok()) {
        return s;
      }
      in.image_width_px = static_cast<int>(corners.image_width_px());
      in.image_height_px = static_cast<int>(corners.image_height_px());
    }
    const double f = std::max(in.image_width_px, in.image_height_px);
    in.K << f, 0, (in.image_width_px - 1) / 2.0, 0, f, (in.image_height_px - 1) / 2.0, 0, 0, 1;
  } else {
    return absl::OkStatus();
  }
  return server::InRequestTerms(ValidateExtrinsicsInputs(in, *cones), "cones", "correspondences",
                                {{".pixel_px", ".u_px/v_px"}, {".p_lidar_m", ".point_lidar"}});
}

}  // namespace

absl::Status CheckBundleForCalibration(const Bundle& b) {
  // The format's minimums first: they name the file's rows.
  constexpr size_t kMinCones = 6, kMinControlPoints = 4;
  for (const BundleLidar& lidar : b.lidars) {
    if (lidar.control_points.size() < kMinControlPoints) {
      return absl::InvalidArgumentError(
          absl::StrCat("lidars/", lidar.id, "/control_points.csv: ", lidar.control_points.size(),
                       " point(s); the format needs at least ", kMinControlPoints));
    }
  }
  for (const BundleCamera& cam : b.cameras) {
    if (cam.cones.size() < kMinCones) {
      return absl::InvalidArgumentError(
          absl::StrCat("pairs/", cam.id, "__", cam.lidar_id, "/cones.csv: ", cam.cones.size(),
                       " row(s); the format needs at least ", kMinCones));
    }
  }
  // Then what each step's RPC checks before it computes, in calibrate's order of calls. PutSite
  // comes first: what it refuses publishes nothing.
  std::map<std::string, ImageSize> images_size;  // camera -> its checkerboard images' size
  for (const BundleCamera& cam : b.cameras) {
    if (cam.checkerboard) {
      const std::string dir = absl::StrCat("cameras/", cam.id, "/checkerboard");
      const v1::CheckerboardSpec& spec = cam.checkerboard->board();
      CheckerboardSpec board;
      board.inner_corners_cols = static_cast<int>(spec.inner_corners_cols());
      board.inner_corners_rows = static_cast<int>(spec.inner_corners_rows());
      board.square_size_m = spec.square_size_m();
      if (absl::Status s = ValidateCheckerboardSpec(board); !s.ok()) {
        return Refused(dir + "/board.yaml", "CalibrateIntrinsics", s);
      }
      if (cam.checkerboard->has_images()) {
        // Decoded here, one at a time: a truncated image, or one of another size, is refused
        // before anything is published, and the size checks the cones.
        std::vector<EncodedImageRef> images;
        for (const v1::EncodedImage& im : cam.checkerboard->images().images()) {
          images.push_back({im.name(), im.data()});
        }
        absl::StatusOr<ImageSize> size = CheckCheckerboardImages(images);
        if (!size.ok()) return Refused(dir, "CalibrateIntrinsics", size.status());
        images_size[cam.id] = *size;
      }
    }
    if (cam.checkerboard && cam.checkerboard->has_corners()) {
      const v1::CheckerboardSpec& board = cam.checkerboard->board();
      if (absl::StatusOr<std::vector<CornerView>> views = server::CornerViewsFromProto(
              cam.checkerboard->corners(), board.inner_corners_cols(), board.inner_corners_rows());
          !views.ok()) {
        return Refused(absl::StrCat("cameras/", cam.id, "/checkerboard/corners.yaml"),
                       "CalibrateIntrinsics", views.status());
      }
    }
    if (!cam.intrinsics) continue;
    if (absl::Status s = CheckIntrinsics(cam); !s.ok()) {
      return Refused(absl::StrCat("cameras/", cam.id, "/intrinsics.yaml"), "PutIntrinsics", s);
    }
  }
  for (const BundleLidar& lidar : b.lidars) {
    if (absl::Status s = CheckControlPoints(lidar, b.site); !s.ok()) {
      return Refused(absl::StrCat("lidars/", lidar.id, "/control_points.csv"), "Georeference",
                     server::WithMessage(s, WithRowIds(s.message(), "control_points",
                                                       IdsOf(lidar.control_points))));
    }
    // Read and dropped: a site's scans together may not fit in memory.
    uint64_t points = 0;
    if (absl::StatusOr<std::string> packed = ReadLidarCloud(lidar, &points); !packed.ok()) {
      return packed.status();
    }
    if (points == 0) {
      return Refused(
          absl::StrCat("lidars/", lidar.id, "/", fs::path(lidar.cloud_path).filename().string()),
          "FitRoad", absl::InvalidArgumentError("points_xyzi: empty (no points to fit)"));
    }
  }
  for (const BundleCamera& cam : b.cameras) {
    const auto size = images_size.find(cam.id);
    if (absl::Status s = CheckCones(
            cam, size == images_size.end() ? std::nullopt : std::optional<ImageSize>(size->second));
        !s.ok()) {
      return Refused(
          absl::StrCat("pairs/", cam.id, "__", cam.lidar_id, "/cones.csv"), "SolveExtrinsics",
          server::WithMessage(s, WithRowIds(s.message(), "correspondences", IdsOf(cam.cones))));
    }
  }
  return absl::OkStatus();
}

std::string WithRowIds(absl::string_view message, absl::string_view field,
                       const std::vector<std::string>& ids) {
  std::string out(message);
  const std::string key = absl::StrCat(field, "[");
  const size_t at = out.find(key);
  if (at == std::string::npos) return out;
  const size_t digits = at + key.size();
  const size_t close = out.find(']', digits);
  size_t index = 0;
  if (close == std::string::npos || !absl::SimpleAtoi(out.substr(digits, close - digits), &index) ||
      index >= ids.size() || ids[index].empty() || out.compare(close + 1, 5, " (id ") == 0 ||
      absl::StrContains(out, absl::StrCat("'", ids[index], "'"))) {
    return out;
  }
  size_t end = close + 1;
  while (end < out.size() && out[end] != ':' && out[end] != ' ') ++end;
  out.insert(end, absl::StrCat(" (id '", ids[index], "')"));
  return out;
}

absl::StatusOr<std::string> ReadLidarCloud(const BundleLidar& lidar, uint64_t* points) {
  ReadCloudStats stats;
  absl::StatusOr<PointCloud> cloud = ReadCloud(lidar.cloud_path, &stats);
  if (!cloud.ok()) return cloud.status();
  if (points != nullptr) *points = cloud->size();
  return PackXyzi(*cloud);
}

}  // namespace roadcalib::client
