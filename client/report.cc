#include "client/report.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <numeric>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/camera.h"
#include "core/road.h"
#include "server/convert.h"

namespace roadcalib::client {
namespace {

namespace fs = std::filesystem;

const cv::Scalar kWhite(255, 255, 255), kGrey(150, 150, 150), kDark(40, 40, 40);
const cv::Scalar kGreen(80, 220, 80), kRed(60, 60, 255), kYellow(0, 230, 255), kBlue(230, 140, 40),
    kOrange(0, 150, 255);

// Turbo colour map, t in [0, 1] (BGR).
cv::Scalar Turbo(double t) {
  static const cv::Mat lut = [] {
    cv::Mat ramp(1, 256, CV_8UC1);
    for (int i = 0; i < 256; ++i) ramp.at<uint8_t>(0, i) = static_cast<uint8_t>(i);
    cv::Mat colours;
    cv::applyColorMap(ramp, colours, cv::COLORMAP_TURBO);
    return colours;
  }();
  const int i = std::clamp(static_cast<int>(std::lround(t * 255)), 0, 255);
  const cv::Vec3b c = lut.at<cv::Vec3b>(0, i);
  return cv::Scalar(c[0], c[1], c[2]);
}

void Text(cv::Mat& img, const std::string& s, cv::Point at, double scale = 0.6,
          const cv::Scalar& colour = kWhite, int thickness = 1) {
  cv::putText(img, s, at + cv::Point(1, 1), cv::FONT_HERSHEY_SIMPLEX, scale, cv::Scalar(0, 0, 0),
              thickness + 1, cv::LINE_AA);
  cv::putText(img, s, at, cv::FONT_HERSHEY_SIMPLEX, scale, colour, thickness, cv::LINE_AA);
}

// A 1-2-5 step giving about `target` intervals over span.
double NiceStep(double span, int target) {
  const double raw = span / std::max(1, target);
  const double p = std::pow(10.0, std::floor(std::log10(raw)));
  for (double m : {1.0, 2.0, 5.0, 10.0}) {
    if (m * p >= raw) return m * p;
  }
  return 10 * p;
}

std::string Num(double v) {
  if (std::abs(v) >= 100 || v == std::floor(v)) return absl::StrFormat("%.0f", v);
  if (std::abs(v) >= 1) return absl::StrFormat("%.1f", v);
  return absl::StrFormat("%.2g", v);
}

struct Axes {
  cv::Rect area;
  double x0 = 0, x1 = 1, y0 = 0, y1 = 1;
  cv::Point Map(double x, double y) const {
    const double fx = (x - x0) / (x1 - x0), fy = (y - y0) / (y1 - y0);
    return {area.x + static_cast<int>(std::lround(fx * area.width)),
            area.y + area.height - static_cast<int>(std::lround(fy * area.height))};
  }
  bool Inside(double x, double y) const { return x >= x0 && x <= x1 && y >= y0 && y <= y1; }
};

void DrawAxes(cv::Mat& img, const Axes& a, const std::string& title, const std::string& xlabel,
              const std::string& ylabel) {
  cv::rectangle(img, a.area, kGrey, 1);
  const double xs = NiceStep(a.x1 - a.x0, 8), ys = NiceStep(a.y1 - a.y0, 6);
  for (double x = std::ceil(a.x0 / xs) * xs; x <= a.x1 + 1e-9; x += xs) {
    const cv::Point p = a.Map(x, a.y0);
    cv::line(img, p, a.Map(x, a.y1), cv::Scalar(70, 70, 70), 1);
    Text(img, Num(x), p + cv::Point(-10, 22), 0.5, kGrey);
  }
  for (double y = std::ceil(a.y0 / ys) * ys; y <= a.y1 + 1e-9; y += ys) {
    const cv::Point p = a.Map(a.x0, y);
    cv::line(img, p, a.Map(a.x1, y), cv::Scalar(70, 70, 70), 1);
    Text(img, Num(y), p + cv::Point(-55, 5), 0.5, kGrey);
  }
  Text(img, title, {a.area.x, a.area.y - 12}, 0.65);
  Text(img, xlabel, {a.area.x + a.area.width / 2 - 60, a.area.y + a.area.height + 45}, 0.55);
  Text(img, ylabel, {a.area.x + 8, a.area.y + 20}, 0.5, kGrey);
}

// Horizontal colour bar with its scale.
void ColourBar(cv::Mat& img, cv::Rect r, double v0, double v1, const std::string& label) {
  for (int x = 0; x < r.width; ++x) {
    cv::line(img, {r.x + x, r.y}, {r.x + x, r.y + r.height},
             Turbo(static_cast<double>(x) / std::max(1, r.width - 1)), 1);
  }
  cv::rectangle(img, r, kGrey, 1);
  const double step = NiceStep(v1 - v0, 5);
  for (double v = std::ceil(v0 / step) * step; v <= v1 + 1e-9; v += step) {
    const int x = r.x + static_cast<int>(std::lround((v - v0) / (v1 - v0) * (r.width - 1)));
    cv::line(img, {x, r.y + r.height}, {x, r.y + r.height + 5}, kWhite, 1);
    Text(img, Num(v), {x - 10, r.y + r.height + 22}, 0.5);
  }
  Text(img, label, {r.x + r.width + 15, r.y + r.height}, 0.55);
}

double Quantile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  const size_t k = std::min(v.size() - 1, static_cast<size_t>(q * (v.size() - 1) + 0.5));
  std::nth_element(v.begin(), v.begin() + k, v.end());
  return v[k];
}

absl::StatusOr<cv::Mat> BaseImage(const CameraReportInputs& in, int width, int height,
                                  std::string* note) {
  if (in.image_bytes.empty()) {
    return cv::Mat(height, width, CV_8UC3, kDark);
  }
  cv::Mat image;
  try {
    const cv::Mat raw(1, static_cast<int>(in.image_bytes.size()), CV_8UC1,
                      const_cast<char*>(in.image_bytes.data()));
    image = cv::imdecode(raw, cv::IMREAD_COLOR);
  } catch (const cv::Exception& e) {
    return absl::InvalidArgumentError(absl::StrCat(in.image_name, ": ", e.what()));
  }
  if (image.empty()) {
    return absl::InvalidArgumentError(
        absl::StrCat(in.image_name, ": does not decode as an image (PNG or JPEG)"));
  }
  if (image.cols != width || image.rows != height) {
    *note = absl::StrFormat(
        "The image %s is %dx%d px but the intrinsics are for %dx%d: the overlay is drawn at the "
        "intrinsics' pixel coordinates and may not line up.",
        in.image_name, image.cols, image.rows, width, height);
  }
  return image;
}

absl::Status WritePng(const std::string& path, const cv::Mat& full, int max_px) {
  try {
    cv::Mat img = full;
    if (max_px > 0 && std::max(full.cols, full.rows) > max_px) {
      const double f = static_cast<double>(max_px) / std::max(full.cols, full.rows);
      cv::resize(full, img, cv::Size(), f, f, cv::INTER_AREA);
    }
    if (!cv::imwrite(path, img)) return absl::InternalError(absl::StrCat(path, ": cannot write"));
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat(path, ": ", e.what()));
  }
  return absl::OkStatus();
}

std::string Html(const std::string& s) {
  std::string out;
  for (char c : s) {
    switch (c) {
      case '<':
        out += "&lt;";
        break;
      case '>':
        out += "&gt;";
        break;
      case '&':
        out += "&amp;";
        break;
      case '"':
        out += "&quot;";
        break;
      default:
        out += c;
    }
  }
  return out;
}

std::string Row(std::initializer_list<std::string> cells, bool header = false) {
  std::string out = "<tr>";
  for (const std::string& c : cells) {
    absl::StrAppend(&out, header ? "<th>" : "<td>", c, header ? "</th>" : "</td>");
  }
  return out + "</tr>\n";
}

std::string F(double v, int digits = 3) { return absl::StrFormat("%.*f", digits, v); }

struct Context {
  const CameraReportInputs* in;
  CameraIntrinsics intrinsics;
  std::optional<CameraModel> camera;
  Eigen::Isometry3d T_camera_lidar = Eigen::Isometry3d::Identity();
  cv::Mat base;  // the scene image (decoded once), or a dark canvas of the image's size
};

absl::Status LidarOnImage(const Context& c, const ReportOptions& o, const std::string& path,
                          int64_t* drawn) {
  cv::Mat img = c.base.clone();
  const PointCloud& scan = c.in->scan_lidar;
  const size_t stride =
      std::max<size_t>(1, (scan.size() + o.max_scan_points - 1) / std::max(1, o.max_scan_points));
  struct Dot {
    double depth;
    cv::Point px;
    double range;
  };
  std::vector<Dot> dots;
  for (size_t i = 0; i < scan.size(); i += stride) {
    const Eigen::Vector3d p(scan[i].x, scan[i].y, scan[i].z);
    const double range = p.norm();
    if (!std::isfinite(range) || range > o.max_range_m) continue;
    const Eigen::Vector3d pc = c.T_camera_lidar * p;
    std::optional<Eigen::Vector2d> px = c.camera->Project(pc);
    if (!px || !c.camera->InImage(*px)) continue;
    dots.push_back(
        {pc.z(),
         {static_cast<int>(std::lround(px->x())), static_cast<int>(std::lround(px->y()))},
         range});
  }
  // Colours span the ranges seen (98th percentile, rounded up), not the maximum drawn.
  std::vector<double> ranges;
  ranges.reserve(dots.size());
  for (const Dot& d : dots) ranges.push_back(d.range);
  const double p98 = std::max(5.0, Quantile(ranges, 0.98));
  const double step = NiceStep(p98, 5);
  const double colour_max_m = std::ceil(p98 / step) * step;
  // Far first, so that near returns stay on top.
  std::sort(dots.begin(), dots.end(), [](const Dot& a, const Dot& b) { return a.depth > b.depth; });
  const int radius = img.cols >= 1600 ? 2 : 1;
  for (const Dot& d : dots) {
    cv::circle(img, d.px, radius, Turbo(d.range / colour_max_m), cv::FILLED);
  }
  *drawn = static_cast<int64_t>(dots.size());
  for (const v1::Correspondence& k : c.in->calibration.correspondences()) {
    cv::drawMarker(
        img, {static_cast<int>(std::lround(k.u_px())), static_cast<int>(std::lround(k.v_px()))},
        kWhite, cv::MARKER_CROSS, 18, 2);
  }
  Text(img,
       absl::StrFormat("%s: LiDAR '%s' through T_camera_lidar (%d points, colour = range)",
                       c.in->calibration.camera_id(), c.in->calibration.lidar_id(), dots.size()),
       {20, 35}, 0.8);
  ColourBar(img, {20, img.rows - 60, std::min(500, img.cols / 3), 18}, 0, colour_max_m, "range m");
  return WritePng(path, img, o.max_figure_px);
}

absl::Status Reprojection(const Context& c, const std::vector<ConeResidual>& cones,
                          const ReportOptions& o, const std::string& path) {
  cv::Mat img = c.base * 0.5;
  for (const ConeResidual& k : cones) {
    const cv::Point obs(static_cast<int>(std::lround(k.u_px)),
                        static_cast<int>(std::lround(k.v_px)));
    const cv::Scalar colour = k.inlier ? kGreen : kRed;
    cv::circle(img, obs, 7, colour, 2, cv::LINE_AA);
    if (k.projected) {
      // An outlier's arrow is drawn at its true length: magnified, it would cross the image.
      const double scale = k.inlier ? o.arrow_scale : 1.0;
      const cv::Point tip(
          static_cast<int>(std::lround(k.u_px + scale * (k.projected_u_px - k.u_px))),
          static_cast<int>(std::lround(k.v_px + scale * (k.projected_v_px - k.v_px))));
      cv::arrowedLine(img, obs, tip, kYellow, 2, cv::LINE_AA, 0, 0.2);
    }
    Text(img, absl::StrFormat("%s %.2f px", k.id, k.residual_px), obs + cv::Point(10, -10), 0.5,
         colour);
  }
  Text(img,
       absl::StrFormat("%s: observed cone pixels (circles; red = outlier) and arrows to the "
                       "projected LiDAR points, x%.0f (outliers x1)",
                       c.in->calibration.camera_id(), o.arrow_scale),
       {20, 35}, 0.8);
  return WritePng(path, img, o.max_figure_px);
}

absl::StatusOr<std::string> RoadResiduals(const v1::RoadResidualMap& m, const ReportOptions& o,
                                          const std::string& title, const std::string& path) {
  const int cols = static_cast<int>(m.grid_cols()), rows = static_cast<int>(m.grid_rows());
  const size_t cells = static_cast<size_t>(cols) * rows;
  if (cells == 0 || m.cell_state_u8().size() != cells) {
    return absl::DataLossError("road_residual_map: cell_state does not match the grid");
  }
  const bool has_residuals = m.cell_residual_rms_mm_u16le().size() == 2 * cells;
  // Cells are finer than the scan's rings far out: show blocks of about 1 m, each the RMS over
  // its cells that hold returns.
  const int block = std::max(1, static_cast<int>(std::lround(1.0 / m.cell_size_m())));
  const int bcols = (cols + block - 1) / block, brows = (rows + block - 1) / block;
  cv::Mat grid(brows, bcols, CV_8UC3, cv::Scalar(25, 25, 25));
  std::vector<double> observed_mm;
  for (int br = 0; br < brows; ++br) {
    for (int bc = 0; bc < bcols; ++bc) {
      double sum_sq = 0;
      int with_returns = 0, observed = 0, filled = 0;
      for (int r = br * block; r < std::min(rows, (br + 1) * block); ++r) {
        for (int col = bc * block; col < std::min(cols, (bc + 1) * block); ++col) {
          const size_t k = static_cast<size_t>(r) * cols + col;
          const uint8_t state = static_cast<uint8_t>(m.cell_state_u8()[k]);
          filled += state == 2;
          if (state != 1) continue;
          ++observed;
          uint16_t mm = kNoResidualMm;
          if (has_residuals) std::memcpy(&mm, m.cell_residual_rms_mm_u16le().data() + 2 * k, 2);
          if (mm == kNoResidualMm) continue;
          sum_sq += static_cast<double>(mm) * mm;
          ++with_returns;
        }
      }
      // Road-frame y grows up in the picture.
      cv::Vec3b& px = grid.at<cv::Vec3b>(brows - 1 - br, bc);
      if (with_returns > 0) {
        const double mm = std::sqrt(sum_sq / with_returns);
        observed_mm.push_back(mm);
        const cv::Scalar c = Turbo(mm / o.max_residual_mm);
        px = cv::Vec3b(static_cast<uint8_t>(c[0]), static_cast<uint8_t>(c[1]),
                       static_cast<uint8_t>(c[2]));
      } else if (observed > 0) {
        px = cv::Vec3b(70, 70, 70);
      } else if (filled > 0) {
        px = cv::Vec3b(120, 120, 120);
      }
    }
  }
  const double scale = static_cast<double>(o.road_map_max_px) / std::max(bcols, brows);
  cv::Mat big;
  cv::resize(grid, big, cv::Size(), scale, scale, cv::INTER_NEAREST);
  const int margin_top = 60, margin_bottom = 90;
  cv::Mat img(big.rows + margin_top + margin_bottom, std::max(big.cols, 900), CV_8UC3, kDark);
  big.copyTo(img(cv::Rect(0, margin_top, big.cols, big.rows)));
  // The LiDAR's nadir and a 10 m scale bar.
  const v1::RigidTransform& T = m.t_road_lidar();
  if (T.matrix_row_major_size() == 16) {
    const double lx = T.matrix_row_major(3), ly = T.matrix_row_major(7);
    const double px_per_m = scale / (block * m.cell_size_m());
    const cv::Point at(
        static_cast<int>(std::lround((lx - m.grid_origin_x_road_m()) * px_per_m)),
        margin_top + big.rows -
            static_cast<int>(std::lround((ly - m.grid_origin_y_road_m()) * px_per_m)));
    cv::drawMarker(img, at, kWhite, cv::MARKER_TRIANGLE_UP, 20, 2);
    Text(img, "LiDAR", at + cv::Point(12, 5), 0.55);
    const int bar = static_cast<int>(std::lround(10 * px_per_m));
    cv::line(img, {20, img.rows - 25}, {20 + bar, img.rows - 25}, kWhite, 3);
    Text(img, "10 m", {25 + bar, img.rows - 20}, 0.55);
  }
  std::string stats =
      has_residuals
          ? absl::StrFormat(
                "%.2g m blocks with returns: median %.0f mm, p95 %.0f mm RMS; "
                "light grey: filled holes; dark grey: observed, no return",
                block * m.cell_size_m(), Quantile(observed_mm, 0.5), Quantile(observed_mm, 0.95))
          : "this road model predates residual maps (FitRoad again for one)";
  Text(img, absl::StrCat(title, " (road frame from above, x right, y up)"), {15, 25}, 0.65);
  Text(img, stats, {15, 50}, 0.55, kGrey);
  ColourBar(img, {250, img.rows - 45, 400, 16}, 0, o.max_residual_mm, "RMS residual mm");
  if (absl::Status s = WritePng(path, img, o.max_figure_px); !s.ok()) return s;
  return stats;
}

absl::Status ErrorVsRange(const Context& c, const std::vector<ConeResidual>& cones,
                          const ReportOptions& o, const std::string& path) {
  cv::Mat img(940, 1300, CV_8UC3, kDark);
  // Panel A: the located grid's bound.
  std::vector<const LocatedSample*> ok;
  double max_range = 10, max_err = 0;
  std::vector<double> errs;
  for (const LocatedSample& s : c.in->located) {
    const v1::Location& l = s.location;
    if (l.status() != v1::LOCATION_STATUS_OK || !std::isfinite(l.horizontal_error_95_m()) ||
        l.horizontal_error_95_m() <= 0) {
      continue;
    }
    ok.push_back(&s);
    max_range = std::max(max_range, l.range_m());
    errs.push_back(l.horizontal_error_95_m());
  }
  for (const ConeResidual& k : cones) max_range = std::max(max_range, k.range_m);
  max_err = errs.empty() ? 1 : std::max(0.05, Quantile(errs, 0.99) * 1.1);
  Axes a{{110, 70, 1150, 330}, 0, max_range * 1.05, 0, max_err};
  DrawAxes(img, a, "Located pixels: 95% horizontal error bound (blue; orange = over a filled hole)",
           "range from the LiDAR, m", "m");
  for (const LocatedSample* s : ok) {
    const v1::Location& l = s->location;
    if (!a.Inside(l.range_m(), l.horizontal_error_95_m())) continue;
    cv::circle(img, a.Map(l.range_m(), l.horizontal_error_95_m()), 2,
               l.extrapolated() ? kOrange : kBlue, cv::FILLED);
  }
  if (ok.empty()) {
    Text(img, "no located pixel carries an uncertainty (no mapper yet, or a learned mapper)",
         {a.area.x + 40, a.area.y + 120}, 0.6, kGrey);
  }
  // Panel B: the cones.
  double max_px = 1;
  for (const ConeResidual& k : cones) {
    if (k.projected) max_px = std::max(max_px, k.residual_px * 1.1);
  }
  max_px = std::min(max_px, 50.0);
  Axes b{{110, 520, 1150, 330}, 0, max_range * 1.05, 0, max_px};
  DrawAxes(img, b, "Cones: reprojection residual (green inlier, red outlier)",
           "range from the LiDAR, m", "px");
  for (const ConeResidual& k : cones) {
    if (!k.projected) continue;
    const double y = std::min(k.residual_px, max_px);
    cv::circle(img, b.Map(k.range_m, y), 5, k.inlier ? kGreen : kRed, cv::FILLED, cv::LINE_AA);
  }
  if (cones.empty()) {
    Text(img, "no calibrator correspondences stored (imported extrinsics, or none solved)",
         {b.area.x + 40, b.area.y + 120}, 0.6, kGrey);
  }
  Text(img, absl::StrCat(c.in->calibration.camera_id(), ": error against range"), {15, 30}, 0.75);
  return WritePng(path, img, o.max_figure_px);
}

std::string Matrix4(const google::protobuf::RepeatedField<double>& m) {
  std::string out = "<pre>";
  for (int r = 0; r < 4 && m.size() == 16; ++r) {
    absl::StrAppendFormat(&out, "%12.6f %12.6f %12.6f %12.6f\n", m[4 * r], m[4 * r + 1],
                          m[4 * r + 2], m[4 * r + 3]);
  }
  return out + "</pre>";
}

std::string CameraSection(const CameraReportInputs& in, const CameraReportSummary& s,
                          const std::vector<std::string>& notes) {
  const v1::GetCalibrationResponse& g = in.calibration;
  std::string h =
      absl::StrCat("<h2>Camera ", Html(g.camera_id()), " (LiDAR ", Html(g.lidar_id()), ")</h2>\n");
  for (const std::string& n : notes) absl::StrAppend(&h, "<p class=note>", Html(n), "</p>\n");
  const v1::CameraIntrinsics& k = g.intrinsics();
  std::string dist;
  for (double d : k.distortion()) absl::StrAppend(&dist, dist.empty() ? "" : ", ", F(d, 6));
  absl::StrAppend(&h, "<h3>Intrinsics (version ", g.intrinsics_metadata().ref().version(),
                  ")</h3>\n<table>",
                  Row({"image", "fx px", "fy px", "cx px", "cy px", "distortion"}, true),
                  Row({absl::StrCat(k.image_width_px(), "x", k.image_height_px()), F(k.fx_px()),
                       F(k.fy_px()), F(k.cx_px()), F(k.cy_px()), dist}),
                  "</table>\n");
  if (g.has_extrinsics()) {
    const v1::SolveExtrinsicsResponse& e = g.extrinsics();
    const v1::RigidTransform& T = e.t_camera_lidar();
    absl::StrAppend(
        &h, "<h3>Extrinsics T_camera_lidar (version ", e.metadata().ref().version(), ", solver ",
        Html(e.solver()), ")</h3>\n", Matrix4(T.matrix_row_major()), "<table>",
        Row({"roll deg", "pitch deg", "yaw deg", "mean px", "median px", "max px", "inliers",
             "rotation sigma deg", "translation sigma m"},
            true),
        e.solver() == "imported"
            ? Row({F(T.roll_deg(), 4), F(T.pitch_deg(), 4), F(T.yaw_deg(), 4), "-", "-", "-", "-",
                   "-", "-"})
            : Row({F(T.roll_deg(), 4), F(T.pitch_deg(), 4), F(T.yaw_deg(), 4),
                   F(e.mean_reprojection_error_px()), F(e.median_reprojection_error_px()),
                   F(e.max_reprojection_error_px()),
                   absl::StrCat(e.num_inliers(), " / ", g.correspondences_size()),
                   F(e.rotation_sigma_deg(), 4), F(e.translation_sigma_m(), 4)}),
        "</table>\n");
    if (!e.degeneracy_note().empty()) {
      absl::StrAppend(&h, "<p class=note>", Html(e.degeneracy_note()), "</p>\n");
    }
  }
  for (const std::string& f : s.figures) {
    const std::string name = fs::path(f).filename().string();
    absl::StrAppend(&h, "<figure><a href=\"", Html(name), "\"><img src=\"", Html(name),
                    "\"></a><figcaption>", Html(name), "</figcaption></figure>\n");
  }
  if (!s.cones.empty()) {
    absl::StrAppend(&h, "<h3>Cones</h3>\n<table>",
                    Row({"id", "range m", "u px", "v px", "projected u px", "projected v px",
                         "residual px", "inlier"},
                        true));
    for (const ConeResidual& c : s.cones) {
      absl::StrAppend(&h, Row({Html(c.id), F(c.range_m, 2), F(c.u_px, 2), F(c.v_px, 2),
                               c.projected ? F(c.projected_u_px, 2) : "-",
                               c.projected ? F(c.projected_v_px, 2) : "-",
                               c.projected ? F(c.residual_px) : "-", c.inlier ? "yes" : "no"}));
    }
    absl::StrAppend(&h, "</table>\n");
  }
  if (g.has_georeference()) {
    const v1::GeoreferenceResponse& r = g.georeference();
    absl::StrAppend(&h, "<h3>Georeference of ", Html(g.lidar_id()), " (version ",
                    r.metadata().ref().version(), ", ", v1::GeoreferenceMethod_Name(r.method()),
                    ", ", v1::EnuModel_Name(r.enu_model()), ")</h3>\n<table>",
                    Row({"control point", "horizontal m", "vertical m"}, true));
    for (const v1::ControlResidual& c : r.residuals()) {
      absl::StrAppend(&h, Row({Html(c.id()), F(c.horizontal_m(), 4), F(c.vertical_m(), 4)}));
    }
    absl::StrAppend(&h, Row({"RMS", F(r.rms_horizontal_m(), 4), F(r.rms_vertical_m(), 4)}),
                    "</table>\n");
  }
  if (g.has_road()) {
    const v1::FitRoadResponse& r = g.road();
    absl::StrAppend(
        &h, "<h3>Road model of ", Html(g.lidar_id()), " (version ", r.metadata().ref().version(),
        ")</h3>\n<table>",
        Row({"input points", "road points", "RMS residual m", "observed m2", "filled m2",
             "coverage", "regions"},
            true),
        Row({absl::StrCat(r.input_points()), absl::StrCat(r.road_points()),
             F(r.rms_residual_m(), 4), F(r.observed_area_m2(), 0), F(r.filled_area_m2(), 0),
             F(r.coverage(), 3), absl::StrCat(r.regions_size())}),
        "</table>\n");
  }
  if (g.has_mapper()) {
    const v1::TrainMapperResponse& m = g.mapper();
    absl::StrAppend(&h, "<h3>Mapper (version ", m.metadata().ref().version(), ", ",
                    v1::MapperMethod_Name(m.method()), ")</h3>\n<table>",
                    Row({"holdout mean m", "holdout p95 m", "pixel table MB",
                         "table interpolated share", "located grid ok"},
                        true),
                    Row({F(m.holdout_mean_error_m(), 4), F(m.holdout_p95_error_m(), 4),
                         F(m.pixel_table_bytes() / 1e6, 1), F(m.pixel_table_interpolated_share()),
                         absl::StrCat(s.located_ok, " / ", in.located.size())}),
                    "</table>\n");
  }
  return h;
}

}  // namespace

absl::Status ValidateReportOptions(const ReportOptions& o) {
  if (o.max_scan_points < 1) return absl::InvalidArgumentError("max_scan_points: must be >= 1");
  if (!(o.arrow_scale > 0) || !std::isfinite(o.arrow_scale)) {
    return absl::InvalidArgumentError("arrow_scale: must be > 0");
  }
  if (!(o.max_residual_mm > 0) || !std::isfinite(o.max_residual_mm)) {
    return absl::InvalidArgumentError("max_residual_mm: must be > 0");
  }
  if (o.road_map_max_px < 100 || o.road_map_max_px > 8000) {
    return absl::InvalidArgumentError("road_map_max_px: must be in 100..8000");
  }
  if (o.max_figure_px != 0 && (o.max_figure_px < 200 || o.max_figure_px > 20000)) {
    return absl::InvalidArgumentError("max_figure_px: 0 (full size) or 200..20000");
  }
  if (!(o.max_range_m > 0) || !std::isfinite(o.max_range_m)) {
    return absl::InvalidArgumentError("max_range_m: must be > 0");
  }
  return absl::OkStatus();
}

absl::StatusOr<std::vector<ConeResidual>> RecomputeConeResiduals(
    const v1::GetCalibrationResponse& g) {
  if (!g.has_extrinsics()) {
    return absl::FailedPreconditionError(absl::StrCat(
        "camera '", g.camera_id(), "' has no extrinsics: run SolveExtrinsics or PutExtrinsics"));
  }
  absl::StatusOr<CameraIntrinsics> intr = server::FromProto(g.intrinsics(), "intrinsics");
  if (!intr.ok()) return intr.status();
  absl::StatusOr<CameraModel> camera = CameraModel::Create(*intr);
  if (!camera.ok()) return camera.status();
  absl::StatusOr<Eigen::Isometry3d> T = server::IsometryFromRowMajor(
      g.extrinsics().t_camera_lidar().matrix_row_major(), "extrinsics.T_camera_lidar");
  if (!T.ok()) return T.status();
  std::vector<ConeResidual> out;
  for (int i = 0; i < g.correspondences_size(); ++i) {
    const v1::Correspondence& c = g.correspondences(i);
    ConeResidual r;
    r.id = c.id();
    const Eigen::Vector3d p(c.point_lidar().x_m(), c.point_lidar().y_m(), c.point_lidar().z_m());
    r.range_m = p.norm();
    r.u_px = c.u_px();
    r.v_px = c.v_px();
    for (const v1::PointResidual& s : g.extrinsics().residuals()) {
      if (s.id() == c.id()) r.inlier = s.inlier();
    }
    if (std::optional<Eigen::Vector2d> px = camera->Project(*T * p)) {
      r.projected = true;
      r.projected_u_px = px->x();
      r.projected_v_px = px->y();
      r.residual_px = std::hypot(px->x() - c.u_px(), px->y() - c.v_px());
    }
    out.push_back(std::move(r));
  }
  return out;
}

absl::StatusOr<ReportSummary> WriteSiteReport(const std::string& site_id,
                                              const std::vector<CameraReportInputs>& cameras,
                                              const std::string& out_dir,
                                              const ReportOptions& options) {
  if (absl::Status s = ValidateReportOptions(options); !s.ok()) return s;
  std::error_code ec;
  fs::create_directories(out_dir, ec);
  if (ec) return absl::InternalError(absl::StrCat(out_dir, ": ", ec.message()));
  ReportSummary summary;
  std::string body;
  for (const CameraReportInputs& in : cameras) {
    CameraReportSummary s;
    s.camera_id = in.calibration.camera_id();
    std::vector<std::string> notes = in.notes;
    if (in.calibration.extrinsics_stale()) {
      notes.push_back(absl::StrCat("Stale extrinsics: ", in.calibration.extrinsics_stale_reason()));
    }
    if (in.calibration.extrinsics().solver() == "imported") {
      notes.push_back(
          "Imported extrinsics: no residuals or uncertainty are known for them, and the located "
          "positions' 95% bounds carry no pose term.");
    }
    Context c;
    c.in = &in;
    absl::StatusOr<CameraIntrinsics> intr =
        server::FromProto(in.calibration.intrinsics(), "intrinsics");
    if (!intr.ok()) return intr.status();
    c.intrinsics = *intr;
    absl::StatusOr<CameraModel> camera = CameraModel::Create(*intr);
    if (!camera.ok()) return camera.status();
    c.camera = *camera;
    const std::string prefix = (fs::path(out_dir) / s.camera_id).string();
    if (in.calibration.has_extrinsics()) {
      absl::StatusOr<std::vector<ConeResidual>> cones = RecomputeConeResiduals(in.calibration);
      if (!cones.ok()) return cones.status();
      s.cones = *cones;
      absl::StatusOr<Eigen::Isometry3d> T = server::IsometryFromRowMajor(
          in.calibration.extrinsics().t_camera_lidar().matrix_row_major(), "T_camera_lidar");
      if (!T.ok()) return T.status();
      c.T_camera_lidar = *T;
      std::string image_note;
      absl::StatusOr<cv::Mat> base =
          BaseImage(in, c.intrinsics.image_width_px, c.intrinsics.image_height_px, &image_note);
      if (!base.ok()) return base.status();
      c.base = *std::move(base);
      if (!image_note.empty()) notes.push_back(image_note);
      if (!in.scan_lidar.empty()) {
        if (absl::Status st =
                LidarOnImage(c, options, prefix + "_lidar_on_image.png", &s.scan_points_drawn);
            !st.ok()) {
          return st;
        }
        s.figures.push_back(prefix + "_lidar_on_image.png");
      } else {
        notes.push_back("No scan given (--bundle): no LiDAR overlay.");
      }
      if (!s.cones.empty()) {
        if (absl::Status st = Reprojection(c, s.cones, options, prefix + "_reprojection.png");
            !st.ok()) {
          return st;
        }
        s.figures.push_back(prefix + "_reprojection.png");
      }
    } else {
      notes.push_back("No extrinsics yet: run SolveExtrinsics (or import them).");
    }
    if (in.calibration.has_road_residual_map()) {
      absl::StatusOr<std::string> stats =
          RoadResiduals(in.calibration.road_residual_map(), options,
                        absl::StrCat("Road residuals of LiDAR '", in.calibration.lidar_id(), "'"),
                        prefix + "_road_residuals.png");
      if (!stats.ok()) return stats.status();
      s.figures.push_back(prefix + "_road_residuals.png");
    }
    for (const LocatedSample& l : in.located) {
      s.located_ok += l.location.status() == v1::LOCATION_STATUS_OK;
    }
    if (absl::Status st = ErrorVsRange(c, s.cones, options, prefix + "_error_vs_range.png");
        !st.ok()) {
      return st;
    }
    s.figures.push_back(prefix + "_error_vs_range.png");
    absl::StrAppend(&body, CameraSection(in, s, notes));
    s.notes = std::move(notes);
    summary.cameras.push_back(std::move(s));
  }
  summary.html_path = (fs::path(out_dir) / "index.html").string();
  std::ofstream html(summary.html_path, std::ios::trunc);
  html << "<!doctype html>\n<html><head><meta charset=\"utf-8\"><title>roadcalib report: "
       << Html(site_id)
       << "</title>\n<style>body{font-family:sans-serif;margin:2em;max-width:1400px}"
          "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #bbb;"
          "padding:2px 8px;text-align:right}th{background:#eee}img{max-width:100%}"
          "figure{margin:1em 0}.note{color:#a40}</style></head><body>\n<h1>Calibration report: "
       << Html(site_id) << "</h1>\n"
       << body << "</body></html>\n";
  html.close();
  if (!html) return absl::InternalError(absl::StrCat(summary.html_path, ": cannot write"));
  return summary;
}

}  // namespace roadcalib::client
