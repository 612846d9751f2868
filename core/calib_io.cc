#include "core/calib_io.h"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <opencv2/core.hpp>
#include <sstream>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "core/camera.h"

namespace roadcalib {
namespace {

cv::FileNode FirstOf(const cv::FileStorage& fs, std::initializer_list<const char*> keys) {
  for (const char* k : keys) {
    cv::FileNode n = fs[k];
    if (!n.empty()) return n;
  }
  return cv::FileNode();
}

// The image size both file kinds carry, under the bundle's or OpenCV's tutorial key names.
absl::Status ReadImageSize(const cv::FileStorage& fs, const std::string& path, int* width_px,
                           int* height_px) {
  cv::FileNode w = FirstOf(fs, {"image_width", "image_Width"});
  cv::FileNode h = FirstOf(fs, {"image_height", "image_Height"});
  if (w.empty() || h.empty()) {
    return absl::DataLossError(absl::StrCat(path, ": missing image_width or image_height"));
  }
  // A whole number: FileNode's int conversion would round 1920.5, and read text as 0.
  for (const cv::FileNode& n : {w, h}) {
    const double v = n.isInt() || n.isReal() ? static_cast<double>(n) : std::nan("");
    if (!(v == std::floor(v)) || std::abs(v) > 1e9) {
      return absl::DataLossError(
          absl::StrCat(path, ": ", n.name(), ": must be a whole number of pixels, got '",
                       n.isString() ? static_cast<std::string>(n) : absl::StrCat(v), "'"));
    }
  }
  *width_px = static_cast<int>(static_cast<double>(w));
  *height_px = static_cast<int>(static_cast<double>(h));
  return absl::OkStatus();
}

}  // namespace

absl::Status CheckReadableFile(const std::string& path) {
  std::error_code ec;
  const std::filesystem::file_status st = std::filesystem::status(path, ec);
  if (!std::filesystem::exists(st)) {
    return absl::NotFoundError(absl::StrCat(path, ": no such file"));
  }
  if (std::filesystem::is_directory(st)) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": is a directory, not a file"));
  }
  // A pipe (--pixels /dev/stdin, a named pipe) is read once, by the caller: opening it here
  // would wait for its writer.
  if (!std::filesystem::is_regular_file(st)) return absl::OkStatus();
  if (!std::ifstream(path, std::ios::binary)) {
    return absl::PermissionDeniedError(absl::StrCat(path, ": cannot be opened for reading"));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::string> ReadFileStorageText(const std::string& path) {
  if (absl::Status s = CheckReadableFile(path); !s.ok()) return s;
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::PermissionDeniedError(absl::StrCat(path, ": cannot be opened for reading"));
  std::ostringstream ss;
  ss << in.rdbuf();
  std::string text = ss.str();
  if (absl::StartsWith(text, "\xEF\xBB\xBF")) text.erase(0, 3);
  return text;
}

absl::StatusOr<CameraIntrinsics> ReadOpenCvIntrinsics(const std::string& path) {
  absl::StatusOr<std::string> text = ReadFileStorageText(path);
  if (!text.ok()) return text.status();
  try {
    cv::FileStorage fs(*text, cv::FileStorage::READ | cv::FileStorage::MEMORY);
    if (!fs.isOpened()) return absl::DataLossError(absl::StrCat(path, ": not a readable YAML"));
    CameraIntrinsics out;
    if (absl::Status st = ReadImageSize(fs, path, &out.image_width_px, &out.image_height_px);
        !st.ok()) {
      return st;
    }
    cv::Mat K, D;
    // Each matrix read on its own, so that a malformed one is named (rows x cols not matching
    // its data, say), not only the file.
    auto read = [&](std::initializer_list<const char*> keys, cv::Mat* mat) -> absl::Status {
      try {
        FirstOf(fs, keys) >> *mat;
      } catch (const cv::Exception& e) {
        return absl::DataLossError(
            absl::StrCat(path, ": ", *keys.begin(), ": not a valid !!opencv-matrix (", e.err, ")"));
      }
      return absl::OkStatus();
    };
    if (absl::Status st = read({"camera_matrix", "Camera_Matrix"}, &K); !st.ok()) return st;
    if (absl::Status st = read({"distortion_coefficients", "Distortion_Coefficients"}, &D);
        !st.ok()) {
      return st;
    }
    if (K.empty() || K.rows != 3 || K.cols != 3) {
      return absl::DataLossError(absl::StrCat(path, ": camera_matrix missing or not 3x3"));
    }
    K.convertTo(K, CV_64F);
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) out.K(r, c) = K.at<double>(r, c);
    }
    // The format requires it: a file without it is more often a wrong or partial file than a
    // pinhole lens (which writes four zeros), and zero distortion would then pass unseen.
    if (D.empty()) {
      return absl::InvalidArgumentError(absl::StrCat(
          path,
          ": distortion_coefficients missing (1x4, 1x5, 1x8, 1x12 or 1x14; 0 0 0 0 for a "
          "lens without distortion)"));
    }
    D.convertTo(D, CV_64F);
    D = D.reshape(1, 1);
    for (int i = 0; i < D.cols; ++i) out.distortion.push_back(D.at<double>(0, i));
    if (absl::Status s = ValidateIntrinsics(out); !s.ok()) {
      return absl::InvalidArgumentError(absl::StrCat(path, ": ", s.message()));
    }
    return out;
  } catch (const cv::Exception& e) {
    // e.err is OpenCV's reason alone ("Input file is invalid"); what() adds its source lines.
    return absl::DataLossError(absl::StrCat(path, ": not a valid OpenCV YAML file (", e.err, ")"));
  }
}

void WriteOpenCvIntrinsicsKeys(cv::FileStorage& fs, const CameraIntrinsics& in) {
  fs << "image_width" << in.image_width_px << "image_height" << in.image_height_px;
  cv::Mat K(3, 3, CV_64F);
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) K.at<double>(r, c) = in.K(r, c);
  }
  // No distortion is written as four zeros: the format needs 1x4 at least.
  cv::Mat D = cv::Mat::zeros(1, std::max<int>(4, static_cast<int>(in.distortion.size())), CV_64F);
  for (size_t i = 0; i < in.distortion.size(); ++i) {
    D.at<double>(0, static_cast<int>(i)) = in.distortion[i];
  }
  fs << "camera_matrix" << K << "distortion_coefficients" << D;
}

absl::Status WriteOpenCvIntrinsics(const std::string& path, const CameraIntrinsics& in) {
  try {
    cv::FileStorage fs(path, cv::FileStorage::WRITE);
    if (!fs.isOpened()) return absl::InternalError(absl::StrCat(path, ": cannot write"));
    WriteOpenCvIntrinsicsKeys(fs, in);
    return absl::OkStatus();
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat(path, ": ", e.what()));
  }
}

absl::StatusOr<CornerFile> ReadCornersYaml(const std::string& path) {
  absl::StatusOr<std::string> text = ReadFileStorageText(path);
  if (!text.ok()) return text.status();
  try {
    cv::FileStorage fs(*text, cv::FileStorage::READ | cv::FileStorage::MEMORY);
    if (!fs.isOpened()) return absl::DataLossError(absl::StrCat(path, ": not a readable YAML"));
    CornerFile out;
    if (absl::Status st = ReadImageSize(fs, path, &out.image_width_px, &out.image_height_px);
        !st.ok()) {
      return st;
    }
    cv::Mat pts;
    FirstOf(fs, {"image_points", "Image_points"}) >> pts;
    if (pts.empty() || pts.channels() != 2) {
      return absl::DataLossError(
          absl::StrCat(path, ": image_points missing or not a 2-channel views x corners matrix"));
    }
    pts.convertTo(pts, CV_32FC2);
    for (int v = 0; v < pts.rows; ++v) {
      CornerView view;
      view.name = absl::StrCat("view", v);
      for (int c = 0; c < pts.cols; ++c) {
        const cv::Vec2f p = pts.at<cv::Vec2f>(v, c);
        view.corners_px.emplace_back(p[0], p[1]);
      }
      out.views.push_back(std::move(view));
    }
    return out;
  } catch (const cv::Exception& e) {
    // e.err is OpenCV's reason alone ("Input file is invalid"); what() adds its source lines.
    return absl::DataLossError(absl::StrCat(path, ": not a valid OpenCV YAML file (", e.err, ")"));
  }
}

}  // namespace roadcalib
