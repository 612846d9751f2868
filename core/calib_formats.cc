#include "core/calib_formats.h"

#include <yaml-cpp/yaml.h>

#include <Eigen/Dense>
#include <algorithm>
#include <cctype>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <limits>
#include <map>
#include <opencv2/core.hpp>
#include <optional>
#include <sstream>
#include <utility>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "core/calib_io.h"
#include "core/camera.h"
#include "core/image.h"

namespace roadcalib {
namespace {

using Matrix34d = Eigen::Matrix<double, 3, 4>;
constexpr double kInf = std::numeric_limits<double>::infinity();

// ---------------------------------------------------------------------------------------------
// Small helpers.

std::string Num(double v) {
  char buf[40];
  std::snprintf(buf, sizeof(buf), "%.17g", v);
  return buf;
}

std::string Stem(const std::string& path) { return std::filesystem::path(path).stem().string(); }

absl::StatusOr<std::string> ReadText(const std::string& path) {
  if (absl::Status s = CheckReadableFile(path); !s.ok()) return s;
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::PermissionDeniedError(absl::StrCat(path, ": cannot be opened for reading"));
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

absl::Status WriteText(const std::string& path, const std::string& text) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out << text;
  out.close();
  if (!out) return absl::InternalError(absl::StrCat(path, ": cannot write"));
  return absl::OkStatus();
}

// A number as text: decimal, exponent, and the spellings of non-finite values in JSON (NaN,
// Infinity, as Python writes them), YAML (.nan, .inf) and C (nan, inf). DATA_LOSS when it is not a
// number, INVALID_ARGUMENT when it is not finite; `where` names the file and the key.
absl::StatusOr<double> ParseNumber(std::string text, const std::string& where) {
  text = std::string(absl::StripAsciiWhitespace(text));
  std::string s = text;
  // YAML's .nan / .inf / -.inf: strtod knows them without the dot.
  const size_t sign = (!s.empty() && (s[0] == '+' || s[0] == '-')) ? 1 : 0;
  if (s.size() > sign + 1 && s[sign] == '.' &&
      std::isalpha(static_cast<unsigned char>(s[sign + 1]))) {
    s.erase(sign, 1);
  }
  if (s.empty()) return absl::DataLossError(absl::StrCat(where, ": empty value, not a number"));
  errno = 0;
  char* end = nullptr;
  const double v = std::strtod(s.c_str(), &end);
  if (end == s.c_str() || *end != '\0') {
    return absl::DataLossError(absl::StrCat(where, ": not a number: \"", text, "\""));
  }
  if (!std::isfinite(v)) {
    return absl::InvalidArgumentError(absl::StrCat(where, ": not finite (", text, ")"));
  }
  return v;
}

absl::StatusOr<int> ToImageDimension(double v, const std::string& where) {
  if (v != std::floor(v) || v < 1 || v > 1e6) {
    return absl::InvalidArgumentError(
        absl::StrCat(where, ": not a positive whole number of pixels: ", v));
  }
  return static_cast<int>(v);
}

// Frobenius ||R^T R - I|| and |det R - 1| of a stored rotation, INVALID_ARGUMENT beyond `tol`.
absl::Status CheckRotation(const Eigen::Matrix3d& r, double tol, const std::string& where) {
  const double ortho = (r.transpose() * r - Eigen::Matrix3d::Identity()).norm();
  const double det = std::abs(r.determinant() - 1.0);
  if (!(ortho <= tol) || !(det <= tol)) {
    return absl::InvalidArgumentError(
        absl::StrCat(where, ": rotation is not orthonormal: ||R^T R - I|| = ", ortho,
                     ", |det R - 1| = ", det, " (allowed ", tol, ")"));
  }
  return absl::OkStatus();
}

Eigen::Matrix3d NearestRotation(const Eigen::Matrix3d& r) {
  const Eigen::JacobiSVD<Eigen::Matrix3d> svd(r, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Eigen::Matrix3d d = Eigen::Matrix3d::Identity();
  if ((svd.matrixU() * svd.matrixV().transpose()).determinant() < 0) d(2, 2) = -1;
  return svd.matrixU() * d * svd.matrixV().transpose();
}

// A 4x4 rigid transform as stored: bottom row [0 0 0 1], rotation within tolerance, then the
// nearest exact rotation.
absl::StatusOr<Eigen::Isometry3d> ToIsometry(const Eigen::Matrix4d& m, double tol,
                                             const std::string& where) {
  const Eigen::RowVector4d bottom = m.row(3);
  if ((bottom - Eigen::RowVector4d(0, 0, 0, 1)).cwiseAbs().maxCoeff() > 1e-9) {
    return absl::InvalidArgumentError(absl::StrCat(where, ": bottom row must be [0 0 0 1], got [",
                                                   bottom(0), " ", bottom(1), " ", bottom(2), " ",
                                                   bottom(3), "]"));
  }
  if (absl::Status s = CheckRotation(m.topLeftCorner<3, 3>(), tol, where); !s.ok()) return s;
  Eigen::Isometry3d t = Eigen::Isometry3d::Identity();
  t.linear() = NearestRotation(m.topLeftCorner<3, 3>());
  t.translation() = m.topRightCorner<3, 1>();
  return t;
}

Matrix34d ProjectionOf(const Eigen::Matrix3d& k, const Eigen::Isometry3d& t) {
  return k * t.matrix().topRows<3>();
}

// P scaled so that its left 3x3 has a unit third row and a positive determinant: the third
// homogeneous coordinate of P X is then the depth of X (positive in front). nullopt if singular.
std::optional<Matrix34d> NormalizeProjection(const Matrix34d& p) {
  if (!p.allFinite()) return std::nullopt;
  const Eigen::Matrix3d a = p.leftCols<3>();
  const double n = a.row(2).norm();
  const double det = a.determinant();
  const double scale = a.norm();
  if (!(n > 0) || !(std::abs(det) > 1e-12 * scale * scale * scale)) return std::nullopt;
  return Matrix34d(p / (det > 0 ? n : -n));
}

// How far `other` moves the pixels of points 5-100 m in front of the `reference` camera whose
// reference pixels span the image (3 x 3 pixels x 4 depths): the largest distance over the points
// `other` also puts in front of its camera, and how many it puts behind.
struct Disagreement {
  double max_px = 0;
  int behind = 0;
  int points = 0;
  bool ok(double tol_px) const { return behind == 0 && max_px <= tol_px; }
  std::string Describe() const {
    if (behind == 0) return absl::StrCat(max_px, " px");
    if (behind == points) {
      return absl::StrCat("putting all ", points, " check points behind the camera");
    }
    return absl::StrCat(max_px, " px, and ", behind, " of ", points,
                        " check points lie behind the camera");
  }
};
Disagreement Compare(const Matrix34d& reference, const Matrix34d& other, int width_px,
                     int height_px) {
  Disagreement out;
  const std::optional<Matrix34d> a = NormalizeProjection(reference);
  const std::optional<Matrix34d> b = NormalizeProjection(other);
  if (!a || !b) {
    out.max_px = kInf;
    return out;
  }
  const Eigen::Matrix3d a_inv = a->leftCols<3>().inverse();
  for (double fu : {0.05, 0.5, 0.95}) {
    for (double fv : {0.05, 0.5, 0.95}) {
      for (double depth : {5.0, 20.0, 50.0, 100.0}) {
        ++out.points;
        const Eigen::Vector3d pixel(fu * width_px, fv * height_px, 1.0);
        const Eigen::Vector3d x = a_inv * (depth * pixel - a->col(3));
        const Eigen::Vector3d pa = *a * x.homogeneous();
        const Eigen::Vector3d pb = *b * x.homogeneous();
        if (!(pb.z() > 0)) {
          ++out.behind;
          continue;
        }
        const double e = (pa.hnormalized() - pb.hnormalized()).norm();
        out.max_px = std::isfinite(e) ? std::max(out.max_px, e) : kInf;
      }
    }
  }
  return out;
}

// fx, fy > 0, OpenCV's camera matrix form, finite values, a supported distortion length
// (ValidateIntrinsics), and a principal point inside the image.
absl::Status CheckIntrinsics(const CameraIntrinsics& in, const std::string& where) {
  if (absl::Status s = ValidateIntrinsics(in); !s.ok()) {
    return absl::InvalidArgumentError(absl::StrCat(where, ": ", s.message()));
  }
  const double cx = in.K(0, 2), cy = in.K(1, 2);
  if (!(cx >= -0.5 && cx < in.image_width_px - 0.5 && cy >= -0.5 &&
        cy < in.image_height_px - 0.5)) {
    return absl::InvalidArgumentError(absl::StrCat(where, ": principal point (", cx, ", ", cy,
                                                   ") lies outside the ", in.image_width_px, "x",
                                                   in.image_height_px, " image"));
  }
  return absl::OkStatus();
}

// The image size the options impose (image_bytes, else image_width_px x image_height_px), or 0x0.
absl::StatusOr<ImageSize> RequiredImageSize(const ImportOptions& options, std::string* name) {
  ImageSize size;
  *name = "the given image size (--width x --height)";
  if (!options.image_bytes.empty()) {
    *name = options.image_name.empty() ? std::string("the image") : options.image_name;
    absl::StatusOr<ImageSize> decoded = DecodeImageSize(options.image_bytes, *name);
    if (!decoded.ok()) return decoded.status();
    size = *decoded;
    if (options.image_width_px > 0 &&
        (options.image_width_px != size.width_px || options.image_height_px != size.height_px)) {
      return absl::InvalidArgumentError(absl::StrCat("--width x --height ", options.image_width_px,
                                                     "x", options.image_height_px, " but ", *name,
                                                     " is ", size.width_px, "x", size.height_px));
    }
  } else if (options.image_width_px > 0) {
    size = ImageSize{options.image_width_px, options.image_height_px};
  }
  return size;
}

absl::Status CheckImageSize(const CameraIntrinsics& in, const std::string& path,
                            const ImportOptions& options) {
  std::string name;
  absl::StatusOr<ImageSize> size = RequiredImageSize(options, &name);
  if (!size.ok()) return size.status();
  if (size->width_px == 0) return absl::OkStatus();
  if (size->width_px != in.image_width_px || size->height_px != in.image_height_px) {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": the file's image size is ", in.image_width_px, "x", in.image_height_px, " but ",
        name, " is ", size->width_px, "x", size->height_px));
  }
  return absl::OkStatus();
}

// A name that a file states for its one camera or LiDAR must be the one asked for, if any.
absl::Status CheckStatedName(const char* what, const std::string& requested,
                             const std::string& stated, const std::string& path) {
  if (requested.empty() || stated.empty() || requested == stated) return absl::OkStatus();
  return absl::InvalidArgumentError(absl::StrCat(path, ": holds ", what, " \"", stated,
                                                 "\", not the requested \"", requested, "\""));
}

std::string Quoted(const std::vector<std::string>& names) {
  return absl::StrCat("\"", absl::StrJoin(names, "\", \""), "\"");
}

// ---------------------------------------------------------------------------------------------
// YAML / JSON (yaml-cpp parses JSON: it is YAML 1.2 flow style).

absl::StatusOr<YAML::Node> LoadYamlMap(const std::string& path) {
  if (absl::Status s = CheckReadableFile(path); !s.ok()) return s;
  YAML::Node root;
  try {
    root = YAML::LoadFile(path);
  } catch (const YAML::Exception& e) {
    return absl::DataLossError(absl::StrCat(path, ": does not parse: ", e.what()));
  }
  if (!root.IsMap()) return absl::DataLossError(absl::StrCat(path, ": top level is not a map"));
  return root;
}

absl::StatusOr<YAML::Node> Child(const YAML::Node& parent, const std::string& key,
                                 const std::string& path, const std::string& key_path) {
  const YAML::Node& p = parent;
  if (!p.IsMap()) return absl::DataLossError(absl::StrCat(path, ": ", key_path, ": not a map"));
  YAML::Node n = p[key];
  if (!n.IsDefined() || n.IsNull()) {
    return absl::DataLossError(absl::StrCat(path, ": missing key ", key_path));
  }
  return n;
}

absl::StatusOr<double> YamlNumber(const YAML::Node& n, const std::string& where) {
  if (!n.IsScalar()) return absl::DataLossError(absl::StrCat(where, ": not a number"));
  return ParseNumber(n.Scalar(), where);
}

absl::StatusOr<std::string> YamlString(const YAML::Node& n, const std::string& where) {
  if (!n.IsScalar()) return absl::DataLossError(absl::StrCat(where, ": not a string"));
  return n.Scalar();
}

absl::StatusOr<int> YamlImageDimension(const YAML::Node& parent, const std::string& key,
                                       const std::string& path, const std::string& key_path) {
  absl::StatusOr<YAML::Node> n = Child(parent, key, path, key_path);
  if (!n.ok()) return n.status();
  const std::string where = absl::StrCat(path, ": ", key_path);
  absl::StatusOr<double> v = YamlNumber(*n, where);
  if (!v.ok()) return v.status();
  return ToImageDimension(*v, where);
}

// A matrix dimension: a whole number >= 0.
absl::StatusOr<int> YamlCount(const YAML::Node& parent, const std::string& key,
                              const std::string& path, const std::string& key_path) {
  absl::StatusOr<YAML::Node> n = Child(parent, key, path, key_path);
  if (!n.ok()) return n.status();
  absl::StatusOr<double> v = YamlNumber(*n, absl::StrCat(path, ": ", key_path));
  if (!v.ok()) return v.status();
  if (*v != std::floor(*v) || *v < 0 || *v > 1e6) {
    return absl::DataLossError(absl::StrCat(path, ": ", key_path, ": not a count: ", *v));
  }
  return static_cast<int>(*v);
}

// A flat list of numbers.
absl::StatusOr<std::vector<double>> YamlList(const YAML::Node& n, const std::string& path,
                                             const std::string& key_path) {
  if (!n.IsSequence()) {
    return absl::DataLossError(absl::StrCat(path, ": ", key_path, ": not a list of numbers"));
  }
  std::vector<double> out;
  for (size_t i = 0; i < n.size(); ++i) {
    absl::StatusOr<double> v = YamlNumber(n[i], absl::StrCat(path, ": ", key_path, "[", i, "]"));
    if (!v.ok()) return v.status();
    out.push_back(*v);
  }
  return out;
}

// A matrix stored as a list of rows ([[..], [..]]). Empty list: a 0x0 matrix.
absl::StatusOr<Eigen::MatrixXd> YamlRows(const YAML::Node& n, const std::string& path,
                                         const std::string& key_path) {
  if (!n.IsSequence()) {
    return absl::DataLossError(absl::StrCat(path, ": ", key_path, ": not a list of rows"));
  }
  const int rows = static_cast<int>(n.size());
  const int cols = rows > 0 && n[0].IsSequence() ? static_cast<int>(n[0].size()) : 0;
  Eigen::MatrixXd m(rows, cols);
  for (int r = 0; r < rows; ++r) {
    if (!n[r].IsSequence() || static_cast<int>(n[r].size()) != cols) {
      return absl::DataLossError(
          absl::StrCat(path, ": ", key_path, ": row ", r, " is not a list of ", cols, " numbers"));
    }
    for (int c = 0; c < cols; ++c) {
      absl::StatusOr<double> v =
          YamlNumber(n[r][c], absl::StrCat(path, ": ", key_path, "[", r, "][", c, "]"));
      if (!v.ok()) return v.status();
      m(r, c) = *v;
    }
  }
  return m;
}

absl::Status CheckShape(const Eigen::MatrixXd& m, int rows, int cols, const std::string& path,
                        const std::string& key_path) {
  if (m.rows() == rows && m.cols() == cols) return absl::OkStatus();
  return absl::DataLossError(absl::StrCat(path, ": ", key_path, ": expected a ", rows, "x", cols,
                                          " matrix, got ", m.rows(), "x", m.cols()));
}

// A {rows, cols, data} map (ROS camera_info, OpenCalib). data: flat (ROS) or a list of rows
// (OpenCalib); its size must match rows x cols.
absl::StatusOr<Eigen::MatrixXd> YamlRowsColsData(const YAML::Node& parent, const std::string& key,
                                                 const std::string& path,
                                                 const std::string& key_path) {
  absl::StatusOr<YAML::Node> node = Child(parent, key, path, key_path);
  if (!node.ok()) return node.status();
  absl::StatusOr<int> rows = YamlCount(*node, "rows", path, key_path + ".rows");
  if (!rows.ok()) return rows.status();
  absl::StatusOr<int> cols = YamlCount(*node, "cols", path, key_path + ".cols");
  if (!cols.ok()) return cols.status();
  absl::StatusOr<YAML::Node> data = Child(*node, "data", path, key_path + ".data");
  if (!data.ok()) return data.status();
  if (!data->IsSequence()) {
    return absl::DataLossError(absl::StrCat(path, ": ", key_path, ".data: not a list"));
  }
  std::vector<double> flat;
  const YAML::Node& d = *data;
  for (size_t i = 0; i < d.size(); ++i) {
    if (d[i].IsSequence()) {
      absl::StatusOr<std::vector<double>> row =
          YamlList(d[i], path, absl::StrCat(key_path, ".data[", i, "]"));
      if (!row.ok()) return row.status();
      if (static_cast<int>(row->size()) != *cols) {
        return absl::DataLossError(absl::StrCat(path, ": ", key_path, ".data[", i,
                                                "]: ", row->size(), " entries, cols is ", *cols));
      }
      flat.insert(flat.end(), row->begin(), row->end());
    } else {
      absl::StatusOr<double> v =
          YamlNumber(d[i], absl::StrCat(path, ": ", key_path, ".data[", i, "]"));
      if (!v.ok()) return v.status();
      flat.push_back(*v);
    }
  }
  if (static_cast<int>(flat.size()) != *rows * *cols) {
    return absl::DataLossError(absl::StrCat(path, ": ", key_path, ".data: ", flat.size(),
                                            " entries for a ", *rows, "x", *cols, " matrix"));
  }
  Eigen::MatrixXd m(*rows, *cols);
  for (int r = 0; r < *rows; ++r) {
    for (int c = 0; c < *cols; ++c) m(r, c) = flat[r * *cols + c];
  }
  return m;
}

std::vector<double> Flatten(const Eigen::MatrixXd& m) {
  std::vector<double> out;
  for (int r = 0; r < m.rows(); ++r) {
    for (int c = 0; c < m.cols(); ++c) out.push_back(m(r, c));
  }
  return out;
}

// ---------------------------------------------------------------------------------------------
// JSON writing in the layout of the files the formats come from (one number per line).

std::string JsonList(const std::vector<double>& v, const std::string& pad,
                     const std::string& unit) {
  if (v.empty()) return "[]";
  std::string out = "[\n";
  for (size_t i = 0; i < v.size(); ++i) {
    absl::StrAppend(&out, pad, unit, Num(v[i]), i + 1 < v.size() ? ",\n" : "\n");
  }
  absl::StrAppend(&out, pad, "]");
  return out;
}

std::string JsonRows(const Eigen::MatrixXd& m, const std::string& pad, const std::string& unit) {
  std::string out = "[\n";
  for (int r = 0; r < m.rows(); ++r) {
    std::vector<double> row(m.cols());
    for (int c = 0; c < m.cols(); ++c) row[c] = m(r, c);
    absl::StrAppend(&out, pad, unit, JsonList(row, pad + unit, unit),
                    r + 1 < m.rows() ? ",\n" : "\n");
  }
  absl::StrAppend(&out, pad, "]");
  return out;
}

// ---------------------------------------------------------------------------------------------
// OpenCV YAML.

// Reads a matrix key if present; INVALID_ARGUMENT naming the key for a non-finite entry.
absl::StatusOr<cv::Mat> FsMatrix(const cv::FileStorage& fs, const std::string& key,
                                 const std::string& path) {
  cv::Mat m;
  const cv::FileNode node = fs[key];
  if (node.empty()) return m;
  node >> m;
  if (m.empty()) {
    return absl::DataLossError(absl::StrCat(path, ": ", key, ": not an !!opencv-matrix"));
  }
  m = m.reshape(1);
  m.convertTo(m, CV_64F);
  for (int r = 0; r < m.rows; ++r) {
    for (int c = 0; c < m.cols; ++c) {
      if (!std::isfinite(m.at<double>(r, c))) {
        return absl::InvalidArgumentError(
            absl::StrCat(path, ": ", key, "(", r, ",", c, "): not finite"));
      }
    }
  }
  return m;
}

absl::StatusOr<std::string> FsString(const cv::FileStorage& fs, const std::string& key,
                                     const std::string& path) {
  const cv::FileNode node = fs[key];
  if (node.empty()) return std::string();
  if (!node.isString()) return absl::DataLossError(absl::StrCat(path, ": ", key, ": not a string"));
  return static_cast<std::string>(node);
}

absl::StatusOr<CameraCalibration> ImportOpenCv(const std::string& path,
                                               const ImportOptions& options) {
  if (absl::Status s = CheckReadableFile(path); !s.ok()) return s;
  absl::StatusOr<std::string> text = ReadFileStorageText(path);
  if (!text.ok()) return text.status();
  CameraCalibration out;
  cv::Mat t_camera_lidar;
  try {
    cv::FileStorage fs(*text, cv::FileStorage::READ | cv::FileStorage::MEMORY);
    if (!fs.isOpened()) return absl::DataLossError(absl::StrCat(path, ": not a readable YAML"));
    // Non-finite values are found here first so that the message names the file's key (calib_io
    // reports them as intrinsics.K).
    for (const char* key : {"image_width", "image_Width", "image_height", "image_Height"}) {
      const cv::FileNode n = fs[key];
      if (n.isReal() && !std::isfinite(static_cast<double>(n))) {
        return absl::InvalidArgumentError(absl::StrCat(path, ": ", key, ": not finite"));
      }
    }
    for (const char* key :
         {"camera_matrix", "Camera_Matrix", "distortion_coefficients", "Distortion_Coefficients"}) {
      if (absl::StatusOr<cv::Mat> m = FsMatrix(fs, key, path); !m.ok()) return m.status();
    }
    absl::StatusOr<cv::Mat> t = FsMatrix(fs, "T_camera_lidar", path);
    if (!t.ok()) return t.status();
    t_camera_lidar = *t;
    absl::StatusOr<std::string> camera = FsString(fs, "camera_name", path);
    if (!camera.ok()) return camera.status();
    absl::StatusOr<std::string> lidar = FsString(fs, "lidar_name", path);
    if (!lidar.ok()) return lidar.status();
    out.camera_name = *camera;
    out.lidar_name = *lidar;
  } catch (const cv::Exception& e) {
    return absl::DataLossError(absl::StrCat(path, ": ", e.what()));
  }
  absl::StatusOr<CameraIntrinsics> intrinsics = ReadOpenCvIntrinsics(path);
  if (!intrinsics.ok()) return intrinsics.status();
  out.intrinsics = *std::move(intrinsics);
  if (absl::Status s = CheckStatedName("camera", options.camera_name, out.camera_name, path);
      !s.ok()) {
    return s;
  }
  if (absl::Status s = CheckStatedName("LiDAR", options.lidar_name, out.lidar_name, path);
      !s.ok()) {
    return s;
  }
  if (out.camera_name.empty()) {
    out.camera_name = options.camera_name.empty() ? Stem(path) : options.camera_name;
  }
  if (out.lidar_name.empty()) out.lidar_name = options.lidar_name;
  if (!t_camera_lidar.empty()) {
    if (t_camera_lidar.rows != 4 || t_camera_lidar.cols != 4) {
      return absl::DataLossError(absl::StrCat(path, ": T_camera_lidar: expected a 4x4 matrix, got ",
                                              t_camera_lidar.rows, "x", t_camera_lidar.cols));
    }
    Eigen::Matrix4d m;
    for (int r = 0; r < 4; ++r) {
      for (int c = 0; c < 4; ++c) m(r, c) = t_camera_lidar.at<double>(r, c);
    }
    absl::StatusOr<Eigen::Isometry3d> t =
        ToIsometry(m, options.max_rotation_error, path + ": T_camera_lidar");
    if (!t.ok()) return t.status();
    out.T_camera_lidar = *t;
    out.has_extrinsics = true;
  }
  return out;
}

absl::Status ExportOpenCv(const CameraCalibration& c, const std::string& path) {
  // One cv::FileStorage for all keys, calib_io's intrinsics keys and then this format's: its
  // file cannot be extended in place (APPEND starts a second YAML document, which most YAML
  // readers refuse).
  // Written to memory, then to the file with WriteText: FileStorage's release() reports no error.
  std::string text;
  try {
    cv::FileStorage fs(".yaml", cv::FileStorage::WRITE | cv::FileStorage::MEMORY);
    if (!fs.isOpened()) return absl::InternalError(absl::StrCat(path, ": cannot write"));
    WriteOpenCvIntrinsicsKeys(fs, c.intrinsics);
    fs << "camera_name" << c.camera_name;
    if (!c.lidar_name.empty()) fs << "lidar_name" << c.lidar_name;
    if (c.has_extrinsics) {
      cv::Mat t(4, 4, CV_64F);
      for (int r = 0; r < 4; ++r) {
        for (int col = 0; col < 4; ++col) t.at<double>(r, col) = c.T_camera_lidar.matrix()(r, col);
      }
      fs << "T_camera_lidar" << t;
    }
    text = fs.releaseAndGetString();
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat(path, ": ", e.what()));
  }
  return WriteText(path, text);
}

// image_width and image_height, as the ROS and TUM Traffic files name them.
absl::Status ReadYamlImageSize(const YAML::Node& root, const std::string& path,
                               CameraIntrinsics* intrinsics) {
  absl::StatusOr<int> w = YamlImageDimension(root, "image_width", path, "image_width");
  if (!w.ok()) return w.status();
  absl::StatusOr<int> h = YamlImageDimension(root, "image_height", path, "image_height");
  if (!h.ok()) return h.status();
  intrinsics->image_width_px = *w;
  intrinsics->image_height_px = *h;
  return absl::OkStatus();
}

// ---------------------------------------------------------------------------------------------
// ROS camera_info YAML (camera_calibration_parsers).

absl::StatusOr<CameraCalibration> ImportRos(const std::string& path, const ImportOptions& options) {
  absl::StatusOr<YAML::Node> root_or = LoadYamlMap(path);
  if (!root_or.ok()) return root_or.status();
  const YAML::Node& root = *root_or;
  CameraCalibration out;
  if (absl::Status st = ReadYamlImageSize(root, path, &out.intrinsics); !st.ok()) return st;
  if (root["camera_name"].IsDefined() && !root["camera_name"].IsNull()) {
    absl::StatusOr<std::string> name = YamlString(root["camera_name"], path + ": camera_name");
    if (!name.ok()) return name.status();
    out.camera_name = *name;
  }

  absl::StatusOr<Eigen::MatrixXd> k =
      YamlRowsColsData(root, "camera_matrix", path, "camera_matrix");
  if (!k.ok()) return k.status();
  if (absl::Status s = CheckShape(*k, 3, 3, path, "camera_matrix"); !s.ok()) return s;
  out.intrinsics.K = *k;

  absl::StatusOr<YAML::Node> model_node = Child(root, "distortion_model", path, "distortion_model");
  if (!model_node.ok()) return model_node.status();
  absl::StatusOr<std::string> model = YamlString(*model_node, path + ": distortion_model");
  if (!model.ok()) return model.status();
  absl::StatusOr<Eigen::MatrixXd> d =
      YamlRowsColsData(root, "distortion_coefficients", path, "distortion_coefficients");
  if (!d.ok()) return d.status();
  if (d->rows() > 1 && d->cols() > 1) {
    return absl::DataLossError(absl::StrCat(path, ": distortion_coefficients: expected 1xN, got ",
                                            d->rows(), "x", d->cols()));
  }
  out.intrinsics.distortion = Flatten(*d);
  const size_t n = out.intrinsics.distortion.size();
  // Both models use OpenCV's order: plumb_bob = k1 k2 p1 p2 k3, rational_polynomial adds k4 k5 k6.
  if (*model == "plumb_bob") {
    if (n != 0 && n != 4 && n != 5) {
      return absl::InvalidArgumentError(absl::StrCat(
          path, ": distortion_model plumb_bob takes 5 coefficients, the file has ", n));
    }
  } else if (*model == "rational_polynomial") {
    if (n != 0 && n != 8) {
      return absl::InvalidArgumentError(absl::StrCat(
          path, ": distortion_model rational_polynomial takes 8 coefficients, the file has ", n));
    }
  } else {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": distortion_model \"", *model,
                     "\" is not supported (plumb_bob, rational_polynomial)"));
  }

  absl::StatusOr<Eigen::MatrixXd> rect =
      YamlRowsColsData(root, "rectification_matrix", path, "rectification_matrix");
  if (!rect.ok()) return rect.status();
  if (absl::Status s = CheckShape(*rect, 3, 3, path, "rectification_matrix"); !s.ok()) return s;
  if (absl::Status s =
          CheckRotation(*rect, options.max_rotation_error, path + ": rectification_matrix");
      !s.ok()) {
    return s;
  }
  absl::StatusOr<Eigen::MatrixXd> p =
      YamlRowsColsData(root, "projection_matrix", path, "projection_matrix");
  if (!p.ok()) return p.status();
  if (absl::Status s = CheckShape(*p, 3, 4, path, "projection_matrix"); !s.ok()) return s;
  // A non-zero last column (Tx = -fx * baseline) is the second camera of a stereo pair, whose
  // pixels are not this monocular model's.
  const Eigen::Vector3d last = p->col(3);
  if (last.cwiseAbs().maxCoeff() > 1e-9 * std::max(1.0, std::abs((*p)(0, 0)))) {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": projection_matrix: last column [", last(0), " ", last(1), " ", last(2),
        "] is not zero: a stereo camera's; only monocular camera_info is imported"));
  }
  if (absl::Status s = CheckStatedName("camera", options.camera_name, out.camera_name, path);
      !s.ok()) {
    return s;
  }
  if (out.camera_name.empty()) {
    out.camera_name = options.camera_name.empty() ? Stem(path) : options.camera_name;
  }
  out.lidar_name = options.lidar_name;
  return out;
}

absl::Status ExportRos(const CameraCalibration& c, const std::string& path) {
  std::vector<double> d = c.intrinsics.distortion;
  std::string model;
  const size_t n = d.size();
  if (n == 0 || n == 4 || n == 5) {
    model = "plumb_bob";  // k3 = 0 (and all zero for none) is the same lens model
    d.resize(5, 0.0);
  } else {
    const bool beyond_rational_zero =
        std::all_of(d.begin() + std::min<size_t>(8, n), d.end(), [](double v) { return v == 0; });
    if (!beyond_rational_zero) {
      return absl::FailedPreconditionError(absl::StrCat(
          "ROS camera_info has no model for ", n,
          " distortion coefficients with non-zero thin-prism/tilt terms (plumb_bob: 5, "
          "rational_polynomial: 8)"));
    }
    model = "rational_polynomial";
    d.resize(8, 0.0);
  }
  auto data = [](const std::vector<double>& v) {
    std::vector<std::string> s;
    for (double x : v) s.push_back(Num(x));
    return absl::StrCat("[", absl::StrJoin(s, ", "), "]");
  };
  const Eigen::Matrix3d& k = c.intrinsics.K;
  std::vector<double> kv, pv;
  for (int r = 0; r < 3; ++r) {
    for (int col = 0; col < 3; ++col) kv.push_back(k(r, col));
    for (int col = 0; col < 3; ++col) pv.push_back(k(r, col));
    pv.push_back(0.0);  // monocular: P = [K | 0] (the undistorted image with the same K)
  }
  std::string text = absl::StrCat(
      "image_width: ", c.intrinsics.image_width_px, "\n",
      "image_height: ", c.intrinsics.image_height_px, "\n", "camera_name: ", c.camera_name, "\n",
      "camera_matrix:\n  rows: 3\n  cols: 3\n  data: ", data(kv), "\n", "distortion_model: ", model,
      "\n", "distortion_coefficients:\n  rows: 1\n  cols: ", d.size(), "\n  data: ", data(d), "\n",
      "rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n",
      "projection_matrix:\n  rows: 3\n  cols: 4\n  data: ", data(pv), "\n");
  return WriteText(path, text);
}

// ---------------------------------------------------------------------------------------------
// KITTI calib.txt.

absl::StatusOr<CameraCalibration> ImportKitti(const std::string& path,
                                              const ImportOptions& options) {
  absl::StatusOr<std::string> text = ReadText(path);
  if (!text.ok()) return text.status();
  std::map<std::string, std::vector<double>> values;
  std::istringstream lines(*text);
  std::string line;
  while (std::getline(lines, line)) {
    std::istringstream tokens(line);
    std::string key;
    if (!(tokens >> key)) continue;
    // "P2: ..." (object detection) or "R_rect ..." (tracking): the key with or without a colon.
    if (key.back() == ':') key.pop_back();
    std::vector<double>& v = values[key];
    v.clear();
    std::string token;
    while (tokens >> token) {
      absl::StatusOr<double> x =
          ParseNumber(token, absl::StrCat(path, ": ", key, "[", v.size(), "]"));
      if (!x.ok()) return x.status();
      v.push_back(*x);
    }
  }
  auto get = [&](std::initializer_list<const char*> keys, size_t count,
                 std::vector<double>* out) -> absl::StatusOr<bool> {
    for (const char* k : keys) {
      auto it = values.find(k);
      if (it == values.end()) continue;
      if (it->second.size() != count) {
        return absl::DataLossError(
            absl::StrCat(path, ": ", k, ": expected ", count, " numbers, got ", it->second.size()));
      }
      *out = it->second;
      return true;
    }
    return false;
  };
  std::vector<double> p2v, r0v, trv;
  absl::StatusOr<bool> has_p2 = get({"P2"}, 12, &p2v);
  if (!has_p2.ok()) return has_p2.status();
  if (!*has_p2) return absl::DataLossError(absl::StrCat(path, ": missing key P2"));
  absl::StatusOr<bool> has_tr = get({"Tr_velo_to_cam", "Tr_velo_cam"}, 12, &trv);
  if (!has_tr.ok()) return has_tr.status();
  absl::StatusOr<bool> has_r0 = get({"R0_rect", "R_rect"}, 9, &r0v);
  if (!has_r0.ok()) return has_r0.status();

  Matrix34d p2;
  for (int i = 0; i < 12; ++i) p2(i / 4, i % 4) = p2v[i];
  if (!(p2(2, 2) > 0)) {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": P2: entry (2,2) must be positive, got ", p2(2, 2)));
  }
  p2 /= p2(2, 2);
  const double scale = std::max(1.0, std::abs(p2(0, 0)));
  if (std::abs(p2(1, 0)) > 1e-9 * scale || std::abs(p2(2, 0)) > 1e-9 || std::abs(p2(2, 1)) > 1e-9) {
    return absl::InvalidArgumentError(absl::StrCat(
        path, ": P2: its left 3x3 is not upper-triangular (entries (1,0), (2,0), (2,1) = ",
        p2(1, 0), ", ", p2(2, 0), ", ", p2(2, 1), "): not a rectified camera's K [I | b]"));
  }
  CameraCalibration out;
  out.intrinsics.K = p2.leftCols<3>();
  out.intrinsics.K(1, 0) = out.intrinsics.K(2, 0) = out.intrinsics.K(2, 1) = 0;
  out.intrinsics.K(2, 2) = 1;
  std::string size_name;
  absl::StatusOr<ImageSize> size = RequiredImageSize(options, &size_name);
  if (!size.ok()) return size.status();
  if (size->width_px == 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        path,
        ": KITTI calib.txt carries no image size: give the camera's image (--image) or "
        "its size (--width and --height)"));
  }
  out.intrinsics.image_width_px = size->width_px;
  out.intrinsics.image_height_px = size->height_px;
  out.camera_name = options.camera_name;
  out.lidar_name = options.lidar_name;
  if (*has_tr) {
    if (!*has_r0) {
      return absl::DataLossError(
          absl::StrCat(path, ": missing key R0_rect (needed with Tr_velo_to_cam)"));
    }
    Eigen::Matrix3d r0;
    for (int i = 0; i < 9; ++i) r0(i / 3, i % 3) = r0v[i];
    if (absl::Status s = CheckRotation(r0, options.max_rotation_error, path + ": R0_rect");
        !s.ok()) {
      return s;
    }
    Eigen::Matrix4d tr = Eigen::Matrix4d::Identity();
    for (int i = 0; i < 12; ++i) tr(i / 4, i % 4) = trv[i];
    absl::StatusOr<Eigen::Isometry3d> tr_iso =
        ToIsometry(tr, options.max_rotation_error, path + ": Tr_velo_to_cam");
    if (!tr_iso.ok()) return tr_iso.status();
    // KITTI projects LiDAR points as P2 * R0_rect * Tr_velo_to_cam * X, where P2 = K [I | b]
    // with b the offset of camera 2 from the rectified reference camera 0 (its baseline):
    // K [I | b] Y = K (Y + b). So camera 2's frame is the rectified frame shifted by b.
    const Eigen::Vector3d b = out.intrinsics.K.inverse() * p2.col(3);
    Eigen::Isometry3d rect = Eigen::Isometry3d::Identity();
    rect.linear() = NearestRotation(r0);
    Eigen::Isometry3d t = Eigen::Translation3d(b) * rect * *tr_iso;
    t.linear() = NearestRotation(t.linear());
    out.T_camera_lidar = t;
    out.has_extrinsics = true;
  }
  return out;
}

absl::Status ExportKitti(const CameraCalibration& c, const std::string& path) {
  auto line = [](const std::string& key, const Eigen::MatrixXd& m) {
    std::vector<std::string> s;
    for (double v : Flatten(m)) s.push_back(Num(v));
    return absl::StrCat(key, ": ", absl::StrJoin(s, " "), "\n");
  };
  Matrix34d p = Matrix34d::Zero();
  p.leftCols<3>() = c.intrinsics.K;
  std::string text;
  for (const char* key : {"P0", "P1", "P2", "P3"}) text += line(key, p);
  text += line("R0_rect", Eigen::Matrix3d::Identity());
  if (c.has_extrinsics) {
    text += line("Tr_velo_to_cam", c.T_camera_lidar.matrix().topRows<3>());
    // No IMU: identity, so that readers which expect the line find it.
    text += line("Tr_imu_to_velo", Matrix34d::Identity());
  }
  return WriteText(path, text);
}

// ---------------------------------------------------------------------------------------------
// OpenCalib JSON.

// The one "<name>-<suffix>" object of an OpenCalib file.
absl::StatusOr<std::pair<std::string, YAML::Node>> OpenCalibEntry(const YAML::Node& root,
                                                                  const std::string& suffix,
                                                                  const std::string& path) {
  std::vector<std::string> keys;
  for (auto it = root.begin(); it != root.end(); ++it) {
    const std::string key = it->first.as<std::string>();
    if (absl::EndsWith(key, suffix) && it->second.IsMap()) keys.push_back(key);
  }
  if (keys.size() != 1) {
    return absl::DataLossError(
        absl::StrCat(path, ": expected one \"<name>", suffix, "\" object, found ", keys.size()));
  }
  return std::make_pair(keys[0], root[keys[0]]);
}

absl::StatusOr<CameraCalibration> ImportOpenCalib(const std::vector<std::string>& paths,
                                                  const ImportOptions& options) {
  const std::string& path = paths[0];
  absl::StatusOr<YAML::Node> root = LoadYamlMap(path);
  if (!root.ok()) return root.status();
  absl::StatusOr<std::pair<std::string, YAML::Node>> entry =
      OpenCalibEntry(*root, "-intrinsic", path);
  if (!entry.ok()) return entry.status();
  const std::string& key = entry->first;
  const YAML::Node& node = entry->second;
  CameraCalibration out;
  out.camera_name = key.substr(0, key.size() - std::string("-intrinsic").size());
  if (node["sensor_name"].IsDefined()) {
    absl::StatusOr<std::string> name = YamlString(node["sensor_name"], path + ": sensor_name");
    if (!name.ok()) return name.status();
    out.camera_name = *name;
  }
  absl::StatusOr<YAML::Node> param = Child(node, "param", path, key + ".param");
  if (!param.ok()) return param.status();
  const std::string pk = key + ".param.";
  absl::StatusOr<int> w = YamlImageDimension(*param, "img_dist_w", path, pk + "img_dist_w");
  if (!w.ok()) return w.status();
  absl::StatusOr<int> h = YamlImageDimension(*param, "img_dist_h", path, pk + "img_dist_h");
  if (!h.ok()) return h.status();
  out.intrinsics.image_width_px = *w;
  out.intrinsics.image_height_px = *h;
  absl::StatusOr<Eigen::MatrixXd> k = YamlRowsColsData(*param, "cam_K", path, pk + "cam_K");
  if (!k.ok()) return k.status();
  if (absl::Status s = CheckShape(*k, 3, 3, path, pk + "cam_K"); !s.ok()) return s;
  out.intrinsics.K = *k;
  absl::StatusOr<Eigen::MatrixXd> d = YamlRowsColsData(*param, "cam_dist", path, pk + "cam_dist");
  if (!d.ok()) return d.status();
  out.intrinsics.distortion = Flatten(*d);
  if (absl::Status s = CheckStatedName("camera", options.camera_name, out.camera_name, path);
      !s.ok()) {
    return s;
  }
  out.lidar_name = options.lidar_name;
  if (paths.size() < 2) return out;

  const std::string& ext_path = paths[1];
  absl::StatusOr<YAML::Node> ext_root = LoadYamlMap(ext_path);
  if (!ext_root.ok()) return ext_root.status();
  absl::StatusOr<std::pair<std::string, YAML::Node>> ext =
      OpenCalibEntry(*ext_root, "-extrinsic", ext_path);
  if (!ext.ok()) return ext.status();
  const std::string& ek = ext->first;
  const YAML::Node& en = ext->second;
  std::string lidar, target;
  // "<lidar>-to-<camera>-extrinsic"; sensor_name / target_sensor_name state the same.
  if (const size_t to = ek.find("-to-"); to != std::string::npos) {
    lidar = ek.substr(0, to);
    target = ek.substr(to + 4, ek.size() - std::string("-extrinsic").size() - to - 4);
  }
  const std::pair<const char*, std::string*> fields[] = {{"sensor_name", &lidar},
                                                         {"target_sensor_name", &target}};
  for (const auto& [field, value] : fields) {
    if (en[field].IsDefined()) {
      absl::StatusOr<std::string> s = YamlString(en[field], absl::StrCat(ext_path, ": ", field));
      if (!s.ok()) return s.status();
      *value = *s;
    }
  }
  if (!target.empty() && target != out.camera_name) {
    return absl::InvalidArgumentError(absl::StrCat(ext_path, ": maps LiDAR \"", lidar,
                                                   "\" into camera \"", target, "\", but ", path,
                                                   " is camera \"", out.camera_name, "\""));
  }
  if (absl::Status s = CheckStatedName("LiDAR", options.lidar_name, lidar, ext_path); !s.ok()) {
    return s;
  }
  absl::StatusOr<YAML::Node> ext_param = Child(en, "param", ext_path, ek + ".param");
  if (!ext_param.ok()) return ext_param.status();
  const std::string calib_key = ek + ".param.sensor_calib";
  absl::StatusOr<Eigen::MatrixXd> m =
      YamlRowsColsData(*ext_param, "sensor_calib", ext_path, calib_key);
  if (!m.ok()) return m.status();
  if (absl::Status s = CheckShape(*m, 4, 4, ext_path, calib_key); !s.ok()) return s;
  absl::StatusOr<Eigen::Isometry3d> t =
      ToIsometry(*m, options.max_rotation_error, absl::StrCat(ext_path, ": ", calib_key));
  if (!t.ok()) return t.status();
  out.T_camera_lidar = *t;
  out.has_extrinsics = true;
  out.lidar_name = lidar.empty() ? options.lidar_name : lidar;
  return out;
}

std::string OpenCalibMatrix(const Eigen::MatrixXd& m, const std::string& pad) {
  const std::string u = "    ";
  return absl::StrCat("{\n", pad, u, "\"rows\": ", m.rows(), ",\n", pad, u, "\"cols\": ", m.cols(),
                      ",\n", pad, u, "\"type\": 6,\n", pad, u, "\"continuous\": true,\n", pad, u,
                      "\"data\": ", JsonRows(m, pad + u, u), "\n", pad, "}");
}

absl::StatusOr<std::vector<std::string>> ExportOpenCalib(const CameraCalibration& c,
                                                         const std::string& dir,
                                                         const std::string& camera,
                                                         const std::string& lidar) {
  const std::string u = "    ";
  Eigen::MatrixXd d(1, c.intrinsics.distortion.size());
  for (size_t i = 0; i < c.intrinsics.distortion.size(); ++i) d(0, i) = c.intrinsics.distortion[i];
  const std::string p3 = u + u + u;
  const std::string intrinsic =
      absl::StrCat("{\n", u, "\"", camera, "-intrinsic\": {\n", u, u, "\"sensor_name\": \"", camera,
                   "\",\n", u, u, "\"target_sensor_name\": \"", camera, "\",\n", u, u,
                   "\"device_type\": \"camera\",\n", u, u, "\"param_type\": \"intrinsic\",\n", u, u,
                   "\"param\": {\n", p3, "\"img_dist_w\": ", c.intrinsics.image_width_px, ",\n", p3,
                   "\"img_dist_h\": ", c.intrinsics.image_height_px, ",\n", p3,
                   "\"cam_K\": ", OpenCalibMatrix(c.intrinsics.K, p3), ",\n", p3,
                   "\"cam_dist\": ", OpenCalibMatrix(d, p3), "\n", u, u, "}\n", u, "}\n}\n");
  std::vector<std::string> written;
  const std::string ipath = absl::StrCat(dir, "/", camera, "-intrinsic.json");
  if (absl::Status s = WriteText(ipath, intrinsic); !s.ok()) return s;
  written.push_back(ipath);
  if (c.has_extrinsics) {
    const std::string name = absl::StrCat(lidar, "-to-", camera, "-extrinsic");
    const std::string extrinsic = absl::StrCat(
        "{\n", u, "\"", name, "\": {\n", u, u, "\"sensor_name\": \"", lidar, "\",\n", u, u,
        "\"target_sensor_name\": \"", camera, "\",\n", u, u, "\"device_type\": \"relational\",\n",
        u, u, "\"param_type\": \"extrinsic\",\n", u, u, "\"param\": {\n", p3, "\"time_lag\": 0,\n",
        p3, "\"sensor_calib\": ", OpenCalibMatrix(c.T_camera_lidar.matrix(), p3), "\n", u, u, "}\n",
        u, "}\n}\n");
    const std::string epath = absl::StrCat(dir, "/", name, ".json");
    if (absl::Status s = WriteText(epath, extrinsic); !s.ok()) return s;
    written.push_back(epath);
  }
  return written;
}

// ---------------------------------------------------------------------------------------------
// TUM Traffic JSON.

// A TUM Traffic matrix value, or nullopt when the file leaves it blank: missing, [] or all -1
// (the dev-kit's placeholder, as in gps_position).
absl::StatusOr<std::optional<Eigen::MatrixXd>> TumOptional(const YAML::Node& root,
                                                           const std::string& key,
                                                           const std::string& path) {
  const YAML::Node n = root[key];
  if (!n.IsDefined() || n.IsNull() || (n.IsSequence() && n.size() == 0)) {
    return std::optional<Eigen::MatrixXd>();
  }
  Eigen::MatrixXd m;
  if (n.IsSequence() && n[0].IsSequence()) {
    absl::StatusOr<Eigen::MatrixXd> rows = YamlRows(n, path, key);
    if (!rows.ok()) return rows.status();
    m = *std::move(rows);
  } else {
    absl::StatusOr<std::vector<double>> v = YamlList(n, path, key);
    if (!v.ok()) return v.status();
    m = Eigen::Map<const Eigen::VectorXd>(v->data(), static_cast<Eigen::Index>(v->size()));
  }
  if (m.size() > 0 && (m.array() == -1.0).all()) return std::optional<Eigen::MatrixXd>();
  return std::optional<Eigen::MatrixXd>(std::move(m));
}

// A camera matrix stored as 3x3 or as 3x4 [K | 0].
absl::StatusOr<Eigen::Matrix3d> TumCameraMatrix(const Eigen::MatrixXd& m, const std::string& path,
                                                const std::string& key) {
  if (m.rows() != 3 || (m.cols() != 3 && m.cols() != 4)) {
    return absl::DataLossError(
        absl::StrCat(path, ": ", key, ": expected 3x3 or 3x4, got ", m.rows(), "x", m.cols()));
  }
  if (m.cols() == 4 && m.col(3).cwiseAbs().maxCoeff() != 0) {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": ", key, ": a 3x4 camera matrix must be [K | 0]"));
  }
  return Eigen::Matrix3d(m.leftCols<3>());
}

// P = lambda K [R | t] with K upper-triangular, positive diagonal, K(2,2) = 1, R a rotation.
struct PinholeFactors {
  Eigen::Matrix3d K;
  Eigen::Matrix3d R;
  Eigen::Vector3d t;
};
std::optional<PinholeFactors> RqDecompose(const Matrix34d& p) {
  const std::optional<Matrix34d> pn = NormalizeProjection(p);
  if (!pn) return std::nullopt;
  const Eigen::Matrix3d a = pn->leftCols<3>();
  // RQ from QR: with J the exchange matrix, (J A)^T = Q U gives A = (J U^T J)(J Q^T), an upper-
  // triangular times an orthogonal factor.
  Eigen::Matrix3d j;
  j << 0, 0, 1, 0, 1, 0, 1, 0, 0;
  const Eigen::HouseholderQR<Eigen::Matrix3d> qr((j * a).transpose());
  const Eigen::Matrix3d q = qr.householderQ();
  const Eigen::Matrix3d u = qr.matrixQR().triangularView<Eigen::Upper>();
  PinholeFactors f;
  f.K = j * u.transpose() * j;
  f.R = j * q.transpose();
  for (int i = 0; i < 3; ++i) {
    if (f.K(i, i) < 0) {
      f.K.col(i) *= -1;
      f.R.row(i) *= -1;
    }
  }
  // det A > 0 (normalised) and det K > 0 give det R = +1.
  f.t = f.K.triangularView<Eigen::Upper>().solve(Eigen::Vector3d(pn->col(3)));
  f.K /= f.K(2, 2);
  return f;
}

struct TumSource {
  std::string path;
  std::string key;
  Matrix34d P;
};

absl::StatusOr<std::optional<Matrix34d>> TumProjection(const YAML::Node& root,
                                                       const std::string& key,
                                                       const std::string& path) {
  absl::StatusOr<std::optional<Eigen::MatrixXd>> m = TumOptional(root, key, path);
  if (!m.ok()) return m.status();
  if (!m->has_value()) return std::optional<Matrix34d>();
  if (absl::Status s = CheckShape(**m, 3, 4, path, key); !s.ok()) return s;
  return std::optional<Matrix34d>(Matrix34d(**m));
}

// The camera file's own pose and projection (rotation_matrix, translation_matrix,
// projection_matrix) are not LiDAR -> camera: in the s110 files they map the station's s110_base
// frame into the camera (the dev-kit's "extrinsic base to south1 camera"), while
// projection_from_<lidar> maps LiDAR points. So projection_matrix is compared with K [R | t] from
// the same file only (not with projection_from_<lidar>). The dev-kit builds projection_matrix with
// calibrated_intrinsic_camera_matrix where the file has one (s110 south2, whose
// intrinsic_camera_matrix differs from it): both camera matrices are tried.
absl::Status CheckTumStationPose(const YAML::Node& root, const std::string& path,
                                 const Eigen::Matrix3d& k, const CameraIntrinsics& intrinsics,
                                 const ImportOptions& options) {
  absl::StatusOr<std::optional<Eigen::MatrixXd>> r = TumOptional(root, "rotation_matrix", path);
  if (!r.ok()) return r.status();
  absl::StatusOr<std::optional<Eigen::MatrixXd>> t = TumOptional(root, "translation_matrix", path);
  if (!t.ok()) return t.status();
  absl::StatusOr<std::optional<Matrix34d>> p = TumProjection(root, "projection_matrix", path);
  if (!p.ok()) return p.status();
  if (!r->has_value()) return absl::OkStatus();
  if (absl::Status s = CheckShape(**r, 3, 3, path, "rotation_matrix"); !s.ok()) return s;
  if (absl::Status s = CheckRotation(**r, options.max_rotation_error, path + ": rotation_matrix");
      !s.ok()) {
    return s;
  }
  if (!t->has_value() || !p->has_value()) return absl::OkStatus();
  if ((*t)->size() != 3) {
    return absl::DataLossError(
        absl::StrCat(path, ": translation_matrix: expected 3 numbers, got ", (*t)->size()));
  }
  Eigen::Isometry3d pose = Eigen::Isometry3d::Identity();
  pose.linear() = NearestRotation(**r);
  pose.translation() = Eigen::Map<const Eigen::Vector3d>((*t)->data());
  std::vector<std::pair<std::string, Eigen::Matrix3d>> cameras = {{"intrinsic_camera_matrix", k}};
  absl::StatusOr<std::optional<Eigen::MatrixXd>> calibrated =
      TumOptional(root, "calibrated_intrinsic_camera_matrix", path);
  if (!calibrated.ok()) return calibrated.status();
  if (calibrated->has_value()) {
    absl::StatusOr<Eigen::Matrix3d> kc =
        TumCameraMatrix(**calibrated, path, "calibrated_intrinsic_camera_matrix");
    if (!kc.ok()) return kc.status();
    cameras.emplace_back("calibrated_intrinsic_camera_matrix", *kc);
  }
  std::vector<std::string> figures;
  for (const auto& [name, kk] : cameras) {
    const Disagreement e =
        Compare(**p, ProjectionOf(kk, pose), intrinsics.image_width_px, intrinsics.image_height_px);
    if (e.ok(options.max_projection_error_px)) return absl::OkStatus();
    figures.push_back(absl::StrCat(e.Describe(), " with ", name));
  }
  return absl::InvalidArgumentError(absl::StrCat(
      path, ": projection_matrix disagrees with K [rotation_matrix | translation_matrix] by ",
      absl::StrJoin(figures, ", "), " (allowed ", options.max_projection_error_px, " px)"));
}

absl::StatusOr<CameraCalibration> ImportTum(const std::vector<std::string>& paths,
                                            const ImportOptions& options) {
  const std::string& path = paths[0];
  absl::StatusOr<YAML::Node> root_or = LoadYamlMap(path);
  if (!root_or.ok()) return root_or.status();
  const YAML::Node& root = *root_or;
  CameraCalibration out;
  if (absl::Status st = ReadYamlImageSize(root, path, &out.intrinsics); !st.ok()) return st;
  absl::StatusOr<YAML::Node> kn =
      Child(root, "intrinsic_camera_matrix", path, "intrinsic_camera_matrix");
  if (!kn.ok()) return kn.status();
  absl::StatusOr<Eigen::MatrixXd> km = YamlRows(*kn, path, "intrinsic_camera_matrix");
  if (!km.ok()) return km.status();
  absl::StatusOr<Eigen::Matrix3d> k = TumCameraMatrix(*km, path, "intrinsic_camera_matrix");
  if (!k.ok()) return k.status();
  out.intrinsics.K = *k;
  absl::StatusOr<YAML::Node> dn = Child(root, "dist_coefficients", path, "dist_coefficients");
  if (!dn.ok()) return dn.status();
  absl::StatusOr<std::vector<double>> dist = YamlList(*dn, path, "dist_coefficients");
  if (!dist.ok()) return dist.status();
  out.intrinsics.distortion = *dist;
  if (absl::Status s = CheckIntrinsics(out.intrinsics, path); !s.ok()) return s;
  if (absl::Status s = CheckTumStationPose(root, path, *k, out.intrinsics, options); !s.ok()) {
    return s;
  }
  // The camera files do not name their camera: the file name does (the LiDAR files use it).
  const std::string camera_stem = Stem(path);

  // LiDAR -> this camera projections in the camera file, by LiDAR name.
  std::map<std::string, TumSource> from_camera_file;
  const std::string from = "projection_from_";
  for (auto it = root.begin(); it != root.end(); ++it) {
    const std::string key = it->first.as<std::string>();
    if (!absl::StartsWith(key, from)) continue;
    absl::StatusOr<std::optional<Matrix34d>> p = TumProjection(root, key, path);
    if (!p.ok()) return p.status();
    if (p->has_value()) from_camera_file[key.substr(from.size())] = {path, key, **p};
  }
  std::optional<TumSource> chosen, second;
  std::string lidar;
  if (paths.size() > 1) {
    const std::string& lidar_path = paths[1];
    absl::StatusOr<YAML::Node> lroot_or = LoadYamlMap(lidar_path);
    if (!lroot_or.ok()) return lroot_or.status();
    const YAML::Node& lroot = *lroot_or;
    const std::string into = "projection_matrix_into_";
    std::map<std::string, TumSource> into_camera;
    for (auto it = lroot.begin(); it != lroot.end(); ++it) {
      const std::string key = it->first.as<std::string>();
      if (!absl::StartsWith(key, into)) continue;
      absl::StatusOr<std::optional<Matrix34d>> p = TumProjection(lroot, key, lidar_path);
      if (!p.ok()) return p.status();
      if (p->has_value()) into_camera[key.substr(into.size())] = {lidar_path, key, **p};
    }
    std::vector<std::string> choices;
    for (const auto& [name, src] : into_camera) choices.push_back(name);
    std::string camera = options.camera_name;
    if (camera.empty()) {
      if (into_camera.count(camera_stem)) {
        camera = camera_stem;
      } else if (into_camera.size() == 1) {
        camera = into_camera.begin()->first;
      }
    }
    if (!into_camera.count(camera)) {
      return absl::InvalidArgumentError(
          absl::StrCat(lidar_path, ": no projection_matrix_into_<camera> for camera \"",
                       camera.empty() ? camera_stem : camera, "\"; give --camera_name, one of ",
                       choices.empty() ? std::string("(none)") : Quoted(choices)));
    }
    lidar = options.lidar_name.empty() ? Stem(lidar_path) : options.lidar_name;
    second = into_camera[camera];
    if (from_camera_file.count(lidar)) chosen = from_camera_file[lidar];
    out.camera_name = camera;
  } else {
    std::vector<std::string> choices;
    for (const auto& [name, src] : from_camera_file) choices.push_back(name);
    lidar = options.lidar_name;
    if (lidar.empty() && from_camera_file.size() == 1) lidar = from_camera_file.begin()->first;
    if (!lidar.empty() && from_camera_file.count(lidar)) {
      chosen = from_camera_file[lidar];
    } else if (!lidar.empty() || from_camera_file.size() > 1) {
      return absl::InvalidArgumentError(
          absl::StrCat(path, ": ",
                       lidar.empty() ? std::string("projections from several LiDARs")
                                     : absl::StrCat("no projection_from_", lidar),
                       "; name the LiDAR (roadcalib import/convert --lidar_name) as one of ",
                       choices.empty() ? std::string("(none)") : Quoted(choices)));
    }
    out.camera_name = options.camera_name.empty() ? camera_stem : options.camera_name;
  }
  // A second, independent statement of the same pair's P must agree with the first.
  if (chosen && second) {
    const Disagreement e = Compare(chosen->P, second->P, out.intrinsics.image_width_px,
                                   out.intrinsics.image_height_px);
    if (!e.ok(options.max_projection_error_px)) {
      return absl::InvalidArgumentError(absl::StrCat(
          chosen->path, ": ", chosen->key, " and ", second->path, ": ", second->key,
          " disagree by ", e.Describe(), " (allowed ", options.max_projection_error_px, " px)"));
    }
  } else if (second) {
    chosen = second;
  }
  if (!chosen) {
    if (options.tumtraf_camera == TumProjectionCamera::kFromProjection) {
      return absl::InvalidArgumentError(
          absl::StrCat(path,
                       ": --tumtraf_camera projection needs a LiDAR -> camera projection; the "
                       "file(s) hold none"));
    }
    return out;
  }
  const std::string where = absl::StrCat(chosen->path, ": ", chosen->key);
  const std::optional<PinholeFactors> rq = RqDecompose(chosen->P);
  if (!rq) return absl::InvalidArgumentError(absl::StrCat(where, ": singular projection matrix"));
  Eigen::Isometry3d t = Eigen::Isometry3d::Identity();
  if (options.tumtraf_camera == TumProjectionCamera::kFromProjection) {
    // K (2,2) = 1 and the lower entries are zero by construction; the skew K(0,1) has no place in
    // OpenCV's model and is dropped: the consistency check below bounds what that costs.
    out.intrinsics.K = rq->K;
    out.intrinsics.K(0, 1) = 0;
    out.intrinsics.K(1, 0) = out.intrinsics.K(2, 0) = out.intrinsics.K(2, 1) = 0;
    out.intrinsics.K(2, 2) = 1;
    out.intrinsics.distortion.clear();
    if (absl::Status s = CheckIntrinsics(out.intrinsics, where); !s.ok()) return s;
    if (absl::Status s = CheckRotation(rq->R, options.max_rotation_error, where); !s.ok()) return s;
    t.linear() = NearestRotation(rq->R);
    t.translation() = rq->t;
  } else {
    // [R | t] ~ K^-1 P: scale so that det R = 1 (P was normalised to positive depth in front).
    const Matrix34d m = out.intrinsics.K.inverse() * *NormalizeProjection(chosen->P);
    const double s = std::cbrt(m.leftCols<3>().determinant());
    const Eigen::Matrix3d r = m.leftCols<3>() / s;
    if (absl::Status st =
            CheckRotation(r, options.max_rotation_error,
                          absl::StrCat(where, ": K^-1 P (K: intrinsic_camera_matrix)"));
        !st.ok()) {
      return absl::InvalidArgumentError(absl::StrCat(
          st.message(),
          ". P is not K [R | t] with this file's K: its own camera matrix (RQ) has fx ",
          rq->K(0, 0), ", fy ", rq->K(1, 1), ", cx ", rq->K(0, 2), ", cy ", rq->K(1, 2),
          " against ", out.intrinsics.K(0, 0), ", ", out.intrinsics.K(1, 1), ", ",
          out.intrinsics.K(0, 2), ", ", out.intrinsics.K(1, 2),
          "; --tumtraf_camera projection imports P's own pinhole camera"));
    }
    t.linear() = NearestRotation(r);
    t.translation() = m.col(3) / s;
  }
  const Disagreement e = Compare(chosen->P, ProjectionOf(out.intrinsics.K, t),
                                 out.intrinsics.image_width_px, out.intrinsics.image_height_px);
  if (!e.ok(options.max_projection_error_px)) {
    return absl::InvalidArgumentError(absl::StrCat(where, ": P disagrees with K [R | t] by ",
                                                   e.Describe(), " (allowed ",
                                                   options.max_projection_error_px, " px)"));
  }
  out.T_camera_lidar = t;
  out.has_extrinsics = true;
  out.lidar_name = lidar;
  return out;
}

absl::Status ExportTum(const CameraCalibration& c, const std::string& path,
                       const std::string& lidar) {
  const std::string u = "  ";
  Eigen::MatrixXd k34 = Eigen::MatrixXd::Zero(3, 4);
  k34.leftCols(3) = c.intrinsics.K;
  std::string text =
      absl::StrCat("{\n", u, "\"image_width\": ", c.intrinsics.image_width_px, ",\n", u,
                   "\"image_height\": ", c.intrinsics.image_height_px, ",\n", u,
                   "\"intrinsic_camera_matrix\": ", JsonRows(k34, u, u), ",\n", u,
                   "\"dist_coefficients\": ", JsonList(c.intrinsics.distortion, u, u));
  if (c.has_extrinsics) {
    absl::StrAppend(&text, ",\n", u, "\"projection_from_", lidar,
                    "\": ", JsonRows(ProjectionOf(c.intrinsics.K, c.T_camera_lidar), u, u));
  }
  absl::StrAppend(&text, "\n}\n");
  return WriteText(path, text);
}

// ---------------------------------------------------------------------------------------------

absl::Status CheckExportName(const std::string& name, const char* what) {
  const bool plain =
      !name.empty() && name[0] != '.' && std::all_of(name.begin(), name.end(), [](char ch) {
        return absl::ascii_isalnum(static_cast<unsigned char>(ch)) || ch == '_' || ch == '-' ||
               ch == '.';
      });
  if (plain) return absl::OkStatus();
  return absl::InvalidArgumentError(absl::StrCat(
      what, " \"", name, "\": not a plain file name (letters, digits, '_', '-', '.')"));
}

absl::StatusOr<CameraCalibration> ImportImpl(CalibFormat format,
                                             const std::vector<std::string>& paths,
                                             const ImportOptions& options) {
  switch (format) {
    case CalibFormat::kOpenCvYaml:
      return ImportOpenCv(paths[0], options);
    case CalibFormat::kRosCameraInfo:
      return ImportRos(paths[0], options);
    case CalibFormat::kKittiCalib:
      return ImportKitti(paths[0], options);
    case CalibFormat::kOpenCalibJson:
      return ImportOpenCalib(paths, options);
    case CalibFormat::kTumTrafficJson:
      return ImportTum(paths, options);
  }
  return absl::InvalidArgumentError("unknown calibration format");
}

}  // namespace

absl::StatusOr<CalibFormat> CalibFormatFromName(const std::string& name) {
  const std::string n = absl::AsciiStrToLower(name);
  for (CalibFormat f :
       {CalibFormat::kOpenCvYaml, CalibFormat::kRosCameraInfo, CalibFormat::kKittiCalib,
        CalibFormat::kOpenCalibJson, CalibFormat::kTumTrafficJson}) {
    if (n == CalibFormatName(f)) return f;
  }
  return absl::InvalidArgumentError(absl::StrCat(
      "unknown calibration format \"", name, "\"; known: opencv, ros, kitti, opencalib, tumtraf"));
}

const char* CalibFormatName(CalibFormat format) {
  switch (format) {
    case CalibFormat::kOpenCvYaml:
      return "opencv";
    case CalibFormat::kRosCameraInfo:
      return "ros";
    case CalibFormat::kKittiCalib:
      return "kitti";
    case CalibFormat::kOpenCalibJson:
      return "opencalib";
    case CalibFormat::kTumTrafficJson:
      return "tumtraf";
  }
  return "unknown";
}

absl::Status ImportOptions::Validate() const {
  if (!(max_rotation_error > 0) || !std::isfinite(max_rotation_error)) {
    return absl::InvalidArgumentError(
        absl::StrCat("ImportOptions::max_rotation_error: must be positive and finite, got ",
                     max_rotation_error));
  }
  if (!(max_projection_error_px > 0) || !std::isfinite(max_projection_error_px)) {
    return absl::InvalidArgumentError(
        absl::StrCat("ImportOptions::max_projection_error_px: must be positive and finite, got ",
                     max_projection_error_px));
  }
  if (image_width_px < 0 || image_height_px < 0 || (image_width_px > 0) != (image_height_px > 0)) {
    return absl::InvalidArgumentError(
        absl::StrCat("--width and --height: both positive or both unset, got ", image_width_px, "x",
                     image_height_px));
  }
  if (tumtraf_camera != TumProjectionCamera::kCameraFile &&
      tumtraf_camera != TumProjectionCamera::kFromProjection) {
    return absl::InvalidArgumentError("ImportOptions::tumtraf_camera: unknown value");
  }
  return absl::OkStatus();
}

absl::Status ExportOptions::Validate() const { return absl::OkStatus(); }

absl::StatusOr<CameraCalibration> ImportCalibration(CalibFormat format,
                                                    const std::vector<std::string>& paths,
                                                    const ImportOptions& options) {
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  const bool two = format == CalibFormat::kOpenCalibJson || format == CalibFormat::kTumTrafficJson;
  if (paths.empty() || paths.size() > (two ? 2u : 1u)) {
    return absl::InvalidArgumentError(absl::StrCat(CalibFormatName(format), " import takes ",
                                                   two ? "1 or 2 files" : "1 file", ", got ",
                                                   paths.size()));
  }
  const std::string joined = absl::StrJoin(paths, ", ");
  try {
    absl::StatusOr<CameraCalibration> out = ImportImpl(format, paths, options);
    if (!out.ok()) return out.status();
    if (absl::Status s = CheckIntrinsics(out->intrinsics, paths[0]); !s.ok()) return s;
    if (absl::Status s = CheckImageSize(out->intrinsics, paths[0], options); !s.ok()) return s;
    return out;
  } catch (const cv::Exception& e) {
    return absl::DataLossError(absl::StrCat(joined, ": ", e.what()));
  } catch (const YAML::Exception& e) {
    return absl::DataLossError(absl::StrCat(joined, ": ", e.what()));
  } catch (const std::exception& e) {
    return absl::DataLossError(absl::StrCat(joined, ": ", e.what()));
  }
}

absl::StatusOr<std::vector<std::string>> ExportCalibration(CalibFormat format,
                                                           const CameraCalibration& calibration,
                                                           const std::string& out_dir,
                                                           const ExportOptions& options) {
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  CameraCalibration c = calibration;
  if (absl::Status s = CheckIntrinsics(c.intrinsics, "calibration.intrinsics"); !s.ok()) return s;
  if (c.has_extrinsics) {
    if (!c.T_camera_lidar.matrix().allFinite()) {
      return absl::InvalidArgumentError("calibration.T_camera_lidar: not finite");
    }
    if (absl::Status s =
            CheckRotation(c.T_camera_lidar.linear(), 1e-6, "calibration.T_camera_lidar");
        !s.ok()) {
      return s;
    }
  }
  const std::string camera = c.camera_name.empty() ? "camera" : c.camera_name;
  const std::string lidar = c.lidar_name.empty() ? "lidar" : c.lidar_name;
  if (absl::Status s = CheckExportName(camera, "camera_name"); !s.ok()) return s;
  if (absl::Status s = CheckExportName(lidar, "lidar_name"); !s.ok()) return s;
  c.camera_name = camera;
  if (format == CalibFormat::kKittiCalib) {
    const bool distorted =
        std::any_of(c.intrinsics.distortion.begin(), c.intrinsics.distortion.end(),
                    [](double v) { return v != 0; });
    if (distorted && !options.drop_distortion) {
      return absl::FailedPreconditionError(absl::StrCat(
          "KITTI calib.txt has no distortion model and the calibration has ",
          c.intrinsics.distortion.size(),
          " distortion coefficients, not all zero; set drop_distortion (roadcalib export "
          "--drop_distortion true) to write K alone (valid for undistorted images only)"));
    }
  }
  try {
    std::error_code ec;
    std::filesystem::create_directories(out_dir, ec);
    if (ec || !std::filesystem::is_directory(out_dir)) {
      return absl::InternalError(
          absl::StrCat(out_dir, ": cannot create directory: ", ec.message()));
    }
    std::vector<std::string> written;
    std::string path;
    absl::Status st;
    switch (format) {
      case CalibFormat::kOpenCvYaml:
        path = absl::StrCat(out_dir, "/", camera, ".yaml");
        st = ExportOpenCv(c, path);
        break;
      case CalibFormat::kRosCameraInfo:
        path = absl::StrCat(out_dir, "/", camera, "_camera_info.yaml");
        st = ExportRos(c, path);
        break;
      case CalibFormat::kKittiCalib:
        path = absl::StrCat(out_dir, "/calib.txt");
        st = ExportKitti(c, path);
        break;
      case CalibFormat::kOpenCalibJson:
        return ExportOpenCalib(c, out_dir, camera, lidar);
      case CalibFormat::kTumTrafficJson:
        path = absl::StrCat(out_dir, "/", camera, ".json");
        st = ExportTum(c, path, lidar);
        break;
    }
    if (!st.ok()) return st;
    written.push_back(path);
    return written;
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat(out_dir, ": ", e.what()));
  } catch (const std::exception& e) {
    return absl::InternalError(absl::StrCat(out_dir, ": ", e.what()));
  }
}

}  // namespace roadcalib
