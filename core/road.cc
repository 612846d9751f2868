#include "core/road.h"

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <deque>
#include <limits>
#include <map>
#include <numeric>
#include <optional>
#include <random>
#include <unordered_map>
#include <utility>

#include "absl/strings/str_cat.h"

namespace roadcalib {
namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();
// RoadSurface: plane heights that differ by more than this at a shared cell corner are a real step
// (a kerb: 10-20 cm) and stay; smaller ones are seams between the fit's regions and are blended.
constexpr double kBlendStepM = 0.05;
// RoadSurface: a step the patches keep (see kBlendStepM) at a corner of a cell within this many
// cells: which side of it a point within the grid's resolution lies on is not known
// (RayHit::step_m). Farther from the returns the reach grows to the distance to them.
constexpr int kStepReachCells = 2;
// FitTile: point_region of a ground candidate in a grazing tile too sparse to make road.
constexpr int32_t kGrazingGround = -2;
// Ring interpolation: brackets further off their cell's surface than a tall kerb are not ground
// the surface can follow.
constexpr double kMaxRingOffsetM = 0.3;
// Level doubt: how much a region's plane, extended across a gap between rings, may miss a return
// on its own grade, per metre of the gap (a tilt known to about 0.1 degree), over the blend step.
// 0.5% let a plane joining a carriageway ring and a sidewalk ring 15 m apart pass as one grade.
constexpr double kGradeSlackPerM = 0.002;
// Ring interpolation: returns averaged per bearing bin and bracket side, at most.
constexpr int kMaxBracketReturns = 16;
// Kerb lines between brackets on two levels: how far along each bracket's ring (bearing bins) the
// step that puts the other level there is sought, and how many bins without returns a step may
// span (a ring that drops off a kerb moves outwards, and a shadow hides it) before its place is
// too poorly known to draw a line through.
constexpr int kKerbSearchBins = 8;
constexpr int kKerbMaxGapBins = 2;
// Chord fill of the blind disc: lines through a cell, evenly spaced over 180 degrees, and how
// closely the two ends' planes must agree (at the other end and at the cell) for the chord to lie
// on one facet. Tighter than the blend step: a chord that drops down a kerb and climbs a crown's
// cross fall can end on two planes that nearly meet (a few cm over ten metres).
constexpr int kChordLines = 32;
constexpr double kChordFacetToleranceM = 0.02;
constexpr double kDegToRad = M_PI / 180.0;

// LiDAR drivers report "no return" as (0, 0, 0); nothing real lies this close to the sensor.
constexpr double kMinPointRangeM = 0.05;

// Dominant ground plane: RANSAC on a deterministic subsample (the plane only defines the road
// frame, so a few tens of thousands of points pin it far better than needed).
constexpr int kRansacSubsample = 30000;
constexpr int kRansacIterations = 500;
constexpr uint64_t kRansacSeed = 0x5eedf00d;
// A road normal within 30 degrees of the LiDAR's +z is preferred; failing that (a strongly
// pitched mount), any plane up to 75 degrees that lies below the sensor.
constexpr double kPreferredTiltRad = 30 * kDegToRad;
constexpr double kMaxTiltRad = 75 * kDegToRad;
// A "plane" through the sensor itself is no ground.
constexpr double kMinSensorHeightM = 0.2;

// Local ground height of a cell: the lowest level where a cluster of points lies within
// max_ground_offset_m (this many points, or this share of the cell's, whichever is more), so that
// a few multipath points below the ground do not pull it down and a wall or vehicle flank, however
// many points it gives the cell, does not lift it; then the median of that cluster's band.
constexpr int kGroundClusterMinPoints = 3;
constexpr double kGroundClusterShare = 0.02;

// Region fit: consensus start (MSAC over sampled planes, residuals capped at the planarity
// tolerance: the largest level wins, e.g. over a sidewalk behind a kerb), then MAD-trimmed least
// squares.
constexpr int kConsensusSamples = 64;
constexpr int kConsensusEvalPoints = 512;
constexpr int kMadIterations = 6;
// Scale floor so that noise-free input does not reject points on rounding error.
constexpr double kMinSigmaM = 1e-3;
// Slopes are regularised towards the road frame's (the dominant plane's) as if every region held
// points spread by this share of its size more than it does: a far tile seen along one scan ring
// only would otherwise tilt freely across the ring (on noise, or on a wall's base) and its plane
// shoot off towards the tile's corners. The bias on a well-spread tile is ~3 % of its slope.
constexpr double kSlopePriorShare = 0.05;
// Automatic tiles: at most this many planes (road, sidewalk beyond a kerb, a step) per tile. A
// plane after the first needs its points spread (minor-axis standard deviation) by this many grid
// cells.
constexpr int kMaxPlanesPerTile = 3;
constexpr double kMinSecondarySpreadCells = 0.5;
// Automatic partition: a tile's returns that none of its planes takes make a level of their own
// (RoadFitOptions::minor_levels) from this many on: a short stretch of one far ring.
constexpr int kMinLevelPoints = 5;
// The dominant plane's inliers must spread this much (minor axis, standard deviation) in the
// plane: a band across a wall is no ground.
constexpr double kMinGroundSpreadM = 1.0;
// Planarity test: medians of sub-blocks with fewer points are too noisy to judge.
constexpr int kMinBlockPoints = 10;
// A tile whose planes leave more than this share of its ground points unassigned is split too.
constexpr double kMaxUnassignedShare = 0.1;

// Conditioning of a region's plane: its points must spread in 2-D, by at least this share of the
// region's size along their minor principal axis (standard deviation; a square filled uniformly
// gives 0.29). A far tile seen by one scan ring holds a line of points (a few cm across), which
// pins the plane along the line only: its tilt across the line is then taken from the
// neighbourhood (the next rings), grown until the joint scatter is 2-D.
constexpr double kMinSpreadShare = 0.1;
constexpr double kMinSpreadRatio = 0.25;
// Neighbourhood growth: radius from kSupportStartShare of the region's size, times kSupportGrowth
// per step, up to kSupportMaxShare of the tile size (a bound on cost: far rings of a roadside
// LiDAR lie a few metres apart, the blind disc under it ~10-25 m across).
constexpr double kSupportStartShare = 0.5;
constexpr double kSupportGrowth = 1.5;
constexpr double kSupportMaxShare = 8.0;
// At most this many neighbourhood points take part in one fit (a deterministic subsample).
constexpr int kMaxSupportPoints = 4096;
constexpr int64_t kMaxSupportPointsPerTile = 1024;

// Cell states from the scan's own sampling, in a polar frame about the LiDAR's nadir: along each
// bearing (bins of kBearingBinDeg) road returns come in rings; a cell between two rings that lie no
// farther apart than kRegularGapFactor times the typical ring gap there (the median over bearings
// within kGapWindowDeg, on a range lattice of kGapLatticeCells grid cells) was sampled at the
// scan's resolution: observed. A larger gap is a hole (a shadow behind an object), as is the disc
// under the sensor that its lowest beam cannot see.
constexpr double kBearingBinDeg = 0.5;
constexpr double kGapWindowDeg = 10;
constexpr int kGapLatticeCells = 2;
constexpr double kRegularGapFactor = 1.5;
// A user region's vertices lie within this of the LiDAR (x and y, metres).
constexpr double kMaxUserVertexM = 10000;
// User polygons: how many, how many vertices each and in all (ValidateRoadFitOptions).
constexpr int kMaxUserRegions = 4096;
constexpr int kMaxUserPolygonVertices = 1024;
constexpr int kMaxUserVerticesTotal = 16384;
// A plane holding at least this share of a cell's road returns may define it (see the votes).
constexpr double kMixedCellShare = 0.25;
// A cell between two rings may take the plane of a leaf up to this many tiles away (see the
// region assignment).
constexpr int kNeighbourLeaves = 1;

// Ground filter windows wider than this many ground cells are refused: their cost grows with the
// square, and cells that small hold too few points for a ground estimate anyway.
constexpr double kMaxWindowCells = 32;
// Grids bigger than this are refused rather than exhausting memory.
constexpr int64_t kMaxGridCells = 16'000'000;

// Ray walk: give up once the ray is this far below the lowest surface cell.
constexpr double kBelowSurfaceMarginM = 1.0;
// The ray cast's blocks: 16 x 16 cells (4 m at the default 0.25 m cells). On site 1 at 1080p the
// ray cast gave 0.82 M px/s walking every cell, 0.98 M with blocks of 8 cells and 1.11 M with 16
// (perf_bench --sections locate; runs vary by 10%, 32 was no faster than 16).
constexpr int kIntersectBlockCells = 16;
// A block is stepped over when the ray leaves it this far above its highest corner: more than
// the cell test's own 1 mm, so every cell stepped over would have passed that test.
constexpr double kBlockSkipMarginM = 2e-3;

// Plane n . p = d with unit normal n.
struct Plane {
  Eigen::Vector3d n = Eigen::Vector3d::UnitZ();
  double d = 0;
};

bool FiniteVec(const Eigen::Vector2d& v) { return std::isfinite(v.x()) && std::isfinite(v.y()); }

absl::Status CheckPositive(double v, const char* name) {
  if (!std::isfinite(v) || !(v > 0)) {
    return absl::InvalidArgumentError(absl::StrCat(name, ": must be finite and > 0, got ", v));
  }
  return absl::OkStatus();
}

// Even-odd rule.
bool InPolygon(const std::vector<Eigen::Vector2d>& poly, double x, double y) {
  bool inside = false;
  for (size_t i = 0, j = poly.size() - 1; i < poly.size(); j = i++) {
    const Eigen::Vector2d& a = poly[i];
    const Eigen::Vector2d& b = poly[j];
    if ((a.y() > y) != (b.y() > y)) {
      const double xc = a.x() + (y - a.y()) * (b.x() - a.x()) / (b.y() - a.y());
      if (x < xc) inside = !inside;
    }
  }
  return inside;
}

double PolygonArea(const std::vector<Eigen::Vector2d>& poly) {
  double a = 0;
  for (size_t i = 0, j = poly.size() - 1; i < poly.size(); j = i++) {
    a += poly[j].x() * poly[i].y() - poly[i].x() * poly[j].y();
  }
  return 0.5 * std::abs(a);
}

double Median(std::vector<double>* v) {
  if (v->empty()) return 0;
  const size_t mid = v->size() / 2;
  std::nth_element(v->begin(), v->begin() + mid, v->end());
  return (*v)[mid];
}

// Orients a plane so that the sensor (LiDAR origin) lies on the side its normal points to.
void OrientTowardsOrigin(Plane* plane) {
  if (plane->d > 0) {  // signed distance of the origin is -d
    plane->n = -plane->n;
    plane->d = -plane->d;
  }
}

// Total-least-squares plane through points (smallest principal axis).
bool FitPlanePca(const std::vector<Eigen::Vector3d>& pts, const std::vector<int>& idx,
                 Plane* plane) {
  if (idx.size() < 3) return false;
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (int i : idx) mean += pts[i];
  mean /= static_cast<double>(idx.size());
  Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
  for (int i : idx) {
    const Eigen::Vector3d q = pts[i] - mean;
    cov += q * q.transpose();
  }
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig(cov);
  if (eig.info() != Eigen::Success) return false;
  plane->n = eig.eigenvectors().col(0).normalized();
  plane->d = plane->n.dot(mean);
  OrientTowardsOrigin(plane);
  return true;
}

struct GroundPlaneResult {
  bool found = false;
  Plane plane;
  int inliers = 0;
  int sample_size = 0;
  double minor_spread_m = 0;
};

GroundPlaneResult FindGroundPlane(const std::vector<Eigen::Vector3f>& points, double threshold_m,
                                  int min_inliers) {
  GroundPlaneResult result;
  std::mt19937_64 rng(kRansacSeed);
  std::vector<Eigen::Vector3d> sample;
  const int64_t n = static_cast<int64_t>(points.size());
  if (n <= kRansacSubsample) {
    sample.reserve(n);
    for (const auto& p : points) sample.push_back(p.cast<double>());
  } else {
    std::uniform_int_distribution<int64_t> pick(0, n - 1);
    sample.reserve(kRansacSubsample);
    for (int i = 0; i < kRansacSubsample; ++i) sample.push_back(points[pick(rng)].cast<double>());
  }
  result.sample_size = static_cast<int>(sample.size());
  if (sample.size() < 3) return result;

  auto count_inliers = [&](const Plane& pl) {
    int c = 0;
    for (const auto& p : sample) c += std::abs(pl.n.dot(p) - pl.d) <= threshold_m;
    return c;
  };
  auto acceptable = [](const Plane& pl, double max_tilt) {
    return -pl.d >= kMinSensorHeightM && std::acos(std::clamp(pl.n.z(), -1.0, 1.0)) <= max_tilt;
  };

  std::uniform_int_distribution<int> pick(0, static_cast<int>(sample.size()) - 1);
  Plane best_preferred, best_any;
  int best_preferred_count = -1, best_any_count = -1;
  for (int it = 0; it < kRansacIterations; ++it) {
    const int i0 = pick(rng), i1 = pick(rng), i2 = pick(rng);
    if (i0 == i1 || i1 == i2 || i0 == i2) continue;
    const Eigen::Vector3d cr = (sample[i1] - sample[i0]).cross(sample[i2] - sample[i0]);
    const double norm = cr.norm();
    if (!(norm > 1e-6)) continue;  // (near) collinear sample
    Plane pl;
    pl.n = cr / norm;
    pl.d = pl.n.dot(sample[i0]);
    OrientTowardsOrigin(&pl);
    if (!acceptable(pl, kMaxTiltRad)) continue;
    const int c = count_inliers(pl);
    if (c > best_any_count) {
      best_any_count = c;
      best_any = pl;
    }
    if (acceptable(pl, kPreferredTiltRad) && c > best_preferred_count) {
      best_preferred_count = c;
      best_preferred = pl;
    }
  }
  Plane plane = best_preferred_count >= 0 ? best_preferred : best_any;
  int count = best_preferred_count >= 0 ? best_preferred_count : best_any_count;
  if (count < std::max(3, min_inliers)) {
    result.inliers = std::max(count, 0);
    return result;
  }
  // Refine: total least squares on the inliers, re-selected each round.
  std::vector<int> idx;
  for (int round = 0; round < 3; ++round) {
    idx.clear();
    for (int i = 0; i < static_cast<int>(sample.size()); ++i) {
      if (std::abs(plane.n.dot(sample[i]) - plane.d) <= threshold_m) idx.push_back(i);
    }
    Plane refined;
    if (!FitPlanePca(sample, idx, &refined) || !acceptable(refined, kMaxTiltRad)) break;
    plane = refined;
  }
  result.inliers = count_inliers(plane);
  {
    idx.clear();
    for (int i = 0; i < static_cast<int>(sample.size()); ++i) {
      if (std::abs(plane.n.dot(sample[i]) - plane.d) <= threshold_m) idx.push_back(i);
    }
    Eigen::Vector3d mean = Eigen::Vector3d::Zero();
    for (int i : idx) mean += sample[i];
    mean /= std::max<double>(1, idx.size());
    Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
    for (int i : idx) cov += (sample[i] - mean) * (sample[i] - mean).transpose();
    cov /= std::max<double>(1, idx.size());
    // Eigenvalues ascending: [0] is the normal, [1] the minor in-plane axis.
    result.minor_spread_m = std::sqrt(
        std::max(0.0, Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d>(cov).eigenvalues()(1)));
    if (result.minor_spread_m < kMinGroundSpreadM) return result;
  }
  result.found = true;
  result.plane = plane;
  return result;
}

// A regular grid over a bounding box, refusing absurd sizes.
struct GridSpec {
  double x0 = 0, y0 = 0, cell = 1;
  int cols = 0, rows = 0;
  int64_t size() const { return static_cast<int64_t>(cols) * rows; }
  int Col(double x) const { return static_cast<int>(std::floor((x - x0) / cell)); }
  int Row(double y) const { return static_cast<int>(std::floor((y - y0) / cell)); }
  double CenterX(int c) const { return x0 + (c + 0.5) * cell; }
  double CenterY(int r) const { return y0 + (r + 0.5) * cell; }
  // The centre of cell k (row-major).
  Eigen::Vector2d Center(int64_t k) const {
    return {CenterX(static_cast<int>(k % cols)), CenterY(static_cast<int>(k / cols))};
  }
};

absl::StatusOr<GridSpec> MakeGrid(double min_x, double min_y, double max_x, double max_y,
                                  double cell, const char* field) {
  GridSpec g;
  g.cell = cell;
  // Aligned to multiples of the cell so that grids (and tiles) of different fits line up.
  g.x0 = std::floor(min_x / cell) * cell;
  g.y0 = std::floor(min_y / cell) * cell;
  const double cols = std::floor((max_x - g.x0) / cell) + 1;
  const double rows = std::floor((max_y - g.y0) / cell) + 1;
  if (!(cols * rows <= static_cast<double>(kMaxGridCells))) {
    return absl::InvalidArgumentError(absl::StrCat(
        field, ": ", cell, " m gives a grid of ", cols, " x ", rows, " cells over the scan (limit ",
        kMaxGridCells, " cells); use a coarser cell or a smaller max_range_m"));
  }
  g.cols = static_cast<int>(cols);
  g.rows = static_cast<int>(rows);
  return g;
}

// Separable min (or max) filter over a (2r+1)^2 square, in place. Empty cells hold +inf (min) or
// -inf (max) and so never win.
void SquareFilter(std::vector<double>* v, int cols, int rows, int r, bool take_min) {
  std::vector<double> line;
  std::vector<double> tmp(v->size());
  auto better = [take_min](double a, double b) {
    return take_min ? std::min(a, b) : std::max(a, b);
  };
  const double empty = take_min ? kInf : -kInf;
  for (int y = 0; y < rows; ++y) {
    for (int x = 0; x < cols; ++x) {
      double m = empty;
      for (int k = std::max(0, x - r); k <= std::min(cols - 1, x + r); ++k) {
        m = better(m, (*v)[static_cast<int64_t>(y) * cols + k]);
      }
      tmp[static_cast<int64_t>(y) * cols + x] = m;
    }
  }
  for (int y = 0; y < rows; ++y) {
    for (int x = 0; x < cols; ++x) {
      double m = empty;
      for (int k = std::max(0, y - r); k <= std::min(rows - 1, y + r); ++k) {
        m = better(m, tmp[static_cast<int64_t>(k) * cols + x]);
      }
      (*v)[static_cast<int64_t>(y) * cols + x] = m;
    }
  }
}

// 1-D squared distance transform with the nearest site (Felzenszwalb & Huttenlocher): for each q,
// min over p of (q - p)^2 + f[p]. f is +inf where there is no site.
void Edt1d(const std::vector<double>& f, std::vector<double>* d, std::vector<int>* arg,
           std::vector<int>* v, std::vector<double>* z) {
  const int n = static_cast<int>(f.size());
  int k = -1;
  for (int q = 0; q < n; ++q) {
    if (!std::isfinite(f[q])) continue;
    if (k < 0) {
      k = 0;
      (*v)[0] = q;
      (*z)[0] = -kInf;
      (*z)[1] = kInf;
      continue;
    }
    // z[0] is -inf and every f here is finite, so the intersection s is finite and the loop
    // stops at k = 0 at the latest.
    double s;
    while (true) {
      const int p = (*v)[k];
      s = ((f[q] + static_cast<double>(q) * q) - (f[p] + static_cast<double>(p) * p)) /
          (2.0 * (q - p));
      if (s > (*z)[k]) break;
      --k;
    }
    ++k;
    (*v)[k] = q;
    (*z)[k] = s;
    (*z)[k + 1] = kInf;
  }
  if (k < 0) {
    std::fill(d->begin(), d->end(), kInf);
    std::fill(arg->begin(), arg->end(), -1);
    return;
  }
  int j = 0;
  for (int q = 0; q < n; ++q) {
    while ((*z)[j + 1] < q) ++j;
    const double dq = q - (*v)[j];
    (*d)[q] = dq * dq + f[(*v)[j]];
    (*arg)[q] = (*v)[j];
  }
}

// Exact Euclidean feature transform on a grid: squared distance (in cells) to the nearest site
// and that site's index, -1 where there is none.
void FeatureTransform(const std::vector<uint8_t>& site, int cols, int rows,
                      std::vector<double>* dist2, std::vector<int32_t>* nearest) {
  const int64_t n = static_cast<int64_t>(cols) * rows;
  std::vector<double> col_d(n);
  std::vector<int> col_arg(n);
  {
    std::vector<double> f(rows), d(rows), z(rows + 1);
    std::vector<int> arg(rows), v(rows);
    for (int x = 0; x < cols; ++x) {
      for (int y = 0; y < rows; ++y) f[y] = site[static_cast<int64_t>(y) * cols + x] ? 0 : kInf;
      Edt1d(f, &d, &arg, &v, &z);
      for (int y = 0; y < rows; ++y) {
        col_d[static_cast<int64_t>(y) * cols + x] = d[y];
        col_arg[static_cast<int64_t>(y) * cols + x] = arg[y];
      }
    }
  }
  dist2->assign(n, kInf);
  nearest->assign(n, -1);
  std::vector<double> f(cols), d(cols), z(cols + 1);
  std::vector<int> arg(cols), v(cols);
  for (int y = 0; y < rows; ++y) {
    const int64_t row = static_cast<int64_t>(y) * cols;
    for (int x = 0; x < cols; ++x) f[x] = col_d[row + x];
    Edt1d(f, &d, &arg, &v, &z);
    for (int x = 0; x < cols; ++x) {
      if (arg[x] < 0 || !std::isfinite(d[x])) continue;
      (*dist2)[row + x] = d[x];
      (*nearest)[row + x] = static_cast<int32_t>(col_arg[row + arg[x]]) * cols + arg[x];
    }
  }
}

// Groups indices 0..n-1 by key (counting sort): returns offsets (keys + 1 entries) and the order.
void GroupByKey(const std::vector<int32_t>& key, int64_t keys, std::vector<int64_t>* offsets,
                std::vector<int32_t>* order) {
  offsets->assign(keys + 1, 0);
  for (int32_t k : key) {
    if (k >= 0) ++(*offsets)[k + 1];
  }
  for (int64_t k = 0; k < keys; ++k) (*offsets)[k + 1] += (*offsets)[k];
  order->assign((*offsets)[keys], 0);
  std::vector<int64_t> fill(offsets->begin(), offsets->end() - 1);
  for (int32_t i = 0; i < static_cast<int32_t>(key.size()); ++i) {
    if (key[i] >= 0) (*order)[fill[key[i]]++] = i;
  }
}

// Candidate road points grouped by the automatic partition's top-level tiles, so that a region's
// neighbourhood can be gathered.
struct TileIndex {
  GridSpec grid;
  std::vector<int64_t> offsets;
  std::vector<int32_t> order;  // point indices, grouped by tile
};

// Road-frame points and the per-point road flag shared by the region fits.
struct FitContext {
  const std::vector<Eigen::Vector3f>* pts = nullptr;
  const RoadFitOptions* options = nullptr;
  // Per point: -1 not road, kGrazingGround ground of a grazing tile too sparse to make road.
  std::vector<int32_t>* point_region = nullptr;
  const TileIndex* tiles = nullptr;              // automatic partition only
  std::vector<uint8_t> scratch_mark;             // per point, all 0 between uses
  std::mt19937_64 rng{kRansacSeed + 1};
  double sensor_height_m = 0;  // above the dominant ground plane (road frame z of the LiDAR)
};

struct PlaneFit {
  bool ok = false;
  Eigen::Vector3d abc = Eigen::Vector3d::Zero();
  double rms = 0;
  int64_t inliers = 0;
};

double PlaneZ(const Eigen::Vector3d& abc, double x, double y) {
  return abc.x() * x + abc.y() * y + abc.z();
}

// A quadric replaces a region's plane only when it explains clearly more than noise: at least
// this many points, spread this much (minor-axis standard deviation, metres) so that the
// curvature is pinned, an F statistic for the three extra terms above kQuadricMinF (p ~ 1e-6 for
// hundreds of points), and an RMS at least kQuadricMinGain below the plane's.
constexpr int kQuadricMinPoints = 60;
constexpr double kQuadricMinSpreadM = 0.75;
constexpr double kQuadricMinF = 20;
constexpr double kQuadricMinGain = 0.1;

// Weighted least squares z = a x + b y + c over the flagged points, centred on (cx, cy) for
// conditioning and with the slope prior (see kSlopePriorShare). weight may be null (all 1).
bool SolvePlane(const FitContext& ctx, const int32_t* idx, int64_t n, const uint8_t* use,
                const float* weight, double cx, double cy, double size, Eigen::Vector3d* abc) {
  Eigen::Matrix3d a = Eigen::Matrix3d::Zero();
  Eigen::Vector3d b = Eigen::Vector3d::Zero();
  int64_t m = 0;
  double wsum = 0;
  for (int64_t i = 0; i < n; ++i) {
    if (use != nullptr && !use[i]) continue;
    const Eigen::Vector3f& p = (*ctx.pts)[idx[i]];
    const double w = weight != nullptr ? weight[i] : 1.0;
    const Eigen::Vector3d q(p.x() - cx, p.y() - cy, 1.0);
    a += w * q * q.transpose();
    b += w * q * static_cast<double>(p.z());
    wsum += w;
    ++m;
  }
  if (m < 3 || !(wsum > 0)) return false;
  const double prior = wsum * std::pow(kSlopePriorShare * size, 2);
  a(0, 0) += prior;
  a(1, 1) += prior;
  const Eigen::LDLT<Eigen::Matrix3d> ldlt(a);
  if (ldlt.info() != Eigen::Success) return false;
  const Eigen::Vector3d s = ldlt.solve(b);
  if (!s.allFinite()) return false;
  *abc = Eigen::Vector3d(s.x(), s.y(), s.z() - s.x() * cx - s.y() * cy);
  return true;
}

// Principal axes of points' x, y: mean, unit major axis, variances along the major and minor axes.
struct Axes {
  Eigen::Vector2d mean = Eigen::Vector2d::Zero();
  Eigen::Vector2d major = Eigen::Vector2d::UnitX();
  double var_major = 0, var_minor = 0;
};

Axes PrincipalAxes(const std::vector<Eigen::Vector3f>& pts, const int32_t* idx, int64_t n) {
  Axes ax;
  if (n < 2) {
    if (n == 1) ax.mean = pts[idx[0]].head<2>().cast<double>();
    return ax;
  }
  for (int64_t i = 0; i < n; ++i) ax.mean += pts[idx[i]].head<2>().cast<double>();
  ax.mean /= static_cast<double>(n);
  Eigen::Matrix2d cov = Eigen::Matrix2d::Zero();
  for (int64_t i = 0; i < n; ++i) {
    const Eigen::Vector2d q = pts[idx[i]].head<2>().cast<double>() - ax.mean;
    cov += q * q.transpose();
  }
  cov /= static_cast<double>(n);
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix2d> eig(cov);
  ax.var_minor = std::max(0.0, eig.eigenvalues()(0));
  ax.var_major = std::max(0.0, eig.eigenvalues()(1));
  ax.major = eig.eigenvectors().col(1).normalized();
  return ax;
}

// Standard deviation of points' x, y along their minor principal axis.
double MinorSpread(const std::vector<Eigen::Vector3f>& pts, const std::vector<int32_t>& idx) {
  if (idx.size() < 3) return 0;
  return std::sqrt(PrincipalAxes(pts, idx.data(), static_cast<int64_t>(idx.size())).var_minor);
}

// Whether points' x, y spread in 2-D, for a region of the given size: the standard deviation of
// their offsets from the best quadratic curve along their major axis must reach kMinSpreadShare of
// the size and kMinSpreadRatio of their spread along that axis. A scan ring, however a kerb or a
// crown bends it (at grazing incidence a few cm of height move it by metres), lies on such a curve
// to a few cm; two rings do not.
bool Spread2D(const std::vector<Eigen::Vector3f>& pts, const int32_t* idx, int64_t n, double size) {
  if (n < 4) return false;
  const Axes ax = PrincipalAxes(pts, idx, n);
  const double along = std::sqrt(ax.var_major);
  if (!(along > 0)) return false;
  const Eigen::Vector2d minor(-ax.major.y(), ax.major.x());
  Eigen::Matrix3d a = Eigen::Matrix3d::Zero();
  Eigen::Vector3d b = Eigen::Vector3d::Zero();
  double tt = 0;
  for (int64_t i = 0; i < n; ++i) {
    const Eigen::Vector2d q = pts[idx[i]].head<2>().cast<double>() - ax.mean;
    const double s = q.dot(ax.major) / along, t = q.dot(minor);
    const Eigen::Vector3d f(1, s, s * s);
    a += f * f.transpose();
    b += f * t;
    tt += t * t;
  }
  const Eigen::Vector3d coef = a.ldlt().solve(b);
  // Residual sum of squares of the least-squares curve: t't - coef' b.
  const double across = std::sqrt(std::max(0.0, (tt - coef.dot(b)) / static_cast<double>(n)));
  return across >= kMinSpreadShare * size && across >= kMinSpreadRatio * along;
}

double Residual(const Eigen::Vector3d& abc, const Eigen::Vector3f& p) {
  return p.z() - PlaneZ(abc, p.x(), p.y());
}

// Robust plane of one region: consensus start, then MAD-trimmed (weighted) least squares. Marks the
// inliers in *inlier (parallel to idx). weight may be null (all 1).
PlaneFit RobustPlaneFit(FitContext* ctx, const int32_t* idx, int64_t n, const float* weight,
                        double cx, double cy, double size, std::vector<uint8_t>* inlier) {
  PlaneFit fit;
  const RoadFitOptions& opt = *ctx->options;
  inlier->assign(n, 1);
  if (n < std::max<int64_t>(3, opt.min_points_per_region)) return fit;
  const std::vector<Eigen::Vector3f>& pts = *ctx->pts;

  // Consensus (MSAC: residuals capped at the band) over candidate planes, the plain least-squares
  // one included (best on clean data). Where no level holds half the points (carriageway, kerb,
  // sidewalk and verge in one tile), the plane of the largest level wins, where a median-based
  // score would pick a tilted compromise across levels.
  const double band = opt.planarity_tolerance_m;
  std::vector<int64_t> eval;
  if (n <= kConsensusEvalPoints) {
    eval.resize(n);
    std::iota(eval.begin(), eval.end(), 0);
  } else {
    std::uniform_int_distribution<int64_t> pick(0, n - 1);
    for (int i = 0; i < kConsensusEvalPoints; ++i) eval.push_back(pick(ctx->rng));
  }
  auto cost = [&](const Eigen::Vector3d& abc) {
    double c = 0;
    for (int64_t e : eval) {
      const double r = Residual(abc, pts[idx[e]]);
      c += std::min(r * r, band * band);
    }
    return c;
  };
  Eigen::Vector3d best;
  if (!SolvePlane(*ctx, idx, n, nullptr, weight, cx, cy, size, &best)) return fit;
  double best_cost = cost(best);
  std::uniform_int_distribution<int64_t> pick(0, n - 1);
  for (int s = 0; s < kConsensusSamples; ++s) {
    const Eigen::Vector3f& p0 = pts[idx[pick(ctx->rng)]];
    const Eigen::Vector3f& p1 = pts[idx[pick(ctx->rng)]];
    const Eigen::Vector3f& p2 = pts[idx[pick(ctx->rng)]];
    Eigen::Matrix3d m;
    m << p0.x() - cx, p0.y() - cy, 1, p1.x() - cx, p1.y() - cy, 1, p2.x() - cx, p2.y() - cy, 1;
    if (!(std::abs(m.determinant()) > 1e-6)) continue;
    const Eigen::Vector3d s3 = m.inverse() * Eigen::Vector3d(p0.z(), p1.z(), p2.z());
    const Eigen::Vector3d abc(s3.x(), s3.y(), s3.z() - s3.x() * cx - s3.y() * cy);
    // A sample plane steeper than any road cannot be this region's.
    if (std::hypot(abc.x(), abc.y()) > 1.0) continue;
    const double c = cost(abc);
    if (c < best_cost) {
      best_cost = c;
      best = abc;
    }
  }
  // The band's points start the trimmed fit.
  std::vector<double> res(n);
  int64_t in_band = 0;
  for (int64_t i = 0; i < n; ++i) {
    res[i] = Residual(best, pts[idx[i]]);
    (*inlier)[i] = std::abs(res[i]) <= band;
    in_band += (*inlier)[i];
  }
  if (in_band < 3) return fit;
  Eigen::Vector3d abc = best;
  std::vector<double> tmp;
  for (int it = 0; it < kMadIterations; ++it) {
    Eigen::Vector3d next;
    if (!SolvePlane(*ctx, idx, n, inlier->data(), weight, cx, cy, size, &next)) break;
    abc = next;
    tmp.clear();
    for (int64_t i = 0; i < n; ++i) {
      res[i] = Residual(abc, pts[idx[i]]);
      if ((*inlier)[i]) tmp.push_back(res[i]);
    }
    const double med = Median(&tmp);
    for (double& t : tmp) t = std::abs(t - med);
    const double sigma = std::max(kMinSigmaM, 1.4826 * Median(&tmp));
    bool changed = false;
    for (int64_t i = 0; i < n; ++i) {
      const uint8_t in = std::abs(res[i] - med) <= opt.outlier_mad_k * sigma;
      changed |= in != (*inlier)[i];
      (*inlier)[i] = in;
    }
    if (!changed) break;
  }
  double ss = 0;
  int64_t m = 0;
  for (int64_t i = 0; i < n; ++i) {
    if (!(*inlier)[i]) continue;
    const double r = Residual(abc, pts[idx[i]]);
    ss += r * r;
    ++m;
  }
  if (m < std::max<int64_t>(3, opt.min_points_per_region)) return fit;
  fit.ok = true;
  fit.abc = abc;
  fit.inliers = m;
  fit.rms = std::sqrt(ss / m);
  return fit;
}

struct FitTotals {
  int64_t road_points = 0;
  double sum_sq = 0;
};

void FitRegionToResult(const PlaneFit& fit, const int32_t* idx, int64_t n,
                       const std::vector<uint8_t>& inlier, int32_t region_index, FitContext* ctx,
                       RoadRegion* region, FitTotals* totals) {
  region->has_plane = fit.ok;
  region->point_count = fit.ok ? fit.inliers : 0;
  if (!fit.ok) return;
  region->plane_abc_road = fit.abc;
  region->rms_residual_m = fit.rms;
  for (int64_t i = 0; i < n; ++i) {
    if (inlier[i]) (*ctx->point_region)[idx[i]] = region_index;
  }
  totals->road_points += fit.inliers;
  totals->sum_sq += fit.rms * fit.rms * static_cast<double>(fit.inliers);
}

// One plane taken out of a point set, with its inliers (point indices).
struct Extracted {
  PlaneFit fit;
  std::vector<int32_t> idx;
};

// Planes extracted in turn (the dominant one, then one in what it rejected, ...), at most
// kMaxPlanesPerTile: a kerb or a step across a region gives a plane per level. weight (parallel
// to idx) may be empty (all 1).
std::vector<Extracted> ExtractPlanes(FitContext* ctx, std::vector<int32_t> remaining,
                                     std::vector<float> weight, const Eigen::Vector2d& mid,
                                     double size) {
  const RoadFitOptions& opt = *ctx->options;
  const std::vector<Eigen::Vector3f>& pts = *ctx->pts;
  const int64_t min_points = std::max<int64_t>(3, opt.min_points_per_region);
  std::vector<Extracted> planes;
  std::vector<int32_t> rest;
  std::vector<float> rest_weight;
  std::vector<uint8_t> inlier;
  while (static_cast<int64_t>(remaining.size()) >= min_points &&
         planes.size() < static_cast<size_t>(kMaxPlanesPerTile)) {
    const PlaneFit fit =
        RobustPlaneFit(ctx, remaining.data(), static_cast<int64_t>(remaining.size()),
                       weight.empty() ? nullptr : weight.data(), mid.x(), mid.y(), size, &inlier);
    // Steeper than the ground filter allows: not road (e.g. kerb faces, vehicle flanks).
    if (!fit.ok || std::hypot(fit.abc.x(), fit.abc.y()) > opt.max_cell_slope) break;
    Extracted e;
    e.fit = fit;
    rest.clear();
    rest_weight.clear();
    for (size_t i = 0; i < remaining.size(); ++i) {
      if (inlier[i]) {
        e.idx.push_back(remaining[i]);
      } else {
        rest.push_back(remaining[i]);
        if (!weight.empty()) rest_weight.push_back(weight[i]);
      }
    }
    // A further plane must cover an area: the base of a wall or a vehicle flank, the points of
    // which pass the ground filter, lines up along one direction only.
    if (!planes.empty() && MinorSpread(pts, e.idx) < kMinSecondarySpreadCells * opt.grid_cell_m) {
      break;
    }
    planes.push_back(std::move(e));
    remaining.swap(rest);
    weight.swap(rest_weight);
  }
  return planes;
}

// A leaf of the automatic partition: a square whose cells take one of its regions' planes
// (regions [first_region, first_region + num_regions) of the model). A leaf without regions holds
// too few road points for a plane; its cells, if any are road, get a plane from the
// neighbourhood later.
struct Leaf {
  Eigen::Vector2d lo, hi;
  int32_t first_region = 0;
  int32_t num_regions = 0;
};

// Where a region's neighbourhood is gathered: a disc about `centre`, or (for a line of points: a
// scan ring) a strip across the line over the line's own extent [s0, s1] along `u`, so that the
// neighbouring rings contribute the same stretch of ground (same side of a crown or a kerb).
struct SupportShape {
  bool strip = false;
  Eigen::Vector2d centre = Eigen::Vector2d::Zero();
  Eigen::Vector2d u = Eigen::Vector2d::UnitX(), v = Eigen::Vector2d::UnitY();
  double s0 = 0, s1 = 0;
};

// Candidate points within `radius` of the shape and outside the box [lo, hi) (the region's own
// points), weighted by 1 / (1 + (d / size)^2) with d their distance from the box.
void GatherSupport(const FitContext& ctx, const SupportShape& shape, double radius,
                   const Eigen::Vector2d& lo, const Eigen::Vector2d& hi, double size,
                   std::vector<int32_t>* idx, std::vector<float>* weight) {
  idx->clear();
  weight->clear();
  const TileIndex& t = *ctx.tiles;
  const std::vector<Eigen::Vector3f>& pts = *ctx.pts;
  Eigen::Vector2d b0, b1;
  if (shape.strip) {
    b0 = b1 = shape.centre + shape.s0 * shape.u + radius * shape.v;
    for (double s : {shape.s0, shape.s1}) {
      for (double r : {-radius, radius}) {
        const Eigen::Vector2d c = shape.centre + s * shape.u + r * shape.v;
        b0 = b0.cwiseMin(c);
        b1 = b1.cwiseMax(c);
      }
    }
  } else {
    b0 = shape.centre - Eigen::Vector2d(radius, radius);
    b1 = shape.centre + Eigen::Vector2d(radius, radius);
  }
  const int c0 = std::max(0, t.grid.Col(b0.x())),
            c1 = std::min(t.grid.cols - 1, t.grid.Col(b1.x()));
  const int r0 = std::max(0, t.grid.Row(b0.y())),
            r1 = std::min(t.grid.rows - 1, t.grid.Row(b1.y()));
  const double r2 = radius * radius;
  for (int r = r0; r <= r1; ++r) {
    for (int c = c0; c <= c1; ++c) {
      const int64_t k = static_cast<int64_t>(r) * t.grid.cols + c;
      // Dense tiles contribute an even subsample: the cost stays bounded on huge scans.
      const int64_t step =
          std::max<int64_t>(1, (t.offsets[k + 1] - t.offsets[k]) / kMaxSupportPointsPerTile);
      for (int64_t j = t.offsets[k]; j < t.offsets[k + 1]; j += step) {
        const int32_t i = t.order[j];
        const Eigen::Vector2d p = pts[i].head<2>().cast<double>();
        if (p.x() >= lo.x() && p.x() < hi.x() && p.y() >= lo.y() && p.y() < hi.y()) continue;
        const Eigen::Vector2d q = p - shape.centre;
        if (shape.strip) {
          const double s = q.dot(shape.u);
          if (s < shape.s0 || s > shape.s1 || std::abs(q.dot(shape.v)) > radius) continue;
        } else if (q.squaredNorm() > r2) {
          continue;
        }
        const double dx = std::max({lo.x() - p.x(), 0.0, p.x() - hi.x()});
        const double dy = std::max({lo.y() - p.y(), 0.0, p.y() - hi.y()});
        idx->push_back(i);
        weight->push_back(static_cast<float>(1.0 / (1.0 + (dx * dx + dy * dy) / (size * size))));
      }
    }
  }
  if (idx->size() > static_cast<size_t>(kMaxSupportPoints)) {
    const double stride = static_cast<double>(idx->size()) / kMaxSupportPoints;
    for (int k = 0; k < kMaxSupportPoints; ++k) {
      const size_t j = static_cast<size_t>(k * stride);
      (*idx)[k] = (*idx)[j];
      (*weight)[k] = (*weight)[j];
    }
    idx->resize(kMaxSupportPoints);
    weight->resize(kMaxSupportPoints);
  }
}

// Planes for the box [lo, hi) from its own points (idx[0, n), possibly none) and a neighbourhood
// grown until the joint scatter, and the dominant plane's inliers, spread in 2-D. The
// neighbourhood is a strip across the own points when they lie along a line (a scan ring: the
// next rings give the tilt across it); else a strip along the bearing from the LiDAR's nadir,
// when it finds ground on both sides (the box lies between rings, or in a shadow); else a disc
// (the blind disc under the sensor, beyond the last ring). Empty when nothing up to the size limit
// qualifies.
std::vector<Extracted> NeighbourhoodPlanes(FitContext* ctx, const int32_t* idx, int64_t n,
                                           const Eigen::Vector2d& lo, const Eigen::Vector2d& hi) {
  const RoadFitOptions& opt = *ctx->options;
  const std::vector<Eigen::Vector3f>& pts = *ctx->pts;
  const double size = hi.x() - lo.x();
  const Eigen::Vector2d mid = 0.5 * (lo + hi);
  const double max_radius = kSupportMaxShare * opt.tile_size_m;
  // Along the bearing over the box's (or its own points') extent across it, reaching ground on both
  // sides (the box lies between rings, or in a shadow); else a disc (the blind disc under the
  // sensor, beyond the last ring).
  SupportShape bearing;
  bearing.strip = true;
  bearing.centre = mid;
  bearing.v = mid.norm() > 1e-6 ? mid.normalized() : Eigen::Vector2d::UnitX();
  bearing.u = Eigen::Vector2d(-bearing.v.y(), bearing.v.x());
  const double half = 0.5 * size * (std::abs(bearing.u.x()) + std::abs(bearing.u.y()));
  bearing.s0 = -half;
  bearing.s1 = half;
  if (n >= 3) {
    bearing.s0 = kInf;
    bearing.s1 = -kInf;
    for (int64_t i = 0; i < n; ++i) {
      const double s = (pts[idx[i]].head<2>().cast<double>() - mid).dot(bearing.u);
      bearing.s0 = std::min(bearing.s0, s);
      bearing.s1 = std::max(bearing.s1, s);
    }
  }
  SupportShape disc;
  disc.centre = mid;
  const std::vector<std::pair<SupportShape, bool>> shapes = {{bearing, true}, {disc, false}};
  std::vector<int32_t> support, all;
  std::vector<float> support_w, all_w;
  for (const auto& [shape, two_sided] : shapes) {
    for (double radius = kSupportStartShare * size; radius <= max_radius * (1 + 1e-9);
         radius *= kSupportGrowth) {
      GatherSupport(*ctx, shape, radius, lo, hi, size, &support, &support_w);
      if (support.empty()) continue;
      if (two_sided) {
        bool nearer = false, farther = false;
        const double t_lo = -0.5 * size, t_hi = 0.5 * size;
        for (int32_t i : support) {
          const double t = (pts[i].head<2>().cast<double>() - shape.centre).dot(shape.v);
          nearer |= t < t_lo;
          farther |= t > t_hi;
        }
        if (!nearer || !farther) continue;
      }
      all.assign(idx, idx + n);
      all_w.assign(n, 1.0f);
      all.insert(all.end(), support.begin(), support.end());
      all_w.insert(all_w.end(), support_w.begin(), support_w.end());
      if (static_cast<int64_t>(all.size()) < std::max(3, opt.min_points_per_region) ||
          !Spread2D(pts, all.data(), static_cast<int64_t>(all.size()), size)) {
        continue;
      }
      std::vector<Extracted> planes = ExtractPlanes(ctx, all, all_w, mid, size);
      // A neighbourhood plane steeper than half the ground filter's slope is a fit across levels
      // (a kerb face and the rings beyond it), not a road.
      planes.erase(std::remove_if(planes.begin(), planes.end(),
                                  [&](const Extracted& e) {
                                    return std::hypot(e.fit.abc.x(), e.fit.abc.y()) >
                                           0.5 * opt.max_cell_slope;
                                  }),
                   planes.end());
      if (planes.empty() ||
          !Spread2D(pts, planes[0].idx.data(), static_cast<int64_t>(planes[0].idx.size()), size)) {
        continue;
      }
      return planes;
    }
  }
  return {};
}

// Emits the planes that claim some of the box's own points (idx[0, n)), in turn, as regions of
// the box: those that claim at least min_claimed, at most max_regions of them.
void EmitNeighbourhoodRegions(FitContext* ctx, const int32_t* idx, int64_t n,
                              const std::vector<Extracted>& planes, const Eigen::Vector2d& lo,
                              const Eigen::Vector2d& hi, std::vector<RoadRegion>* regions,
                              FitTotals* totals, int64_t min_claimed = 1,
                              int max_regions = std::numeric_limits<int>::max()) {
  const std::vector<Eigen::Vector3f>& pts = *ctx->pts;
  std::vector<uint8_t>& own = ctx->scratch_mark;
  for (int64_t i = 0; i < n; ++i) own[idx[i]] = 1;
  int emitted = 0;
  for (const Extracted& e : planes) {
    if (emitted == max_regions) break;
    int64_t claimed = 0;
    double ss = 0;
    for (int32_t i : e.idx) {
      if (own[i] != 1) continue;
      own[i] = 2;  // claimed by this plane (an earlier plane's inliers are not in e.idx)
      ++claimed;
      const double r = Residual(e.fit.abc, pts[i]);
      ss += r * r;
    }
    if (claimed < std::max<int64_t>(1, min_claimed)) {
      for (int32_t i : e.idx) {
        if (own[i] == 2) own[i] = 1;  // left to the planes after it
      }
      continue;
    }
    ++emitted;
    const int32_t region_index = static_cast<int32_t>(regions->size());
    for (int32_t i : e.idx) {
      if (own[i] == 2) {
        (*ctx->point_region)[i] = region_index;
        own[i] = 3;
      }
    }
    RoadRegion region;
    region.polygon_xy_road_m = {lo, {hi.x(), lo.y()}, hi, {lo.x(), hi.y()}};
    region.plane_abc_road = e.fit.abc;
    region.rms_residual_m = e.fit.rms;
    region.point_count = e.fit.inliers;
    regions->push_back(std::move(region));
    totals->road_points += claimed;
    totals->sum_sq += ss;
  }
  for (int64_t i = 0; i < n; ++i) own[idx[i]] = 0;
}

void SplitTile(FitContext* ctx, int32_t* idx, int64_t n, const Eigen::Vector2d& lo,
               const Eigen::Vector2d& hi, std::vector<RoadRegion>* regions, FitTotals* totals,
               std::vector<Leaf>* leaves);

// RoadFitOptions::minor_levels: the returns of the tile (idx[0, n)) that none of its planes took,
// if a plane fitted to them and their neighbourhood lies off every one of the tile's planes by
// more than the blend step (at their centre) and takes kMinLevelPoints of them, become regions of
// their own. Only their own returns vote for them (the leaf is finished first, so its other cells
// keep choosing among the tile's planes); their cells and the ring interpolation's brackets then
// see that level. The fits draw from a copy of the generator, so that the tiles' own fits keep
// their samples.
void AddMinorLevels(FitContext* ctx, const int32_t* idx, int64_t n,
                    const std::vector<Extracted>& planes, const Eigen::Vector2d& lo,
                    const Eigen::Vector2d& hi, std::vector<RoadRegion>* regions,
                    FitTotals* totals) {
  const std::vector<Eigen::Vector3f>& pts = *ctx->pts;
  // The tile's planes have given their inliers a region.
  std::vector<int32_t> left;
  for (int64_t i = 0; i < n; ++i) {
    if ((*ctx->point_region)[idx[i]] < 0) left.push_back(idx[i]);
  }
  const int64_t m = static_cast<int64_t>(left.size());
  if (m < kMinLevelPoints) return;
  const std::mt19937_64 rng = ctx->rng;
  std::vector<Extracted> levels = NeighbourhoodPlanes(ctx, left.data(), m, lo, hi);
  ctx->rng = rng;
  Eigen::Vector2d centre = Eigen::Vector2d::Zero();
  for (int32_t i : left) centre += pts[i].head<2>().cast<double>();
  centre /= static_cast<double>(m);
  std::erase_if(levels, [&](const Extracted& level) {
    return std::any_of(planes.begin(), planes.end(), [&](const Extracted& e) {
      return std::abs(PlaneZ(level.fit.abc, centre.x(), centre.y()) -
                      PlaneZ(e.fit.abc, centre.x(), centre.y())) <= kBlendStepM;
    });
  });
  // Each level takes kMinLevelPoints of the returns itself, and a tile holds at most
  // kMaxPlanesPerTile levels, minor ones included.
  EmitNeighbourhoodRegions(ctx, left.data(), m, levels, lo, hi, regions, totals, kMinLevelPoints,
                           kMaxPlanesPerTile - static_cast<int>(planes.size()));
}

// Automatic partition of one tile. Planes are extracted in turn (the dominant one, then one in
// what it rejected, ...): a kerb or a step across the tile becomes two regions sharing the tile's
// square, and each cell later takes the plane most of its points fit. A tile that is still not
// near-planar (some ninth of it sits off its plane: a crest, a sag) is split in four, as long as
// the quarters stay above min_tile_size_m and each can hold its own plane. A tile whose points do
// not spread in 2-D (a far scan ring, a sliver at the edge of a hole) or are too few for a plane of
// their own takes its planes from its neighbourhood (NeighbourhoodPlanes). idx[0, n) is reordered
// in place by the split. Every call records its leaves.
void FitTile(FitContext* ctx, int32_t* idx, int64_t n, const Eigen::Vector2d& lo,
             const Eigen::Vector2d& hi, std::vector<RoadRegion>* regions, FitTotals* totals,
             std::vector<Leaf>* leaves) {
  const RoadFitOptions& opt = *ctx->options;
  const std::vector<Eigen::Vector3f>& pts = *ctx->pts;
  const int64_t min_points = std::max<int64_t>(3, opt.min_points_per_region);
  const Eigen::Vector2d mid = 0.5 * (lo + hi);
  const double size = hi.x() - lo.x();
  Leaf leaf{lo, hi, static_cast<int32_t>(regions->size()), 0};
  auto finish_leaf = [&] {
    leaf.num_regions = static_cast<int32_t>(regions->size()) - leaf.first_region;
    leaves->push_back(leaf);
  };
  if (n == 0) {
    finish_leaf();
    return;
  }
  const bool spread_2d = n >= min_points && Spread2D(pts, idx, n, size);
  // Where the beams graze the ground so flatly that they drop less than the ground filter's
  // tolerance across one ground cell, the filter cannot tell road from anything else lying low
  // (a low sensor sees this from a few tens of metres on): a handful of such points makes no road
  // of its own, and its cells are left to the hole filling from better-supported neighbours.
  const double grazing_slope = opt.max_ground_offset_m / opt.ground_cell_m;
  if (n < min_points && ctx->sensor_height_m > 0 &&
      ctx->sensor_height_m < grazing_slope * mid.norm()) {
    // Still ground candidates: the ring interpolation may use them between rings.
    for (int64_t i = 0; i < n; ++i) (*ctx->point_region)[idx[i]] = kGrazingGround;
    finish_leaf();
    return;
  }
  if (!spread_2d && ctx->tiles != nullptr) {
    const std::vector<Extracted> planes = NeighbourhoodPlanes(ctx, idx, n, lo, hi);
    if (!planes.empty() || n < min_points) {
      EmitNeighbourhoodRegions(ctx, idx, n, planes, lo, hi, regions, totals);
      finish_leaf();
      // A tile with too few returns, or returns along a line (a scan without rings leaves a few
      // dozen a far tile; one far ring), takes the dominant planes of a neighbourhood that may be
      // mostly another level; the returns none of them takes are a level of their own as in a
      // tile with planes of its own.
      if (opt.minor_levels && opt.minor_levels_in_neighbourhood_tiles && !planes.empty() &&
          planes.size() < static_cast<size_t>(kMaxPlanesPerTile)) {
        AddMinorLevels(ctx, idx, n, planes, lo, hi, regions, totals);
      }
      return;
    }
  }
  std::vector<Extracted> planes =
      ExtractPlanes(ctx, std::vector<int32_t>(idx, idx + n), {}, mid, size);
  if (planes.empty()) {
    finish_leaf();
    return;
  }

  bool split = false;
  if (0.5 * size >= opt.min_tile_size_m - 1e-9) {
    std::array<int64_t, 4> quarter{};
    for (int64_t i = 0; i < n; ++i) {
      const Eigen::Vector3f& p = pts[idx[i]];
      ++quarter[(p.x() >= mid.x()) + 2 * (p.y() >= mid.y())];
    }
    const bool quarters_fit = std::all_of(quarter.begin(), quarter.end(),
                                          [&](int64_t q) { return q == 0 || q >= min_points; });
    int64_t assigned = 0;
    for (const Extracted& e : planes) assigned += static_cast<int64_t>(e.idx.size());
    // Ground that none of the tile's planes takes (a fourth level, a crown the planes cut) makes
    // the tile not near-planar either.
    split = quarters_fit &&
            static_cast<double>(assigned) < (1 - kMaxUnassignedShare) * static_cast<double>(n);
    if (quarters_fit && !split) {
      // Medians of the residuals, each point against its own plane, over a 3 x 3 subdivision.
      std::array<std::vector<double>, 9> blocks;
      for (const Extracted& e : planes) {
        for (int32_t i : e.idx) {
          const Eigen::Vector3f& p = pts[i];
          const int bx = std::clamp(static_cast<int>(3 * (p.x() - lo.x()) / size), 0, 2);
          const int by = std::clamp(static_cast<int>(3 * (p.y() - lo.y()) / size), 0, 2);
          blocks[by * 3 + bx].push_back(Residual(e.fit.abc, p));
        }
      }
      for (auto& b : blocks) {
        if (static_cast<int>(b.size()) >= kMinBlockPoints &&
            std::abs(Median(&b)) > opt.planarity_tolerance_m) {
          split = true;
          break;
        }
      }
    }
  }
  if (!split) {
    for (const Extracted& e : planes) {
      RoadRegion region;
      region.polygon_xy_road_m = {lo, {hi.x(), lo.y()}, hi, {lo.x(), hi.y()}};
      const std::vector<uint8_t> all(e.idx.size(), 1);
      FitRegionToResult(e.fit, e.idx.data(), static_cast<int64_t>(e.idx.size()), all,
                        static_cast<int32_t>(regions->size()), ctx, &region, totals);
      regions->push_back(std::move(region));
    }
    finish_leaf();
    if (opt.minor_levels && ctx->tiles != nullptr &&
        planes.size() < static_cast<size_t>(kMaxPlanesPerTile)) {
      AddMinorLevels(ctx, idx, n, planes, lo, hi, regions, totals);
    }
    return;
  }
  SplitTile(ctx, idx, n, lo, hi, regions, totals, leaves);
}

// Fits the four quarters of a tile, splitting idx[0, n) in place: first by x, then each half by y.
void SplitTile(FitContext* ctx, int32_t* idx, int64_t n, const Eigen::Vector2d& lo,
               const Eigen::Vector2d& hi, std::vector<RoadRegion>* regions, FitTotals* totals,
               std::vector<Leaf>* leaves) {
  const std::vector<Eigen::Vector3f>& pts = *ctx->pts;
  const Eigen::Vector2d mid = 0.5 * (lo + hi);
  int32_t* end = idx + n;
  int32_t* mx = std::partition(idx, end, [&](int32_t i) { return pts[i].x() < mid.x(); });
  int32_t* my0 = std::partition(idx, mx, [&](int32_t i) { return pts[i].y() < mid.y(); });
  int32_t* my1 = std::partition(mx, end, [&](int32_t i) { return pts[i].y() < mid.y(); });
  FitTile(ctx, idx, my0 - idx, lo, mid, regions, totals, leaves);
  FitTile(ctx, my0, mx - my0, {lo.x(), mid.y()}, {mid.x(), hi.y()}, regions, totals, leaves);
  FitTile(ctx, mx, my1 - mx, {mid.x(), lo.y()}, {hi.x(), mid.y()}, regions, totals, leaves);
  FitTile(ctx, my1, end - my1, mid, hi, regions, totals, leaves);
}

// The scan's fault, not a step left out: INVALID_ARGUMENT (FAILED_PRECONDITION names a step to
// run first).
absl::Status NoRoad(const std::string& why) {
  return absl::InvalidArgumentError(absl::StrCat("no road surface found: ", why));
}

}  // namespace

absl::Status ValidateRoadFitOptions(const RoadFitOptions& o) {
  for (const auto& [v, name] : std::initializer_list<std::pair<double, const char*>>{
           {o.max_range_m, "max_range_m"},
           {o.ground_cell_m, "ground_cell_m"},
           {o.max_ground_offset_m, "max_ground_offset_m"},
           {o.max_cell_slope, "max_cell_slope"},
           {o.tile_size_m, "tile_size_m"},
           {o.outlier_mad_k, "outlier_mad_k"},
           {o.grid_cell_m, "grid_cell_m"},
           {o.object_window_m, "object_window_m"},
           {o.planarity_tolerance_m, "planarity_tolerance_m"},
           {o.min_tile_size_m, "min_tile_size_m"}}) {
    if (absl::Status s = CheckPositive(v, name); !s.ok()) return s;
  }
  if (!std::isfinite(o.hole_fill_m) || o.hole_fill_m < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("hole_fill_m: must be finite and >= 0, got ", o.hole_fill_m));
  }
  if (o.min_points_per_region < 3) {
    return absl::InvalidArgumentError(absl::StrCat(
        "min_points_per_region: a plane needs at least 3 points, got ", o.min_points_per_region));
  }
  if (o.min_tile_size_m > o.tile_size_m) {
    return absl::InvalidArgumentError(absl::StrCat("min_tile_size_m: ", o.min_tile_size_m,
                                                   " exceeds tile_size_m ", o.tile_size_m));
  }
  // The ground filter's window and links span (window / cell)^2 cells per cell.
  if (const double ratio = std::max(o.object_window_m, o.hole_fill_m) / o.ground_cell_m;
      ratio > kMaxWindowCells) {
    return absl::InvalidArgumentError(
        absl::StrCat("ground_cell_m: ", o.ground_cell_m, " m is too fine for object_window_m ",
                     o.object_window_m, " m and hole_fill_m ", o.hole_fill_m, " m (", ratio,
                     " cells, limit ", kMaxWindowCells, ")"));
  }
  if (o.max_cell_slope > 10) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_cell_slope: ", o.max_cell_slope, " (rise/run) accepts walls as ground"));
  }
  // Every point and cell is tested against the polygons: bounded, so that a request cannot buy
  // minutes of a worker (hand-drawn regions have tens of vertices).
  if (o.user_regions_xy_lidar_m.size() > static_cast<size_t>(kMaxUserRegions)) {
    return absl::InvalidArgumentError(
        absl::StrCat("user_regions_xy_lidar_m: ", o.user_regions_xy_lidar_m.size(),
                     " polygons, at most ", kMaxUserRegions));
  }
  size_t total_vertices = 0;
  for (const auto& poly : o.user_regions_xy_lidar_m) total_vertices += poly.size();
  if (total_vertices > static_cast<size_t>(kMaxUserVerticesTotal)) {
    return absl::InvalidArgumentError(absl::StrCat("user_regions_xy_lidar_m: ", total_vertices,
                                                   " vertices in all, at most ",
                                                   kMaxUserVerticesTotal));
  }
  for (size_t i = 0; i < o.user_regions_xy_lidar_m.size(); ++i) {
    const auto& poly = o.user_regions_xy_lidar_m[i];
    const std::string field = absl::StrCat("user_regions_xy_lidar_m[", i, "]");
    if (poly.size() < 3) {
      return absl::InvalidArgumentError(
          absl::StrCat(field, ": a polygon needs at least 3 vertices, got ", poly.size()));
    }
    if (poly.size() > static_cast<size_t>(kMaxUserPolygonVertices)) {
      return absl::InvalidArgumentError(
          absl::StrCat(field, ": ", poly.size(), " vertices, at most ", kMaxUserPolygonVertices));
    }
    for (const auto& v : poly) {
      if (!FiniteVec(v))
        return absl::InvalidArgumentError(absl::StrCat(field, ": vertex not finite"));
      // Beyond any LiDAR's reach (and the grid's int indexing): a unit or frame mix-up.
      if (v.cwiseAbs().maxCoeff() > kMaxUserVertexM) {
        return absl::InvalidArgumentError(absl::StrCat(field, ": vertex (", v.x(), ", ", v.y(),
                                                       ") m is farther than ", kMaxUserVertexM,
                                                       " m from the LiDAR"));
      }
    }
    if (!(PolygonArea(poly) > 1e-6)) {
      return absl::InvalidArgumentError(absl::StrCat(field, ": polygon has no area"));
    }
  }
  return absl::OkStatus();
}

// Quadric patches for the regions whose points bend (see kQuadricMin*): least squares of
// z = a x + b y + c + xx dx^2 + xy dx dy + yy dy^2 over each region's points (road frame).
void FitQuadrics(const std::vector<Eigen::Vector3f>& pts, const std::vector<int32_t>& point_region,
                 std::vector<RoadRegion>* regions) {
  std::vector<std::vector<int32_t>> members(regions->size());
  for (size_t i = 0; i < point_region.size(); ++i) {
    if (point_region[i] >= 0) members[point_region[i]].push_back(static_cast<int32_t>(i));
  }
  for (size_t k = 0; k < regions->size(); ++k) {
    RoadRegion& region = (*regions)[k];
    const std::vector<int32_t>& idx = members[k];
    const int n = static_cast<int>(idx.size());
    if (!region.has_plane || n < kQuadricMinPoints) continue;
    if (MinorSpread(pts, idx) < kQuadricMinSpreadM) continue;
    Eigen::Vector2d lo(kInf, kInf), hi(-kInf, -kInf);
    for (int32_t i : idx) {
      const Eigen::Vector2d p(pts[i].x(), pts[i].y());
      lo = lo.cwiseMin(p);
      hi = hi.cwiseMax(p);
    }
    const Eigen::Vector2d centre = 0.5 * (lo + hi), half = 0.5 * (hi - lo);
    // Centred and scaled columns keep the normal equations well conditioned.
    const double s = std::max({half.x(), half.y(), 1e-3});
    Eigen::MatrixXd A(n, 6);
    Eigen::VectorXd z(n);
    for (int j = 0; j < n; ++j) {
      const Eigen::Vector3f& p = pts[idx[j]];
      const double u = (p.x() - centre.x()) / s, v = (p.y() - centre.y()) / s;
      A.row(j) << u, v, 1, u * u, u * v, v * v;
      z(j) = p.z();
    }
    const Eigen::VectorXd q = A.colPivHouseholderQr().solve(z);
    if (!q.allFinite()) continue;
    // The F test compares nested least-squares fits on the same points: the region's own plane is
    // robust and slope-regularised, and its bias alone would pass as bend.
    const Eigen::MatrixXd A3 = A.leftCols(3);
    const Eigen::VectorXd p3 = A3.colPivHouseholderQr().solve(z);
    const double plane_ssr = (A3 * p3 - z).squaredNorm();
    const double quad_ssr = (A * q - z).squaredNorm();
    const double f = (plane_ssr - quad_ssr) / 3 / std::max(quad_ssr / (n - 6), 1e-12);
    const double plane_rms = std::sqrt(plane_ssr / n), quad_rms = std::sqrt(quad_ssr / n);
    if (!(f > kQuadricMinF) || !(quad_rms < (1 - kQuadricMinGain) * plane_rms)) continue;
    // Back to road-frame coefficients: the plane part absolute, the bend about the centre.
    region.plane_abc_road =
        Eigen::Vector3d(q(0) / s, q(1) / s, q(2) - q(0) / s * centre.x() - q(1) / s * centre.y());
    region.has_quadric = true;
    region.quadric_xx_xy_yy = Eigen::Vector3d(q(3), q(4), q(5)) / (s * s);
    region.quadric_centre_xy_road_m = centre;
    region.quadric_half_extent_m = half;
    region.rms_residual_m = quad_rms;
  }
}

namespace {

// Polled between FitRoad's steps and in its long loops: a client that has gone, or is past its
// deadline, stops the fit there.
absl::Status PollCancelled(const RoadFitOptions& options) {
  return options.cancelled && options.cancelled() ? absl::CancelledError("FitRoad: cancelled")
                                                  : absl::OkStatus();
}

}  // namespace

absl::StatusOr<RoadModel> FitRoad(const PointCloud& scan_lidar, const RoadFitOptions& options) {
  if (absl::Status s = ValidateRoadFitOptions(options); !s.ok()) return s;
  const RoadFitOptions& opt = options;
  if (scan_lidar.empty()) return absl::InvalidArgumentError("scan_lidar: empty point cloud");

  // (a) Finite points within range. They are rewritten in the road frame below, in place, so that
  // a 5 M point scan costs one float copy plus a few index arrays.
  std::vector<Eigen::Vector3f> pts;
  pts.reserve(scan_lidar.size());
  const double max_r2 = opt.max_range_m * opt.max_range_m;
  for (const PointXYZI& p : scan_lidar) {
    if (!std::isfinite(p.x) || !std::isfinite(p.y) || !std::isfinite(p.z)) continue;
    const double r2 = static_cast<double>(p.x) * p.x + static_cast<double>(p.y) * p.y +
                      static_cast<double>(p.z) * p.z;
    if (r2 > max_r2 || r2 < kMinPointRangeM * kMinPointRangeM) continue;
    pts.emplace_back(p.x, p.y, p.z);
  }
  if (pts.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("scan_lidar: none of the ", scan_lidar.size(),
                                                   " points is finite and within max_range_m ",
                                                   opt.max_range_m, " m"));
  }
  if (pts.size() > static_cast<size_t>(std::numeric_limits<int32_t>::max())) {
    return absl::InvalidArgumentError("scan_lidar: more than 2^31 points");
  }
  // The fits below sample points by index, so the same scan in another order (another tool's
  // writer, an organized cloud's NaN padding dropped) would fit another surface: a canonical order
  // makes the result a function of the point set alone.
  std::sort(pts.begin(), pts.end(), [](const Eigen::Vector3f& a, const Eigen::Vector3f& b) {
    if (a.x() != b.x()) return a.x() < b.x();
    if (a.y() != b.y()) return a.y() < b.y();
    return a.z() < b.z();
  });
  const int64_t n = static_cast<int64_t>(pts.size());

  if (absl::Status cancelled = PollCancelled(options); !cancelled.ok()) return cancelled;
  // (b) Dominant ground plane -> road frame.
  const GroundPlaneResult ground =
      FindGroundPlane(pts, opt.max_ground_offset_m, opt.min_points_per_region);
  if (!ground.found) {
    return NoRoad(absl::StrCat(
        "no plane within ", kMaxTiltRad / kDegToRad, " degrees of the LiDAR's +z and at least ",
        kMinSensorHeightM, " m below it holds ", std::max(3, opt.min_points_per_region),
        " points within max_ground_offset_m over an area at least ", kMinGroundSpreadM,
        " m across (best: ", ground.inliers, " of ", ground.sample_size, " sampled points, spread ",
        ground.minor_spread_m, " m)"));
  }
  RoadModel model;
  model.input_points = static_cast<int64_t>(scan_lidar.size());
  {
    const Eigen::Matrix3d r =
        Eigen::Quaterniond::FromTwoVectors(ground.plane.n, Eigen::Vector3d::UnitZ())
            .toRotationMatrix();
    model.T_road_lidar.linear() = r;
    // Road frame z = n . p - d: the dominant plane is z = 0 and the sensor sits at z = -d > 0.
    model.T_road_lidar.translation() = Eigen::Vector3d(0, 0, -ground.plane.d);
  }
  const Eigen::Matrix3f r_road_lidar = model.T_road_lidar.linear().cast<float>();
  const Eigen::Vector3f t_road_lidar = model.T_road_lidar.translation().cast<float>();
  double min_x = kInf, min_y = kInf, max_x = -kInf, max_y = -kInf;
  for (Eigen::Vector3f& p : pts) {
    p = r_road_lidar * p + t_road_lidar;
    min_x = std::min<double>(min_x, p.x());
    max_x = std::max<double>(max_x, p.x());
    min_y = std::min<double>(min_y, p.y());
    max_y = std::max<double>(max_y, p.y());
  }

  if (absl::Status cancelled = PollCancelled(options); !cancelled.ok()) return cancelled;
  // (c) Ground segmentation on the local-ground-height map.
  std::vector<int32_t> candidates;  // indices of points near the local ground
  {
    absl::StatusOr<GridSpec> gs =
        MakeGrid(min_x, min_y, max_x, max_y, opt.ground_cell_m, "ground_cell_m");
    if (!gs.ok()) return gs.status();
    const GridSpec& g = *gs;
    std::vector<int64_t> offsets;
    std::vector<int32_t> order;
    {
      std::vector<int32_t> cell_of(n);
      for (int64_t i = 0; i < n; ++i) {
        const int c = std::clamp(g.Col(pts[i].x()), 0, g.cols - 1);
        const int r = std::clamp(g.Row(pts[i].y()), 0, g.rows - 1);
        cell_of[i] = static_cast<int32_t>(static_cast<int64_t>(r) * g.cols + c);
      }
      GroupByKey(cell_of, g.size(), &offsets, &order);
    }
    std::vector<double> height(g.size(), kInf);  // local ground, +inf = no points
    std::vector<double> zs;
    for (int64_t c = 0; c < g.size(); ++c) {
      const int64_t b = offsets[c], e = offsets[c + 1];
      if (b == e) continue;
      zs.clear();
      for (int64_t k = b; k < e; ++k) zs.push_back(pts[order[k]].z());
      std::sort(zs.begin(), zs.end());
      const size_t m = zs.size();
      const size_t k =
          std::min(m, std::max<size_t>(kGroundClusterMinPoints,
                                       static_cast<size_t>(std::ceil(kGroundClusterShare * m))));
      size_t lo = 0;
      while (lo + k <= m && zs[lo + k - 1] - zs[lo] > opt.max_ground_offset_m) ++lo;
      if (lo + k > m) lo = 0;  // no cluster: the cell's lowest point stands for its ground
      size_t hi = lo;
      while (hi < m && zs[hi] - zs[lo] <= opt.max_ground_offset_m) ++hi;
      height[c] = zs[lo + (hi - lo) / 2];
    }
    // Morphological opening (erosion then dilation over observed cells only): removes anything
    // narrower than the window that stands above its surroundings (vehicles, shelters, bushes)
    // while leaving planes, slopes and depressions (ditches) intact. A cell is ground if it stands
    // at most the allowed rise over one cell above the opened surface.
    const int win = std::max(1, static_cast<int>(std::ceil(opt.object_window_m / g.cell)));
    std::vector<double> opened = height;
    SquareFilter(&opened, g.cols, g.rows, win, /*take_min=*/true);
    for (int64_t c = 0; c < g.size(); ++c) {
      if (!std::isfinite(height[c])) opened[c] = -kInf;
    }
    SquareFilter(&opened, g.cols, g.rows, win, /*take_min=*/false);
    const double step_m = opt.max_ground_offset_m + opt.max_cell_slope * g.cell;
    std::vector<uint8_t> ground_cell(g.size(), 0);
    for (int64_t c = 0; c < g.size(); ++c) {
      ground_cell[c] = std::isfinite(height[c]) && height[c] - opened[c] <= step_m;
    }
    // Plateaus wider than the window (a kiosk roof) survive the opening; keep only ground that
    // links, by steps the slope allows, to cells on the dominant plane. The link reaches over
    // empty cells (gaps between far scan rings) up to the window or hole-filling distance.
    {
      const int link = std::max(
          win,
          static_cast<int>(std::ceil(std::max(opt.object_window_m, opt.hole_fill_m) / g.cell)));
      std::vector<uint8_t> reached(g.size(), 0);
      std::deque<int64_t> queue;
      for (int64_t c = 0; c < g.size(); ++c) {
        if (ground_cell[c] && std::abs(height[c]) <= step_m) {
          reached[c] = 1;
          queue.push_back(c);
        }
      }
      while (!queue.empty()) {
        const int64_t c = queue.front();
        queue.pop_front();
        const int cx = static_cast<int>(c % g.cols), cy = static_cast<int>(c / g.cols);
        for (int y = std::max(0, cy - link); y <= std::min(g.rows - 1, cy + link); ++y) {
          for (int x = std::max(0, cx - link); x <= std::min(g.cols - 1, cx + link); ++x) {
            const int64_t k = static_cast<int64_t>(y) * g.cols + x;
            if (reached[k] || !ground_cell[k]) continue;
            const double run = g.cell * std::hypot(x - cx, y - cy);
            if (std::abs(height[k] - height[c]) <= step_m + opt.max_cell_slope * run) {
              reached[k] = 1;
              queue.push_back(k);
            }
          }
        }
      }
      ground_cell.swap(reached);
    }
    // Local ground per point: the cell's height plus its slope from ground neighbours (central
    // differences, clipped to the allowed slope), so that graded roads keep a tight band.
    const double max_slope = opt.max_cell_slope;
    for (int64_t c = 0; c < g.size(); ++c) {
      if (!ground_cell[c]) continue;
      const int cx = static_cast<int>(c % g.cols), cy = static_cast<int>(c / g.cols);
      auto neighbour = [&](int x, int y) -> double {
        if (x < 0 || y < 0 || x >= g.cols || y >= g.rows) return kInf;
        const int64_t k = static_cast<int64_t>(y) * g.cols + x;
        return ground_cell[k] ? height[k] : kInf;
      };
      auto slope = [&](double lo, double hi) {
        double s = 0;
        if (std::isfinite(lo) && std::isfinite(hi)) {
          s = (hi - lo) / (2 * g.cell);
        } else if (std::isfinite(hi)) {
          s = (hi - height[c]) / g.cell;
        } else if (std::isfinite(lo)) {
          s = (height[c] - lo) / g.cell;
        }
        return std::clamp(s, -max_slope, max_slope);
      };
      const double sx = slope(neighbour(cx - 1, cy), neighbour(cx + 1, cy));
      const double sy = slope(neighbour(cx, cy - 1), neighbour(cx, cy + 1));
      const double mx = g.CenterX(cx), my = g.CenterY(cy);
      for (int64_t k = offsets[c]; k < offsets[c + 1]; ++k) {
        const Eigen::Vector3f& p = pts[order[k]];
        const double local = height[c] + sx * (p.x() - mx) + sy * (p.y() - my);
        if (std::abs(p.z() - local) <= opt.max_ground_offset_m) candidates.push_back(order[k]);
      }
    }
  }
  if (static_cast<int64_t>(candidates.size()) < opt.min_points_per_region) {
    return NoRoad(absl::StrCat(candidates.size(), " of ", n, " points within max_range_m ",
                               opt.max_range_m, " m lie within max_ground_offset_m ",
                               opt.max_ground_offset_m, " m of a local ground (need ",
                               opt.min_points_per_region, ")"));
  }

  if (absl::Status cancelled = PollCancelled(options); !cancelled.ok()) return cancelled;
  // (d) Partition and per-region planes.
  std::vector<int32_t> point_region(n, -1);
  FitContext ctx;
  ctx.rng.seed(kRansacSeed + 1 + opt.sampling_seed);
  ctx.pts = &pts;
  ctx.options = &opt;
  ctx.point_region = &point_region;
  ctx.sensor_height_m = model.T_road_lidar.translation().z();
  FitTotals totals;
  const bool user_mode = !opt.user_regions_xy_lidar_m.empty();
  TileIndex tiles;
  std::vector<Leaf> leaves;
  const Eigen::Isometry3d T_lidar_road = model.T_road_lidar.inverse();
  if (user_mode) {
    // Polygon vertices in the road frame: where the vertical (LiDAR z) prism edge meets the
    // dominant plane.
    const Eigen::Vector3d& nrm = ground.plane.n;
    for (const auto& poly : opt.user_regions_xy_lidar_m) {
      RoadRegion region;
      for (const Eigen::Vector2d& v : poly) {
        const double z = (ground.plane.d - nrm.x() * v.x() - nrm.y() * v.y()) / nrm.z();
        region.polygon_xy_road_m.push_back(
            (model.T_road_lidar * Eigen::Vector3d(v.x(), v.y(), z)).head<2>());
      }
      model.regions.push_back(std::move(region));
    }
    std::vector<int32_t> region_of(candidates.size(), -1);
    const Eigen::Matrix3f r_lr = T_lidar_road.linear().cast<float>();
    const Eigen::Vector3f t_lr = T_lidar_road.translation().cast<float>();
    std::vector<Eigen::Vector4d> bbox;  // min x, min y, max x, max y (LiDAR frame)
    for (const auto& poly : opt.user_regions_xy_lidar_m) {
      Eigen::Vector4d b(kInf, kInf, -kInf, -kInf);
      for (const auto& v : poly) {
        b = Eigen::Vector4d(std::min(b[0], v.x()), std::min(b[1], v.y()), std::max(b[2], v.x()),
                            std::max(b[3], v.y()));
      }
      bbox.push_back(b);
    }
    for (size_t i = 0; i < candidates.size(); ++i) {
      if (i % 65536 == 0) {
        if (absl::Status cancelled = PollCancelled(options); !cancelled.ok()) return cancelled;
      }
      const Eigen::Vector3f q = r_lr * pts[candidates[i]] + t_lr;
      for (size_t k = 0; k < bbox.size(); ++k) {
        if (q.x() < bbox[k][0] || q.y() < bbox[k][1] || q.x() > bbox[k][2] || q.y() > bbox[k][3]) {
          continue;
        }
        if (InPolygon(opt.user_regions_xy_lidar_m[k], q.x(), q.y())) {
          region_of[i] = static_cast<int32_t>(k);
          break;
        }
      }
    }
    std::vector<int64_t> offsets;
    std::vector<int32_t> order;
    GroupByKey(region_of, static_cast<int64_t>(model.regions.size()), &offsets, &order);
    std::vector<int32_t> idx;
    std::vector<uint8_t> inlier;
    for (size_t k = 0; k < model.regions.size(); ++k) {
      idx.clear();
      for (int64_t j = offsets[k]; j < offsets[k + 1]; ++j) idx.push_back(candidates[order[j]]);
      Eigen::Vector2d centre = Eigen::Vector2d::Zero();
      for (const auto& v : model.regions[k].polygon_xy_road_m) centre += v;
      centre /= static_cast<double>(model.regions[k].polygon_xy_road_m.size());
      const double size = std::sqrt(PolygonArea(model.regions[k].polygon_xy_road_m));
      const PlaneFit fit = RobustPlaneFit(&ctx, idx.data(), static_cast<int64_t>(idx.size()),
                                          nullptr, centre.x(), centre.y(), size, &inlier);
      FitRegionToResult(fit, idx.data(), static_cast<int64_t>(idx.size()), inlier,
                        static_cast<int32_t>(k), &ctx, &model.regions[k], &totals);
    }
  } else {
    double cmin_x = kInf, cmin_y = kInf, cmax_x = -kInf, cmax_y = -kInf;
    for (int32_t i : candidates) {
      cmin_x = std::min<double>(cmin_x, pts[i].x());
      cmax_x = std::max<double>(cmax_x, pts[i].x());
      cmin_y = std::min<double>(cmin_y, pts[i].y());
      cmax_y = std::max<double>(cmax_y, pts[i].y());
    }
    absl::StatusOr<GridSpec> ts =
        MakeGrid(cmin_x, cmin_y, cmax_x, cmax_y, opt.tile_size_m, "tile_size_m");
    if (!ts.ok()) return ts.status();
    tiles.grid = *ts;
    const GridSpec& t = tiles.grid;
    std::vector<int32_t> tile_of(candidates.size());
    for (size_t i = 0; i < candidates.size(); ++i) {
      const Eigen::Vector3f& p = pts[candidates[i]];
      const int c = std::clamp(t.Col(p.x()), 0, t.cols - 1);
      const int r = std::clamp(t.Row(p.y()), 0, t.rows - 1);
      tile_of[i] = static_cast<int32_t>(static_cast<int64_t>(r) * t.cols + c);
    }
    GroupByKey(tile_of, t.size(), &tiles.offsets, &tiles.order);
    for (int32_t& o : tiles.order) o = candidates[o];  // point indices, grouped by tile
    std::vector<int32_t>().swap(tile_of);
    std::vector<int32_t>().swap(candidates);
    ctx.tiles = &tiles;
    ctx.scratch_mark.assign(n, 0);
    for (int64_t k = 0; k < t.size(); ++k) {
      if (tiles.offsets[k] == tiles.offsets[k + 1]) continue;
      const int c = static_cast<int>(k % t.cols), r = static_cast<int>(k / t.cols);
      const Eigen::Vector2d lo(t.x0 + c * t.cell, t.y0 + r * t.cell);
      FitTile(&ctx, tiles.order.data() + tiles.offsets[k], tiles.offsets[k + 1] - tiles.offsets[k],
              lo, lo + Eigen::Vector2d(t.cell, t.cell), &model.regions, &totals, &leaves);
    }
  }
  if (totals.road_points == 0) {
    return NoRoad(absl::StrCat("no ", user_mode ? "user region" : "tile",
                               " holds min_points_per_region (", opt.min_points_per_region,
                               ") ground points that fit a plane"));
  }
  model.road_points = totals.road_points;
  model.rms_residual_m = std::sqrt(totals.sum_sq / static_cast<double>(totals.road_points));

  if (absl::Status cancelled = PollCancelled(options); !cancelled.ok()) return cancelled;
  // (e) The surface grid over the road footprint, padded by the hole-filling distance.
  double rmin_x = kInf, rmin_y = kInf, rmax_x = -kInf, rmax_y = -kInf;
  for (int64_t i = 0; i < n; ++i) {
    if (point_region[i] < 0) continue;
    rmin_x = std::min<double>(rmin_x, pts[i].x());
    rmax_x = std::max<double>(rmax_x, pts[i].x());
    rmin_y = std::min<double>(rmin_y, pts[i].y());
    rmax_y = std::max<double>(rmax_y, pts[i].y());
  }
  const double pad = opt.hole_fill_m + opt.grid_cell_m;
  absl::StatusOr<GridSpec> gs = MakeGrid(rmin_x - pad, rmin_y - pad, rmax_x + pad, rmax_y + pad,
                                         opt.grid_cell_m, "grid_cell_m");
  if (!gs.ok()) return gs.status();
  const GridSpec& g = *gs;
  const int64_t cells = g.size();
  // Each cell holding road points takes the region most of them belong to.
  std::vector<int32_t> cell_vote(cells, -1);
  {
    std::vector<std::pair<int32_t, int32_t>> votes;  // (cell, region) per road point
    votes.reserve(totals.road_points);
    for (int64_t i = 0; i < n; ++i) {
      if (point_region[i] < 0) continue;
      const int c = std::clamp(g.Col(pts[i].x()), 0, g.cols - 1);
      const int r = std::clamp(g.Row(pts[i].y()), 0, g.rows - 1);
      votes.emplace_back(static_cast<int32_t>(static_cast<int64_t>(r) * g.cols + c),
                         point_region[i]);
    }
    std::sort(votes.begin(), votes.end());
    // A cell holding returns of several planes (a kerb, a step inside it) takes the lowest plane
    // (at its centre) that holds a fair share of them: the face of the step then stands at the
    // cell's far edge, and rays grazing along the foot of a kerb are not caught by its top.
    std::vector<std::pair<int32_t, size_t>> found;
    for (size_t i = 0; i < votes.size();) {
      const int32_t cell = votes[i].first;
      found.clear();
      size_t total = 0;
      while (i < votes.size() && votes[i].first == cell) {
        size_t j = i;
        while (j < votes.size() && votes[j] == votes[i]) ++j;
        found.emplace_back(votes[i].second, j - i);
        total += j - i;
        i = j;
      }
      const Eigen::Vector2d centre = g.Center(cell);
      const double x = centre.x(), y = centre.y();
      int32_t best = -1;
      double best_z = kInf;
      for (const auto& [region, count] : found) {
        if (static_cast<double>(count) < kMixedCellShare * static_cast<double>(total)) continue;
        const double z = PlaneZ(model.regions[region].plane_abc_road, x, y);
        if (z < best_z) {
          best_z = z;
          best = region;
        }
      }
      cell_vote[cell] = best;
    }
  }
  std::vector<uint8_t> has_points(cells, 0);
  for (int64_t c = 0; c < cells; ++c) has_points[c] = cell_vote[c] >= 0;

  // User mode: surface between returns and over holes lies inside the user's polygons only;
  // such a cell takes the (first) polygon holding its centre.
  std::vector<uint8_t> in_user_region(cells, user_mode ? 0 : 1);
  std::vector<int32_t> user_region_of;
  if (user_mode) {
    user_region_of.assign(cells, -1);
    for (size_t k = 0; k < model.regions.size(); ++k) {
      const auto& poly = model.regions[k].polygon_xy_road_m;
      double bx0 = kInf, by0 = kInf, bx1 = -kInf, by1 = -kInf;
      for (const auto& v : poly) {
        bx0 = std::min(bx0, v.x());
        by0 = std::min(by0, v.y());
        bx1 = std::max(bx1, v.x());
        by1 = std::max(by1, v.y());
      }
      const int c0 = std::max(0, g.Col(bx0)), c1 = std::min(g.cols - 1, g.Col(bx1));
      const int r0 = std::max(0, g.Row(by0)), r1 = std::min(g.rows - 1, g.Row(by1));
      for (int r = r0; r <= r1; ++r) {
        if (absl::Status cancelled = PollCancelled(options); !cancelled.ok()) return cancelled;
        for (int c = c0; c <= c1; ++c) {
          const int64_t k2 = static_cast<int64_t>(r) * g.cols + c;
          if (!in_user_region[k2] && InPolygon(poly, g.CenterX(c), g.CenterY(r))) {
            in_user_region[k2] = 1;
            user_region_of[k2] = static_cast<int32_t>(k);
          }
        }
      }
    }
  }

  // The surface's stages below take most of a large scan's time: polled between them too, so
  // that a client that gave up waits for one stage at most.
  if (absl::Status cancelled = PollCancelled(options); !cancelled.ok()) return cancelled;
  // The scan's sampling, about the LiDAR's nadir (the road frame's origin in x, y; the sensor
  // stands sensor_h above the dominant plane).
  const double sensor_h = model.T_road_lidar.translation().z();
  const int bins = static_cast<int>(std::lround(360.0 / kBearingBinDeg));
  auto bin_of = [bins](double x, double y) {
    const int b = static_cast<int>(std::floor((std::atan2(y, x) + M_PI) / (2 * M_PI) * bins));
    return std::clamp(b, 0, bins - 1);
  };
  // Returns per bearing bin, sorted by range: the road's, and for the ring interpolation also the
  // ground of grazing tiles too sparse to make road (between far rings they are what there is).
  struct BearingBins {
    std::vector<int64_t> offsets;
    std::vector<float> range;
    std::vector<int32_t> point;  // index into pts, in the same order
  };
  auto make_bins = [&](bool with_grazing) {
    BearingBins out;
    std::vector<int32_t> key(n, -1);
    for (int64_t i = 0; i < n; ++i) {
      if (point_region[i] >= 0 || (with_grazing && point_region[i] == kGrazingGround)) {
        key[i] = bin_of(pts[i].x(), pts[i].y());
      }
    }
    std::vector<int32_t> order;
    GroupByKey(key, bins, &out.offsets, &order);
    std::vector<std::pair<float, int32_t>> ranged(order.size());
    for (size_t j = 0; j < order.size(); ++j) {
      ranged[j] = {std::hypot(pts[order[j]].x(), pts[order[j]].y()), order[j]};
    }
    for (int b = 0; b < bins; ++b) {
      std::sort(ranged.begin() + out.offsets[b], ranged.begin() + out.offsets[b + 1]);
    }
    out.range.resize(ranged.size());
    out.point.resize(ranged.size());
    for (size_t j = 0; j < ranged.size(); ++j) {
      out.range[j] = ranged[j].first;
      out.point[j] = ranged[j].second;
    }
    return out;
  };
  BearingBins road_bins = make_bins(false);
  // The disc under the sensor that its lowest beam cannot see, per bearing: where the steepest
  // return of the bin (on whatever it hit) would have met the dominant plane.
  std::vector<double> blind_range(bins, 0);
  if (sensor_h > 0) {
    std::vector<double> max_depression(bins, -kInf);
    for (int64_t i = 0; i < n; ++i) {
      const double rho = std::hypot(pts[i].x(), pts[i].y());
      if (rho < kMinPointRangeM) continue;
      const int b = bin_of(pts[i].x(), pts[i].y());
      max_depression[b] = std::max(max_depression[b], std::atan2(sensor_h - pts[i].z(), rho));
    }
    for (int b = 0; b < bins; ++b) {
      if (max_depression[b] > 0 && max_depression[b] < M_PI / 2) {
        blind_range[b] = sensor_h / std::tan(max_depression[b]);
      }
    }
  }
  // Gaps between successive road returns along each bearing, on a range lattice, and the typical
  // gap there: the median over neighbouring bearings (a shadow covers only some of them).
  const double lattice = kGapLatticeCells * g.cell;
  double max_rho = 0;
  for (double x : {g.x0, g.x0 + g.cols * g.cell}) {
    for (double y : {g.y0, g.y0 + g.rows * g.cell}) max_rho = std::max(max_rho, std::hypot(x, y));
  }
  const int lat_n = static_cast<int>(std::ceil(max_rho / lattice)) + 1;
  auto typical_gaps = [&](const BearingBins& in) {
    std::vector<float> typical_gap(static_cast<size_t>(bins) * lat_n,
                                   std::numeric_limits<float>::infinity());
    std::vector<float> gap(static_cast<size_t>(bins) * lat_n,
                           std::numeric_limits<float>::infinity());
    for (int b = 0; b < bins; ++b) {
      const float* r0 = in.range.data() + in.offsets[b];
      const float* r1 = in.range.data() + in.offsets[b + 1];
      const float* it = r0;
      for (int k = 0; k < lat_n && r1 > r0; ++k) {
        const double rho = k * lattice;
        while (it < r1 && *it < rho) ++it;
        if (it == r0 || it == r1) continue;
        gap[static_cast<size_t>(b) * lat_n + k] = *it - *(it - 1);
      }
    }
    const int half = static_cast<int>(std::lround(kGapWindowDeg / kBearingBinDeg));
    std::vector<float> window;
    for (int b = 0; b < bins; ++b) {
      for (int k = 0; k < lat_n; ++k) {
        window.clear();
        for (int d = -half; d <= half; ++d) {
          const float v = gap[static_cast<size_t>((b + d + bins) % bins) * lat_n + k];
          if (std::isfinite(v)) window.push_back(v);
        }
        // Rings on most of the window's bearings, or no typical gap.
        if (static_cast<int>(window.size()) <= half) continue;
        const size_t mid = window.size() / 2;
        std::nth_element(window.begin(), window.begin() + mid, window.end());
        typical_gap[static_cast<size_t>(b) * lat_n + k] = window[mid];
      }
    }
    return typical_gap;
  };
  const std::vector<float> typical_gap = typical_gaps(road_bins);
  // The typical ring gap of bearing bin b at range rho (of the road's returns, or of `gaps`).
  auto typical_gap_at = [&](int b, double rho, const std::vector<float>& gaps) {
    return gaps[static_cast<size_t>(b) * lat_n +
                std::min(lat_n - 1, static_cast<int>(std::lround(rho / lattice)))];
  };
  // Observed: holds road returns, or lies between two returns of its bearing no farther apart than
  // the scan's regular ring gap there. A hole: a larger gap (a shadow; filled up to twice the sum
  // of the hole-filling distance and a ring gap), or the blind disc under the sensor.
  std::vector<uint8_t> observed(cells, 0), hole(cells, 0);
  // The blind disc's cells (no return of their bearing is nearer to the sensor): no ring brackets
  // them, chords across the disc do (see the ring interpolation).
  std::vector<uint8_t> blind(cells, 0);
  // Between two returns of its bearing: their heights interpolated at the cell, which picks the
  // level (of a kerb, a step) among a leaf's planes and lets its neighbours' planes compete. The
  // road's returns; where they do not bracket a cell (beyond the road's last ring, or a bearing
  // without road), the grazing ground's when its two returns lie on one level (below). In the
  // blind disc: the chords' height (below).
  std::vector<float> between_z(cells, std::numeric_limits<float>::quiet_NaN());
  // Cells whose brackets lie on two levels that no kerb line separates (see cell_level_doubt_cm).
  std::vector<uint8_t> two_levels_cm(cells, 0);
  auto level_gap_cm = [](double dz) {
    return static_cast<uint8_t>(std::lround(100 * std::min(std::abs(dz), kMaxRingOffsetM)));
  };
  // Where range rho falls among bin b's returns: j is the first at or beyond it, in [first,
  // last]; returns j - 1 and j bracket it when both exist, gap metres apart, rho at share w.
  struct BinSlot {
    int64_t first = 0, last = 0, j = 0;
    double gap = 0, w = 0.5;
    bool Bracketed() const { return j > first && j < last; }
  };
  auto slot_of = [](const BearingBins& bins, int b, double rho) {
    BinSlot s;
    s.first = bins.offsets[b];
    s.last = bins.offsets[b + 1];
    s.j = std::lower_bound(bins.range.begin() + s.first, bins.range.begin() + s.last,
                           static_cast<float>(rho)) -
          bins.range.begin();
    if (s.Bracketed()) {
      s.gap = bins.range[s.j] - bins.range[s.j - 1];
      s.w = s.gap > 0 ? (rho - bins.range[s.j - 1]) / s.gap : 0.5;
    }
    return s;
  };
  // Bin bb's ring at range rho_ring: the mean height and position of the returns within a cell
  // (in range) of the one nearest to rho_ring (the kMaxBracketReturns nearest to it), if that lies
  // within tol. False: none.
  struct RingSample {
    double z = 0;
    Eigen::Vector2d xy = Eigen::Vector2d::Zero();
  };
  auto ring_sample = [&](const BearingBins& in, int bb, double rho_ring, double tol,
                         RingSample* out) {
    bb = (bb % bins + bins) % bins;
    const auto begin = in.range.cbegin() + in.offsets[bb];
    const auto end = in.range.cbegin() + in.offsets[bb + 1];
    auto it = std::lower_bound(begin, end, static_cast<float>(rho_ring));
    if (it == end || (it != begin && rho_ring - *(it - 1) < *it - rho_ring)) {
      if (it == begin) return false;
      --it;
    }
    if (std::abs(*it - rho_ring) > tol) return false;
    const float centre = *it;
    double sum_z = 0;
    Eigen::Vector2d sum_xy = Eigen::Vector2d::Zero();
    int count = 0;
    auto add = [&](decltype(it) q) {
      const Eigen::Vector3f& p = pts[in.point[q - in.range.cbegin()]];
      sum_z += p.z();
      sum_xy += p.head<2>().cast<double>();
      ++count;
    };
    // Outwards from the nearest, the closer side first.
    auto lo = it, hi = it + 1;
    add(it);
    while (count < kMaxBracketReturns) {
      const bool lo_ok = lo != begin && centre - *(lo - 1) <= g.cell;
      const bool hi_ok = hi != end && *hi - centre <= g.cell;
      if (!lo_ok && !hi_ok) break;
      if (lo_ok && (!hi_ok || centre - *(lo - 1) <= *hi - centre)) {
        add(--lo);
      } else {
        add(hi++);
      }
    }
    out->z = sum_z / count;
    out->xy = sum_xy / count;
    return true;
  };
  // A kerb between the two brackets of bin b (inner return p_in on one level, outer p_out on the
  // other): the line it follows across the gap, through the places where it crosses the two
  // brackets' rings. Along the inner ring, the nearest step towards the outer level; along the
  // outer ring, the nearest towards the inner one, on the other side of the bearing (a kerb that
  // crosses the bearing between the rings crosses the rings on opposite sides of it). Of the two
  // sides, the pair nearer to the bearing. A step is a jump of half the rings' difference (at
  // least half the blend step) between successive samples of a ring (at most kKerbMaxGapBins
  // bins without returns between them): a cross fall drifts along a ring by far less. The ring on
  // the other level lies farther out or nearer in by the step over the beam's slope, so the ring
  // is sought within max(cell, gap / 4) plus 1.5 times that of the bracket's range. Empty: the
  // rings do not differ by more than the blend step, no such pair within kKerbSearchBins, or a
  // line that does not pass between the brackets.
  using KerbLine = std::pair<Eigen::Vector2d, Eigen::Vector2d>;
  // Whether a and b lie on the same side of the line.
  auto same_side = [](const KerbLine& line, const Eigen::Vector2d& a, const Eigen::Vector2d& b) {
    const Eigen::Vector2d d = line.second - line.first;
    auto side = [&](const Eigen::Vector2d& q) {
      const Eigen::Vector2d v = q - line.first;
      return d.x() * v.y() - d.y() * v.x() > 0;
    };
    return side(a) == side(b);
  };
  auto kerb_line = [&](const BearingBins& in, int b, const Eigen::Vector3f& p_in,
                       const Eigen::Vector3f& p_out) -> std::optional<KerbLine> {
    const double rho_in = std::hypot(p_in.x(), p_in.y()),
                 rho_out = std::hypot(p_out.x(), p_out.y());
    // The two levels from the brackets' rings (a few returns each), not one noisy return each.
    RingSample ring_in, ring_out;
    const double near = std::max(g.cell, 0.25 * (rho_out - rho_in));
    if (!ring_sample(in, b, rho_in, near, &ring_in) ||
        !ring_sample(in, b, rho_out, near, &ring_out) ||
        std::abs(ring_out.z - ring_in.z) <= kBlendStepM) {
      return std::nullopt;
    }
    const double step = std::abs(ring_out.z - ring_in.z);
    const double jump = std::max(0.5 * step, 0.5 * kBlendStepM);
    const double up = ring_out.z > ring_in.z ? 1 : -1;
    // Where the ring at rho_ring (sampled at the bracket: start) steps by `sign` (towards the
    // other level) walking along side dir: the midpoint of the samples either side, and how far
    // away it lies (half bins); 0: nowhere within reach.
    auto crossing = [&](const RingSample& start, double rho_ring, double sign, int dir,
                        Eigen::Vector2d* at) -> int {
      const double shift = sensor_h > 0 ? step * rho_ring / sensor_h : 0;
      const double tol = near + 1.5 * shift;
      RingSample prev = start, next;
      int d_prev = 0;
      for (int d = 1; d <= kKerbSearchBins; ++d) {
        if (!ring_sample(in, b + dir * d, rho_ring, tol, &next)) continue;
        if (d - d_prev > kKerbMaxGapBins + 1) return 0;
        if ((next.z - prev.z) * sign > jump) {
          *at = 0.5 * (prev.xy + next.xy);
          return d + d_prev;
        }
        prev = next;
        d_prev = d;
      }
      return 0;
    };
    std::optional<KerbLine> best;
    double best_span = kInf;
    for (int dir : {-1, 1}) {
      Eigen::Vector2d at_in, at_out;
      const int d_in = crossing(ring_in, rho_in, up, dir, &at_in);
      if (d_in == 0) continue;
      const int d_out = crossing(ring_out, rho_out, -up, -dir, &at_out);
      if (d_out == 0) continue;
      const double span = rho_in * d_in + rho_out * d_out;  // lateral, in half-bin units
      if (span < best_span && (at_out - at_in).squaredNorm() > 1e-12) {
        best_span = span;
        best = KerbLine{at_in, at_out};
      }
    }
    // A line that leaves both brackets on one side does not cross the bearing between them (each
    // crossing lies half a ring's shift off its ring): no line.
    if (best && same_side(*best, p_in.head<2>().cast<double>(), p_out.head<2>().cast<double>())) {
      return std::nullopt;
    }
    return best;
  };
  // Whether two returns on different heights lie on one grade: each one's region's plane, extended
  // across the gap, meets the other within the blend step plus kGradeSlackPerM of the gap. A kerb's
  // two levels fail that however a plane fitted to both (a tilt joining two far rings) may lean; a
  // grade both sides follow passes. Grazing ground has no plane of its own to judge by: its pairs
  // count as one grade (no doubt from them).
  auto one_grade = [&](int64_t i, int64_t j) {
    const int32_t ri = point_region[i], rj = point_region[j];
    if (ri < 0 || rj < 0) return true;
    const double tol = kBlendStepM + kGradeSlackPerM * (pts[j].head<2>() - pts[i].head<2>()).norm();
    return std::abs(RegionHeight(model.regions[ri], pts[j].x(), pts[j].y()) - pts[j].z()) <= tol &&
           std::abs(RegionHeight(model.regions[rj], pts[i].x(), pts[i].y()) - pts[i].z()) <= tol;
  };
  if (absl::Status cancelled = PollCancelled(options); !cancelled.ok()) return cancelled;
  // By the outer bracket's index in road_bins (unique across bins).
  std::unordered_map<int64_t, std::optional<KerbLine>> kerb_lines;
  for (int r = 0; r < g.rows; ++r) {
    for (int c = 0; c < g.cols; ++c) {
      const int64_t k = static_cast<int64_t>(r) * g.cols + c;
      if (has_points[k]) {
        observed[k] = 1;
        continue;
      }
      if (!in_user_region[k]) continue;
      const double x = g.CenterX(c), y = g.CenterY(r);
      const double rho = std::hypot(x, y);
      const int b = bin_of(x, y);
      const BinSlot s = slot_of(road_bins, b, rho);
      if (s.Bracketed()) {
        const Eigen::Vector3f& p_in = pts[road_bins.point[s.j - 1]];
        const Eigen::Vector3f& p_out = pts[road_bins.point[s.j]];
        between_z[k] = static_cast<float>((1 - s.w) * p_in.z() + s.w * p_out.z());
        // Brackets on two levels: a kerb crosses the bearing between them. Where its line is
        // known, the cell takes its side's level; else the blend splits the gap half way, and
        // the cell's level is in doubt.
        if (std::abs(p_out.z() - p_in.z()) > kBlendStepM) {
          if (!one_grade(road_bins.point[s.j - 1], road_bins.point[s.j])) {
            two_levels_cm[k] = level_gap_cm(p_out.z() - p_in.z());
          }
          if (opt.ring_interpolation && opt.kerb_lines && !user_mode) {
            // One line per pair of brackets, shared by the cells between them.
            auto [cached, fresh] = kerb_lines.try_emplace(s.j);
            if (fresh) {
              cached->second = kerb_line(road_bins, b, p_in, p_out);
            }
            const std::optional<KerbLine>& line = cached->second;
            if (line) {
              between_z[k] =
                  same_side(*line, {x, y}, p_in.head<2>().cast<double>()) ? p_in.z() : p_out.z();
              two_levels_cm[k] = 0;
            }
          }
        }
        // No typical gap (+inf: few bearings of the window hold road rings, as in the far field's
        // sparse rings) makes every bracketed cell observed, on purpose: calling such cells holes
        // (or observed only within 2 hole_fill_m) fills them from low-order fits and took the 25
        // benchmark sites' mean beyond 80 m from 0.49 to 0.91 m. Their sigma still grows with the
        // distance to the nearest return.
        const double typical = typical_gap_at(b, rho, typical_gap);
        if (s.gap <= kRegularGapFactor * typical) {
          observed[k] = 1;
        } else if (s.gap <= 2 * (opt.hole_fill_m + typical)) {
          hole[k] = 1;
        }
      } else if (s.j == s.first && s.j != s.last && rho <= blind_range[b] + g.cell) {
        hole[k] = 1;
        blind[k] = 1;
      }
    }
  }
  // The road's bins have done their work; the ring interpolation's take their place (one set in
  // memory at a time).
  road_bins = BearingBins();
  std::unordered_map<int64_t, std::optional<KerbLine>>().swap(kerb_lines);
  BearingBins ring_bins;
  std::vector<float> ring_typical_gap;
  // Ring interpolation: brackets no farther apart than a shadow the hole filling bridges. Where
  // the road's returns give no typical gap (beyond its last rings, where only the grazing ground
  // brackets a cell; where few bearings of the window hold road rings), the interpolation's own
  // bins' typical gap.
  auto within_reach = [&](int b, double rho, double gap) {
    double typical = typical_gap_at(b, rho, typical_gap);
    if (!std::isfinite(typical) && !ring_typical_gap.empty()) {
      typical = typical_gap_at(b, rho, ring_typical_gap);
    }
    return gap <= 2 * (opt.hole_fill_m + (std::isfinite(typical) ? typical : 0));
  };
  if (absl::Status cancelled = PollCancelled(options); !cancelled.ok()) return cancelled;
  if (opt.ring_interpolation) {
    ring_bins = make_bins(true);
    ring_typical_gap = typical_gaps(ring_bins);
    // Where the road's returns do not bracket a cell along its bearing (beyond the road's last
    // ring, a bearing without road), the grazing ground may: where its two returns lie on one
    // level, their interpolation picks the level among the candidate planes, as the road's
    // brackets do. Where they do not (a kerb between returns metres apart, which a blend would
    // place half way), the nearest cell with returns picks, as before. The level test compares
    // raw heights (the road frame's z): a grade against the dominant plane across a long gap
    // counts against it. User polygons keep their own regions.
    for (int r = 0; r < g.rows && !user_mode; ++r) {
      for (int c = 0; c < g.cols; ++c) {
        const int64_t k = static_cast<int64_t>(r) * g.cols + c;
        if (has_points[k] || blind[k] || std::isfinite(between_z[k])) continue;
        const double x = g.CenterX(c), y = g.CenterY(r);
        const double rho = std::hypot(x, y);
        const int b = bin_of(x, y);
        const BinSlot s = slot_of(ring_bins, b, rho);
        if (!s.Bracketed() || !within_reach(b, rho, s.gap)) continue;
        const double z_below = pts[ring_bins.point[s.j - 1]].z();
        const double z_above = pts[ring_bins.point[s.j]].z();
        if (std::abs(z_above - z_below) > kBlendStepM) {
          if (!one_grade(ring_bins.point[s.j - 1], ring_bins.point[s.j])) {
            two_levels_cm[k] = level_gap_cm(z_above - z_below);
          }
          continue;
        }
        between_z[k] = static_cast<float>((1 - s.w) * z_below + s.w * z_above);
      }
    }
  }
  // Quadrics are fitted while the points' regions are known, and take effect once every cell has
  // its region (the assignment compares the regions' planes).
  std::vector<RoadRegion> fitted_regions = model.regions;
  if (opt.quadric_patches) FitQuadrics(pts, point_region, &fitted_regions);
  // The residual map: RMS of each cell's road points from the surface they were fitted to.
  model.cell_residual_rms_mm.assign(cells, kNoResidualMm);
  {
    std::vector<double> sum_sq(cells, 0);
    std::vector<int32_t> count(cells, 0);
    for (int64_t i = 0; i < n; ++i) {
      if (point_region[i] < 0) continue;
      const int c = std::clamp(g.Col(pts[i].x()), 0, g.cols - 1);
      const int r = std::clamp(g.Row(pts[i].y()), 0, g.rows - 1);
      const int64_t k = static_cast<int64_t>(r) * g.cols + c;
      const double d =
          pts[i].z() - RegionHeight(fitted_regions[point_region[i]], pts[i].x(), pts[i].y());
      sum_sq[k] += d * d;
      ++count[k];
    }
    for (int64_t k = 0; k < cells; ++k) {
      if (count[k] == 0) continue;
      const double mm = 1000.0 * std::sqrt(sum_sq[k] / count[k]);
      model.cell_residual_rms_mm[k] =
          static_cast<uint16_t>(std::min<double>(std::lround(mm), kNoResidualMm - 1));
    }
  }
  std::vector<int32_t>().swap(point_region);

  model.grid_origin_xy_road_m = Eigen::Vector2d(g.x0, g.y0);
  model.cell_size_m = g.cell;
  model.grid_cols = g.cols;
  model.grid_rows = g.rows;
  model.cell_region.assign(cells, -1);
  model.cell_state.assign(cells, static_cast<uint8_t>(CellState::kNone));
  {
    std::vector<double> dist2;
    std::vector<int32_t> nearest;
    FeatureTransform(observed, g.cols, g.rows, &dist2, &nearest);
    const double fill_cells = opt.hole_fill_m / g.cell;
    const double fill2 = fill_cells * fill_cells + 1e-9;
    for (int64_t c = 0; c < cells; ++c) {
      if (observed[c]) {
        model.cell_state[c] = static_cast<uint8_t>(CellState::kObserved);
      } else if (in_user_region[c] && (hole[c] || dist2[c] <= fill2)) {
        model.cell_state[c] = static_cast<uint8_t>(CellState::kFilled);
      }
    }
  }
  std::vector<uint8_t>().swap(observed);
  std::vector<uint8_t>().swap(hole);

  // Across the blind disc no ring brackets a cell along its bearing; a chord through the cell
  // does. Of kChordLines lines through the cell, the shortest whose two ends (the first cells with
  // road returns either way) lie on one facet: each end's surface, extended to the other end and
  // to the cell, meets the other's there. A kerb, a crown line or a fold between two ends on
  // different regions fails that (two ends on one region pass: a chord along a kerb whose end
  // cells voted for the other level is not caught). The cell takes the nearer end's region and
  // the chord's height, interpolated between its ends (an offset of at most the tolerance, applied
  // with the ring interpolation's): in effect the chord chooses the cell's plane. Where no chord
  // lies on one facet, the median of the chords' heights picks the level among the cell's
  // candidate planes, as the rings' brackets do (between_z). A disc crossed by a kerb is where the
  // neighbourhood's planes, fitted across it, miss most (10-20 cm on simulated corners); so is a
  // crowned road. The surfaces are the fitted ones (quadrics included). Not in user mode, where a
  // cell keeps the polygon holding it.
  if (absl::Status cancelled = PollCancelled(options); !cancelled.ok()) return cancelled;
  struct BlindChord {
    int64_t cell = 0;
    double z = 0;
    int32_t region = -1;  // the nearer end's, when a chord lies on one facet
  };
  std::vector<BlindChord> blind_chords;
  if (opt.ring_interpolation && !user_mode) {
    double max_blind_m = 0;
    for (double b_range : blind_range) max_blind_m = std::max(max_blind_m, b_range);
    const double max_reach_m =
        std::min(2 * max_blind_m + 2 * g.cell, static_cast<double>(g.rows + g.cols) * g.cell);
    std::array<Eigen::Vector2d, kChordLines> chord_dir;
    for (int d = 0; d < kChordLines; ++d) {
      const double theta = M_PI * d / kChordLines;
      chord_dir[d] = Eigen::Vector2d(std::cos(theta), std::sin(theta));
    }
    // The first cell with road returns from (x, y) along dir, within reach_m, and its distance;
    // -1 when the walk leaves the road or the reach first. Steps of a cell: a walk may cut the
    // corner of a diagonal ring of cells and end one cell farther.
    auto chord_end = [&](double x, double y, const Eigen::Vector2d& dir, double reach_m,
                         double* dist) {
      for (int step = 1; step * g.cell <= reach_m; ++step) {
        const double t = step * g.cell;
        const int cc = g.Col(x + t * dir.x()), rr = g.Row(y + t * dir.y());
        if (cc < 0 || rr < 0 || cc >= g.cols || rr >= g.rows) return int64_t{-1};
        const int64_t kk = static_cast<int64_t>(rr) * g.cols + cc;
        if (model.cell_state[kk] == static_cast<uint8_t>(CellState::kNone)) return int64_t{-1};
        if (has_points[kk]) {
          *dist = t;
          return kk;
        }
      }
      return int64_t{-1};
    };
    std::vector<double> heights;
    for (int r = 0; r < g.rows; ++r) {
      for (int c = 0; c < g.cols; ++c) {
        const int64_t k = static_cast<int64_t>(r) * g.cols + c;
        if (!blind[k] || has_points[k] ||
            model.cell_state[k] == static_cast<uint8_t>(CellState::kNone)) {
          continue;
        }
        const double x = g.CenterX(c), y = g.CenterY(r);
        double best_length = kInf;
        BlindChord chord{k, 0, -1};
        heights.clear();
        for (const Eigen::Vector2d& dir : chord_dir) {
          // Once a chord lies on one facet only shorter ones matter (the heights are for the
          // median, which is then not needed).
          double da = 0, db = 0;
          const int64_t a = chord_end(x, y, dir, std::min(max_reach_m, best_length), &da);
          if (a < 0) continue;
          const int64_t b = chord_end(x, y, -dir, std::min(max_reach_m, best_length - da), &db);
          if (b < 0) continue;
          const RoadRegion& ra = fitted_regions[cell_vote[a]];
          const RoadRegion& rb = fitted_regions[cell_vote[b]];
          const Eigen::Vector2d pa = g.Center(a), pb = g.Center(b);
          const double za = RegionHeight(ra, pa.x(), pa.y());
          const double zb = RegionHeight(rb, pb.x(), pb.y());
          const double z = (db * za + da * zb) / (da + db);
          heights.push_back(z);
          if (da + db >= best_length ||
              std::abs(RegionHeight(ra, pb.x(), pb.y()) - zb) > kChordFacetToleranceM ||
              std::abs(RegionHeight(rb, pa.x(), pa.y()) - za) > kChordFacetToleranceM ||
              std::abs(RegionHeight(ra, x, y) - RegionHeight(rb, x, y)) > kChordFacetToleranceM) {
            continue;
          }
          best_length = da + db;
          chord.z = z;
          chord.region = cell_vote[da <= db ? a : b];
        }
        if (heights.empty()) continue;
        if (chord.region < 0) {
          std::nth_element(heights.begin(), heights.begin() + heights.size() / 2, heights.end());
          chord.z = heights[heights.size() / 2];
        }
        between_z[k] = static_cast<float>(chord.z);
        blind_chords.push_back(chord);
      }
    }
  }
  std::vector<uint8_t>().swap(blind);

  if (absl::Status cancelled = PollCancelled(options); !cancelled.ok()) return cancelled;
  // Regions. A cell with road returns takes its vote. Any other road cell takes a plane of its
  // leaf (user mode: its polygon); where the leaf has several (a kerb, a step), the one that
  // agrees best with the returns that bracket it along its bearing (interpolated at the cell), or
  // else with the nearest cell holding returns (at that cell). A leaf without planes (no
  // returns of its own: the blind disc, a shadow, between far rings) gets them from its
  // neighbourhood, grown until it spreads in 2-D: a smooth, low-order fit to the surrounding
  // ground, never a plane of a few points extrapolated metres away.
  std::vector<double> dist2;
  std::vector<int32_t> nearest_point_cell;
  FeatureTransform(has_points, g.cols, g.rows, &dist2, &nearest_point_cell);
  std::vector<double>().swap(dist2);
  std::vector<int32_t> leaf_of;
  std::map<std::pair<int64_t, int64_t>, int32_t> tile_leaf;  // leaves for tiles without points
  const double fill_leaf_m = opt.tile_size_m;
  if (!user_mode) {
    leaf_of.assign(cells, -1);
    for (size_t l = 0; l < leaves.size(); ++l) {
      const int c0 = std::max(0, static_cast<int>(std::lround((leaves[l].lo.x() - g.x0) / g.cell)));
      const int c1 =
          std::min(g.cols, static_cast<int>(std::lround((leaves[l].hi.x() - g.x0) / g.cell)));
      const int r0 = std::max(0, static_cast<int>(std::lround((leaves[l].lo.y() - g.y0) / g.cell)));
      const int r1 =
          std::min(g.rows, static_cast<int>(std::lround((leaves[l].hi.y() - g.y0) / g.cell)));
      for (int r = r0; r < r1; ++r) {
        for (int c = c0; c < c1; ++c)
          leaf_of[static_cast<int64_t>(r) * g.cols + c] = static_cast<int32_t>(l);
      }
    }
  }
  // Planes from the neighbourhood, per leaf without its own: candidates, and their region
  // indices once a cell uses them.
  std::vector<std::vector<Extracted>> leaf_planes(leaves.size());
  std::vector<std::vector<int32_t>> leaf_plane_region(leaves.size());
  std::vector<uint8_t> leaf_planes_done(leaves.size(), 0);
  std::vector<Eigen::Vector3d> candidates_abc;
  for (int r = 0; r < g.rows; ++r) {
    for (int c = 0; c < g.cols; ++c) {
      const int64_t k = static_cast<int64_t>(r) * g.cols + c;
      if (model.cell_state[k] == static_cast<uint8_t>(CellState::kNone)) continue;
      if (has_points[k]) {
        model.cell_region[k] = cell_vote[k];
        continue;
      }
      const int32_t np = nearest_point_cell[k];
      if (user_mode) {
        const int32_t own = user_region_of[k];
        model.cell_region[k] =
            own >= 0 && model.regions[own].has_plane ? own : (np >= 0 ? cell_vote[np] : -1);
        if (model.cell_region[k] < 0) {
          model.cell_state[k] = static_cast<uint8_t>(CellState::kNone);
        }
        continue;
      }
      int32_t l = leaf_of[k];
      if (l < 0) {
        // A tile without candidate points: a leaf of its own.
        const GridSpec& t = tiles.grid;
        const int64_t tx = static_cast<int64_t>(std::floor((g.CenterX(c) - t.x0) / fill_leaf_m));
        const int64_t ty = static_cast<int64_t>(std::floor((g.CenterY(r) - t.y0) / fill_leaf_m));
        auto [pos, inserted] = tile_leaf.try_emplace({tx, ty}, static_cast<int32_t>(leaves.size()));
        if (inserted) {
          const Eigen::Vector2d lo(t.x0 + tx * fill_leaf_m, t.y0 + ty * fill_leaf_m);
          leaves.push_back({lo, lo + Eigen::Vector2d(fill_leaf_m, fill_leaf_m),
                            static_cast<int32_t>(model.regions.size()), 0});
          leaf_planes.emplace_back();
          leaf_plane_region.emplace_back();
          leaf_planes_done.push_back(0);
        }
        l = pos->second;
      }
      const Leaf& leaf = leaves[l];
      candidates_abc.clear();
      const bool own_planes = leaf.num_regions > 0;
      if (own_planes) {
        for (int32_t q = 0; q < leaf.num_regions; ++q) {
          candidates_abc.push_back(model.regions[leaf.first_region + q].plane_abc_road);
        }
      } else {
        if (!leaf_planes_done[l]) {
          leaf_planes_done[l] = 1;
          leaf_planes[l] = NeighbourhoodPlanes(&ctx, nullptr, 0, leaf.lo, leaf.hi);
          leaf_plane_region[l].assign(leaf_planes[l].size(), -1);
        }
        for (const Extracted& e : leaf_planes[l]) candidates_abc.push_back(e.fit.abc);
      }
      if (candidates_abc.empty()) {
        model.cell_state[k] = static_cast<uint8_t>(CellState::kNone);
        continue;
      }
      size_t pick = 0;
      if (candidates_abc.size() > 1 && std::isfinite(between_z[k])) {
        const double x = g.CenterX(c), y = g.CenterY(r);
        double best = kInf;
        for (size_t q = 0; q < candidates_abc.size(); ++q) {
          const double d = std::abs(PlaneZ(candidates_abc[q], x, y) - between_z[k]);
          if (d < best) {
            best = d;
            pick = q;
          }
        }
      } else if (candidates_abc.size() > 1 && np >= 0) {
        const Eigen::Vector2d centre = g.Center(np);
        const double xp = centre.x(), yp = centre.y();
        const double z_ref = PlaneZ(model.regions[cell_vote[np]].plane_abc_road, xp, yp);
        double best = kInf;
        for (size_t q = 0; q < candidates_abc.size(); ++q) {
          const double d = std::abs(PlaneZ(candidates_abc[q], xp, yp) - z_ref);
          if (d < best) {
            best = d;
            pick = q;
          }
        }
      }
      // Between two rings, the planes of the neighbouring leaves compete too: the one closest to
      // the interpolated returns follows the cross profile (a crown seen by far rings) best.
      if (std::isfinite(between_z[k])) {
        const double x = g.CenterX(c), y = g.CenterY(r);
        double best = std::abs(PlaneZ(candidates_abc[pick], x, y) - between_z[k]);
        int32_t best_region = -1;
        const int reach = static_cast<int>(std::lround(opt.tile_size_m / g.cell));
        for (int dy = -kNeighbourLeaves; dy <= kNeighbourLeaves; ++dy) {
          for (int dx = -kNeighbourLeaves; dx <= kNeighbourLeaves; ++dx) {
            const int cc = c + dx * reach, rr = r + dy * reach;
            if ((dx == 0 && dy == 0) || cc < 0 || rr < 0 || cc >= g.cols || rr >= g.rows) continue;
            const int32_t nl = leaf_of[static_cast<int64_t>(rr) * g.cols + cc];
            if (nl < 0 || nl == l) continue;
            for (int32_t q = 0; q < leaves[nl].num_regions; ++q) {
              const int32_t reg = leaves[nl].first_region + q;
              const double d =
                  std::abs(PlaneZ(model.regions[reg].plane_abc_road, x, y) - between_z[k]);
              if (d < best) {
                best = d;
                best_region = reg;
              }
            }
          }
        }
        if (best_region >= 0) {
          model.cell_region[k] = best_region;
          continue;
        }
      }
      if (own_planes) {
        model.cell_region[k] = leaf.first_region + static_cast<int32_t>(pick);
        continue;
      }
      int32_t& region = leaf_plane_region[l][pick];
      if (region < 0) {
        const Extracted& e = leaf_planes[l][pick];
        RoadRegion rr;
        rr.polygon_xy_road_m = {
            leaf.lo, {leaf.hi.x(), leaf.lo.y()}, leaf.hi, {leaf.lo.x(), leaf.hi.y()}};
        rr.plane_abc_road = e.fit.abc;
        rr.rms_residual_m = e.fit.rms;
        rr.point_count = e.fit.inliers;
        region = static_cast<int32_t>(model.regions.size());
        model.regions.push_back(std::move(rr));
      }
      model.cell_region[k] = region;
    }
  }

  for (size_t k = 0; k < fitted_regions.size(); ++k) {
    if (!fitted_regions[k].has_quadric) continue;
    RoadRegion& r = model.regions[k];
    r.plane_abc_road = fitted_regions[k].plane_abc_road;
    r.rms_residual_m = fitted_regions[k].rms_residual_m;
    r.has_quadric = true;
    r.quadric_xx_xy_yy = fitted_regions[k].quadric_xx_xy_yy;
    r.quadric_centre_xy_road_m = fitted_regions[k].quadric_centre_xy_road_m;
    r.quadric_half_extent_m = fitted_regions[k].quadric_half_extent_m;
  }
  std::vector<RoadRegion>().swap(fitted_regions);

  // Ring interpolation: the residuals, from the cell's own surface, of the returns that bracket
  // the cell along its bearing, interpolated at the cell.
  if (opt.ring_interpolation) {
    model.cell_offset_mm.assign(cells, 0);
    model.cell_level_doubt_cm.assign(cells, 0);
    const BearingBins& rb = ring_bins;
    const RoadRegion* region = nullptr;  // the cell's
    // Mean residual from the cell's region of one bracket: the returns of the cell's bearing bin
    // and its two neighbours within a cell in range of the bracket's, on its side of the cell
    // (range in [lo, hi]). Three bins and a cell of range average a few returns of the ring either
    // side of the bearing, whose residuals vary linearly along it.
    // A dense scan holds hundreds of returns in a window: each bin gives the nearest
    // kMaxBracketReturns to the cell (walking away from it: down in range below it, up above it).
    auto side_residual = [&](int b, double lo, double hi, bool below_cell) {
      double sum = 0;
      int count = 0;
      auto add = [&](std::vector<float>::const_iterator it) {
        const Eigen::Vector3f& p = pts[rb.point[it - rb.range.begin()]];
        sum += p.z() - RegionHeight(*region, p.x(), p.y());
        ++count;
      };
      for (int d = -1; d <= 1; ++d) {
        const int bb = (b + d + bins) % bins;
        const auto begin = rb.range.cbegin() + rb.offsets[bb];
        const auto end = rb.range.cbegin() + rb.offsets[bb + 1];
        int taken = 0;
        if (below_cell) {
          for (auto it = std::upper_bound(begin, end, static_cast<float>(hi));
               it != begin && *(it - 1) >= lo && taken < kMaxBracketReturns; --it, ++taken) {
            add(it - 1);
          }
        } else {
          for (auto it = std::lower_bound(begin, end, static_cast<float>(lo));
               it != end && *it <= hi && taken < kMaxBracketReturns; ++it, ++taken) {
            add(it);
          }
        }
      }
      return sum / std::max(count, 1);
    };
    for (int r = 0; r < g.rows; ++r) {
      for (int c = 0; c < g.cols; ++c) {
        const int64_t k = static_cast<int64_t>(r) * g.cols + c;
        if (has_points[k] || model.cell_state[k] == static_cast<uint8_t>(CellState::kNone)) {
          continue;
        }
        model.cell_level_doubt_cm[k] = two_levels_cm[k];
        const double x = g.CenterX(c), y = g.CenterY(r);
        const double rho = std::hypot(x, y);
        const int b = bin_of(x, y);
        const BinSlot s = slot_of(rb, b, rho);
        if (!s.Bracketed() || !within_reach(b, rho, s.gap)) continue;
        const int64_t j = s.j;
        region = &model.regions[model.cell_region[k]];
        const double below = side_residual(b, rb.range[j - 1] - g.cell,
                                           std::min<double>(rb.range[j - 1] + g.cell, rho), true);
        const double above = side_residual(b, std::max<double>(rb.range[j] - g.cell, rho),
                                           rb.range[j] + g.cell, false);
        // Both brackets on the cell's level (the plane is right there, or off by the same at both:
        // a level or a height error), not a kerb between them; and no further off than a kerb.
        const bool same_level = std::abs(below - above) <= kBlendStepM ||
                                (std::abs(below) <= kBlendStepM && std::abs(above) <= kBlendStepM);
        const double farther = std::max(std::abs(below), std::abs(above));
        if (!same_level && two_levels_cm[k] > 0) {
          model.cell_level_doubt_cm[k] =
              std::max(model.cell_level_doubt_cm[k], level_gap_cm(farther));
        }
        if (!same_level || farther > kMaxRingOffsetM) continue;
        model.cell_offset_mm[k] =
            static_cast<int16_t>(std::lround(1000 * ((1 - s.w) * below + s.w * above)));
      }
    }
    // The blind disc's chords (see above), on the regions the cells now have.
    for (const BlindChord& ch : blind_chords) {
      if (ch.region < 0 || model.cell_state[ch.cell] == static_cast<uint8_t>(CellState::kNone)) {
        continue;
      }
      const int64_t k = ch.cell;
      const Eigen::Vector2d centre = g.Center(k);
      const double offset = ch.z - RegionHeight(model.regions[ch.region], centre.x(), centre.y());
      if (std::abs(offset) > kMaxRingOffsetM) continue;
      model.cell_region[k] = ch.region;
      model.cell_offset_mm[k] = static_cast<int16_t>(std::lround(1000 * offset));
    }
  }
  ring_bins = BearingBins();
  std::vector<float>().swap(ring_typical_gap);
  std::vector<uint8_t>().swap(two_levels_cm);

  int64_t n_observed = 0, n_filled = 0;
  for (int64_t c = 0; c < cells; ++c) {
    const uint8_t state = model.cell_state[c];
    if (state == static_cast<uint8_t>(CellState::kNone)) continue;
    model.regions[model.cell_region[c]].area_m2 += g.cell * g.cell;
    (state == static_cast<uint8_t>(CellState::kObserved) ? n_observed : n_filled) += 1;
  }
  model.observed_area_m2 = static_cast<double>(n_observed) * g.cell * g.cell;
  model.filled_area_m2 = static_cast<double>(n_filled) * g.cell * g.cell;
  model.coverage = n_observed + n_filled > 0 ? static_cast<double>(n_observed) /
                                                   static_cast<double>(n_observed + n_filled)
                                             : 0;
  return model;
}

namespace {

// A quadric's offset from its centre, clamped to its extent: beyond it the bend does not grow.
Eigen::Vector2d QuadricOffset(const RoadRegion& region, double x, double y) {
  const Eigen::Vector2d& c = region.quadric_centre_xy_road_m;
  const Eigen::Vector2d& h = region.quadric_half_extent_m;
  return {std::clamp(x - c.x(), -h.x(), h.x()), std::clamp(y - c.y(), -h.y(), h.y())};
}

}  // namespace

double RegionHeight(const RoadRegion& region, double x, double y) {
  double z = PlaneZ(region.plane_abc_road, x, y);
  if (region.has_quadric) {
    const Eigen::Vector2d o = QuadricOffset(region, x, y);
    const Eigen::Vector3d& q = region.quadric_xx_xy_yy;
    z += q.x() * o.x() * o.x() + q.y() * o.x() * o.y() + q.z() * o.y() * o.y();
  }
  return z;
}

Eigen::Vector2d RegionSlopes(const RoadRegion& region, double x, double y) {
  Eigen::Vector2d slopes = region.plane_abc_road.head<2>();
  if (region.has_quadric) {
    const Eigen::Vector2d o = QuadricOffset(region, x, y);
    const Eigen::Vector2d& c = region.quadric_centre_xy_road_m;
    const Eigen::Vector2d& h = region.quadric_half_extent_m;
    const Eigen::Vector3d& q = region.quadric_xx_xy_yy;
    // Beyond the extent the clamped offset does not move: no bend along that axis.
    if (std::abs(x - c.x()) < h.x()) slopes.x() += 2 * q.x() * o.x() + q.y() * o.y();
    if (std::abs(y - c.y()) < h.y()) slopes.y() += q.y() * o.x() + 2 * q.z() * o.y();
  }
  return slopes;
}

absl::Status ValidateRoadModel(const RoadModel& m) {
  if (!m.T_road_lidar.matrix().allFinite()) {
    return absl::InvalidArgumentError("T_road_lidar: not finite");
  }
  const Eigen::Matrix3d r = m.T_road_lidar.linear();
  if ((r.transpose() * r - Eigen::Matrix3d::Identity()).norm() > 1e-6 || r.determinant() < 0) {
    return absl::InvalidArgumentError("T_road_lidar: rotation is not orthonormal and proper");
  }
  if (!FiniteVec(m.grid_origin_xy_road_m)) {
    return absl::InvalidArgumentError("grid_origin_xy_road_m: not finite");
  }
  if (absl::Status s = CheckPositive(m.cell_size_m, "cell_size_m"); !s.ok()) return s;
  if (m.grid_cols < 0 || m.grid_rows < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("grid_cols, grid_rows: negative (", m.grid_cols, " x ", m.grid_rows, ")"));
  }
  const int64_t cells = static_cast<int64_t>(m.grid_cols) * m.grid_rows;
  if (cells > kMaxGridCells) {
    return absl::InvalidArgumentError(
        absl::StrCat("grid_cols, grid_rows: ", cells, " cells exceed the limit ", kMaxGridCells));
  }
  if (static_cast<int64_t>(m.cell_region.size()) != cells) {
    return absl::InvalidArgumentError(absl::StrCat("cell_region: ", m.cell_region.size(),
                                                   " entries for a grid of ", cells, " cells"));
  }
  if (!m.cell_residual_rms_mm.empty() &&
      static_cast<int64_t>(m.cell_residual_rms_mm.size()) != cells) {
    return absl::InvalidArgumentError(
        absl::StrCat("cell_residual_rms_mm: ", m.cell_residual_rms_mm.size(), " values for ", cells,
                     " cells (or none)"));
  }
  if (!m.cell_offset_mm.empty()) {
    if (static_cast<int64_t>(m.cell_offset_mm.size()) != cells) {
      return absl::InvalidArgumentError(absl::StrCat("cell_offset_mm: ", m.cell_offset_mm.size(),
                                                     " values for ", cells, " cells (or none)"));
    }
    // The fit writes at most kMaxRingOffsetM; a metre is no interpolation between rings.
    for (size_t k = 0; k < m.cell_offset_mm.size(); ++k) {
      if (std::abs(m.cell_offset_mm[k]) > 1000) {
        return absl::InvalidArgumentError(
            absl::StrCat("cell_offset_mm[", k, "]: ", m.cell_offset_mm[k], " mm exceeds 1 m"));
      }
    }
  }
  if (!m.cell_level_doubt_cm.empty() &&
      static_cast<int64_t>(m.cell_level_doubt_cm.size()) != cells) {
    return absl::InvalidArgumentError(
        absl::StrCat("cell_level_doubt_cm: ", m.cell_level_doubt_cm.size(), " values for ", cells,
                     " cells (or none)"));
  }
  if (static_cast<int64_t>(m.cell_state.size()) != cells) {
    return absl::InvalidArgumentError(absl::StrCat("cell_state: ", m.cell_state.size(),
                                                   " entries for a grid of ", cells, " cells"));
  }
  for (size_t k = 0; k < m.regions.size(); ++k) {
    if (m.regions[k].has_plane && !m.regions[k].plane_abc_road.allFinite()) {
      return absl::InvalidArgumentError(
          absl::StrCat("regions[", k, "].plane_abc_road: not finite"));
    }
    if (m.regions[k].has_quadric && (!m.regions[k].quadric_xx_xy_yy.allFinite() ||
                                     !m.regions[k].quadric_centre_xy_road_m.allFinite() ||
                                     !m.regions[k].quadric_half_extent_m.allFinite() ||
                                     m.regions[k].quadric_half_extent_m.minCoeff() < 0)) {
      return absl::InvalidArgumentError(
          absl::StrCat("regions[", k, "].quadric: not finite, or a negative extent"));
    }
  }
  const int64_t nreg = static_cast<int64_t>(m.regions.size());
  for (int64_t c = 0; c < cells; ++c) {
    const uint8_t s = m.cell_state[c];
    if (s > static_cast<uint8_t>(CellState::kFilled)) {
      return absl::InvalidArgumentError(
          absl::StrCat("cell_state[", c, "]: unknown state ", static_cast<int>(s)));
    }
    const int32_t reg = m.cell_region[c];
    if (reg < -1 || reg >= nreg) {
      return absl::InvalidArgumentError(
          absl::StrCat("cell_region[", c, "]: ", reg, " is not a region index (", nreg, ")"));
    }
    if (s != static_cast<uint8_t>(CellState::kNone) && (reg < 0 || !m.regions[reg].has_plane)) {
      return absl::InvalidArgumentError(
          absl::StrCat("cell_region[", c, "]: a road cell needs a region with a plane"));
    }
  }
  return absl::OkStatus();
}

namespace {
// A distance in metres as saturated decimetres (infinity: no such cell at all).
uint16_t Decimetres(double m) {
  const double dm = 10 * m;
  return static_cast<uint16_t>(std::isfinite(dm) ? std::min(dm + 0.5, 65535.0) : 65535.0);
}
}  // namespace

absl::StatusOr<RoadSurface> RoadSurface::Create(const RoadModel& model) {
  if (absl::Status s = ValidateRoadModel(model); !s.ok()) return s;
  RoadSurface surface;
  surface.model_ = model;
  surface.T_lidar_road_ = model.T_road_lidar.inverse();
  double zmin = kInf;
  const RoadModel& m = surface.model_;
  surface.corner_dz_.assign(m.cell_state.size(), {0, 0, 0, 0});
  surface.cell_zmax_.assign(m.cell_state.size(), -std::numeric_limits<float>::infinity());
  auto plane_z = [&](int64_t k, int corner_col, int corner_row) {
    const double x = m.grid_origin_xy_road_m.x() + corner_col * m.cell_size_m;
    const double y = m.grid_origin_xy_road_m.y() + corner_row * m.cell_size_m;
    return RegionHeight(m.regions[m.cell_region[k]], x, y);
  };
  // A cell's own height at a corner: its region's, plus the ring interpolation's offset.
  auto cell_z = [&](int64_t k, int corner_col, int corner_row) {
    const double offset = m.cell_offset_mm.empty() ? 0 : 0.001 * m.cell_offset_mm[k];
    return plane_z(k, corner_col, corner_row) + offset;
  };
  // The largest step the patches keep at a corner of each cell (a kerb's height).
  std::vector<float> corner_step(m.cell_state.size(), 0);
  for (int r = 0; r < m.grid_rows; ++r) {
    for (int c = 0; c < m.grid_cols; ++c) {
      const int64_t k = static_cast<int64_t>(r) * m.grid_cols + c;
      if (m.cell_state[k] == static_cast<uint8_t>(CellState::kNone)) continue;
      for (int q = 0; q < 4; ++q) {
        const int cc = c + (q & 1), cr = r + (q >> 1);  // the corner, in grid lines
        const double own = cell_z(k, cc, cr);
        double sum = 0;
        int n = 0;
        for (int nr = cr - 1; nr <= cr; ++nr) {
          for (int nc = cc - 1; nc <= cc; ++nc) {
            if (nr < 0 || nc < 0 || nr >= m.grid_rows || nc >= m.grid_cols) continue;
            const int64_t j = static_cast<int64_t>(nr) * m.grid_cols + nc;
            if (m.cell_state[j] == static_cast<uint8_t>(CellState::kNone)) continue;
            const double z = cell_z(j, cc, cr);
            if (std::abs(z - own) <= kBlendStepM) {
              sum += z;
              ++n;
            } else {
              corner_step[k] = std::max(corner_step[k], static_cast<float>(std::abs(z - own)));
            }
          }
        }
        const double z = sum / n;  // n >= 1: the cell itself
        surface.corner_dz_[k][q] = static_cast<float>(z - plane_z(k, cc, cr));
        surface.cell_zmax_[k] = std::max(surface.cell_zmax_[k], static_cast<float>(z));
        zmin = std::min(zmin, z);
      }
    }
  }
  surface.min_surface_z_m_ = std::isfinite(zmin) ? zmin : 0;
  surface.block_cols_ = (m.grid_cols + kIntersectBlockCells - 1) / kIntersectBlockCells;
  const int block_rows = (m.grid_rows + kIntersectBlockCells - 1) / kIntersectBlockCells;
  surface.block_zmax_.assign(static_cast<size_t>(surface.block_cols_) * block_rows,
                             -std::numeric_limits<float>::infinity());
  for (int r = 0; r < m.grid_rows; ++r) {
    for (int c = 0; c < m.grid_cols; ++c) {
      float& b =
          surface.block_zmax_[static_cast<size_t>(r / kIntersectBlockCells) * surface.block_cols_ +
                              c / kIntersectBlockCells];
      b = std::max(b, surface.cell_zmax_[static_cast<size_t>(r) * m.grid_cols + c]);
    }
  }
  // The offsets live on in corner_dz_: a cached locator need not carry them twice.
  std::vector<int16_t>().swap(surface.model_.cell_offset_mm);
  // How far each filled cell is from the data: its surface is extrapolated over that distance.
  {
    std::vector<uint8_t> observed(m.cell_state.size());
    for (size_t k = 0; k < observed.size(); ++k) {
      observed[k] = m.cell_state[k] == static_cast<uint8_t>(CellState::kObserved);
    }
    std::vector<double> dist2;
    std::vector<int32_t> nearest;
    FeatureTransform(observed, m.grid_cols, m.grid_rows, &dist2, &nearest);
    surface.fill_distance_dm_.assign(m.cell_state.size(), 0);
    for (size_t k = 0; k < observed.size(); ++k) {
      if (m.cell_state[k] != static_cast<uint8_t>(CellState::kFilled)) continue;
      surface.fill_distance_dm_[k] = Decimetres(m.cell_size_m * std::sqrt(dist2[k]));
    }
  }
  // How far each cell is from a road return: between far rings an observed cell can lie metres
  // from the nearest measurement. (Squared, in cells; empty without a residual map.)
  std::vector<double> return_dist2;
  if (!m.cell_residual_rms_mm.empty()) {
    std::vector<uint8_t> returns(m.cell_state.size());
    for (size_t k = 0; k < returns.size(); ++k) {
      returns[k] = m.cell_residual_rms_mm[k] != kNoResidualMm;
    }
    std::vector<int32_t> nearest;
    FeatureTransform(returns, m.grid_cols, m.grid_rows, &return_dist2, &nearest);
    surface.return_distance_dm_.assign(m.cell_state.size(), 0);
    for (size_t k = 0; k < returns.size(); ++k) {
      if (m.cell_state[k] == static_cast<uint8_t>(CellState::kNone)) continue;
      surface.return_distance_dm_[k] = static_cast<uint8_t>(
          std::min<uint16_t>(Decimetres(m.cell_size_m * std::sqrt(return_dist2[k])), 255));
    }
    // What the surface needs of the map is in return_distance_dm_: a cached locator need not
    // carry the map too.
    std::vector<uint16_t>().swap(surface.model_.cell_residual_rms_mm);
  }
  // The step a hit may be on the wrong side of: the nearest kept step (the one whose line the
  // hit's level depends on; kept steps are kerbs and real steps, seams under kBlendStepM are
  // blended), if it lies within kStepReachCells of the cell (Euclidean, centre to centre) or,
  // farther from the data, within the distance to the nearest road return (between far rings
  // and in holes a kerb's line is known only that well).
  {
    std::vector<uint8_t> has_step(corner_step.size());
    for (size_t k = 0; k < has_step.size(); ++k) has_step[k] = corner_step[k] > 0;
    std::vector<double> dist2;
    std::vector<int32_t> nearest;
    FeatureTransform(has_step, m.grid_cols, m.grid_rows, &dist2, &nearest);
    surface.step_cm_.assign(m.cell_state.size(), 0);
    const double min_reach2 = static_cast<double>(kStepReachCells) * kStepReachCells;
    for (size_t k = 0; k < has_step.size(); ++k) {
      if (m.cell_state[k] == static_cast<uint8_t>(CellState::kNone) || nearest[k] < 0) continue;
      const double reach2 =
          return_dist2.empty() ? min_reach2 : std::max(min_reach2, return_dist2[k]);
      if (dist2[k] > reach2) continue;
      surface.step_cm_[k] =
          static_cast<uint8_t>(std::min(100.0 * corner_step[nearest[k]] + 0.5, 255.0));
    }
    // A cell between two levels that no kerb line separates may lie on either, whatever steps
    // the surface keeps near it.
    for (size_t k = 0; k < m.cell_level_doubt_cm.size(); ++k) {
      surface.step_cm_[k] = std::max(surface.step_cm_[k], m.cell_level_doubt_cm[k]);
    }
    std::vector<uint8_t>().swap(surface.model_.cell_level_doubt_cm);
  }
  return surface;
}

std::optional<double> RoadSurface::HeightAt(double x_road_m, double y_road_m) const {
  const RoadModel& m = model_;
  if (!std::isfinite(x_road_m) || !std::isfinite(y_road_m)) return std::nullopt;
  const double fx = std::floor((x_road_m - m.grid_origin_xy_road_m.x()) / m.cell_size_m);
  const double fy = std::floor((y_road_m - m.grid_origin_xy_road_m.y()) / m.cell_size_m);
  if (fx < 0 || fy < 0 || fx >= m.grid_cols || fy >= m.grid_rows) return std::nullopt;
  const int64_t k = static_cast<int64_t>(fy) * m.grid_cols + static_cast<int64_t>(fx);
  if (m.cell_state[k] == static_cast<uint8_t>(CellState::kNone)) return std::nullopt;
  return CellZ(k, (x_road_m - m.grid_origin_xy_road_m.x()) / m.cell_size_m - fx,
               (y_road_m - m.grid_origin_xy_road_m.y()) / m.cell_size_m - fy);
}

std::array<double, 4> RoadSurface::CornerZ(int64_t k) const {
  const RoadModel& m = model_;
  const RoadRegion& region = m.regions[m.cell_region[k]];
  const int64_t c = k % m.grid_cols, r = k / m.grid_cols;
  std::array<double, 4> h;
  for (int q = 0; q < 4; ++q) {
    const double x = m.grid_origin_xy_road_m.x() + (c + (q & 1)) * m.cell_size_m;
    const double y = m.grid_origin_xy_road_m.y() + (r + (q >> 1)) * m.cell_size_m;
    h[q] = RegionHeight(region, x, y) + corner_dz_[k][q];
  }
  return h;
}

double RoadSurface::CellZ(int64_t k, double a, double b) const {
  const std::array<double, 4> h = CornerZ(k);
  return h[0] + (h[1] - h[0]) * a + (h[2] - h[0]) * b + (h[3] - h[1] - h[2] + h[0]) * a * b;
}

RayHit RoadSurface::Intersect(const Eigen::Vector3d& origin_lidar_m,
                              const Eigen::Vector3d& direction_lidar, double max_range_m) const {
  RayHit hit;
  const RoadModel& m = model_;
  const double dnorm = direction_lidar.norm();
  if (!origin_lidar_m.allFinite() || !direction_lidar.allFinite() || !(dnorm > 0) ||
      !(max_range_m > 0)) {
    return hit;
  }
  // Road frame; t is a distance in metres along the ray.
  const Eigen::Vector3d o = m.T_road_lidar * origin_lidar_m;
  const Eigen::Vector3d d = m.T_road_lidar.linear() * (direction_lidar / dnorm);
  if (!(d.z() < 0)) {
    hit.status = RayHitStatus::kAboveHorizon;
    return hit;
  }
  if (m.grid_cols == 0 || m.grid_rows == 0) return hit;
  double t_end = max_range_m;
  // Below the lowest cell there is nothing left to hit.
  t_end = std::min(t_end, (min_surface_z_m_ - kBelowSurfaceMarginM - o.z()) / d.z());
  if (!(t_end > 0)) return hit;

  // Grid units for x, y (cells), t stays in metres.
  const double cs = m.cell_size_m;
  const double gx = (o.x() - m.grid_origin_xy_road_m.x()) / cs;
  const double gy = (o.y() - m.grid_origin_xy_road_m.y()) / cs;
  const double dgx = d.x() / cs, dgy = d.y() / cs;
  double t0 = 0, t1 = t_end;
  auto clip = [&](double g0, double dg, int n) {
    if (std::abs(dg) < 1e-15) return g0 >= 0 && g0 < n;
    double a = (0 - g0) / dg, b = (n - g0) / dg;
    if (a > b) std::swap(a, b);
    t0 = std::max(t0, a);
    t1 = std::min(t1, b);
    return true;
  };
  if (!clip(gx, dgx, m.grid_cols) || !clip(gy, dgy, m.grid_rows) || !(t0 < t1)) return hit;

  int cx = std::clamp(static_cast<int>(std::floor(gx + t0 * dgx)), 0, m.grid_cols - 1);
  int cy = std::clamp(static_cast<int>(std::floor(gy + t0 * dgy)), 0, m.grid_rows - 1);
  const int step_x = dgx > 0 ? 1 : (dgx < 0 ? -1 : 0);
  const int step_y = dgy > 0 ? 1 : (dgy < 0 ? -1 : 0);
  // Where the ray crosses the far side of cell c along one axis.
  auto crossing = [](int c, double g, double dg, int step) {
    return step > 0 ? (c + 1 - g) / dg : (step < 0 ? (c - g) / dg : kInf);
  };
  double t_max_x = crossing(cx, gx, dgx, step_x);
  double t_max_y = crossing(cy, gy, dgy, step_y);
  const double t_delta_x = step_x != 0 ? std::abs(1 / dgx) : kInf;
  const double t_delta_y = step_y != 0 ? std::abs(1 / dgy) : kInf;

  // Slopes (metres per metre, road frame) of the bilinear patch of cell (col, row) at q.
  auto patch_slopes = [&](int col, int row, const Eigen::Vector3d& q) {
    const std::array<double, 4> hz = CornerZ(static_cast<int64_t>(row) * m.grid_cols + col);
    const double a = std::clamp((q.x() - m.grid_origin_xy_road_m.x()) / cs - col, 0.0, 1.0);
    const double b = std::clamp((q.y() - m.grid_origin_xy_road_m.y()) / cs - row, 0.0, 1.0);
    const double g = hz[3] - hz[1] - hz[2] + hz[0];
    return Eigen::Vector2d((hz[1] - hz[0] + g * b) / cs, (hz[2] - hz[0] + g * a) / cs);
  };
  double t_cur = t0;
  bool prev_surface = false;
  int prev_cx = cx, prev_cy = cy;  // the cell the ray left last (a face's foot, on a face hit)
  int64_t walked_block = -1;       // the block whose cells the walk is in
  while (t_cur < t1) {
    const int bx = cx / kIntersectBlockCells, by = cy / kIntersectBlockCells;
    const int64_t block = static_cast<int64_t>(by) * block_cols_ + bx;
    if (!walk_every_cell_ && block != walked_block) {
      // Where the ray leaves this cell's block. It descends, so it is lowest there: above the
      // block's highest corner, it passes over every cell of the block it crosses.
      const double tbx = step_x > 0   ? ((bx + 1) * kIntersectBlockCells - gx) / dgx
                         : step_x < 0 ? (bx * kIntersectBlockCells - gx) / dgx
                                      : kInf;
      const double tby = step_y > 0   ? ((by + 1) * kIntersectBlockCells - gy) / dgy
                         : step_y < 0 ? (by * kIntersectBlockCells - gy) / dgy
                                      : kInf;
      const double t_exit = std::min({tbx, tby, t1});
      // Where the ray leaves the block near a cell's corner, the cell it enters next is a tie
      // that the walk's accumulated crossings break, and a cell computed here may break it the
      // other way: walk such a block instead.
      const double across = tbx <= tby ? gy + t_exit * dgy : gx + t_exit * dgx;
      const bool clear_exit = std::abs(tbx - tby) > 1e-9 * (1 + t_exit) &&
                              std::abs(across - std::round(across)) > 1e-9 * (1 + std::abs(across));
      if (t_exit > t_cur && o.z() + t_exit * d.z() > block_zmax_[block] + kBlockSkipMarginM &&
          (t_exit >= t1 || clear_exit)) {
        if (t_exit >= t1) break;
        // Into the next block's first cell; the last cell of this one becomes the cell the ray
        // left (a kerb face at the blocks' border is met as the cell walk would meet it).
        const int row_lo = by * kIntersectBlockCells, col_lo = bx * kIntersectBlockCells;
        if (tbx <= tby) {
          cx = step_x > 0 ? col_lo + kIntersectBlockCells : col_lo - 1;
          cy = std::clamp(static_cast<int>(std::floor(gy + t_exit * dgy)), row_lo,
                          std::min(row_lo + kIntersectBlockCells, m.grid_rows) - 1);
          prev_cx = cx - step_x;
          prev_cy = cy;
        } else {
          cy = step_y > 0 ? row_lo + kIntersectBlockCells : row_lo - 1;
          cx = std::clamp(static_cast<int>(std::floor(gx + t_exit * dgx)), col_lo,
                          std::min(col_lo + kIntersectBlockCells, m.grid_cols) - 1);
          prev_cx = cx;
          prev_cy = cy - step_y;
        }
        if (cx < 0 || cy < 0 || cx >= m.grid_cols || cy >= m.grid_rows) break;
        prev_surface = m.cell_state[static_cast<int64_t>(prev_cy) * m.grid_cols + prev_cx] !=
                       static_cast<uint8_t>(CellState::kNone);
        t_cur = t_exit;
        t_max_x = crossing(cx, gx, dgx, step_x);
        t_max_y = crossing(cy, gy, dgy, step_y);
        continue;
      }
      walked_block = block;  // its cells one by one, without asking again
    }
    const double t_next = std::min({t_max_x, t_max_y, t1});
    const int64_t k = static_cast<int64_t>(cy) * m.grid_cols + cx;
    const uint8_t state = m.cell_state[k];
    // The ray descends: above the patch's highest corner at the cell's far side, it misses the
    // cell (the float bound is widened by a millimetre).
    const bool above = o.z() + t_next * d.z() > cell_zmax_[k] + 1e-3;
    if (state != static_cast<uint8_t>(CellState::kNone) && above) {
      prev_surface = true;
    } else if (state != static_cast<uint8_t>(CellState::kNone)) {
      // The cell's bilinear patch along the ray, in tau = t - t_cur from the entry point (cell
      // units for a, b): f(tau) = surface z - ray z = C + B tau + A tau^2.
      const Eigen::Vector3d p_in = o + t_cur * d;
      const double a0 = (p_in.x() - m.grid_origin_xy_road_m.x()) / cs - cx;
      const double b0 = (p_in.y() - m.grid_origin_xy_road_m.y()) / cs - cy;
      const std::array<double, 4> h = CornerZ(k);
      const double e = h[1] - h[0], f = h[2] - h[0], g = h[3] - h[1] - h[2] + h[0];
      const double C = h[0] + e * a0 + f * b0 + g * a0 * b0 - p_in.z();
      const double B = e * dgx + f * dgy + g * (a0 * dgy + b0 * dgx) - d.z();
      const double A = g * dgx * dgy;
      const double len = t_next - t_cur;
      double tau_hit = -1;
      bool face = false;
      if (prev_surface && t_cur > 0 && C > 0) {
        // The ray enters this cell under its surface: it meets the step between the previous
        // cell and this one (a kerb face), at the cell boundary.
        tau_hit = 0;
        face = true;
      } else {
        const double eps = 1e-9 * (1 + len);
        // Only a crossing from above (f rising through zero) is a hit.
        auto consider = [&](double tau) {
          if (tau >= -eps && tau <= len + eps && B + 2 * A * tau >= 0 &&
              (tau_hit < 0 || tau < tau_hit)) {
            tau_hit = std::max(tau, 0.0);
          }
        };
        if (std::abs(A) < 1e-12 * (std::abs(B) + 1e-12)) {
          if (B != 0) consider(-C / B);
        } else {
          const double disc = B * B - 4 * A * C;
          if (disc >= 0) {
            // Numerically stable roots.
            const double qq = -0.5 * (B + std::copysign(std::sqrt(disc), B));
            if (qq != 0) consider(C / qq);
            consider(qq / A);
          }
        }
      }
      const double t_hit = tau_hit >= 0 ? t_cur + tau_hit : -1;
      if (t_hit >= 0 && t_hit <= max_range_m) {
        const Eigen::Vector3d p = o + t_hit * d;
        // The patch's tangent plane at the hit.
        const Eigen::Vector2d slopes = patch_slopes(cx, cy, p);
        const double zx = slopes.x(), zy = slopes.y();
        const double den = d.z() - zx * d.x() - zy * d.y();
        hit.status = RayHitStatus::kHit;
        hit.p_lidar_m = T_lidar_road_ * p;
        hit.extrapolated = state == static_cast<uint8_t>(CellState::kFilled);
        hit.fill_distance_m = 0.1 * fill_distance_dm_[k];
        if (!return_distance_dm_.empty()) hit.return_distance_m = 0.1 * return_distance_dm_[k];
        hit.step_m = 0.01 * step_cm_[k];
        hit.region = m.cell_region[k];
        hit.normal_lidar = T_lidar_road_.linear() * Eigen::Vector3d(-zx, -zy, 1).normalized();
        // Raising the surface by h meets the ray at t + h / den (den < 0: nearer).
        if (!face && den < 0) {
          // How far a height error moves the hit depends on the ray's incidence on the true
          // ground, which the patch's tangent plane only estimates: a blended seam or a ring's
          // offset can tilt a patch by as much as a far ray's own slope, and the ray then meets
          // it at 1.7 times the angle it meets the ground (site 2 q0395, 89 m: 0.12 against
          // 0.07). The region's surface is the other estimate; the bound takes the more grazing
          // one, but at most kMaxGrazing times the patch's: where the region's surface rises
          // along the ray as fast as the ray descends (den_region -> 0, or >= 0: no estimate of
          // where a descending ray meets the ground) the term would have no bound at all.
          constexpr double kMaxGrazing = 4;
          double den_used = den;
          if (hit.region >= 0 && hit.region < static_cast<int32_t>(m.regions.size())) {
            const Eigen::Vector2d region_slopes = RegionSlopes(m.regions[hit.region], p.x(), p.y());
            const double den_region = d.z() - region_slopes.x() * d.x() - region_slopes.y() * d.y();
            // All three < 0 but den_region: nearer zero is more grazing.
            den_used = std::min(std::max(den, std::min(den_region, 0.0)), den / kMaxGrazing);
          }
          hit.dp_dheight_lidar = T_lidar_road_.linear() * (d / den_used);
          hit.dp_dlevel_lidar = hit.dp_dheight_lidar;
        } else if (face) {
          // Without the step the ray would go on to the level at the face's foot: that cell's
          // tangent plane where the ray left it.
          const Eigen::Vector2d foot = patch_slopes(prev_cx, prev_cy, p);
          const double den_foot = d.z() - foot.x() * d.x() - foot.y() * d.y();
          if (den_foot < 0) hit.dp_dlevel_lidar = T_lidar_road_.linear() * (d / den_foot);
        }
        return hit;
      }
      prev_surface = true;
    } else {
      prev_surface = false;
    }
    if (t_next >= t1) break;
    prev_cx = cx;
    prev_cy = cy;
    if (t_max_x < t_max_y) {
      cx += step_x;
      t_cur = t_max_x;
      t_max_x += t_delta_x;
    } else {
      cy += step_y;
      t_cur = t_max_y;
      t_max_y += t_delta_y;
    }
    if (cx < 0 || cy < 0 || cx >= m.grid_cols || cy >= m.grid_rows) break;
  }
  return hit;
}

void RoadSurface::ForEachUpsampledPoint(
    double spacing_m, const std::function<void(const Eigen::Vector3d& p_lidar_m)>& fn) const {
  ForEachUpsampledPoint(
      spacing_m, [](const UpsampleCell&) { return true; }, fn);
}

void RoadSurface::ForEachUpsampledPoint(
    double spacing_m, const std::function<bool(const UpsampleCell& cell)>& keep_cell,
    const std::function<void(const Eigen::Vector3d& p_lidar_m)>& fn) const {
  if (!std::isfinite(spacing_m) || !(spacing_m > 0)) return;
  const RoadModel& m = model_;
  const double cs = m.cell_size_m;
  const double s = spacing_m;
  // One global lattice x_i = x0 + (i + 0.5) s; a cell takes the i whose x_i lies in
  // [x0 + c cs, x0 + (c + 1) cs). Both bounds use the same expression, so neighbouring cells
  // neither share nor drop a lattice line.
  auto first = [&](int c) { return static_cast<int64_t>(std::ceil(c * cs / s - 0.5)); };
  const Eigen::Matrix3d r_lr = T_lidar_road_.linear();
  const Eigen::Vector3d t_lr = T_lidar_road_.translation();
  const double x0 = m.grid_origin_xy_road_m.x(), y0 = m.grid_origin_xy_road_m.y();
  UpsampleCell cell;
  for (int r = 0; r < m.grid_rows; ++r) {
    const int64_t j0 = first(r), j1 = first(r + 1);
    if (j1 <= j0) continue;
    for (int c = 0; c < m.grid_cols; ++c) {
      const int64_t k = static_cast<int64_t>(r) * m.grid_cols + c;
      if (m.cell_state[k] == static_cast<uint8_t>(CellState::kNone)) continue;
      const int64_t i0 = first(c), i1 = first(c + 1);
      if (i1 <= i0) continue;
      const RoadRegion& region = m.regions[m.cell_region[k]];
      cell.col = c;
      cell.row = r;
      cell.state = static_cast<CellState>(m.cell_state[k]);
      cell.point_count = (i1 - i0) * (j1 - j0);
      for (int q = 0; q < 4; ++q) {
        const double x = x0 + (c + (q & 1)) * cs, y = y0 + (r + (q >> 1)) * cs;
        cell.corners_lidar_m[q] = T_lidar_road_ * Eigen::Vector3d(x, y, RegionHeight(region, x, y));
      }
      if (!keep_cell(cell)) continue;
      for (int64_t j = j0; j < j1; ++j) {
        const double y = y0 + (j + 0.5) * s;
        for (int64_t i = i0; i < i1; ++i) {
          const double x = x0 + (i + 0.5) * s;
          fn(r_lr * Eigen::Vector3d(x, y, RegionHeight(region, x, y)) + t_lr);
        }
      }
    }
  }
}

}  // namespace roadcalib
