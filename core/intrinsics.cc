#include "core/intrinsics.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_join.h"
#include "absl/strings/string_view.h"
#include "core/camera.h"
#include "core/image.h"

namespace roadcalib {
namespace {

// The share of the image's width and of its height below which the views' corners, together,
// are said to cover too little of it (both axes).
constexpr double kMinCornerSpan = 0.5;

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

// Views repeating a pose: every corner within this of the other view's. Re-detecting a still board
// moves corners by a tenth of a pixel; a board moved on purpose moves them by many pixels.
constexpr double kSamePosePx = 1.0;
// Focal length is observable only through perspective: the depth differences across a tilted
// board. A view is tilted when its farthest corner is this much farther than its nearest one.
// Fronto-parallel views with 0.2 px noise solve to at most 0.3% (noisier ones read more tilt, and
// are caught as one orientation below); a 20x telephoto's board tilted by 26 degrees spans only
// 0.4-0.9% (its depth is large against its size), OpenCV's barely tilted tutorial views 1.4-7.5%.
constexpr double kMinDepthSpread = 0.005;
// Board normals closer than this are one orientation; repeated captures of one board orientation
// solve to within 0.2 degrees of each other.
constexpr double kSameOrientationDeg = 2.0;
// Zhang's method needs three orientations in general (two with zero skew, which is fragile).
constexpr int kMinOrientations = 3;
// fx, fy as a multiple of the image width: 0.05 is a pinhole field of view of 169 degrees, past
// any lens the pinhole-plus-distortion model can describe (fisheye-ish lenses are ~0.3); 50 is a
// field of view of 1.1 degrees, 2.5 times past a long telephoto (~20).
constexpr double kMinFocalPerWidth = 0.05;
constexpr double kMaxFocalPerWidth = 50;
// Corner detectors reach 0.1-0.5 px (OpenCV's tutorial: 0.38 px). Past 2 px per 1000 px of the
// image's diagonal (4.4 px at 1920x1080; never under 2 px) the fit has not converged to the views
// (boards tilted about one axis only make a valley it wanders along: 9.6 px at 1920x1080). Scaled,
// since a larger sensor's corners and lens-model residuals are as many more pixels.
constexpr double kMaxRmsPxPerKilopixelDiagonal = 2.0;
constexpr double kMinMaxRmsPx = 2.0;
// OpenCV's tutorial calibration (barely tilted views) has fy uncertain by 4.4%; an fx uncertain by
// more than 10% (1 sigma) scales every distance derived from it by as much: not a calibration.
constexpr double kMaxFocalStdFraction = 0.10;

// Indices as ranges: "0-4", "0, 2, 5-7".
std::string IndexList(const std::vector<size_t>& indices) {
  std::vector<std::string> parts;
  for (size_t i = 0; i < indices.size();) {
    size_t j = i;
    while (j + 1 < indices.size() && indices[j + 1] == indices[j] + 1) ++j;
    parts.push_back(j == i ? absl::StrCat(indices[i]) : absl::StrCat(indices[i], "-", indices[j]));
    i = j + 1;
  }
  return absl::StrJoin(parts, ", ");
}

// Greedy groups of views, each view joining the first group whose first member is `same` as it.
template <typename Same>
std::vector<std::vector<size_t>> Group(size_t n, Same same) {
  std::vector<std::vector<size_t>> groups;
  for (size_t v = 0; v < n; ++v) {
    auto it = std::find_if(groups.begin(), groups.end(),
                           [&](const std::vector<size_t>& g) { return same(g[0], v); });
    if (it != groups.end()) {
      it->push_back(v);
    } else {
      groups.push_back({v});
    }
  }
  return groups;
}

// "views 0-4 ...; views 5, 7 ..." for the groups of more than one view, in the caller's indices.
std::string DescribeGroups(const std::vector<std::vector<size_t>>& groups,
                           const std::vector<size_t>& input_index, absl::string_view label,
                           absl::string_view what) {
  std::vector<std::string> parts;
  for (const std::vector<size_t>& g : groups) {
    if (g.size() < 2) continue;
    std::vector<size_t> in;
    for (size_t v : g) in.push_back(input_index[v]);
    parts.push_back(absl::StrCat(label, " ", IndexList(in), " ", what));
  }
  return absl::StrJoin(parts, "; ");
}

// input_index[v]: the caller's index of views[v] (corner views, or images), named `label`.
absl::StatusOr<IntrinsicsResult> Calibrate(const CheckerboardSpec& board, int width, int height,
                                           const std::vector<CornerView>& views,
                                           const std::vector<size_t>& input_index,
                                           absl::string_view label,
                                           const IntrinsicsOptions& options,
                                           IntrinsicsResult result) {
  if (absl::Status s = ValidateIntrinsicsOptions(options); !s.ok()) return s;
  if (absl::Status s = ValidateCheckerboardSpec(board); !s.ok()) return s;
  if (width <= 0 || height <= 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("image size: must be positive, got ", width, "x", height));
  }
  const size_t expected = static_cast<size_t>(board.inner_corners_cols) * board.inner_corners_rows;
  const std::vector<cv::Point3f> board_pts = BoardPoints(board);
  std::vector<std::vector<cv::Point3f>> object_points;
  std::vector<std::vector<cv::Point2f>> image_points;
  std::vector<size_t> used_index;  // caller's index of each used view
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
            absl::StrCat(label, "[", input_index[v], "].corners_px[", i, "]: not finite"));
      }
      // Pixel centres are at integers, so the image covers [-0.5, w - 0.5] x [-0.5, h - 0.5].
      if (c.x() < -0.5f || c.x() > width - 0.5f || c.y() < -0.5f || c.y() > height - 0.5f) {
        return absl::InvalidArgumentError(
            absl::StrCat(label, "[", input_index[v], "].corners_px[", i, "]: (", c.x(), ", ", c.y(),
                         ") px lies outside the ", width, "x", height, " image"));
      }
      pts.emplace_back(c.x(), c.y());
    }
    object_points.push_back(board_pts);
    image_points.push_back(std::move(pts));
    used_index.push_back(input_index[v]);
    result.used_views.push_back(view.name);
  }
  std::vector<std::string> skipped;
  for (size_t i = 0; i < result.skipped_views.size(); ++i) {
    skipped.push_back(absl::StrCat(result.skipped_views[i], " (", result.skipped_reasons[i], ")"));
  }
  const std::string skipped_note =
      skipped.empty() ? "" : absl::StrCat("; skipped: ", absl::StrJoin(skipped, ", "));
  if (static_cast<int>(image_points.size()) < options.min_views) {
    return absl::InvalidArgumentError(absl::StrCat(
        "only ", image_points.size(), " usable views, need ", options.min_views, skipped_note));
  }
  // A repeated pose adds no constraint: OpenCV fits the repeats to an arbitrary focal length.
  const std::vector<std::vector<size_t>> poses =
      Group(image_points.size(), [&](size_t a, size_t b) {
        for (size_t i = 0; i < expected; ++i) {
          if (cv::norm(image_points[a][i] - image_points[b][i]) > kSamePosePx) return false;
        }
        return true;
      });
  if (static_cast<int>(poses.size()) < options.min_views) {
    return absl::InvalidArgumentError(absl::StrCat(
        DescribeGroups(poses, used_index, label,
                       absl::StrCat("show the board in the same pose (every corner within ",
                                    kSamePosePx, " px)")),
        ": ", poses.size(), " distinct poses, need ", options.min_views,
        "; Zhang's method needs at least ", kMinOrientations,
        " views at different tilts: tilt the board differently for each capture", skipped_note));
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
  cv::Mat std_intrinsics, std_extrinsics, per_view_errors;
  cv::calibrateCamera(object_points, image_points, cv::Size(width, height), camera_matrix, dist,
                      rvecs, tvecs, std_intrinsics, std_extrinsics, per_view_errors, flags);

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
    return absl::InvalidArgumentError(
        absl::StrCat("calibration produced unusable intrinsics: ", s.message()));
  }
  const double fx = in.K(0, 0), fy = in.K(1, 1), cx = in.K(0, 2), cy = in.K(1, 2);
  // With a fixed aspect ratio OpenCV derives fx from fy and reports no deviation of its own.
  result.fy_std_px = std_intrinsics.at<double>(1);
  result.fx_std_px = (flags & cv::CALIB_FIX_ASPECT_RATIO) ? fx / fy * result.fy_std_px
                                                          : std_intrinsics.at<double>(0);

  const double max_rms_px =
      std::max(kMinMaxRmsPx, kMaxRmsPxPerKilopixelDiagonal * std::hypot(width, height) / 1000);
  if (!(result.rms_reprojection_error_px <= max_rms_px)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "calibration fits the corners with an RMS error of ", result.rms_reprojection_error_px,
        " px, more than ", max_rms_px,
        " px: the fit did not converge to these views (as with boards tilted about one axis only) "
        "or their corners are misplaced; tilt the board by 20-45 degrees about different axes"));
  }
  // The checks on the solved poses come first: where they fail, they name what to capture.
  std::vector<cv::Vec3d> normals;  // board normals in the camera frame
  double max_spread = 0;
  size_t max_spread_view = 0;
  for (size_t v = 0; v < rvecs.size(); ++v) {
    cv::Matx33d rot;
    cv::Rodrigues(rvecs[v], rot);
    const cv::Vec3d t(tvecs[v].at<double>(0), tvecs[v].at<double>(1), tvecs[v].at<double>(2));
    normals.emplace_back(rot(0, 2), rot(1, 2), rot(2, 2));
    double near = std::numeric_limits<double>::infinity(), far = -near;
    for (const cv::Point3f& p : object_points[v]) {
      const double z = (rot * cv::Vec3d(p.x, p.y, p.z) + t)[2];
      near = std::min(near, z);
      far = std::max(far, z);
    }
    const double spread = (far - near) / near;
    if (near > 0 && spread > max_spread) {
      max_spread = spread;
      max_spread_view = v;
    }
  }
  if (!(max_spread >= kMinDepthSpread)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "no view shows the board tilted (the most tilted, ", label, "[",
        used_index[max_spread_view], "], has its farthest corner ", max_spread * 100,
        "% farther than its nearest, need ", kMinDepthSpread * 100,
        "%): with boards facing the camera squarely the focal length is unobservable; tilt the "
        "board by 20-45 degrees, about different axes, in at least ",
        kMinOrientations, " views"));
  }
  const double cos_same = std::cos(kSameOrientationDeg * M_PI / 180);
  const std::vector<std::vector<size_t>> orientations =
      Group(normals.size(),
            [&](size_t a, size_t b) { return std::abs(normals[a].dot(normals[b])) >= cos_same; });
  const int min_orientations = std::min(kMinOrientations, options.min_views);
  if (static_cast<int>(orientations.size()) < min_orientations) {
    return absl::InvalidArgumentError(absl::StrCat(
        DescribeGroups(orientations, used_index, label,
                       absl::StrCat("show the board at one tilt (normals within ",
                                    kSameOrientationDeg, " degrees)")),
        ": ", orientations.size(), " distinct board orientations, need ", min_orientations,
        "; Zhang's method needs at least ", min_orientations,
        " views at different tilts: tilt the board by 20-45 degrees about different axes"));
  }
  for (const auto& [name, f] : {std::pair<const char*, double>{"fx", fx}, {"fy", fy}}) {
    if (f < kMinFocalPerWidth * width || f > kMaxFocalPerWidth * width) {
      return absl::InvalidArgumentError(absl::StrCat(
          "calibration produced ", name, " = ", f, " px, ", f / width,
          " times the image width, outside the ", kMinFocalPerWidth, "-", kMaxFocalPerWidth,
          " of lenses this model describes: the views do not determine the focal length; capture "
          "the board tilted by 20-45 degrees about different axes, filling much of the image"));
    }
  }
  if (!PrincipalPointPlausible(in)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "calibration produced a principal point (", cx, ", ", cy,
        ") px, more than half an image beyond the edges of the ", width, "x", height,
        " image: the views do not determine it; capture the board in all parts of the image, "
        "tilted about different axes"));
  }
  const double std_fraction = std::max(result.fx_std_px / fx, result.fy_std_px / fy);
  if (!(std_fraction <= kMaxFocalStdFraction)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "calibration produced fx = ", fx, " px uncertain by ", result.fx_std_px, " px and fy = ",
        fy, " px by ", result.fy_std_px, " px (1 sigma), more than ", kMaxFocalStdFraction * 100,
        "%: the views barely determine the focal length; add views with the board tilted by "
        "20-45 degrees about different axes"));
  }
  // A polynomial fitted to corners that stop short of the image's corners may turn back before
  // them: those pixels then have no ray (undistort_failed at every locate). Said now.
  if (absl::StatusOr<CameraModel> model = CameraModel::Create(result.intrinsics); model.ok()) {
    // Every 8 px, or about 240 columns of a larger image: a few tens of thousands of pixels.
    const int step_px = std::max(8, width / 240);
    int64_t sampled = 0, folded = 0;
    for (int v = 0; v < height; v += step_px) {
      for (int u = 0; u < width; u += step_px) {
        ++sampled;
        folded += !model->Undistort(Eigen::Vector2d(u, v)).has_value();
      }
    }
    result.undistortable_share = 1 - static_cast<double>(folded) / sampled;
    if (folded > 0) {
      result.warnings.push_back(absl::StrFormat(
          "the fitted distortion folds back inside the image: %.1f%% of it (towards its corners) "
          "does not undistort, and locating there answers undistort_failed; add views whose "
          "board reaches the corners, or fit fewer terms (opencv_flags with CALIB_FIX_K3)",
          100.0 * folded / sampled));
    }
  }
  // Corners that span a small part of the image leave the distortion there extrapolated; far
  // smaller than the image, they most often come from smaller images than the size stated.
  float min_u = std::numeric_limits<float>::max(), min_v = min_u, max_u = -min_u, max_v = -min_u;
  for (const std::vector<cv::Point2f>& view : image_points) {
    for (const cv::Point2f& p : view) {
      min_u = std::min(min_u, p.x);
      max_u = std::max(max_u, p.x);
      min_v = std::min(min_v, p.y);
      max_v = std::max(max_v, p.y);
    }
  }
  const double span_u = (max_u - min_u) / width, span_v = (max_v - min_v) / height;
  if (span_u < kMinCornerSpan && span_v < kMinCornerSpan) {
    result.warnings.push_back(absl::StrFormat(
        "the corners of all views span only columns %.0f-%.0f and rows %.0f-%.0f of the %dx%d "
        "image (%.0f%% and %.0f%%): the distortion beyond them is extrapolated; add views near "
        "the image's edges and corners (corners read from a file must state the size of the "
        "images they were found in)",
        min_u, max_u, min_v, max_v, width, height, 100 * span_u, 100 * span_v));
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

namespace {
struct NamedFlag {
  const char* name;
  int value;
};
constexpr NamedFlag kCalibFlags[] = {
    {"CALIB_USE_INTRINSIC_GUESS", cv::CALIB_USE_INTRINSIC_GUESS},
    {"CALIB_FIX_ASPECT_RATIO", cv::CALIB_FIX_ASPECT_RATIO},
    {"CALIB_FIX_PRINCIPAL_POINT", cv::CALIB_FIX_PRINCIPAL_POINT},
    {"CALIB_ZERO_TANGENT_DIST", cv::CALIB_ZERO_TANGENT_DIST},
    {"CALIB_FIX_FOCAL_LENGTH", cv::CALIB_FIX_FOCAL_LENGTH},
    {"CALIB_FIX_K1", cv::CALIB_FIX_K1},
    {"CALIB_FIX_K2", cv::CALIB_FIX_K2},
    {"CALIB_FIX_K3", cv::CALIB_FIX_K3},
    {"CALIB_FIX_K4", cv::CALIB_FIX_K4},
    {"CALIB_FIX_K5", cv::CALIB_FIX_K5},
    {"CALIB_FIX_K6", cv::CALIB_FIX_K6},
    {"CALIB_RATIONAL_MODEL", cv::CALIB_RATIONAL_MODEL},
    {"CALIB_THIN_PRISM_MODEL", cv::CALIB_THIN_PRISM_MODEL},
    {"CALIB_FIX_S1_S2_S3_S4", cv::CALIB_FIX_S1_S2_S3_S4},
    {"CALIB_TILTED_MODEL", cv::CALIB_TILTED_MODEL},
    {"CALIB_FIX_TAUX_TAUY", cv::CALIB_FIX_TAUX_TAUY},
    {"CALIB_USE_QR", cv::CALIB_USE_QR},
    {"CALIB_FIX_TANGENT_DIST", cv::CALIB_FIX_TANGENT_DIST},
    {"CALIB_FIX_INTRINSIC", cv::CALIB_FIX_INTRINSIC},
    {"CALIB_USE_LU", cv::CALIB_USE_LU},
};
}  // namespace

absl::StatusOr<int> CalibFlagByName(absl::string_view name) {
  if (absl::StartsWith(name, "cv::")) name.remove_prefix(4);
  std::vector<std::string> names;
  for (const NamedFlag& f : kCalibFlags) {
    if (name == f.name) return f.value;
    names.push_back(f.name);
  }
  return absl::InvalidArgumentError(absl::StrCat("'", name, "' is not an OpenCV calibration flag (",
                                                 absl::StrJoin(names, ", "), ")"));
}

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
  int known = 0;
  for (const NamedFlag& f : kCalibFlags) known |= f.value;
  if ((options.opencv_flags & ~known) != 0) {
    return absl::InvalidArgumentError(
        absl::StrFormat("options.opencv_flags: bits 0x%x are no cv::CALIB_* flag of this OpenCV",
                        options.opencv_flags & ~known));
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
  // OpenCV reads the ratio only under CALIB_FIX_ASPECT_RATIO: one given without it would be
  // ignored, and the calibration would not be the one asked for.
  if (options.fixed_aspect_ratio != 1.0 && !(options.opencv_flags & cv::CALIB_FIX_ASPECT_RATIO)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "options.fixed_aspect_ratio: ", options.fixed_aspect_ratio,
        " is kept only with CALIB_FIX_ASPECT_RATIO in opencv_flags: add the flag, or drop the "
        "ratio"));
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
    std::vector<size_t> index(views.size());
    for (size_t i = 0; i < index.size(); ++i) index[i] = i;
    absl::StatusOr<IntrinsicsResult> result = Calibrate(
        board, image_width_px, image_height_px, views, index, "views", options, IntrinsicsResult{});
    // Corners given as a list fit only the board layout they were detected with: cols and rows
    // swapped (as easily written as not) fail every check. Refused still, but named.
    if (absl::IsInvalidArgument(result.status()) &&
        board.inner_corners_cols != board.inner_corners_rows) {
      CheckerboardSpec swapped = board;
      std::swap(swapped.inner_corners_cols, swapped.inner_corners_rows);
      absl::StatusOr<IntrinsicsResult> other =
          Calibrate(swapped, image_width_px, image_height_px, views, index, "views", options, {});
      if (other.ok()) {
        return absl::InvalidArgumentError(absl::StrFormat(
            "%s. With the board's inner corners the other way round (%d per row, %d per column), "
            "the same corners fit at %.3f px RMS: are cols and rows swapped (a bundle's "
            "board.yaml: inner_corners: [cols, rows])?",
            result.status().message(), swapped.inner_corners_cols, swapped.inner_corners_rows,
            other->rms_reprojection_error_px));
      }
    }
    return result;
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("OpenCV calibration failed: ", e.what()));
  }
}

namespace {

// An image decoded to grey (images[i], named `name`), after its header's size (a small file can
// state a size that decodes into gigabytes); the first image's size is kept in *width/*height,
// and another size refused. The bytes are decoded where they lie, not copied.
absl::StatusOr<cv::Mat> DecodeView(absl::string_view name, absl::string_view bytes, size_t i,
                                   int* width, int* height) {
  if (absl::StatusOr<ImageSize> header =
          ImageHeaderSize(bytes, absl::StrCat("images[", i, "] (", name, ")"));
      !header.ok()) {
    return header.status();  // also an empty image
  }
  const cv::Mat buf(1, static_cast<int>(bytes.size()), CV_8UC1, const_cast<char*>(bytes.data()));
  cv::Mat gray = cv::imdecode(buf, cv::IMREAD_GRAYSCALE);
  if (gray.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat("images[", i, "] (", name, "): cannot be decoded as PNG or JPEG"));
  }
  if (*width == 0) {
    *width = gray.cols;
    *height = gray.rows;
  } else if (gray.cols != *width || gray.rows != *height) {
    return absl::InvalidArgumentError(
        absl::StrCat("images[", i, "] (", name, "): size ", gray.cols, "x", gray.rows,
                     " differs from the first image's ", *width, "x", *height));
  }
  return gray;
}

}  // namespace

absl::Status ValidateCheckerboardSpec(const CheckerboardSpec& board) {
  if (board.inner_corners_cols < 2 || board.inner_corners_rows < 2 ||
      board.inner_corners_cols > kMaxInnerCorners || board.inner_corners_rows > kMaxInnerCorners) {
    return absl::InvalidArgumentError(
        absl::StrCat("board.inner_corners_cols/rows: must be in 2..", kMaxInnerCorners, ", got ",
                     board.inner_corners_cols, "x", board.inner_corners_rows));
  }
  if (!std::isfinite(board.square_size_m) || !(board.square_size_m > 0)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "board.square_size_m: must be positive and finite (metres), got ", board.square_size_m));
  }
  return absl::OkStatus();
}

absl::StatusOr<ImageSize> CheckCheckerboardImages(const std::vector<EncodedImageRef>& images) {
  try {
    int width = 0, height = 0;
    for (size_t i = 0; i < images.size(); ++i) {
      if (absl::StatusOr<cv::Mat> decoded =
              DecodeView(images[i].name, images[i].bytes, i, &width, &height);
          !decoded.ok()) {
        return decoded.status();
      }
    }
    if (width == 0) return absl::InvalidArgumentError("images: none given");
    return ImageSize{width, height};
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("OpenCV calibration failed: ", e.what()));
  }
}

absl::StatusOr<IntrinsicsResult> CalibrateFromImages(const CheckerboardSpec& board,
                                                     const std::vector<EncodedImage>& images,
                                                     const IntrinsicsOptions& options) {
  if (absl::Status s = ValidateIntrinsicsOptions(options); !s.ok()) return s;
  if (absl::Status s = ValidateCheckerboardSpec(board); !s.ok()) return s;
  try {
    IntrinsicsResult result;
    std::vector<CornerView> views;
    std::vector<size_t> index;  // of each view's image
    int width = 0, height = 0;
    for (size_t i = 0; i < images.size(); ++i) {
      const EncodedImage& image = images[i];
      absl::StatusOr<cv::Mat> decoded = DecodeView(image.name, image.bytes, i, &width, &height);
      if (!decoded.ok()) return decoded.status();
      const cv::Mat& gray = *decoded;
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
      index.push_back(i);
    }
    if (width == 0) return absl::InvalidArgumentError("images: none given");
    return Calibrate(board, width, height, views, index, "images", options, std::move(result));
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("OpenCV calibration failed: ", e.what()));
  }
}

}  // namespace roadcalib
