#include "core/forest.h"

#include <algorithm>
#include <bit>
#include <cmath>
#include <cstring>
#include <numeric>
#include <random>

#include "absl/strings/str_cat.h"

namespace roadcalib {
namespace {

static_assert(std::endian::native == std::endian::little, "the model blob is little-endian");
constexpr char kMagic[4] = {'R', 'C', 'R', 'F'};
constexpr uint32_t kFormatVersion = 1;
constexpr int kMaxDepthLimit = 64;

using Node = RegressionForest::Node;

class TreeBuilder {
 public:
  TreeBuilder(const std::vector<Eigen::Vector2f>& x, const std::vector<Eigen::Vector3f>& y,
              const std::vector<uint32_t>& weight,
              const std::array<std::vector<uint32_t>, 2>& sorted, const ForestOptions& options,
              std::vector<Node>* nodes, std::vector<Eigen::Vector3f>* leaves)
      : x_(x), y_(y), w_(weight), options_(options), nodes_(nodes), leaves_(leaves) {
    for (int f = 0; f < 2; ++f) {
      order_[f].reserve(sorted[f].size());
      for (uint32_t id : sorted[f]) {
        if (w_[id] > 0) order_[f].push_back(id);
      }
    }
    goes_left_.assign(x.size(), 0);
    tmp_.resize(order_[0].size());
  }

  void Build() { Grow(0, order_[0].size(), 0); }

 private:
  void Leaf(const Eigen::Vector3d& sum, double weight) {
    nodes_->push_back({0.0f, RegressionForest::kLeafBit | static_cast<uint32_t>(leaves_->size())});
    leaves_->push_back((sum / weight).cast<float>());
  }

  void Grow(size_t begin, size_t end, int depth) {
    Eigen::Vector3d sum = Eigen::Vector3d::Zero();
    double weight = 0, sum_sq = 0;
    for (size_t k = begin; k < end; ++k) {
      const uint32_t id = order_[0][k];
      const double w = w_[id];
      const Eigen::Vector3d v = y_[id].cast<double>();
      sum += w * v;
      sum_sq += w * v.squaredNorm();
      weight += w;
    }
    const double sse = sum_sq - sum.squaredNorm() / weight;
    const double min_leaf = options_.min_samples_leaf;
    if (depth >= options_.max_depth || weight < 2 * min_leaf || sse <= 1e-12 * weight) {
      Leaf(sum, weight);
      return;
    }
    // Best split: maximise |S_l|^2 / W_l + |S_r|^2 / W_r (equivalently minimise the children's
    // SSE).
    const double parent_score = sum.squaredNorm() / weight;
    double best_score = parent_score * (1 + 1e-12);
    int best_feature = -1;
    size_t best_count = 0;
    float best_threshold = 0;
    for (int f = 0; f < 2; ++f) {
      const std::vector<uint32_t>& ord = order_[f];
      Eigen::Vector3d left = Eigen::Vector3d::Zero();
      double wl = 0;
      for (size_t k = begin; k + 1 < end; ++k) {
        const uint32_t id = ord[k];
        left += w_[id] * y_[id].cast<double>();
        wl += w_[id];
        const float a = x_[id][f], b = x_[ord[k + 1]][f];
        if (!(a < b) || wl < min_leaf || weight - wl < min_leaf) continue;
        const double score = left.squaredNorm() / wl + (sum - left).squaredNorm() / (weight - wl);
        if (score > best_score) {
          best_score = score;
          best_feature = f;
          best_count = k + 1 - begin;
          float t = a + (b - a) / 2;
          if (!(t < b)) t = a;  // float rounding: keep a on the left and b on the right
          best_threshold = t;
        }
      }
    }
    if (best_feature < 0) {
      Leaf(sum, weight);
      return;
    }
    // The split feature's order is already partitioned; partition the other one stably.
    const std::vector<uint32_t>& split_ord = order_[best_feature];
    for (size_t k = begin; k < end; ++k) goes_left_[split_ord[k]] = k < begin + best_count;
    std::vector<uint32_t>& other = order_[1 - best_feature];
    size_t l = begin, r = 0;
    for (size_t k = begin; k < end; ++k) {
      const uint32_t id = other[k];
      if (goes_left_[id]) {
        other[l++] = id;
      } else {
        tmp_[r++] = id;
      }
    }
    std::copy(tmp_.begin(), tmp_.begin() + r, other.begin() + l);

    const size_t self = nodes_->size();
    nodes_->push_back({best_threshold, 0});
    Grow(begin, begin + best_count, depth + 1);
    (*nodes_)[self].payload = static_cast<uint32_t>(nodes_->size()) |
                              (best_feature == 1 ? RegressionForest::kFeatureBit : 0u);
    Grow(begin + best_count, end, depth + 1);
  }

  const std::vector<Eigen::Vector2f>& x_;
  const std::vector<Eigen::Vector3f>& y_;
  const std::vector<uint32_t>& w_;
  const ForestOptions& options_;
  std::vector<Node>* nodes_;
  std::vector<Eigen::Vector3f>* leaves_;
  std::array<std::vector<uint32_t>, 2> order_;
  std::vector<uint8_t> goes_left_;
  std::vector<uint32_t> tmp_;
};

template <typename T>
void Put(std::string* out, const T& v) {
  out->append(reinterpret_cast<const char*>(&v), sizeof(T));
}

template <typename T>
bool Get(std::string_view* in, T* v) {
  if (in->size() < sizeof(T)) return false;
  std::memcpy(v, in->data(), sizeof(T));
  in->remove_prefix(sizeof(T));
  return true;
}

}  // namespace

absl::Status ValidateForestOptions(const ForestOptions& o) {
  if (o.trees < 1 || o.trees > 1000) {
    return absl::InvalidArgumentError(absl::StrCat("trees: must be in [1, 1000], got ", o.trees));
  }
  if (o.max_depth < 1 || o.max_depth > kMaxDepthLimit) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_depth: must be in [1, ", kMaxDepthLimit, "], got ", o.max_depth));
  }
  if (o.min_samples_leaf < 1) {
    return absl::InvalidArgumentError(
        absl::StrCat("min_samples_leaf: must be >= 1, got ", o.min_samples_leaf));
  }
  return absl::OkStatus();
}

absl::StatusOr<RegressionForest> RegressionForest::Train(const std::vector<Eigen::Vector2f>& x,
                                                         const std::vector<Eigen::Vector3f>& y,
                                                         const ForestOptions& options) {
  if (absl::Status s = ValidateForestOptions(options); !s.ok()) return s;
  if (x.empty() || x.size() != y.size()) {
    return absl::InvalidArgumentError(absl::StrCat("training data: ", x.size(), " inputs and ",
                                                   y.size(), " outputs; need equal, non-zero"));
  }
  if (x.size() > kIndexMask / 2) {
    return absl::InvalidArgumentError(
        absl::StrCat("training data: ", x.size(), " samples, more than the model can index"));
  }
  for (size_t i = 0; i < x.size(); ++i) {
    if (!x[i].allFinite() || !y[i].allFinite()) {
      return absl::InvalidArgumentError(absl::StrCat("training data[", i, "]: not finite"));
    }
  }
  const uint32_t n = static_cast<uint32_t>(x.size());
  std::array<std::vector<uint32_t>, 2> sorted;
  for (int f = 0; f < 2; ++f) {
    sorted[f].resize(n);
    std::iota(sorted[f].begin(), sorted[f].end(), 0u);
    std::stable_sort(sorted[f].begin(), sorted[f].end(),
                     [&](uint32_t a, uint32_t b) { return x[a][f] < x[b][f]; });
  }
  RegressionForest forest;
  std::vector<uint32_t> weight(n);
  for (int t = 0; t < options.trees; ++t) {
    if (options.cancelled && options.cancelled()) {
      return absl::CancelledError("training cancelled");
    }
    if (options.bootstrap) {
      std::fill(weight.begin(), weight.end(), 0u);
      std::mt19937_64 rng(options.seed + 0x9e3779b97f4a7c15ull * static_cast<uint64_t>(t + 1));
      std::uniform_int_distribution<uint32_t> pick(0, n - 1);
      for (uint32_t k = 0; k < n; ++k) ++weight[pick(rng)];
    } else {
      std::fill(weight.begin(), weight.end(), 1u);
    }
    forest.roots_.push_back(static_cast<uint32_t>(forest.nodes_.size()));
    TreeBuilder(x, y, weight, sorted, options, &forest.nodes_, &forest.leaves_).Build();
    if (forest.nodes_.size() > kIndexMask || forest.leaves_.size() > kIndexMask) {
      return absl::ResourceExhaustedError("forest: too many nodes; raise min_samples_leaf");
    }
  }
  return forest;
}

Eigen::Vector3f RegressionForest::Predict(const Eigen::Vector2f& x) const {
  Eigen::Vector3f sum = Eigen::Vector3f::Zero();
  for (uint32_t root : roots_) {
    uint32_t i = root;
    while (!(nodes_[i].payload & kLeafBit)) {
      const Node& node = nodes_[i];
      const float v = (node.payload & kFeatureBit) ? x.y() : x.x();
      i = v <= node.threshold ? i + 1 : (node.payload & kIndexMask);
    }
    sum += leaves_[nodes_[i].payload & kIndexMask];
  }
  return sum / static_cast<float>(roots_.size());
}

std::string RegressionForest::Serialize() const {
  std::string out;
  out.reserve(32 + roots_.size() * 4 + nodes_.size() * 8 + leaves_.size() * 12);
  out.append(kMagic, 4);
  Put(&out, kFormatVersion);
  Put(&out, static_cast<uint32_t>(roots_.size()));
  Put(&out, static_cast<uint64_t>(nodes_.size()));
  Put(&out, static_cast<uint64_t>(leaves_.size()));
  for (uint32_t r : roots_) Put(&out, r);
  for (const Node& n : nodes_) {
    Put(&out, n.threshold);
    Put(&out, n.payload);
  }
  for (const Eigen::Vector3f& v : leaves_) {
    for (int a = 0; a < 3; ++a) Put(&out, v[a]);
  }
  return out;
}

absl::StatusOr<RegressionForest> RegressionForest::Deserialize(std::string_view in) {
  auto bad = [](const std::string& why) {
    return absl::InvalidArgumentError(absl::StrCat("forest model: ", why));
  };
  if (in.size() < 4 || std::memcmp(in.data(), kMagic, 4) != 0) return bad("not a forest model");
  in.remove_prefix(4);
  uint32_t version = 0, trees = 0;
  uint64_t nodes = 0, leaves = 0;
  if (!Get(&in, &version) || !Get(&in, &trees) || !Get(&in, &nodes) || !Get(&in, &leaves)) {
    return bad("truncated header");
  }
  if (version != kFormatVersion) return bad(absl::StrCat("unknown format version ", version));
  if (trees == 0 || nodes == 0 || leaves == 0 || nodes > kIndexMask || leaves > kIndexMask ||
      in.size() != trees * 4ull + nodes * 8ull + leaves * 12ull) {
    return bad("sizes do not match the header");
  }
  RegressionForest f;
  f.roots_.resize(trees);
  f.nodes_.resize(nodes);
  f.leaves_.resize(leaves);
  for (uint32_t& r : f.roots_) Get(&in, &r);
  for (Node& n : f.nodes_) {
    Get(&in, &n.threshold);
    Get(&in, &n.payload);
  }
  for (Eigen::Vector3f& v : f.leaves_) {
    for (int a = 0; a < 3; ++a) Get(&in, &v[a]);
  }
  // Every walk must end in a leaf: children lie after their parent and inside the array.
  for (uint32_t r : f.roots_) {
    if (r >= nodes) return bad("tree root out of range");
  }
  for (uint64_t i = 0; i < nodes; ++i) {
    const Node& n = f.nodes_[i];
    if (n.payload & kLeafBit) {
      if ((n.payload & ~kLeafBit) >= leaves) return bad(absl::StrCat("node ", i, ": bad leaf"));
      continue;
    }
    const uint64_t right = n.payload & kIndexMask;
    if (!std::isfinite(n.threshold) || i + 1 >= nodes || right <= i + 1 || right >= nodes) {
      return bad(absl::StrCat("node ", i, ": bad split"));
    }
  }
  for (uint64_t i = 0; i < leaves; ++i) {
    if (!f.leaves_[i].allFinite()) return bad(absl::StrCat("leaf ", i, ": not finite"));
  }
  return f;
}

}  // namespace roadcalib
