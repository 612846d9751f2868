#pragma once
// Per-pixel lookup table of a mapper: PixelToWGS84 in O(1) per pixel, from memory-mapped bytes.
//
// BuildPixelTable samples an exact locator (the ray cast) on a node grid of `stride_px` pixels
// (node (i, j) at raw pixel (i * stride, j * stride)) and stores each node's LiDAR-frame point,
// covariance, status and hole flag. A query interpolates its cell's four nodes bilinearly. A cell
// interpolates only if its four nodes are ok with the same hole flag and the interpolation agrees
// with the exact answer, at every whole pixel of the cell (its centre and edges' midpoints first),
// to within the stated bound (options: 1 cm, or a fifth of the position's own 1-sigma uncertainty
// where that is larger; 3-D, metres), and its uncertainty's scale to within 20% (the surface's
// sigma steps between regions, and a step's term switches on near a kerb). A cell that does not
// gets a fine block: its whole pixels as nodes, and the same checks on each one-pixel sub-cell
// (at its centre and its edges' midpoints; neighbouring corners' sigmas within 10%). What
// neither level passes -- a sub-cell that a status border (road edge, horizon) or a kerb's step
// crosses -- falls back to the exact locator; the rest answers from the table in O(1). Between
// checked points a jump inside a cell goes unseen: positions off by up to about twice what the
// checked points beside them show, and a bound that a kerb's step term switches on or off between
// them (2026-12-24, an acceptance test over 124k sub-pixel positions: 16 whose 95% bound differs
// from the ray cast's by more than 20%, the largest 0.66 against 4.03 m).
//
// Bytes (little-endian, 8-byte aligned): a 64-byte header ("RCPT", format 2, width, height,
// stride, nodes_x, nodes_y, fine_blocks), nodes_x * nodes_y nodes of 40 bytes (x, y, z, cov xx xy
// xz yy yz zz as float32, status, hole flag, 2 pad), one uint32 per cell (0 exact, 1 interpolate,
// k >= 2 fine block k - 2) padded to 8 bytes, then the fine blocks: (stride + 1)^2 nodes
// (row-major, the cell's corners included) and stride^2 sub-cell flags (1 = interpolate), padded to
// 8 bytes, each block named by exactly one cell. Format 1 (one byte per cell, no fine blocks) still
// loads. The table does not copy the bytes: the caller keeps them alive (e.g. an mmap of the
// registry's blob).
#include <cstdint>
#include <functional>
#include <memory>
#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/mapper.h"

namespace roadcalib {

struct PixelTableOptions {
  int stride_px = 4;
  // A cell interpolates where its error against the ray cast stays within
  // max(max_interpolation_error_m, max_interpolation_error_sigma_share x the exact answer's
  // 1-sigma uncertainty): at 0.2 sigma an independent error adds 2% to the total RMS.
  double max_interpolation_error_m = 0.01;
  double max_interpolation_error_sigma_share = 0.2;
  // Give the cells that do not interpolate a fine block (their one-pixel sub-cells checked and
  // interpolated in turn): 2.7-4x the bytes at 1080p, 1.7x the pixels per second (simulated
  // sites 3 and 1).
  bool fine_blocks = true;
  // Threads sampling the exact locator (it is thread-safe); 0: one per core, at most 8.
  int threads = 0;
  // Polled before each row of nodes or cells, from the sampling threads at once (so it must be
  // thread-safe): true stops the build with CANCELLED.
  std::function<bool()> cancelled;
};
absl::Status ValidatePixelTableOptions(const PixelTableOptions& options);

struct PixelTableReport {
  int64_t nodes = 0;
  int64_t cells = 0;
  int64_t interpolated_cells = 0;     // from their four nodes
  int64_t fine_blocks = 0;            // cells of the others with a fine block
  int64_t interpolated_subcells = 0;  // one-pixel sub-cells of the fine blocks that interpolate
  // Share of the cells' area that answers from the table (whole cells and fine sub-cells); the
  // rest answers exactly.
  double interpolated_area_share = 0;
  double max_checked_error_m = 0;  // largest interpolation error at the checked points it kept
  double build_seconds = 0;
  int64_t bytes = 0;
};

// `exact` answers for every pixel of a width x height image.
absl::StatusOr<std::string> BuildPixelTable(const PixelLocator& exact, int width_px, int height_px,
                                            const PixelTableOptions& options,
                                            PixelTableReport* report = nullptr);

// A locator over table bytes (validated here: INVALID_ARGUMENT naming the problem) that answers
// flagged cells with `exact`. `keepalive` owns `data`; Project() is the exact locator's.
absl::StatusOr<std::unique_ptr<PixelLocator>> CreateTableLocator(
    std::shared_ptr<const void> keepalive, const uint8_t* data, size_t size,
    std::unique_ptr<PixelLocator> exact, int width_px, int height_px);

}  // namespace roadcalib
