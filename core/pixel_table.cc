#include "core/pixel_table.h"

#include <algorithm>
#include <atomic>
#include <bit>
#include <chrono>
#include <cmath>
#include <cstring>
#include <functional>
#include <limits>
#include <system_error>
#include <thread>
#include <vector>

#include "absl/strings/str_cat.h"

namespace roadcalib {
namespace {

static_assert(std::endian::native == std::endian::little, "the table is little-endian");
constexpr char kMagic[4] = {'R', 'C', 'P', 'T'};
// Format 1: one byte per cell (0 exact, 1 interpolate). Format 2: a uint32 per cell (0 exact, 1
// interpolate, k >= 2 the cell's fine block k - 2), then the fine blocks.
constexpr uint32_t kFormatCellBytes = 1;
constexpr uint32_t kFormat = 2;
constexpr size_t kHeaderBytes = 64;
constexpr double kSigmaTolerance = 0.2;
// Largest relative change of the exact sigma between neighbouring whole pixels of a cell that
// interpolates: more is a step in the sigma, which bilinear blending cannot follow.
constexpr double kSigmaStepPerPixel = 0.2;
// The same between neighbouring corners of a fine block's one-pixel sub-cell. Tighter: those cells
// lie where the sigma steps (kerbs' bands, regions' borders), and a step between two whole pixels
// shows in full at the sub-pixel points next to it; at 0.2 the share of sub-pixel queries whose
// sigma is more than 20% off tripled (site 3: 32 of 127k, against 10 with one level), at 0.1 it
// is 21, and the table answered 3.9 M px/s instead of 4.6 M in one run (one level: 2.3 M).
constexpr double kFineSigmaStep = 0.1;

struct Node {
  float p[3];
  float cov[6];  // xx xy xz yy yz zz
  uint8_t status;
  uint8_t hole;
  uint8_t pad[2];
};
static_assert(sizeof(Node) == 40);

struct Header {
  char magic[4];
  uint32_t format;
  uint32_t width;
  uint32_t height;
  uint32_t stride;
  uint32_t nodes_x;
  uint32_t nodes_y;
  uint32_t fine_blocks;  // format 2
};

// A fine block: a cell's whole pixels as nodes ((stride + 1)^2, its corners included, row-major),
// then one flag per one-pixel sub-cell (1 = interpolate), padded to 8 bytes.
size_t FineBlockBytes(int stride) {
  const size_t flags = static_cast<size_t>(stride) * stride;
  return sizeof(Node) * (stride + 1) * (stride + 1) + (flags + 7) / 8 * 8;
}

// fn(j) for every j in [0, n), rows split among up to `threads` threads (the exact locator is
// thread-safe; one thread if none can be started). Once `cancelled` (polled before each row, from
// those threads) says so, the rows not yet taken are skipped and false is returned.
bool ForEachRow(int n, int threads, const std::function<bool()>& cancelled,
                const std::function<void(int)>& fn) {
  threads = std::clamp(threads, 1, std::max(1, n));
  std::atomic<int> next{0};
  std::atomic<bool> stop{false};
  auto work = [&] {
    for (int j = next++; j < n && !stop; j = next++) {
      if (cancelled && cancelled()) {
        stop = true;
        break;
      }
      fn(j);
    }
  };
  std::vector<std::thread> pool;
  try {
    for (int t = 1; t < threads; ++t) pool.emplace_back(work);
  } catch (const std::system_error&) {
    // Fewer threads: the calling thread and those started share the rows.
  }
  work();
  for (std::thread& t : pool) t.join();
  return !stop;
}

Node ToNode(const PixelLocation& loc) {
  Node n{};
  n.status = static_cast<uint8_t>(loc.status);
  if (loc.status != LocateStatus::kOk) return n;
  for (int a = 0; a < 3; ++a) n.p[a] = static_cast<float>(loc.p_lidar_m[a]);
  const Eigen::Matrix3d& c = loc.covariance_lidar_m2;
  const double v[6] = {c(0, 0), c(0, 1), c(0, 2), c(1, 1), c(1, 2), c(2, 2)};
  for (int k = 0; k < 6; ++k) {
    n.cov[k] =
        std::isfinite(v[k]) ? static_cast<float>(v[k]) : std::numeric_limits<float>::infinity();
  }
  n.hole = loc.extrapolated ? 1 : 0;
  return n;
}

// Bilinear blend of four nodes (00, 10, 01, 11) at fractions (fx, fy).
PixelLocation Blend(const Node* n00, const Node* n10, const Node* n01, const Node* n11, double fx,
                    double fy) {
  const double w[4] = {(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy};
  const Node* n[4] = {n00, n10, n01, n11};
  PixelLocation loc;
  loc.status = LocateStatus::kOk;
  double cov[6] = {0, 0, 0, 0, 0, 0};
  for (int k = 0; k < 4; ++k) {
    for (int a = 0; a < 3; ++a) loc.p_lidar_m[a] += w[k] * n[k]->p[a];
    for (int c = 0; c < 6; ++c) cov[c] += w[k] * n[k]->cov[c];
  }
  loc.covariance_lidar_m2 << cov[0], cov[1], cov[2], cov[1], cov[3], cov[4], cov[2], cov[4], cov[5];
  loc.range_m = loc.p_lidar_m.norm();
  loc.extrapolated = n00->hole != 0;
  return loc;
}

class TableLocator final : public PixelLocator {
 public:
  // `cells8` (format 1) or `cells32` (format 2) holds the cells' flags; `fine` the fine blocks.
  TableLocator(std::shared_ptr<const void> keepalive, const Header& h, const Node* nodes,
               const uint8_t* cells8, const uint32_t* cells32, const uint8_t* fine,
               size_t fine_blocks, std::unique_ptr<PixelLocator> exact)
      : keepalive_(std::move(keepalive)),
        width_(h.width),
        height_(h.height),
        stride_(h.stride),
        nodes_x_(h.nodes_x),
        nodes_y_(h.nodes_y),
        nodes_(nodes),
        cells8_(cells8),
        cells32_(cells32),
        fine_(fine),
        fine_blocks_(fine_blocks),
        fine_bytes_(FineBlockBytes(stride_)),
        exact_(std::move(exact)) {}

  PixelLocation Locate(const Eigen::Vector2d& px) const override {
    if (!px.allFinite()) return exact_->Locate(px);
    const double fu = px.x() / stride_, fv = px.y() / stride_;
    if (!(fu >= 0 && fv >= 0 && fu < nodes_x_ - 1 && fv < nodes_y_ - 1)) return exact_->Locate(px);
    if (!(px.x() >= -0.5 && px.y() >= -0.5 && px.x() <= width_ - 0.5 && px.y() <= height_ - 0.5)) {
      return exact_->Locate(px);
    }
    const int i = static_cast<int>(fu), j = static_cast<int>(fv);
    const size_t cell = static_cast<size_t>(j) * (nodes_x_ - 1) + i;
    const uint32_t flag = cells32_ != nullptr ? cells32_[cell] : cells8_[cell];
    if (flag == 1) {
      const Node* row0 = nodes_ + static_cast<size_t>(j) * nodes_x_ + i;
      const Node* row1 = row0 + nodes_x_;
      return Blend(row0, row0 + 1, row1, row1 + 1, fu - i, fv - j);
    }
    // A flag naming no block was checked at load; the mapped bytes may change since (a file
    // overwritten in place, not through the registry): the exact answer rather than a read
    // outside the table.
    if (flag == 0 || flag - 2 >= fine_blocks_) return exact_->Locate(px);
    // The cell's one-pixel sub-cells.
    const uint8_t* block = fine_ + (flag - 2) * fine_bytes_;
    const double x = px.x() - static_cast<double>(i) * stride_,
                 y = px.y() - static_cast<double>(j) * stride_;
    const int c = std::min(static_cast<int>(x), stride_ - 1),
              b = std::min(static_cast<int>(y), stride_ - 1);
    const int side = stride_ + 1;
    const uint8_t* flags = block + sizeof(Node) * side * side;
    if (!flags[b * stride_ + c]) return exact_->Locate(px);
    const Node* n = reinterpret_cast<const Node*>(block) + b * side + c;
    return Blend(n, n + 1, n + side, n + side + 1, x - c, y - b);
  }

  PointProjection Project(const Eigen::Vector3d& p_lidar_m) const override {
    return exact_->Project(p_lidar_m);
  }

 private:
  std::shared_ptr<const void> keepalive_;
  int width_, height_, stride_, nodes_x_, nodes_y_;
  const Node* nodes_;
  const uint8_t* cells8_;
  const uint32_t* cells32_;
  const uint8_t* fine_;
  size_t fine_blocks_;
  size_t fine_bytes_;
  std::unique_ptr<PixelLocator> exact_;
};

}  // namespace

absl::Status ValidatePixelTableOptions(const PixelTableOptions& o) {
  if (o.threads < 0 || o.threads > 256) {
    return absl::InvalidArgumentError(
        absl::StrCat("pixel table threads: must be in [0, 256], got ", o.threads));
  }
  if (o.stride_px < 1 || o.stride_px > 64) {
    return absl::InvalidArgumentError(
        absl::StrCat("pixel_table_stride_px: must be in [1, 64], got ", o.stride_px));
  }
  if (!std::isfinite(o.max_interpolation_error_sigma_share) ||
      o.max_interpolation_error_sigma_share < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_interpolation_error_sigma_share: must be finite and >= 0, got ",
                     o.max_interpolation_error_sigma_share));
  }
  if (!std::isfinite(o.max_interpolation_error_m) || !(o.max_interpolation_error_m > 0)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "max_interpolation_error_m: must be finite and > 0, got ", o.max_interpolation_error_m));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::string> BuildPixelTable(const PixelLocator& exact, int width, int height,
                                            const PixelTableOptions& options,
                                            PixelTableReport* report) {
  if (absl::Status s = ValidatePixelTableOptions(options); !s.ok()) return s;
  if (width < 2 || height < 2 || width > 65536 || height > 65536) {
    return absl::InvalidArgumentError(
        absl::StrCat("image size: ", width, " x ", height, " is outside [2, 65536]"));
  }
  const auto t0 = std::chrono::steady_clock::now();
  const int s = options.stride_px;
  // Nodes reach the last pixel centre; beyond it a cell falls back.
  const int nx = (width - 1 + s - 1) / s + 1, ny = (height - 1 + s - 1) / s + 1;
  const size_t cells_x = nx - 1, cells_y = ny - 1;
  std::vector<Node> node_store(static_cast<size_t>(nx) * ny);
  Node* nodes = node_store.data();
  const int threads =
      options.threads > 0
          ? options.threads
          : std::min(8, std::max(1, static_cast<int>(std::thread::hardware_concurrency())));
  const absl::Status cancelled = absl::CancelledError("pixel table: cancelled");
  if (!ForEachRow(ny, threads, options.cancelled, [&](int j) {
        for (int i = 0; i < nx; ++i) {
          nodes[static_cast<size_t>(j) * nx + i] = ToNode(exact.Locate(
              Eigen::Vector2d(static_cast<double>(i) * s, static_cast<double>(j) * s)));
        }
      })) {
    return cancelled;
  }
  // Checks: each horizontal edge's midpoint, each vertical edge's, each cell's centre.
  const double bound = options.max_interpolation_error_m;
  auto agrees = [&](const Node* a, const Node* b, const Node* c, const Node* d, double fx,
                    double fy, const Eigen::Vector2d& px, double* worst,
                    double* sigma_exact = nullptr) {
    const PixelLocation e = exact.Locate(px);
    if (e.status != LocateStatus::kOk || e.extrapolated != (a->hole != 0)) return false;
    const PixelLocation t = Blend(a, b, c, d, fx, fy);
    const double err = (t.p_lidar_m - e.p_lidar_m).norm();
    *worst = std::max(*worst, err);
    // The uncertainty interpolates too: its scale within kSigmaTolerance of the exact one.
    const double se = std::sqrt(e.covariance_lidar_m2.trace());
    if (sigma_exact != nullptr) *sigma_exact = se;
    const double st = std::sqrt(t.covariance_lidar_m2.trace());
    const bool sigma_ok = std::isfinite(se) ? std::abs(st - se) <= kSigmaTolerance * se : false;
    return sigma_ok && err <= std::max(bound, options.max_interpolation_error_sigma_share * se);
  };
  std::vector<uint8_t> h_ok(static_cast<size_t>(cells_x) * ny, 0),
      v_ok(static_cast<size_t>(nx) * cells_y, 0);
  std::vector<double> h_err(h_ok.size(), 0), v_err(v_ok.size(), 0);
  // The exact sigmas at the edges' midpoints, kept for the whole-pixel pass below (they are whole
  // pixels when the step is even, and need no second ray cast).
  std::vector<double> h_sigma(h_ok.size(), 0), v_sigma(v_ok.size(), 0);
  auto ok_node = [&](const Node* n) {
    return n->status == static_cast<uint8_t>(LocateStatus::kOk);
  };
  if (!ForEachRow(ny, threads, options.cancelled, [&](int j) {
        for (int i = 0; i + 1 < nx; ++i) {
          const Node* a = nodes + static_cast<size_t>(j) * nx + i;
          if (!ok_node(a) || !ok_node(a + 1) || a->hole != a[1].hole) continue;
          const size_t k = static_cast<size_t>(j) * cells_x + i;
          h_ok[k] = agrees(a, a + 1, a, a + 1, 0.5, 0, Eigen::Vector2d((i + 0.5) * s, j * s),
                           &h_err[k], &h_sigma[k]);
        }
      })) {
    return cancelled;
  }
  if (!ForEachRow(ny - 1, threads, options.cancelled, [&](int j) {
        for (int i = 0; i < nx; ++i) {
          const Node* a = nodes + static_cast<size_t>(j) * nx + i;
          const Node* b = a + nx;
          if (!ok_node(a) || !ok_node(b) || a->hole != b->hole) continue;
          const size_t k = static_cast<size_t>(j) * nx + i;
          v_ok[k] = agrees(a, a, b, b, 0, 0.5, Eigen::Vector2d(i * s, (j + 0.5) * s), &v_err[k],
                           &v_sigma[k]);
        }
      })) {
    return cancelled;
  }
  auto node_sigma = [](const Node& n) {
    return std::sqrt(static_cast<double>(n.cov[0]) + n.cov[3] + n.cov[5]);
  };
  auto sigma_close = [](double p, double q, double step = kSigmaStepPerPixel) {
    return std::abs(p - q) <= step * std::max(p, q);
  };
  // Whether cell (i, j) interpolates from its four nodes: its edges' midpoints, its centre, then
  // every whole pixel.
  auto coarse_cell = [&](size_t i, size_t j, std::vector<double>& sig, double* worst) {
    const bool edges = h_ok[j * cells_x + i] && h_ok[(j + 1) * cells_x + i] && v_ok[j * nx + i] &&
                       v_ok[j * nx + i + 1];
    if (!edges) return false;
    const Node* a = nodes + j * nx + i;
    *worst = std::max({h_err[j * cells_x + i], h_err[(j + 1) * cells_x + i], v_err[j * nx + i],
                       v_err[j * nx + i + 1]});
    double centre_sigma = 0;
    if (!agrees(a, a + 1, a + nx, a + nx + 1, 0.5, 0.5,
                Eigen::Vector2d((i + 0.5) * s, (j + 0.5) * s), worst, &centre_sigma)) {
      return false;
    }
    // Then every whole pixel of the cell: a kerb's step, a minor level or a step's sigma
    // switching on can lie between the five points above, and the table would answer across it
    // (0.7 m off, or a bound a tenth of the exact one, at 0.03-0.2% of a site's pixels). A jump
    // of the position inside a cell shows at the whole pixels beside it, since bilinear blending
    // spreads it over the cell; a jump of the sigma need not (it may lie between two whole
    // pixels that each agree), so neighbouring whole pixels' exact sigmas must also lie within
    // kSigmaStepPerPixel of each other. A smooth sigma changes by a few per cent a pixel (it
    // grows as the range squared); 10% instead of 20% left the worst sigma between whole pixels
    // as it was (37% off on site 3) and cost 6 points of interpolated cells.
    sig.assign(static_cast<size_t>(s + 1) * (s + 1), 0);
    for (int b = 0; b <= s; ++b) {
      for (int c = 0; c <= s; ++c) {
        double& se = sig[static_cast<size_t>(b) * (s + 1) + c];
        const bool edge_b = b == 0 || b == s, edge_c = c == 0 || c == s;
        if (edge_b && edge_c) {
          se = node_sigma(a[(b == s ? nx : 0) + (c == s ? 1 : 0)]);
        } else if (edge_b && 2 * c == s) {  // checked above, as a horizontal edge's midpoint
          se = h_sigma[(j + (b == s ? 1 : 0)) * cells_x + i];
        } else if (edge_c && 2 * b == s) {  // a vertical edge's midpoint
          se = v_sigma[j * nx + i + (c == s ? 1 : 0)];
        } else if (2 * b == s && 2 * c == s) {  // the centre
          se = centre_sigma;
        } else if (!agrees(a, a + 1, a + nx, a + nx + 1, static_cast<double>(c) / s,
                           static_cast<double>(b) / s,
                           Eigen::Vector2d(static_cast<double>(i * s + c),
                                           static_cast<double>(j * s + b)),
                           worst, &se)) {
          return false;
        }
        if (c > 0 && !sigma_close(se, sig[static_cast<size_t>(b) * (s + 1) + c - 1])) return false;
        if (b > 0 && !sigma_close(se, sig[static_cast<size_t>(b - 1) * (s + 1) + c])) return false;
      }
    }
    return true;
  };
  // A cell that does not interpolate gets a fine block when some of its one-pixel sub-cells do:
  // the same checks one level down (four ok nodes with one hole flag, neighbouring corners'
  // sigmas within kFineSigmaStep of each other, its centre and its edges' midpoints within the
  // bound). This answers the far rows and the ground beside a kerb's line from the table too; a
  // sub-cell that a status border or a step crosses still falls back. Appends the block to `out`.
  const int side = s + 1;
  auto fine_block = [&](size_t i, size_t j, std::vector<Node>& fn, std::string* out,
                        int64_t* subcells, double* worst) {
    fn.assign(static_cast<size_t>(side) * side, Node{});
    bool any_ok = false;
    for (int b = 0; b <= s; ++b) {
      for (int c = 0; c <= s; ++c) {
        Node& n = fn[static_cast<size_t>(b) * side + c];
        if ((b == 0 || b == s) && (c == 0 || c == s)) {
          n = nodes[(j + (b == s ? 1 : 0)) * nx + i + (c == s ? 1 : 0)];
        } else {
          n = ToNode(exact.Locate(
              Eigen::Vector2d(static_cast<double>(i * s + c), static_cast<double>(j * s + b))));
        }
        any_ok = any_ok || ok_node(&n);
      }
    }
    if (!any_ok) return false;
    std::string flags(FineBlockBytes(s) - sizeof(Node) * side * side, '\0');
    int64_t count = 0;
    double cell_worst = 0;
    // Whether the sub-cells' horizontal (row b, column c: b * s + c) and vertical (b * side + c)
    // edges' midpoints agree (-1: not yet checked), and their errors.
    struct EdgeCheck {
      int8_t ok = -1;
      double err = 0;
    };
    std::vector<EdgeCheck> h_memo(static_cast<size_t>(side) * s), v_memo(h_memo.size());
    for (int b = 0; b < s; ++b) {
      for (int c = 0; c < s; ++c) {
        const Node* n00 = &fn[static_cast<size_t>(b) * side + c];
        const Node* q[4] = {n00, n00 + 1, n00 + side, n00 + side + 1};
        bool ok = true;
        for (const Node* n : q) ok = ok && ok_node(n) && n->hole == n00->hole;
        if (!ok) continue;
        const double sg[4] = {node_sigma(*q[0]), node_sigma(*q[1]), node_sigma(*q[2]),
                              node_sigma(*q[3])};
        if (!sigma_close(sg[0], sg[1], kFineSigmaStep) ||
            !sigma_close(sg[2], sg[3], kFineSigmaStep) ||
            !sigma_close(sg[0], sg[2], kFineSigmaStep) ||
            !sigma_close(sg[1], sg[3], kFineSigmaStep)) {
          continue;
        }
        // Only the errors of the sub-cells kept count towards the report's worst.
        double sub_worst = 0;
        if (!agrees(q[0], q[1], q[2], q[3], 0.5, 0.5,
                    Eigen::Vector2d(i * s + c + 0.5, j * s + b + 0.5), &sub_worst)) {
          continue;
        }
        // Then its edges' midpoints, each shared with the neighbouring sub-cell.
        auto edge = [&](EdgeCheck& memo, const Node* p0, const Node* p1, double fx, double fy,
                        const Eigen::Vector2d& px) {
          if (memo.ok < 0) memo.ok = agrees(p0, p1, p0, p1, fx, fy, px, &memo.err) ? 1 : 0;
          sub_worst = std::max(sub_worst, memo.err);
          return memo.ok == 1;
        };
        const double u0 = static_cast<double>(i * s + c), v0 = static_cast<double>(j * s + b);
        if (!edge(h_memo[b * s + c], q[0], q[1], 0.5, 0, {u0 + 0.5, v0}) ||
            !edge(h_memo[(b + 1) * s + c], q[2], q[3], 0.5, 0, {u0 + 0.5, v0 + 1}) ||
            !edge(v_memo[b * side + c], q[0], q[2], 0.5, 0, {u0, v0 + 0.5}) ||
            !edge(v_memo[b * side + c + 1], q[1], q[3], 0.5, 0, {u0 + 1, v0 + 0.5})) {
          continue;
        }
        flags[static_cast<size_t>(b) * s + c] = 1;
        cell_worst = std::max(cell_worst, sub_worst);
        ++count;
      }
    }
    if (count == 0) return false;
    out->append(reinterpret_cast<const char*>(fn.data()), sizeof(Node) * fn.size());
    out->append(flags);
    *subcells += count;
    *worst = std::max(*worst, cell_worst);
    return true;
  };
  PixelTableReport rep;
  std::vector<int64_t> row_interpolated(cells_y, 0), row_fine(cells_y, 0), row_subcells(cells_y, 0);
  std::vector<double> row_worst(cells_y, 0);
  std::vector<std::string> row_blocks(cells_y);
  std::vector<uint32_t> cell_flag(cells_x * cells_y, 0);
  if (!ForEachRow(static_cast<int>(cells_y), threads, options.cancelled, [&](int row) {
        const size_t j = static_cast<size_t>(row);
        std::vector<double> sigma_scratch;
        std::vector<Node> fine_scratch;
        for (size_t i = 0; i < cells_x; ++i) {
          double worst = 0;
          if (coarse_cell(i, j, sigma_scratch, &worst)) {
            cell_flag[j * cells_x + i] = 1;
            ++row_interpolated[j];
            row_worst[j] = std::max(row_worst[j], worst);
          } else if (s > 1 && options.fine_blocks &&
                     fine_block(i, j, fine_scratch, &row_blocks[j], &row_subcells[j],
                                &row_worst[j])) {
            // Numbered within the row for now; offset by the rows above below.
            cell_flag[j * cells_x + i] = static_cast<uint32_t>(2 + row_fine[j]++);
          }
        }
      })) {
    return cancelled;
  }
  int64_t fine_blocks = 0, subcells = 0;
  for (size_t j = 0; j < cells_y; ++j) {
    for (size_t i = 0; i < cells_x; ++i) {
      if (cell_flag[j * cells_x + i] >= 2) cell_flag[j * cells_x + i] += fine_blocks;
    }
    fine_blocks += row_fine[j];
    subcells += row_subcells[j];
    rep.interpolated_cells += row_interpolated[j];
    rep.max_checked_error_m = std::max(rep.max_checked_error_m, row_worst[j]);
  }
  if (fine_blocks > std::numeric_limits<uint32_t>::max() - 2) {
    return absl::ResourceExhaustedError("pixel table: too many fine blocks");
  }
  const size_t cell_bytes = (sizeof(uint32_t) * cell_flag.size() + 7) / 8 * 8;
  std::string out;
  out.reserve(kHeaderBytes + sizeof(Node) * node_store.size() + cell_bytes +
              FineBlockBytes(s) * fine_blocks);
  Header h{{'R', 'C', 'P', 'T'},         kFormat,
           static_cast<uint32_t>(width), static_cast<uint32_t>(height),
           static_cast<uint32_t>(s),     static_cast<uint32_t>(nx),
           static_cast<uint32_t>(ny),    static_cast<uint32_t>(fine_blocks)};
  out.assign(kHeaderBytes, '\0');
  std::memcpy(out.data(), &h, sizeof(h));
  out.append(reinterpret_cast<const char*>(node_store.data()), sizeof(Node) * node_store.size());
  out.append(reinterpret_cast<const char*>(cell_flag.data()), sizeof(uint32_t) * cell_flag.size());
  out.resize(kHeaderBytes + sizeof(Node) * node_store.size() + cell_bytes, '\0');
  for (const std::string& b : row_blocks) out.append(b);
  rep.nodes = static_cast<int64_t>(nx) * ny;
  rep.cells = static_cast<int64_t>(cells_x * cells_y);
  rep.fine_blocks = fine_blocks;
  rep.interpolated_subcells = subcells;
  rep.interpolated_area_share =
      (static_cast<double>(rep.interpolated_cells) * s * s + static_cast<double>(subcells)) /
      (static_cast<double>(rep.cells) * s * s);
  rep.bytes = static_cast<int64_t>(out.size());
  rep.build_seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  if (report != nullptr) *report = rep;
  return out;
}

absl::StatusOr<std::unique_ptr<PixelLocator>> CreateTableLocator(
    std::shared_ptr<const void> keepalive, const uint8_t* data, size_t size,
    std::unique_ptr<PixelLocator> exact, int width, int height) {
  auto bad = [](const std::string& why) {
    return absl::InvalidArgumentError(absl::StrCat("pixel table: ", why));
  };
  if (exact == nullptr) return absl::InvalidArgumentError("pixel table: no exact locator");
  if (data == nullptr || size < kHeaderBytes || std::memcmp(data, kMagic, 4) != 0) {
    return bad("not a pixel table");
  }
  if (reinterpret_cast<uintptr_t>(data) % alignof(Node) != 0) return bad("misaligned bytes");
  Header h;
  std::memcpy(&h, data, sizeof(h));
  if (h.format != kFormat && h.format != kFormatCellBytes) {
    return bad(absl::StrCat("unknown format ", h.format));
  }
  if (static_cast<int>(h.width) != width || static_cast<int>(h.height) != height) {
    return bad(absl::StrCat("built for ", h.width, " x ", h.height, ", the camera is ", width,
                            " x ", height));
  }
  if (h.stride < 1 || h.stride > 64 || h.nodes_x != (h.width - 1 + h.stride - 1) / h.stride + 1 ||
      h.nodes_y != (h.height - 1 + h.stride - 1) / h.stride + 1) {
    return bad("node grid does not match the image size and stride");
  }
  const bool wide = h.format == kFormat;
  const size_t nodes = static_cast<size_t>(h.nodes_x) * h.nodes_y;
  const size_t cells = static_cast<size_t>(h.nodes_x - 1) * (h.nodes_y - 1);
  const size_t cell_bytes = wide ? (sizeof(uint32_t) * cells + 7) / 8 * 8 : cells;
  const size_t fine_blocks = wide ? h.fine_blocks : 0;
  const size_t block_bytes = FineBlockBytes(static_cast<int>(h.stride));
  const size_t expected =
      kHeaderBytes + nodes * sizeof(Node) + cell_bytes + fine_blocks * block_bytes;
  if (size != expected) return bad(absl::StrCat(size, " bytes, expected ", expected));
  const Node* n = reinterpret_cast<const Node*>(data + kHeaderBytes);
  const uint8_t* c8 = wide ? nullptr : data + kHeaderBytes + nodes * sizeof(Node);
  const uint32_t* c32 =
      wide ? reinterpret_cast<const uint32_t*>(data + kHeaderBytes + nodes * sizeof(Node))
           : nullptr;
  const uint8_t* fine = data + kHeaderBytes + nodes * sizeof(Node) + cell_bytes;
  // An interpolated cell or sub-cell must rest on four finite ok nodes.
  auto good_node = [](const Node* q) {
    bool finite = q->status == static_cast<uint8_t>(LocateStatus::kOk);
    for (float v : q->p) finite = finite && std::isfinite(v);
    for (float v : q->cov) finite = finite && !std::isnan(v);
    return finite;
  };
  const int side = static_cast<int>(h.stride) + 1;
  std::vector<uint8_t> block_used(fine_blocks, 0);
  for (size_t j = 0; j + 1 < h.nodes_y; ++j) {
    for (size_t i = 0; i + 1 < h.nodes_x; ++i) {
      const size_t k = j * (h.nodes_x - 1) + i;
      const uint32_t flag = wide ? c32[k] : c8[k];
      if (flag == 0) continue;
      if (flag == 1) {
        for (const Node* q : {n + j * h.nodes_x + i, n + j * h.nodes_x + i + 1,
                              n + (j + 1) * h.nodes_x + i, n + (j + 1) * h.nodes_x + i + 1}) {
          if (!good_node(q)) return bad(absl::StrCat("cell ", i, ",", j, ": rests on a bad node"));
        }
        continue;
      }
      if (!wide || flag - 2 >= fine_blocks || block_used[flag - 2]) {
        return bad(absl::StrCat("cell ", i, ",", j, ": bad flag"));
      }
      block_used[flag - 2] = 1;
      const uint8_t* block = fine + (flag - 2) * block_bytes;
      const Node* fn = reinterpret_cast<const Node*>(block);
      const uint8_t* sub = block + sizeof(Node) * side * side;
      for (int b = 0; b + 1 < side; ++b) {
        for (int a = 0; a + 1 < side; ++a) {
          const uint8_t f = sub[b * (side - 1) + a];
          if (f > 1) return bad(absl::StrCat("cell ", i, ",", j, ": bad sub-cell flag"));
          if (!f) continue;
          const Node* q = fn + b * side + a;
          for (const Node* r : {q, q + 1, q + side, q + side + 1}) {
            if (!good_node(r)) {
              return bad(absl::StrCat("cell ", i, ",", j, " sub-cell ", a, ",", b,
                                      ": rests on a bad node"));
            }
          }
        }
      }
    }
  }
  if (std::count(block_used.begin(), block_used.end(), 1) != static_cast<ptrdiff_t>(fine_blocks)) {
    return bad("a fine block no cell names");
  }
  return std::unique_ptr<PixelLocator>(
      new TableLocator(std::move(keepalive), h, n, c8, c32, fine, fine_blocks, std::move(exact)));
}

}  // namespace roadcalib
