#include "core/intrinsics.h"

#include <algorithm>
#include <cmath>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "core/camera.h"

namespace roadcalib {
namespace {

absl::Status ValidateBoard(const CheckerboardSpec& board) {
  if (board.inner_corners_cols < 2 || board.inner_corners_rows < 2) {
    return absl::InvalidArgumentError(absl::StrCat("board: need at least 2x2 inner corners, got ",
                                                   board.inner_corners_cols, "x",
                                                   board.inner_corners_rows));
  }
  if (!std::isfinite(board.square_size_m) || !(board.square_size_m > 0)) {
    return absl::InvalidArgumentError(
        absl::StrCat("board.square_size_m: must be positive, got ", board.square_size_m));
  }
  return absl::OkStatus();
}

int ModelFlags(int num_distortion_coeffs) {
  switch (num_distortion_coeffs) {
    case 4:
      return cv::CALIB_FIX_K3;
    case 8:
      return cv::CALIB_RATIONAL_MODEL;
    case 12:
      return cv::CALIB_RATIONAL_MODEL | cv::CALIB_THIN_PRISM_MODEL;
    case 14:
      return cv::CALIB_RATIONAL_MODEL | cv::CALIB_THIN_PRISM_MODEL | cv::CALIB_TILTED_MODEL;
    default:
      return 0;
  }
}

// Board corners in the board's plane, in the row-major order of cv::findChessboardCorners.
std::vector<cv::Point3f> BoardPoints(const CheckerboardSpec& board) {
  std::vector<cv::Point3f> pts;
  const float s = static_cast<float>(board.square_size_m);
  for (int r = 0; r < board.inner_corners_rows; ++r) {
    for (int c = 0; c < board.inner_corners_cols; ++c) pts.emplace_back(c * s, r * s, 0.0f);
  }
  return pts;
}

absl::StatusOr<IntrinsicsResult> Calibrate(const CheckerboardSpec& board, int width, int height,
                                           const std::vector<CornerView>& views,
                                           const IntrinsicsOptions& options,
                                           IntrinsicsResult result) {
  if (absl::Status s = ValidateIntrinsicsOptions(options); !s.ok()) return s;
  if (absl::Status s = ValidateBoard(board); !s.ok()) return s;
  if (width <= 0 || height <= 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("image size: must be positive, got ", width, "x", height));
  }
  const size_t expected = static_cast<size_t>(board.inner_corners_cols) * board.inner_corners_rows;
  const std::vector<cv::Point3f> board_pts = BoardPoints(board);
  std::vector<std::vector<cv::Point3f>> object_points;
  std::vector<std::vector<cv::Point2f>> image_points;
  for (size_t v = 0; v < views.size(); ++v) {
    const CornerView& view = views[v];
    if (view.corners_px.size() != expected) {
      result.skipped_views.push_back(view.name);
      result.skipped_reasons.push_back(
          absl::StrCat("expected ", expected, " corners, got ", view.corners_px.size()));
      continue;
    }
    std::vector<cv::Point2f> pts;
    for (size_t i = 0; i < view.corners_px.size(); ++i) {
      const Eigen::Vector2f& c = view.corners_px[i];
      if (!c.allFinite()) {
        return absl::InvalidArgumentError(
            absl::StrCat("views[", v, "].corners_px[", i, "]: not finite"));
      }
      pts.emplace_back(c.x(), c.y());
    }
    object_points.push_back(board_pts);
    image_points.push_back(std::move(pts));
    result.used_views.push_back(view.name);
  }
  if (static_cast<int>(image_points.size()) < options.min_views) {
    std::vector<std::string> skipped;
    for (size_t i = 0; i < result.skipped_views.size(); ++i) {
      skipped.push_back(
          absl::StrCat(result.skipped_views[i], " (", result.skipped_reasons[i], ")"));
    }
    return absl::FailedPreconditionError(
        absl::StrCat("only ", image_points.size(), " usable views, need ", options.min_views,
                     skipped.empty() ? "" : "; skipped: ", absl::StrJoin(skipped, ", ")));
  }

  const int flags = ModelFlags(options.num_distortion_coeffs) | options.opencv_flags;
  // Without CALIB_USE_INTRINSIC_GUESS OpenCV only reads fx/fy (for the fixed aspect ratio) from
  // the initial matrix and puts the principal point at ((w-1)/2, (h-1)/2).
  cv::Mat camera_matrix = cv::Mat::eye(3, 3, CV_64F);
  if (flags & cv::CALIB_FIX_ASPECT_RATIO) {
    camera_matrix.at<double>(0, 0) = options.fixed_aspect_ratio;
  }
  // OpenCV insists that the vector is no longer than the model the flags select.
  cv::Mat dist = cv::Mat::zeros(std::max(5, options.num_distortion_coeffs), 1, CV_64F);
  std::vector<cv::Mat> rvecs, tvecs;
  cv::calibrateCamera(object_points, image_points, cv::Size(width, height), camera_matrix, dist,
                      rvecs, tvecs, flags);

  // Per-view and overall RMS as in OpenCV's calibration tutorial (Avg_Reprojection_Error).
  double total_sq = 0;
  size_t total_n = 0;
  for (size_t v = 0; v < image_points.size(); ++v) {
    std::vector<cv::Point2f> projected;
    cv::projectPoints(object_points[v], rvecs[v], tvecs[v], camera_matrix, dist, projected);
    double sq = 0;
    for (size_t i = 0; i < projected.size(); ++i) {
      const cv::Point2f d = projected[i] - image_points[v][i];
      sq += static_cast<double>(d.x) * d.x + static_cast<double>(d.y) * d.y;
    }
    result.per_view_rms_error_px.push_back(std::sqrt(sq / projected.size()));
    total_sq += sq;
    total_n += projected.size();
  }
  result.rms_reprojection_error_px = std::sqrt(total_sq / total_n);

  CameraIntrinsics& in = result.intrinsics;
  in.image_width_px = width;
  in.image_height_px = height;
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) in.K(r, c) = camera_matrix.at<double>(r, c);
  }
  in.distortion.resize(options.num_distortion_coeffs);
  for (int i = 0; i < options.num_distortion_coeffs; ++i) in.distortion[i] = dist.at<double>(i);
  if (absl::Status s = ValidateIntrinsics(in); !s.ok()) {
    return absl::FailedPreconditionError(
        absl::StrCat("calibration produced unusable intrinsics: ", s.message()));
  }
  return result;
}

// Corners of one image, or an empty vector when the board is not found.
std::vector<cv::Point2f> DetectCorners(const cv::Mat& gray, const CheckerboardSpec& board) {
  const cv::Size pattern(board.inner_corners_cols, board.inner_corners_rows);
  std::vector<cv::Point2f> corners;
  const int flags =
      cv::CALIB_CB_ADAPTIVE_THRESH | cv::CALIB_CB_NORMALIZE_IMAGE | cv::CALIB_CB_FAST_CHECK;
  if (cv::findChessboardCorners(gray, pattern, corners, flags)) {
    cv::cornerSubPix(gray, corners, cv::Size(11, 11), cv::Size(-1, -1),
                     cv::TermCriteria(cv::TermCriteria::EPS + cv::TermCriteria::COUNT, 30, 0.001));
    return corners;
  }
  // The sector-based detector is more robust to blur and uneven light; it refines on its own.
  corners.clear();
  if (cv::findChessboardCornersSB(gray, pattern, corners, cv::CALIB_CB_NORMALIZE_IMAGE)) {
    return corners;
  }
  return {};
}

}  // namespace

absl::Status ValidateIntrinsicsOptions(const IntrinsicsOptions& options) {
  const int n = options.num_distortion_coeffs;
  if (n != 4 && n != 5 && n != 8 && n != 12 && n != 14) {
    return absl::InvalidArgumentError(
        absl::StrCat("options.num_distortion_coeffs: must be 4, 5, 8, 12 or 14, got ", n));
  }
  if (options.opencv_flags < 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "options.opencv_flags: must be a set of cv::CALIB_* bits, got ", options.opencv_flags));
  }
  constexpr int kNeedGuess =
      cv::CALIB_USE_INTRINSIC_GUESS | cv::CALIB_FIX_FOCAL_LENGTH | cv::CALIB_FIX_INTRINSIC;
  if (options.opencv_flags & kNeedGuess) {
    return absl::InvalidArgumentError(
        "options.opencv_flags: CALIB_USE_INTRINSIC_GUESS, CALIB_FIX_FOCAL_LENGTH and "
        "CALIB_FIX_INTRINSIC need an initial camera matrix, which this API does not take");
  }
  constexpr int kModelFlags =
      cv::CALIB_RATIONAL_MODEL | cv::CALIB_THIN_PRISM_MODEL | cv::CALIB_TILTED_MODEL;
  if ((options.opencv_flags & kModelFlags & ~ModelFlags(n)) != 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "options.opencv_flags: the distortion model flags (rational, thin prism, tilted) follow "
        "from num_distortion_coeffs = ",
        n, " and must not contradict it"));
  }
  if (!std::isfinite(options.fixed_aspect_ratio) || !(options.fixed_aspect_ratio > 0)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "options.fixed_aspect_ratio: must be positive, got ", options.fixed_aspect_ratio));
  }
  if (options.min_views < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("options.min_views: must be at least 1, got ", options.min_views));
  }
  return absl::OkStatus();
}

absl::StatusOr<IntrinsicsResult> CalibrateFromCorners(const CheckerboardSpec& board,
                                                      int image_width_px, int image_height_px,
                                                      const std::vector<CornerView>& views,
                                                      const IntrinsicsOptions& options) {
  try {
    return Calibrate(board, image_width_px, image_height_px, views, options, IntrinsicsResult{});
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("OpenCV calibration failed: ", e.what()));
  }
}

absl::StatusOr<IntrinsicsResult> CalibrateFromImages(const CheckerboardSpec& board,
                                                     const std::vector<EncodedImage>& images,
                                                     const IntrinsicsOptions& options) {
  if (absl::Status s = ValidateIntrinsicsOptions(options); !s.ok()) return s;
  if (absl::Status s = ValidateBoard(board); !s.ok()) return s;
  try {
    IntrinsicsResult result;
    std::vector<CornerView> views;
    int width = 0, height = 0;
    for (size_t i = 0; i < images.size(); ++i) {
      const EncodedImage& image = images[i];
      const std::vector<uchar> bytes(image.bytes.begin(), image.bytes.end());
      const cv::Mat gray = bytes.empty() ? cv::Mat() : cv::imdecode(bytes, cv::IMREAD_GRAYSCALE);
      if (gray.empty()) {
        return absl::InvalidArgumentError(
            absl::StrCat("images[", i, "] (", image.name, "): cannot be decoded as PNG or JPEG"));
      }
      if (width == 0) {
        width = gray.cols;
        height = gray.rows;
      } else if (gray.cols != width || gray.rows != height) {
        return absl::InvalidArgumentError(
            absl::StrCat("images[", i, "] (", image.name, "): size ", gray.cols, "x", gray.rows,
                         " differs from the first image's ", width, "x", height));
      }
      std::vector<cv::Point2f> corners = DetectCorners(gray, board);
      if (corners.empty()) {
        result.skipped_views.push_back(image.name);
        result.skipped_reasons.push_back(absl::StrCat("chessboard of ", board.inner_corners_cols,
                                                      "x", board.inner_corners_rows,
                                                      " inner corners not found"));
        continue;
      }
      CornerView view;
      view.name = image.name;
      for (const cv::Point2f& c : corners) view.corners_px.emplace_back(c.x, c.y);
      views.push_back(std::move(view));
    }
    if (width == 0) return absl::InvalidArgumentError("images: none given");
    return Calibrate(board, width, height, views, options, std::move(result));
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("OpenCV calibration failed: ", e.what()));
  }
}

}  // namespace roadcalib
