#pragma once
// Road surface from a raw roadside LiDAR scan (the paper's step 4).
//
// FitRoad finds the road in a scan that also holds vehicles, poles, kerbs and vegetation, defines
// a road frame (the LiDAR frame rotated so that z is the dominant ground normal), partitions the
// road into near-planar regions (user polygons, as the paper does by hand, or automatic tiles),
// removes noise per region and fits a least-squares plane per region. A region whose points do
// not spread in 2-D (a far tile seen by one scan ring, a sliver at the edge of a hole) or are too
// few takes its plane jointly with its neighbourhood, grown until the joint scatter is 2-D. The
// result is a grid over the road frame's xy plane: each cell knows its region and whether the
// LiDAR sampled road there at its own resolution (the cell holds road returns, or lies between two
// rings of road returns along its bearing that are no farther apart than 1.5 times the scan's
// typical ring gap there, or anywhere apart where few bearings around hold rings to tell a typical
// gap, as in the far field: observed) or the cell is a real hole: the blind disc under the sensor,
// a shadow behind an object, the ground beyond the last ring (filled, from a low-order fit to the
// surrounding ground). Between rings and across shadows the surface follows the returns that
// bracket a cell along its bearing (ring interpolation: an offset per cell on its region's plane;
// where the two lie on two levels, the kerb's line between their rings picks the cell's side),
// and across the blind disc the chords through a cell whose two ends lie on one facet.
// RoadSurface answers height queries and intersects rays with the surface, exactly, by walking the
// grid cells the ray crosses. Up-sampling (paper: 1 cm) streams points, never materialising them.
// Units: metres. Input cloud in the LiDAR frame.
#include <array>
#include <cstdint>
#include <functional>
#include <optional>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/types.h"

namespace roadcalib {

struct RoadFitOptions {
  double max_range_m = 200;           // points farther from the LiDAR are ignored
  double ground_cell_m = 1.0;         // cell of the local-ground-height map used to find the road
  double max_ground_offset_m = 0.08;  // a point within this of the local ground is road
  double max_cell_slope = 0.15;  // rejects cells whose ground is a step from neighbours (rise/run)
  double tile_size_m = 5.0;      // automatic partition: square tiles in the road frame
  int min_points_per_region = 30;  // fewer: the tile merges into its neighbours' surface
  double outlier_mad_k = 3.5;      // per-region noise removal: drop |r| > k * 1.4826 * MAD
  double grid_cell_m = 0.25;       // resolution of the road mask and of the surface grid
  // Unobserved cells within this of observed road are filled; so are shadows between two rings
  // along a bearing up to twice (this plus the typical ring gap), and the blind disc under the
  // sensor.
  double hole_fill_m = 4.0;
  // Paper mode: regions given by hand, as polygons in the LiDAR frame's x, y (metres; a vertical
  // prism along the LiDAR z). Empty: automatic partition. At most 4096 polygons, 1024 vertices
  // each and 16384 in all (every point and cell is tested against them).
  std::vector<std::vector<Eigen::Vector2d>> user_regions_xy_lidar_m;
  // Ground filter: half-width of the window of its morphological opening. An object narrower
  // than this (seen from at least one side) cannot pass as ground: 3 m covers cars, buses, trucks.
  double object_window_m = 3.0;
  // Automatic partition: a tile first yields up to three planes in turn (the dominant one, then
  // one in what it rejected: a sidewalk beyond a kerb, a step), each a region. A tile whose planes
  // still miss the median residual of one of its ninths by more than this is not near-planar (a
  // crest, a sag) and is split in four, down to min_tile_size_m and only while each quarter holds
  // min_points_per_region (or leaves more than a tenth of its ground in no plane). Above the
  // sensor noise's effect on a median, below a kerb's step. Also the consensus band of each plane
  // (the plane holding most points within it wins: the largest level of a tile).
  double planarity_tolerance_m = 0.02;
  double min_tile_size_m = 1.0;
  // Automatic partition: the returns of a tile that none of its planes takes (too few for a plane
  // of their own: a stretch of one far ring along a gutter, a strip of sidewalk beyond a kerb)
  // make a level of their own where a plane fitted to them and their neighbourhood lies off every
  // plane of the tile by more than the blend step (5 cm) and holds 5 of them (at most three levels
  // a tile, minor ones included). Only their own returns vote for it, and the ring
  // interpolation's brackets and kerb lines see them. Without it, a far tile whose
  // dominant plane leans across a kerb (a sidewalk and the crown beyond the gutter joined by a
  // tilt) drops the gutter's returns as noise, and the carriageway along the kerb takes the
  // sidewalk's level. Off in paper mode.
  bool minor_levels = true;
  // The same for a tile that takes its neighbourhood's planes, with too few returns for planes of
  // its own or returns that do not spread in 2-D (far tiles of a scan without rings, slivers of
  // one far ring). Takes effect only with minor_levels.
  bool minor_levels_in_neighbourhood_tiles = true;
  // The regions' plane fits draw their consensus samples (random triplets of returns, and the
  // returns that score them) from a generator seeded with this: a fit is deterministic for a seed.
  // Other seeds show how much a fit depends on its samples (docs/accuracy.md: far tiles with two
  // levels and few returns do). The dominant ground plane (the road frame) keeps its own seed.
  uint64_t sampling_seed = 0;
  // Quadric patches (the paper's future work): a region whose returns bend measurably (a crest or
  // sag curve, a warped crossing, a long user polygon) takes a quadric height. Opt-in: on roads
  // that are planar between crowns and kerbs (the simulated intersections) the adaptive partition
  // already fits them and quadrics change little; large regions over curved roads gain (road_test,
  // docs/accuracy.md).
  bool quadric_patches = false;
  // Between two rings of road returns along a bearing (far rings metres apart, a shadow behind a
  // vehicle), the surface follows the returns that bracket the cell: its region's plane plus their
  // residuals from that plane, interpolated along the bearing (RoadModel::cell_offset_mm). A plane
  // fitted to far, one-ring tiles tilts by a few per cent between the rings, which at grazing
  // incidence is most of the surface's error. Each bracket is the mean residual of the returns of
  // its bearing (and the two next; the 16 nearest to the cell of each) within a cell of it, the
  // ground of far tiles too sparse to make road included. The cell moves only when both brackets
  // are off the plane by the same (to within the blend step: a height or level error of the plane)
  // or both lie within it, and neither by more than a tall kerb; brackets that disagree may have a
  // kerb between them, and the plane stays. Where no road returns bracket a cell along its
  // bearing (beyond the road's last ring), the grazing ground's two returns that do, where they
  // lie on one level (within the blend step), pick its plane as the road's brackets do: among its
  // leaf's candidates and its neighbouring leaves' planes. Not with user polygons.
  // Across the blind disc under the sensor, where nothing brackets a cell along its bearing, chords
  // do: of 32 lines through the cell, the shortest whose two ends (the first cells with road
  // returns either way) lie on one facet (each end's plane, extended to the other end and to the
  // cell, meets it within 2 cm: no kerb, crown line or fold between two ends on different
  // regions) gives the cell the nearer end's region and the chord's height (within 2 cm of that
  // region's: in effect the chord chooses the plane). Where no chord lies on one facet, the median
  // of the chords' heights picks the cell's level among its candidate planes, as the brackets do
  // between rings. Not with user polygons (a cell keeps the polygon holding it). Off in paper
  // mode (planes only).
  bool ring_interpolation = true;
  // With ring_interpolation: where a bearing's two brackets of road returns lie on two levels
  // (their rings more than the blend step apart: a kerb crosses the bearing between them), the
  // kerb's line across the gap picks the cell's level: the line through the places where it crosses
  // the two brackets' rings (a jump of half their difference between successive samples along each
  // ring, within 4 degrees, on opposite sides of the bearing), if it passes between the brackets.
  // The cell takes the level of the bracket on its side. Without it (or where no such line is
  // found) the brackets' blend picks, which splits the gap half way: a kerb running at a few
  // degrees to the bearings then puts a band of carriageway metres wide at sidewalk level (or the
  // reverse); such cells carry a level doubt (RoadModel::cell_level_doubt_cm). Off: for
  // comparisons.
  bool kerb_lines = true;
  // Polled between the fit's stages: true stops it with CANCELLED (the caller went away).
  std::function<bool()> cancelled;
};
absl::Status ValidateRoadFitOptions(const RoadFitOptions& options);

struct RoadRegion {
  // Road frame. Automatic mode: the tile's square, shared by the regions (planes) of one tile;
  // which cells each plane covers is in RoadModel::cell_region. User mode: the user's polygon.
  std::vector<Eigen::Vector2d> polygon_xy_road_m;
  // Plane z = a x + b y + c in the road frame (coefficients a, b, c).
  Eigen::Vector3d plane_abc_road = Eigen::Vector3d::Zero();
  double rms_residual_m = 0;
  // The returns the plane was fitted to (its inliers). A sparse tile's plane, and a filled hole's,
  // is fitted with support from the neighbouring tiles, whose returns it counts too: the counts of
  // a model's regions can add up to more than its road returns.
  int64_t point_count = 0;
  double area_m2 = 0;  // area of the grid cells whose height this region's plane defines
  // False for a user region with too few road points: it has no plane and no cell refers to it
  // (automatic tiles without a plane are simply not listed).
  bool has_plane = true;
  // Quadric patch: the height is the plane plus xx dx^2 + xy dx dy + yy dy^2 (1/m), with (dx, dy)
  // from quadric_centre clamped to quadric_half_extent (the extent of the returns it was fitted
  // to: beyond it the bend does not grow, so filled cells never extrapolate a parabola).
  bool has_quadric = false;
  Eigen::Vector3d quadric_xx_xy_yy = Eigen::Vector3d::Zero();
  Eigen::Vector2d quadric_centre_xy_road_m = Eigen::Vector2d::Zero();
  Eigen::Vector2d quadric_half_extent_m = Eigen::Vector2d::Zero();
};

// Height of a region's surface (road frame z) at road-frame x, y: its plane, plus its quadric.
double RegionHeight(const RoadRegion& region, double x_road_m, double y_road_m);
// Its gradient there (dz/dx, dz/dy; metres per metre): beyond the quadric's extent along an axis
// (at its edge too) the bend does not grow along that axis, as in RegionHeight.
Eigen::Vector2d RegionSlopes(const RoadRegion& region, double x_road_m, double y_road_m);

// kObserved: sampled by the scan at its own resolution (see above); kFilled: a hole whose surface
// is extrapolated from the surrounding ground.
enum class CellState : uint8_t { kNone = 0, kObserved = 1, kFilled = 2 };

inline constexpr uint16_t kNoResidualMm = 65535;

struct RoadModel {
  Eigen::Isometry3d T_road_lidar = Eigen::Isometry3d::Identity();
  Eigen::Vector2d grid_origin_xy_road_m = Eigen::Vector2d::Zero();  // corner of cell (0, 0)
  double cell_size_m = 0.25;
  int grid_cols = 0;                 // along road-frame x
  int grid_rows = 0;                 // along road-frame y
  std::vector<int32_t> cell_region;  // row-major, region index or -1
  std::vector<uint8_t> cell_state;   // row-major, CellState
  std::vector<RoadRegion> regions;
  // The residual map: per cell (row-major), the RMS in millimetres of its road points' distances
  // (along road-frame z) from the surface (plane, or quadric) of the region they were fitted to;
  // kNoResidualMm where the cell holds no road point. Empty in models stored before the map
  // existed.
  std::vector<uint16_t> cell_residual_rms_mm;
  // Per cell (row-major), what the surface adds to its region's height over the whole cell
  // (road-frame z, millimetres, interpolated at the range of the cell's centre;
  // RoadFitOptions::ring_interpolation; in the blind disc: the chord's height): 0 where the cell
  // holds road returns, nothing brackets it, or its brackets disagree. Neighbouring offsets that
  // differ by more than the blend step (5 cm) leave a step in the surface, as a kerb does. Empty:
  // none (paper mode, models stored before it existed).
  std::vector<int16_t> cell_offset_mm;
  // Per cell (row-major), centimetres (at most 30): where the road returns that bracket a cell
  // without returns of its own along its bearing lie on two levels (heights more than the blend
  // step apart that no common grade explains: each one's region's plane, extended across the gap,
  // misses the other) and no kerb line across their gap placed the cell, the larger of their
  // height difference and the farther one's offset from the cell's surface: the ground there may
  // be at either level, wherever the kerb crosses the gap (a kerb running along far rings metres
  // apart). RayHit::step_m takes it. 0 elsewhere; empty: none (paper mode, older models).
  std::vector<uint8_t> cell_level_doubt_cm;
  // Metrics.
  int64_t input_points = 0;
  int64_t road_points = 0;    // points accepted as road surface (after noise removal)
  double rms_residual_m = 0;  // over all road points
  double observed_area_m2 = 0;
  double filled_area_m2 = 0;
  double coverage = 0;  // observed / (observed + filled)
};

// The version of FitRoad (segmentation, plane fits, levels, interpolation, filling): bumped
// whenever a change makes it give another result for the same inputs and options. An artifact
// records the version that computed it; a server whose version is newer reports the artifact
// `outdated`, and `roadcalib batch` computes it again.
// road_test's ItsResultIsPinnedToItsAlgorithmVersion fails when the result moves.
inline constexpr int kRoadFitAlgorithm = 2;

// The result is a function of the set of finite points and the options: the points' order and
// non-finite points (an organized cloud's padding) do not change it (version 2 on; version 1 fitted
// the points in the file's order).
// INVALID_ARGUMENT "no road surface found: ..." for a scan in which no road is found.
absl::StatusOr<RoadModel> FitRoad(const PointCloud& scan_lidar, const RoadFitOptions& options);

// Checks sizes and finiteness of a model (e.g. one read back from storage).
absl::Status ValidateRoadModel(const RoadModel& model);

enum class RayHitStatus { kHit, kAboveHorizon, kMiss };

struct RayHit {
  RayHitStatus status = RayHitStatus::kMiss;
  Eigen::Vector3d p_lidar_m = Eigen::Vector3d::Zero();
  bool extrapolated = false;   // the hit lies in a filled hole
  double fill_distance_m = 0;  // in a filled hole: distance to the nearest observed cell, metres
  // Distance (metres, centre to centre) from the hit's cell to the nearest cell holding road
  // returns: 0 on a return, metres between far rings or inside a hole. -1 when unknown (a model
  // stored without its residual map).
  double return_distance_m = -1;
  // The step (metres: a kerb's height) the hit may lie on the wrong side of: the nearest step the
  // surface keeps at a cell corner, if it lies within two cells of the hit's cell or within
  // return_distance_m of it (far from the returns a kerb's line is known only that well), or the
  // cell's level doubt (RoadModel::cell_level_doubt_cm) if that is larger; 0 when there is none
  // (seams under 5 cm are blended, not steps).
  double step_m = 0;
  int32_t region = -1;  // RoadModel::regions index of the plane hit
  // Unit normal of that plane (LiDAR frame, pointing up), and how far the hit moves (LiDAR frame,
  // metres) per metre the surface rises along the road frame's z: zero on a kerb's face. Taken on
  // the more grazing of the patch's tangent plane and its region's surface (RegionSlopes), at most
  // 4 times the patch's: which of the two the true ground follows is not known, and the grazing
  // one moves the hit more. dp_dlevel_lidar below follows it off a face.
  Eigen::Vector3d normal_lidar = Eigen::Vector3d::UnitZ();
  Eigen::Vector3d dp_dheight_lidar = Eigen::Vector3d::Zero();
  // How far the hit moves per metre the level under the ray changes (the ray meets the other side
  // of a step): dp_dheight_lidar, and on a kerb's face that of the level the face rises from (the
  // cell before it along the ray, where the ray would go on to if the step were not there).
  Eigen::Vector3d dp_dlevel_lidar = Eigen::Vector3d::Zero();
};

class RoadSurface {
 public:
  static absl::StatusOr<RoadSurface> Create(const RoadModel& model);

  // Surface height (road frame z) at road-frame x, y; nullopt off the road.
  std::optional<double> HeightAt(double x_road_m, double y_road_m) const;

  // First intersection of the ray origin + t * direction (t > 0, LiDAR frame) with the surface,
  // walking the cells the ray crosses. kAboveHorizon when the ray never descends in the road frame.
  // Blocks of cells whose highest corner lies below the ray where it leaves them are stepped over
  // whole: the same hit as walking every cell (road_test compares the two).
  RayHit Intersect(const Eigen::Vector3d& origin_lidar_m, const Eigen::Vector3d& direction_lidar,
                   double max_range_m = 500) const;
  // Makes Intersect walk every cell: the reference its block steps are tested against.
  void WalkEveryCellForTesting() { walk_every_cell_ = true; }

  // Streams points of each region's fitted plane (or quadric) on a regular road-frame grid of
  // `spacing_m` (LiDAR frame): the paper's up-sampled planes, which the learned mappers learn. Not
  // the surface HeightAt and Intersect use: that one also carries the ring interpolation's offsets
  // and the corners blended across seams (up to 0.3 m apart, at far rings and kerbs).
  void ForEachUpsampledPoint(double spacing_m,
                             const std::function<void(const Eigen::Vector3d& p_lidar_m)>& fn) const;

  // One grid cell as seen by the cell-filtered ForEachUpsampledPoint below.
  struct UpsampleCell {
    int col = 0;
    int row = 0;
    CellState state = CellState::kNone;
    Eigen::Vector3d corners_lidar_m[4];  // the cell's corners on its plane, LiDAR frame
    int64_t point_count = 0;             // lattice points of this cell
  };
  // The same lattice, visited cell by cell: `keep_cell` sees each cell with state != kNone first
  // and returns false to skip its points (e.g. a consumer culls cells out of its view cheaply).
  void ForEachUpsampledPoint(double spacing_m,
                             const std::function<bool(const UpsampleCell& cell)>& keep_cell,
                             const std::function<void(const Eigen::Vector3d& p_lidar_m)>& fn) const;

  // The model, without its residual map, ring offsets and level doubts (the surface keeps what
  // it needs of them).
  const RoadModel& model() const { return model_; }

 private:
  RoadSurface() = default;
  // Corner heights of cell k's patch (00, 10, 01, 11; road frame z), and its height at
  // cell-local (a, b) in [0, 1]^2.
  std::array<double, 4> CornerZ(int64_t k) const;
  double CellZ(int64_t k, double a, double b) const;
  RoadModel model_;
  // The surface the ray cast and HeightAt use: per cell, a bilinear patch through its corners
  // (00, 10, 01, 11). A corner's height is the mean of the heights (plane plus ring offset) of
  // the cells sharing it that agree with this cell's there to within kBlendStepM: the fit's seams
  // between regions close (continuous), a kerb's step stays. The up-sampling keeps the planes
  // (the paper's).
  // Stored as offsets from the cell's own plane (small, so float loses nothing that matters).
  std::vector<std::array<float, 4>> corner_dz_;
  std::vector<float> cell_zmax_;  // highest corner of each patch (a bilinear patch peaks there)
  // cell_zmax_'s maximum over each block of kIntersectBlockCells x kIntersectBlockCells cells
  // (-inf where none is road), row-major with block_cols_ blocks a row.
  std::vector<float> block_zmax_;
  int block_cols_ = 0;
  bool walk_every_cell_ = false;
  // Filled cells: distance (centre to centre) to the nearest observed cell, decimetres, saturated.
  std::vector<uint16_t> fill_distance_dm_;
  // Every road cell: distance to the nearest cell holding road returns, decimetres; empty when
  // the model has no residual map (which marks those cells).
  std::vector<uint8_t> return_distance_dm_;  // saturated at 25.5 m
  std::vector<uint8_t> step_cm_;             // every road cell: RayHit::step_m, centimetres
  Eigen::Isometry3d T_lidar_road_ = Eigen::Isometry3d::Identity();
  double min_surface_z_m_ = 0;  // lowest surface height over all cells (road frame)
};

}  // namespace roadcalib
