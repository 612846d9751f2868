#pragma once
// Regression trees and random forests from 2-D inputs to 3-D outputs: the paper's learners for
// pixel (u, v) -> LiDAR point (x, y, z).
//
// CART as scikit-learn's DecisionTreeRegressor / RandomForestRegressor build it: one multi-output
// tree per estimator, splits chosen to minimise the summed squared error of the three outputs,
// thresholds halfway between neighbouring distinct input values (x <= threshold goes left), leaves
// hold the mean output. A forest bags trees on bootstrap samples (each tree its own seed) and
// averages their leaves. Training is presorted (O(n) per tree level), so a forest over a few
// hundred thousand pixels trains in seconds. Models serialise to a compact little-endian binary
// blob (8 bytes a node, 12 a leaf) that Predict can also read in place. Units are the caller's.
#include <Eigen/Core>
#include <cstdint>
#include <functional>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace roadcalib {

struct ForestOptions {
  int trees = 10;            // 1 with bootstrap = false is a single decision tree
  bool bootstrap = true;     // sample n of n with replacement for each tree
  int max_depth = 40;        // root at depth 0
  int min_samples_leaf = 1;  // counted with bootstrap multiplicity, as scikit-learn does
  uint64_t seed = 1;
  std::function<bool()> cancelled;  // polled before each tree: true -> CANCELLED
};
absl::Status ValidateForestOptions(const ForestOptions& options);

class RegressionForest {
 public:
  RegressionForest() = default;

  // x and y of equal, non-zero size, all finite.
  static absl::StatusOr<RegressionForest> Train(const std::vector<Eigen::Vector2f>& x,
                                                const std::vector<Eigen::Vector3f>& y,
                                                const ForestOptions& options);
  // The bytes of Serialize(); DATA_LOSS-style INVALID_ARGUMENT naming the problem when malformed.
  static absl::StatusOr<RegressionForest> Deserialize(std::string_view bytes);

  std::string Serialize() const;
  Eigen::Vector3f Predict(const Eigen::Vector2f& x) const;

  int num_trees() const { return static_cast<int>(roots_.size()); }
  int64_t num_nodes() const { return static_cast<int64_t>(nodes_.size()); }
  int64_t num_leaves() const { return static_cast<int64_t>(leaves_.size()); }

  // Internal nodes: threshold and (right child index | feature bit); the left child follows its
  // parent. Leaves: kLeafBit | index into leaves_.
  struct Node {
    float threshold = 0;
    uint32_t payload = 0;
  };
  static constexpr uint32_t kLeafBit = 0x80000000u;
  static constexpr uint32_t kFeatureBit = 0x40000000u;
  static constexpr uint32_t kIndexMask = 0x3fffffffu;

 private:
  std::vector<uint32_t> roots_;
  std::vector<Node> nodes_;
  std::vector<Eigen::Vector3f> leaves_;
};

}  // namespace roadcalib
