#include "core/mapper.h"

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <limits>
#include <numeric>
#include <optional>
#include <random>
#include <utility>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "core/camera.h"
#include "core/forest.h"

namespace roadcalib {
namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();

// Points nearer the camera plane than this are "behind" it (the same bound CameraModel uses).
constexpr double kMinDepthM = 1e-9;
// Cell culling treats corners within this many pixels of the image as possibly inside: a cell's
// edges bow slightly under distortion.
constexpr double kCullMarginPx = 2.0;
// Project(): how far outside the image a point may project and still be in it (see there). The
// round trip of located pixels measures under 0.06 px (e2e, with the pixel table).
constexpr double kEdgeRoundTripPx = 0.1;
// Learned methods refuse an up-sampling that would stream more surface points than this (about
// two minutes of projection): the spacing is then too fine for the road's extent.
constexpr double kMaxUpsampledPoints = 2e9;
constexpr int64_t kMaxTrainingPairsLimit = 50'000'000;

absl::Status ValidatePose(const Eigen::Isometry3d& T, const char* field) {
  if (!T.matrix().allFinite()) {
    return absl::InvalidArgumentError(absl::StrCat(field, ": not finite"));
  }
  const Eigen::Matrix3d r = T.linear();
  if ((r.transpose() * r - Eigen::Matrix3d::Identity()).norm() > 1e-6 || r.determinant() < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat(field, ": rotation is not orthonormal and proper"));
  }
  return absl::OkStatus();
}

enum class Outcome { kOk, kNonFinite, kBehind, kPastRadius, kOutside, kBeyondRange };

// The rejection rules shared by training and ProjectToPixels.
class Projector {
 public:
  Projector(const CameraModel* camera, const Eigen::Isometry3d& T_camera_lidar, double max_range_m)
      : camera_(camera),
        r_(T_camera_lidar.linear()),
        t_(T_camera_lidar.translation()),
        max_range_(max_range_m) {}

  Outcome Project(const Eigen::Vector3d& p_lidar, Eigen::Vector2d* pixel, double* range) const {
    if (!p_lidar.allFinite()) return Outcome::kNonFinite;
    const Eigen::Vector3d pc = r_ * p_lidar + t_;
    if (!(pc.z() > kMinDepthM)) return Outcome::kBehind;
    const std::optional<Eigen::Vector2d> px = camera_->Project(pc);
    if (!px) return Outcome::kPastRadius;
    if (!camera_->InImage(*px)) return Outcome::kOutside;
    *range = pc.norm();
    if (*range > max_range_) return Outcome::kBeyondRange;
    *pixel = *px;
    return Outcome::kOk;
  }

  Eigen::Vector3d ToCamera(const Eigen::Vector3d& p_lidar) const { return r_ * p_lidar + t_; }
  const CameraModel& camera() const { return *camera_; }
  double max_range() const { return max_range_; }

 private:
  const CameraModel* camera_;
  Eigen::Matrix3d r_;
  Eigen::Vector3d t_;
  double max_range_;
};

void Count(Outcome o, ProjectionCounts* c) {
  switch (o) {
    case Outcome::kOk:
      break;
    case Outcome::kNonFinite:
      ++c->non_finite;
      break;
    case Outcome::kBehind:
      ++c->behind_camera;
      break;
    case Outcome::kPastRadius:
      ++c->past_distortion_radius;
      break;
    case Outcome::kOutside:
      ++c->outside_image;
      break;
    case Outcome::kBeyondRange:
      ++c->beyond_range;
      break;
  }
}

// Nearest point per pixel. Floats keep a 1920 x 1080 buffer at ~50 MB; LiDAR-frame coordinates
// within a few hundred metres keep sub-millimetre precision in them.
class ZBuffer {
 public:
  ZBuffer(int width, int height)
      : width_(width),
        height_(height),
        range_(static_cast<size_t>(width) * height, std::numeric_limits<float>::infinity()),
        pixel_(range_.size()),
        point_(range_.size()) {}

  void Insert(const Eigen::Vector2d& px, double range, const Eigen::Vector3d& p_lidar) {
    // InImage() guarantees u in [-0.5, width - 0.5): the nearest pixel centre is in range.
    const int u = std::clamp(static_cast<int>(std::floor(px.x() + 0.5)), 0, width_ - 1);
    const int v = std::clamp(static_cast<int>(std::floor(px.y() + 0.5)), 0, height_ - 1);
    const size_t k = static_cast<size_t>(v) * width_ + u;
    if (!(range < range_[k])) return;
    range_[k] = static_cast<float>(range);
    pixel_[k] = px.cast<float>();
    point_[k] = p_lidar.cast<float>();
  }

  template <typename Fn>
  void ForEach(Fn fn) const {
    for (size_t k = 0; k < range_.size(); ++k) {
      if (std::isfinite(range_[k])) fn(pixel_[k], point_[k]);
    }
  }

 private:
  int width_, height_;
  std::vector<float> range_;
  std::vector<Eigen::Vector2f> pixel_;
  std::vector<Eigen::Vector3f> point_;
};

struct Pair {
  Eigen::Vector2f pixel;
  Eigen::Vector3f point;
};

ForestOptions LearnerOptions(const MapperOptions& o) {
  ForestOptions f;
  if (o.method == MapperMethod::kRandomForest) {
    f.trees = o.forest_trees;
    f.bootstrap = true;
  } else {
    f.trees = 1;
    f.bootstrap = false;
  }
  f.max_depth = o.max_depth;
  f.min_samples_leaf = o.min_samples_leaf;
  f.seed = o.seed;
  f.cancelled = o.cancelled;
  return f;
}

// Road-frame cell state at a LiDAR-frame point (kNone off the grid).
CellState CellStateAt(const RoadModel& road, const Eigen::Vector3d& p_lidar) {
  const Eigen::Vector3d q = road.T_road_lidar * p_lidar;
  const double fx = std::floor((q.x() - road.grid_origin_xy_road_m.x()) / road.cell_size_m);
  const double fy = std::floor((q.y() - road.grid_origin_xy_road_m.y()) / road.cell_size_m);
  if (!(fx >= 0 && fy >= 0 && fx < road.grid_cols && fy < road.grid_rows)) return CellState::kNone;
  return static_cast<CellState>(
      road.cell_state[static_cast<size_t>(fy) * road.grid_cols + static_cast<size_t>(fx)]);
}

// [v]x: [v]x w = v x w.
Eigen::Matrix3d Skew(const Eigen::Vector3d& v) {
  Eigen::Matrix3d m;
  m << 0, -v.z(), v.y(), v.z(), 0, -v.x(), -v.y(), v.x(), 0;
  return m;
}

PixelLocation StatusOnly(LocateStatus s) {
  PixelLocation loc;
  loc.status = s;
  return loc;
}

class RayCastLocator final : public PixelLocator {
 public:
  RayCastLocator(CameraModel camera, const Eigen::Isometry3d& T_camera_lidar, RoadSurface surface,
                 const Eigen::Matrix<double, 6, 6>& cov_pose, double filled_sigma_m,
                 double filled_slope_sigma)
      : PixelLocator(&camera_, T_camera_lidar),
        camera_(std::move(camera)),
        T_lidar_camera_(T_camera_lidar.inverse()),
        R_camera_lidar_(T_camera_lidar.linear()),
        t_camera_lidar_(T_camera_lidar.translation()),
        surface_(std::move(surface)),
        cov_pose_(cov_pose),
        filled_sigma_m_(filled_sigma_m),
        filled_slope_sigma_(filled_slope_sigma) {}

  PixelLocation Locate(const Eigen::Vector2d& pixel_px) const override {
    if (!pixel_px.allFinite()) return StatusOnly(LocateStatus::kInvalidPixel);
    if (!camera_.InImage(pixel_px)) return StatusOnly(LocateStatus::kOutsideImage);
    const std::optional<Eigen::Vector3d> ray = camera_.Ray(pixel_px);
    if (!ray) return StatusOnly(LocateStatus::kUndistortFailed);
    // The camera centre in the LiDAR frame, and the ray turned into it.
    const RayHit hit =
        surface_.Intersect(T_lidar_camera_.translation(), T_lidar_camera_.linear() * *ray);
    switch (hit.status) {
      case RayHitStatus::kAboveHorizon:
        return StatusOnly(LocateStatus::kAboveHorizon);
      case RayHitStatus::kMiss:
        return StatusOnly(LocateStatus::kOffRoad);
      case RayHitStatus::kHit:
        break;
    }
    PixelLocation loc;
    loc.status = LocateStatus::kOk;
    loc.p_lidar_m = hit.p_lidar_m;
    loc.range_m = hit.p_lidar_m.norm();
    loc.extrapolated = hit.extrapolated;
    loc.covariance_lidar_m2 = Covariance(*ray, hit);
    return loc;
  }

 private:
  // First-order propagation on the plane hit: the pose through the ray-plane intersection's
  // Jacobian (no cell walk, so no jumps at cell borders), the height along dp_dheight.
  Eigen::Matrix3d Covariance(const Eigen::Vector3d& ray_camera, const RayHit& hit) const {
    Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
    if (!cov_pose_.isZero(0)) {
      // The pose perturbed on the left, R = exp([w]x) R_camera_lidar, t = t_camera_lidar + dt,
      // moves the ray's origin o = -R^T t and direction d = R^T ray: do = -R^T ([t]x w + dt),
      // dd = R^T [ray]x w. The hit p = o + s d on the plane n.(p - p_hit) = 0 moves by
      // (I - d n^T / n.d) (do + s dd), which is analytic where central differences took twelve
      // intersections (the same to 1e-9 relative).
      const Eigen::Vector3d& n = hit.normal_lidar;
      const Eigen::Vector3d o = T_lidar_camera_.translation();
      const Eigen::Vector3d d = R_camera_lidar_.transpose() * ray_camera;
      const double nd = n.dot(d);
      if (!(nd < -1e-9)) return Eigen::Matrix3d::Constant(kInvalid);  // grazing or behind
      const double s = n.dot(hit.p_lidar_m - o) / nd;
      const Eigen::Matrix3d slide = Eigen::Matrix3d::Identity() - d * n.transpose() / nd;
      const Eigen::Matrix3d A = slide * R_camera_lidar_.transpose();
      Eigen::Matrix<double, 3, 6> jac;
      jac.leftCols<3>() = A * Skew(s * ray_camera - t_camera_lidar_);
      jac.rightCols<3>() = -A;
      if (!jac.allFinite() || jac.cwiseAbs().maxCoeff() > 1e8) {
        return Eigen::Matrix3d::Constant(kInvalid);  // grazing: the estimate is unbounded
      }
      cov += jac * cov_pose_ * jac.transpose();
    }
    if (hit.region >= 0 && hit.region < static_cast<int32_t>(surface_.model().regions.size())) {
      double sigma = surface_.model().regions[hit.region].rms_residual_m;
      double step_sigma = 0;
      if (hit.return_distance_m < 0) {
        // A road stored without its residual map: the distance to the returns is not known, and
        // only a hole has a term of its own (from the nearest observed cell).
        if (hit.extrapolated) {
          sigma = std::max(sigma,
                           std::hypot(filled_sigma_m_, filled_slope_sigma_ * hit.fill_distance_m));
        }
      } else {
        // Away from the returns the world may leave the fitted plane: by filled_slope_sigma per
        // metre to the nearest return (between far rings, inside a hole), on top of a hole's
        // floor.
        const double distance = std::max(hit.return_distance_m, hit.fill_distance_m);
        sigma = hit.extrapolated
                    ? std::max(sigma, std::hypot(filled_sigma_m_, filled_slope_sigma_ * distance))
                    : std::max(sigma, filled_slope_sigma_ * distance);
        // Near a step (a kerb), which side of it the point lies on is not known: either level.
        // A sigma of the whole step, along the ray (a hit on the kerb's face moves too), so that
        // the 95% bound reaches the other level with as much again for that level's own error
        // (its height, where its kerb line runs). Half the step, the variance of "either level,
        // evenly", reached only the other level itself (0.98 steps): on 25 simulated sites it
        // left 32 positions more than 1 m off outside their bound, the whole step 10.
        step_sigma = hit.step_m;
      }
      cov += sigma * sigma * hit.dp_dheight_lidar * hit.dp_dheight_lidar.transpose() +
             step_sigma * step_sigma * hit.dp_dlevel_lidar * hit.dp_dlevel_lidar.transpose();
    }
    return cov;
  }

  static constexpr double kInvalid = std::numeric_limits<double>::infinity();
  CameraModel camera_;
  Eigen::Isometry3d T_lidar_camera_;
  Eigen::Matrix3d R_camera_lidar_;
  Eigen::Vector3d t_camera_lidar_;
  RoadSurface surface_;
  Eigen::Matrix<double, 6, 6> cov_pose_;
  double filled_sigma_m_;
  double filled_slope_sigma_;
};

class LearnedLocator final : public PixelLocator {
 public:
  LearnedLocator(CameraModel camera, RegressionForest forest, const MapperModel& model)
      : PixelLocator(&camera_, model.T_camera_lidar),
        camera_(std::move(camera)),
        forest_(std::move(forest)),
        block_(model.coverage_block_px),
        cols_(model.coverage_cols),
        coverage_(model.coverage),
        road_(model.road) {}

  PixelLocation Locate(const Eigen::Vector2d& pixel_px) const override {
    if (!pixel_px.allFinite()) return StatusOnly(LocateStatus::kInvalidPixel);
    if (!camera_.InImage(pixel_px)) return StatusOnly(LocateStatus::kOutsideImage);
    const int bx = static_cast<int>(std::floor((pixel_px.x() + 0.5) / block_));
    const int by = static_cast<int>(std::floor((pixel_px.y() + 0.5) / block_));
    if (!coverage_[static_cast<size_t>(by) * cols_ + bx]) {
      return StatusOnly(LocateStatus::kOffRoad);  // no training pair near this pixel
    }
    PixelLocation loc;
    loc.p_lidar_m = forest_.Predict(pixel_px.cast<float>()).cast<double>();
    if (!loc.p_lidar_m.allFinite()) return StatusOnly(LocateStatus::kOffRoad);
    loc.status = LocateStatus::kOk;
    loc.range_m = loc.p_lidar_m.norm();
    loc.extrapolated = CellStateAt(road_, loc.p_lidar_m) == CellState::kFilled;
    return loc;
  }

 private:
  CameraModel camera_;
  RegressionForest forest_;
  int block_;
  int cols_;
  std::vector<uint8_t> coverage_;
  RoadModel road_;
};

absl::Status CheckCommon(const CameraIntrinsics& intrinsics,
                         const Eigen::Isometry3d& T_camera_lidar, const RoadModel& road) {
  if (absl::Status s = ValidatePose(T_camera_lidar, "T_camera_lidar"); !s.ok()) return s;
  if (absl::Status s = ValidateRoadModel(road); !s.ok()) {
    return absl::Status(s.code(), absl::StrCat("road.", s.message()));
  }
  return absl::OkStatus();
}

absl::StatusOr<MapperModel> TrainLearned(const CameraModel& camera,
                                         const Eigen::Isometry3d& T_camera_lidar,
                                         const RoadSurface& surface, const MapperOptions& options,
                                         MapperModel model) {
  const CameraIntrinsics& intr = camera.intrinsics();
  const RoadModel& road = surface.model();
  {
    int64_t road_cells = 0;
    for (uint8_t s : road.cell_state) road_cells += s != static_cast<uint8_t>(CellState::kNone);
    const double points = static_cast<double>(road_cells) * road.cell_size_m * road.cell_size_m /
                          (options.upsample_spacing_m * options.upsample_spacing_m);
    if (points > kMaxUpsampledPoints) {
      return absl::InvalidArgumentError(absl::StrCat(
          "upsample_spacing_m: ", options.upsample_spacing_m, " m over ", road_cells,
          " road cells would stream ", points, " points (limit ", kMaxUpsampledPoints, ")"));
    }
  }
  MapperReport& rep = model.report;
  const Projector projector(&camera, T_camera_lidar, options.max_range_m);
  ZBuffer zbuffer(intr.image_width_px, intr.image_height_px);
  ProjectionCounts counts;
  const Eigen::Vector3d cam_centre_lidar = T_camera_lidar.inverse().translation();
  const double w = intr.image_width_px, h = intr.image_height_px;

  // Stream the up-sampled surface into the z-buffer, one cell at a time: whole cells behind the
  // camera, beyond range or off one side of the image are counted and skipped unprojected.
  // The learned model's domain, one byte a pixel: every pixel a surface cell projects over (the
  // points alone leave gaps near the camera, where 1 cm spans pixels), plus every pair's pixel.
  const int block = model.coverage_block_px;
  model.coverage_cols = (intr.image_width_px + block - 1) / block;
  model.coverage_rows = (intr.image_height_px + block - 1) / block;
  model.coverage.assign(static_cast<size_t>(model.coverage_cols) * model.coverage_rows, 0);
  auto mark_quad = [&](const std::array<Eigen::Vector2d, 4>& quad) {
    Eigen::Vector2d lo = quad[0], hi = quad[0];
    for (const Eigen::Vector2d& q : quad) {
      lo = lo.cwiseMin(q);
      hi = hi.cwiseMax(q);
    }
    const int c0 = std::max(0, static_cast<int>(std::floor((lo.x() + 0.5) / block)));
    const int r0 = std::max(0, static_cast<int>(std::floor((lo.y() + 0.5) / block)));
    const int c1 =
        std::min(model.coverage_cols - 1, static_cast<int>(std::floor((hi.x() + 0.5) / block)));
    const int r1 =
        std::min(model.coverage_rows - 1, static_cast<int>(std::floor((hi.y() + 0.5) / block)));
    for (int r = r0; r <= r1; ++r) {
      for (int c = c0; c <= c1; ++c) {
        const Eigen::Vector2d p((c + 0.5) * block - 0.5, (r + 0.5) * block - 0.5);
        int pos = 0, neg = 0;
        for (int k = 0; k < 4; ++k) {
          const Eigen::Vector2d e = quad[(k + 1) % 4] - quad[k], d = p - quad[k];
          const double cross = e.x() * d.y() - e.y() * d.x();
          pos += cross >= 0;
          neg += cross <= 0;
        }
        if (pos == 4 || neg == 4)
          model.coverage[static_cast<size_t>(r) * model.coverage_cols + c] = 1;
      }
    }
  };
  bool cancelled = false;
  int64_t cells_seen = 0;
  auto keep_cell = [&](const RoadSurface::UpsampleCell& cell) {
    if (cancelled || (options.cancelled && ++cells_seen % 4096 == 0 && options.cancelled())) {
      cancelled = true;
      return false;
    }
    rep.upsampled_points += cell.point_count;
    bool all_behind = true;
    int left = 0, right = 0, top = 0, bottom = 0, projected = 0;
    Eigen::Vector3d centre = Eigen::Vector3d::Zero();
    std::array<Eigen::Vector2d, 4> corners_px;
    for (int q = 0; q < 4; ++q) {
      const Eigen::Vector3d& c = cell.corners_lidar_m[q];
      centre += c / 4;
      const Eigen::Vector3d pc = projector.ToCamera(c);
      if (pc.z() > kMinDepthM) all_behind = false;
      const std::optional<Eigen::Vector2d> px =
          pc.z() > kMinDepthM ? camera.Project(pc) : std::nullopt;
      if (!px) continue;
      // Corners 0, 1, 3, 2 go round the cell.
      corners_px[q == 2 ? 3 : q == 3 ? 2 : q] = *px;
      ++projected;
      left += px->x() < -0.5 - kCullMarginPx;
      right += px->x() > w - 0.5 + kCullMarginPx;
      top += px->y() < -0.5 - kCullMarginPx;
      bottom += px->y() > h - 0.5 + kCullMarginPx;
    }
    if (all_behind) {
      counts.behind_camera += cell.point_count;
      return false;
    }
    double half_diag = 0;
    for (const Eigen::Vector3d& c : cell.corners_lidar_m)
      half_diag = std::max(half_diag, (c - centre).norm());
    if ((centre - cam_centre_lidar).norm() - half_diag > options.max_range_m) {
      counts.beyond_range += cell.point_count;
      return false;
    }
    if (projected == 4 && (left == 4 || right == 4 || top == 4 || bottom == 4)) {
      counts.outside_image += cell.point_count;
      return false;
    }
    if (projected == 4) mark_quad(corners_px);
    return true;
  };
  auto on_point = [&](const Eigen::Vector3d& p) {
    Eigen::Vector2d px;
    double range;
    const Outcome o = projector.Project(p, &px, &range);
    if (o != Outcome::kOk) {
      Count(o, &counts);
      return;
    }
    zbuffer.Insert(px, range, p);
  };
  surface.ForEachUpsampledPoint(options.upsample_spacing_m, keep_cell, on_point);
  if (cancelled) return absl::CancelledError("TrainMapper: cancelled");
  rep.rejected_behind_camera = counts.behind_camera;
  rep.rejected_past_distortion_radius = counts.past_distortion_radius;
  rep.rejected_outside_image = counts.outside_image;
  rep.rejected_beyond_range = counts.beyond_range;

  std::vector<Pair> pairs;
  zbuffer.ForEach([&](const Eigen::Vector2f& px, const Eigen::Vector3f& p) {
    pairs.push_back({px, p});
  });
  rep.pairs = static_cast<int64_t>(pairs.size());
  if (pairs.size() < 10) {
    return absl::FailedPreconditionError(absl::StrCat(
        "no road in view: ", pairs.size(), " pixel-point pairs from ", rep.upsampled_points,
        " surface points (behind the camera ", rep.rejected_behind_camera,
        ", past the distortion radius ", rep.rejected_past_distortion_radius,
        ", outside the image ", rep.rejected_outside_image, ", beyond max_range_m ",
        rep.rejected_beyond_range, ")"));
  }

  // Coverage also from all pairs, before subsampling.
  for (const Pair& p : pairs) {
    const int bx = std::clamp(static_cast<int>(std::floor((p.pixel.x() + 0.5) / block)), 0,
                              model.coverage_cols - 1);
    const int by = std::clamp(static_cast<int>(std::floor((p.pixel.y() + 0.5) / block)), 0,
                              model.coverage_rows - 1);
    model.coverage[static_cast<size_t>(by) * model.coverage_cols + bx] = 1;
  }

  // Deterministic subsample and hold-out split.
  std::mt19937_64 rng(options.seed);
  std::shuffle(pairs.begin(), pairs.end(), rng);
  if (static_cast<int64_t>(pairs.size()) > options.max_training_pairs) {
    pairs.resize(options.max_training_pairs);
  }
  const int64_t n = static_cast<int64_t>(pairs.size());
  rep.holdout_pairs = std::min<int64_t>(n - 1, std::llround(options.holdout_fraction * n));
  rep.train_pairs = n - rep.holdout_pairs;

  std::vector<Eigen::Vector2f> train_x(rep.train_pairs);
  std::vector<Eigen::Vector3f> train_y(rep.train_pairs);
  for (int64_t i = 0; i < rep.train_pairs; ++i) {
    train_x[i] = pairs[rep.holdout_pairs + i].pixel;
    train_y[i] = pairs[rep.holdout_pairs + i].point;
  }
  const auto t0 = std::chrono::steady_clock::now();
  absl::StatusOr<RegressionForest> forest =
      RegressionForest::Train(train_x, train_y, LearnerOptions(options));
  if (!forest.ok()) return forest.status();
  rep.train_seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  rep.forest_nodes = forest->num_nodes();

  if (rep.holdout_pairs > 0) {
    std::vector<double> err(rep.holdout_pairs);
    for (int64_t i = 0; i < rep.holdout_pairs; ++i) {
      err[i] = (forest->Predict(pairs[i].pixel) - pairs[i].point).norm();
    }
    rep.holdout_mean_error_m = std::accumulate(err.begin(), err.end(), 0.0) / err.size();
    std::sort(err.begin(), err.end());
    rep.holdout_p95_error_m = err[static_cast<size_t>(0.95 * (err.size() - 1))];
    rep.holdout_max_error_m = err.back();
  }
  model.forest_model = forest->Serialize();
  return model;
}

}  // namespace

std::string_view MapperMethodName(MapperMethod method) {
  switch (method) {
    case MapperMethod::kRayCast:
      return "raycast";
    case MapperMethod::kRandomForest:
      return "random_forest";
    case MapperMethod::kDecisionTree:
      return "decision_tree";
  }
  return "unknown";
}

absl::StatusOr<MapperMethod> ParseMapperMethod(std::string_view name) {
  // absl::string_view is not std::string_view in every Abseil build: go through std::string.
  const std::string given(name);
  const std::string lower = absl::AsciiStrToLower(given);
  for (MapperMethod m :
       {MapperMethod::kRayCast, MapperMethod::kRandomForest, MapperMethod::kDecisionTree}) {
    if (lower == MapperMethodName(m)) return m;
  }
  return absl::InvalidArgumentError(
      absl::StrCat("method: unknown mapper method '", given,
                   "' (expected raycast, random_forest or decision_tree)"));
}

std::string_view LocateStatusName(LocateStatus status) {
  switch (status) {
    case LocateStatus::kOk:
      return "ok";
    case LocateStatus::kInvalidPixel:
      return "invalid_pixel";
    case LocateStatus::kOutsideImage:
      return "outside_image";
    case LocateStatus::kUndistortFailed:
      return "undistort_failed";
    case LocateStatus::kAboveHorizon:
      return "above_horizon";
    case LocateStatus::kOffRoad:
      return "off_road";
  }
  return "unknown";
}

absl::Status ValidateMapperOptions(const MapperOptions& o) {
  if (o.method != MapperMethod::kRayCast && o.method != MapperMethod::kRandomForest &&
      o.method != MapperMethod::kDecisionTree) {
    return absl::InvalidArgumentError(
        absl::StrCat("method: unknown MapperMethod value ", static_cast<int>(o.method)));
  }
  if (!std::isfinite(o.upsample_spacing_m) || !(o.upsample_spacing_m > 0)) {
    return absl::InvalidArgumentError(
        absl::StrCat("upsample_spacing_m: must be finite and > 0, got ", o.upsample_spacing_m));
  }
  if (o.max_training_pairs < 10 || o.max_training_pairs > kMaxTrainingPairsLimit) {
    return absl::InvalidArgumentError(absl::StrCat("max_training_pairs: must be in [10, ",
                                                   kMaxTrainingPairsLimit, "], got ",
                                                   o.max_training_pairs));
  }
  if (!(o.holdout_fraction >= 0 && o.holdout_fraction <= 0.5)) {
    return absl::InvalidArgumentError(
        absl::StrCat("holdout_fraction: must be in [0, 0.5], got ", o.holdout_fraction));
  }
  if (o.forest_trees < 1 || o.forest_trees > 1000) {
    return absl::InvalidArgumentError(
        absl::StrCat("forest_trees: must be in [1, 1000], got ", o.forest_trees));
  }
  if (o.max_depth < 1 || o.max_depth > 64) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_depth: must be in [1, 64], got ", o.max_depth));
  }
  if (o.min_samples_leaf < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("min_samples_leaf: must be >= 1, got ", o.min_samples_leaf));
  }
  if (!std::isfinite(o.max_range_m) || !(o.max_range_m > 0)) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_range_m: must be finite and > 0, got ", o.max_range_m));
  }
  if (!std::isfinite(o.filled_surface_sigma_m) || o.filled_surface_sigma_m < 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "filled_surface_sigma_m: must be finite and >= 0, got ", o.filled_surface_sigma_m));
  }
  if (!std::isfinite(o.filled_slope_sigma) || o.filled_slope_sigma < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("filled_slope_sigma: must be finite and >= 0, got ", o.filled_slope_sigma));
  }
  return absl::OkStatus();
}

absl::StatusOr<MapperModel> TrainMapper(const CameraIntrinsics& intrinsics,
                                        const Eigen::Isometry3d& T_camera_lidar,
                                        const RoadModel& road, const MapperOptions& options) {
  if (absl::Status s = ValidateMapperOptions(options); !s.ok()) return s;
  absl::StatusOr<CameraModel> camera = CameraModel::Create(intrinsics);
  if (!camera.ok()) {
    return absl::Status(camera.status().code(),
                        absl::StrCat("intrinsics.", camera.status().message()));
  }
  if (absl::Status s = CheckCommon(intrinsics, T_camera_lidar, road); !s.ok()) return s;
  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(road);
  if (!surface.ok()) return surface.status();

  MapperModel model;
  model.method = options.method;
  model.intrinsics = intrinsics;
  model.T_camera_lidar = T_camera_lidar;
  model.road = road;
  model.filled_surface_sigma_m = options.filled_surface_sigma_m;
  model.filled_slope_sigma = options.filled_slope_sigma;
  if (options.method == MapperMethod::kRayCast) return model;
  try {
    return TrainLearned(*camera, T_camera_lidar, *surface, options, std::move(model));
  } catch (const std::bad_alloc&) {
    return absl::ResourceExhaustedError(
        "out of memory training the mapper; lower max_training_pairs or raise upsample_spacing_m");
  }
}

std::string_view ProjectStatusName(ProjectStatus status) {
  switch (status) {
    case ProjectStatus::kOk:
      return "ok";
    case ProjectStatus::kInvalidPoint:
      return "invalid_point";
    case ProjectStatus::kBehindCamera:
      return "behind_camera";
    case ProjectStatus::kPastDistortionRadius:
      return "past_distortion_radius";
    case ProjectStatus::kOutsideImage:
      return "outside_image";
  }
  return "unknown";
}

PointProjection PixelLocator::Project(const Eigen::Vector3d& p_lidar_m) const {
  PointProjection out;
  if (!p_lidar_m.allFinite()) return out;
  const Eigen::Vector3d pc = T_camera_lidar_ * p_lidar_m;
  out.depth_m = pc.z();
  if (!(pc.z() > kMinDepthM)) {
    out.status = ProjectStatus::kBehindCamera;
    return out;
  }
  const std::optional<Eigen::Vector2d> px = projection_camera_->Project(pc);
  if (!px) {
    out.status = ProjectStatus::kPastDistortionRadius;
    return out;
  }
  // A pixel on the image's edge that Locate() accepted must project back inside: the round trip
  // (the pixel table's interpolation, the lens model's inversion) leaves it a few hundredths of a
  // pixel off, outside when the pixel was on the edge. Within that margin the pixel is clamped
  // onto the image, so that a caller rounding it to an index stays in the image.
  out.pixel_px = *px;
  if (!projection_camera_->InImage(*px, kEdgeRoundTripPx)) {
    out.status = ProjectStatus::kOutsideImage;
    return out;
  }
  out.status = ProjectStatus::kOk;
  const CameraIntrinsics& in = projection_camera_->intrinsics();
  // The far edges are open: the last pixel's area ends just short of them.
  out.pixel_px = {std::clamp(px->x(), -0.5, std::nextafter(in.image_width_px - 0.5, 0.0)),
                  std::clamp(px->y(), -0.5, std::nextafter(in.image_height_px - 0.5, 0.0))};
  return out;
}

absl::StatusOr<std::unique_ptr<PixelLocator>> PixelLocator::Create(const MapperModel& model) {
  absl::StatusOr<CameraModel> camera = CameraModel::Create(model.intrinsics);
  if (!camera.ok()) {
    return absl::Status(camera.status().code(),
                        absl::StrCat("intrinsics.", camera.status().message()));
  }
  if (absl::Status s = CheckCommon(model.intrinsics, model.T_camera_lidar, model.road); !s.ok()) {
    return s;
  }
  absl::StatusOr<RoadSurface> surface = RoadSurface::Create(model.road);
  if (!surface.ok()) return surface.status();
  const Eigen::Matrix<double, 6, 6>& cov = model.extrinsics_covariance;
  if (!cov.allFinite() || (cov - cov.transpose()).cwiseAbs().maxCoeff() > 1e-9 * (1 + cov.norm()) ||
      cov.diagonal().minCoeff() < 0) {
    return absl::InvalidArgumentError(
        "extrinsics_covariance: must be finite and symmetric with a non-negative diagonal");
  }
  if (!std::isfinite(model.filled_surface_sigma_m) || model.filled_surface_sigma_m < 0) {
    return absl::InvalidArgumentError("filled_surface_sigma_m: must be finite and >= 0");
  }
  if (!std::isfinite(model.filled_slope_sigma) || model.filled_slope_sigma < 0) {
    return absl::InvalidArgumentError("filled_slope_sigma: must be finite and >= 0");
  }
  switch (model.method) {
    case MapperMethod::kRayCast:
      return std::unique_ptr<PixelLocator>(new RayCastLocator(
          *std::move(camera), model.T_camera_lidar, *std::move(surface),
          model.extrinsics_covariance, model.filled_surface_sigma_m, model.filled_slope_sigma));
    case MapperMethod::kRandomForest:
    case MapperMethod::kDecisionTree:
      break;
    default:
      return absl::InvalidArgumentError(
          absl::StrCat("method: unknown MapperMethod value ", static_cast<int>(model.method)));
  }
  if (model.forest_model.empty()) {
    return absl::InvalidArgumentError("forest_model: a learned mapper needs its trained model");
  }
  if (model.coverage_block_px < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("coverage_block_px: must be >= 1, got ", model.coverage_block_px));
  }
  const int block = model.coverage_block_px;
  const int cols = (model.intrinsics.image_width_px + block - 1) / block;
  const int rows = (model.intrinsics.image_height_px + block - 1) / block;
  if (model.coverage_cols != cols || model.coverage_rows != rows ||
      model.coverage.size() != static_cast<size_t>(cols) * rows) {
    return absl::InvalidArgumentError(absl::StrCat(
        "coverage: expected ", cols, " x ", rows, " blocks of ", block, " px for a ",
        model.intrinsics.image_width_px, " x ", model.intrinsics.image_height_px, " image, got ",
        model.coverage_cols, " x ", model.coverage_rows, " (", model.coverage.size(), " entries)"));
  }
  absl::StatusOr<RegressionForest> forest = RegressionForest::Deserialize(model.forest_model);
  if (!forest.ok()) return forest.status();
  return std::unique_ptr<PixelLocator>(
      new LearnedLocator(*std::move(camera), *std::move(forest), model));
}

absl::StatusOr<std::vector<std::pair<Eigen::Vector2d, Eigen::Vector3d>>> ProjectToPixels(
    const CameraIntrinsics& intrinsics, const Eigen::Isometry3d& T_camera_lidar,
    const std::vector<Eigen::Vector3d>& points_lidar_m, bool keep_nearest_per_pixel,
    double max_range_m, ProjectionCounts* counts) {
  absl::StatusOr<CameraModel> camera = CameraModel::Create(intrinsics);
  if (!camera.ok()) {
    return absl::Status(camera.status().code(),
                        absl::StrCat("intrinsics.", camera.status().message()));
  }
  if (absl::Status s = ValidatePose(T_camera_lidar, "T_camera_lidar"); !s.ok()) return s;
  if (std::isnan(max_range_m) || !(max_range_m > 0)) {
    return absl::InvalidArgumentError(absl::StrCat("max_range_m: must be > 0, got ", max_range_m));
  }
  ProjectionCounts local;
  ProjectionCounts* c = counts != nullptr ? counts : &local;
  *c = ProjectionCounts{};
  const Projector projector(&*camera, T_camera_lidar, max_range_m);
  std::vector<std::pair<Eigen::Vector2d, Eigen::Vector3d>> out;
  if (!keep_nearest_per_pixel) {
    for (const Eigen::Vector3d& p : points_lidar_m) {
      Eigen::Vector2d px;
      double range;
      const Outcome o = projector.Project(p, &px, &range);
      if (o == Outcome::kOk) {
        out.emplace_back(px, p);
      } else {
        Count(o, c);
      }
    }
    return out;
  }
  // Exact z-buffer (doubles, point indices) for this public helper: inputs are bounded by the
  // caller, unlike the training's streamed surface.
  const size_t w = static_cast<size_t>(intrinsics.image_width_px);
  std::vector<double> best(w * intrinsics.image_height_px, kInf);
  std::vector<int64_t> owner(best.size(), -1);
  std::vector<Eigen::Vector2d> pixel(points_lidar_m.size());
  for (size_t i = 0; i < points_lidar_m.size(); ++i) {
    double range;
    const Outcome o = projector.Project(points_lidar_m[i], &pixel[i], &range);
    if (o != Outcome::kOk) {
      Count(o, c);
      continue;
    }
    const size_t u = std::clamp<int64_t>(std::llround(std::floor(pixel[i].x() + 0.5)), 0,
                                         intrinsics.image_width_px - 1);
    const size_t v = std::clamp<int64_t>(std::llround(std::floor(pixel[i].y() + 0.5)), 0,
                                         intrinsics.image_height_px - 1);
    const size_t k = v * w + u;
    if (owner[k] >= 0) ++c->occluded;
    if (range < best[k]) {
      best[k] = range;
      owner[k] = static_cast<int64_t>(i);
    }
  }
  for (size_t k = 0; k < owner.size(); ++k) {
    if (owner[k] >= 0) out.emplace_back(pixel[owner[k]], points_lidar_m[owner[k]]);
  }
  return out;
}

}  // namespace roadcalib
