#include "core/forest.h"

#include <gtest/gtest.h>

#include <cmath>
#include <random>

namespace roadcalib {
namespace {

ForestOptions TreeOptions() {
  ForestOptions o;
  o.trees = 1;
  o.bootstrap = false;
  return o;
}

TEST(ForestTest, TreeRecoversAPiecewiseConstantFunctionExactly) {
  // Truth: a 4 x 3 checkerboard of distinct values over [0, 400) x [0, 300).
  auto truth = [](float u, float v) {
    const int cu = static_cast<int>(u / 100), cv = static_cast<int>(v / 100);
    return Eigen::Vector3f(cu, cv, 10.0f * cu + cv);
  };
  std::vector<Eigen::Vector2f> x;
  std::vector<Eigen::Vector3f> y;
  std::mt19937 rng(3);
  std::uniform_real_distribution<float> u(0, 400), v(0, 300);
  for (int i = 0; i < 3000; ++i) {
    x.emplace_back(u(rng), v(rng));
    y.push_back(truth(x.back().x(), x.back().y()));
  }
  absl::StatusOr<RegressionForest> tree = RegressionForest::Train(x, y, TreeOptions());
  ASSERT_TRUE(tree.ok()) << tree.status();
  EXPECT_EQ(tree->num_leaves(), 12);  // one per cell: no split inside a constant cell pays
  for (int i = 0; i < 500; ++i) {
    const Eigen::Vector2f q(u(rng), v(rng));
    // Away from the borders, where a split between two samples may fall either side.
    if (std::fmod(q.x(), 100.0f) < 3 || std::fmod(q.x(), 100.0f) > 97 ||
        std::fmod(q.y(), 100.0f) < 3 || std::fmod(q.y(), 100.0f) > 97) {
      continue;
    }
    EXPECT_EQ(tree->Predict(q), truth(q.x(), q.y())) << q.transpose();
  }
}

TEST(ForestTest, RootSplitMatchesAnExhaustiveSearch) {
  // Second implementation: try every threshold of both features, keep the least summed SSE.
  std::mt19937 rng(5);
  std::normal_distribution<float> g(0, 1);
  std::vector<Eigen::Vector2f> x;
  std::vector<Eigen::Vector3f> y;
  for (int i = 0; i < 200; ++i) {
    x.emplace_back(g(rng) * 10, g(rng) * 10);
    y.emplace_back(x.back().x() > 3 ? 5 + g(rng) : g(rng), 0.3f * x.back().y() + g(rng), g(rng));
  }
  auto sse = [&](int f, float t, bool left) {
    Eigen::Vector3d s = Eigen::Vector3d::Zero();
    double q = 0, n = 0;
    for (size_t i = 0; i < x.size(); ++i) {
      if ((x[i][f] <= t) != left) continue;
      s += y[i].cast<double>();
      q += y[i].cast<double>().squaredNorm();
      ++n;
    }
    return n == 0 ? 0.0 : q - s.squaredNorm() / n;
  };
  double best = 1e300;
  Eigen::Vector2f best_split = Eigen::Vector2f::Zero();
  for (int f = 0; f < 2; ++f) {
    for (const Eigen::Vector2f& p : x) {
      const double c = sse(f, p[f], true) + sse(f, p[f], false);
      if (c < best) {
        best = c;
        best_split = Eigen::Vector2f(f, p[f]);
      }
    }
  }
  ForestOptions o = TreeOptions();
  o.max_depth = 1;
  absl::StatusOr<RegressionForest> stump = RegressionForest::Train(x, y, o);
  ASSERT_TRUE(stump.ok());
  ASSERT_EQ(stump->num_leaves(), 2);
  // Every training point falls on the same side as under the exhaustive split.
  const int f = static_cast<int>(best_split.x());
  Eigen::Vector3d left_mean = Eigen::Vector3d::Zero();
  int nl = 0;
  for (const auto& p : x) {
    if (p[f] <= best_split.y()) {
      ++nl;
    }
  }
  for (size_t i = 0; i < x.size(); ++i) {
    if (x[i][f] <= best_split.y()) left_mean += y[i].cast<double>() / nl;
  }
  for (size_t i = 0; i < x.size(); ++i) {
    if (x[i][f] <= best_split.y()) {
      EXPECT_NEAR((stump->Predict(x[i]).cast<double>() - left_mean).norm(), 0, 1e-4);
    }
  }
}

TEST(ForestTest, ForestApproximatesASmoothMappingAndBeatsOneTreeOnHeldOutPoints) {
  // A pinhole-like ground mapping: depth grows as 1 / (v - horizon), as on a road image.
  auto truth = [](float u, float v) {
    const float depth = 7.0f * 1000.0f / (v - 400.0f);
    return Eigen::Vector3f(depth, (u - 960.0f) * depth / 1000.0f, -7.0f);
  };
  std::mt19937 rng(9);
  std::uniform_real_distribution<float> u(0, 1920), v(500, 1080);
  std::vector<Eigen::Vector2f> x, xq;
  std::vector<Eigen::Vector3f> y;
  for (int i = 0; i < 100000; ++i) {
    x.emplace_back(u(rng), v(rng));
    y.push_back(truth(x.back().x(), x.back().y()));
  }
  for (int i = 0; i < 2000; ++i) xq.emplace_back(u(rng), v(rng));
  ForestOptions rf;
  rf.trees = 10;
  absl::StatusOr<RegressionForest> forest = RegressionForest::Train(x, y, rf);
  absl::StatusOr<RegressionForest> tree = RegressionForest::Train(x, y, TreeOptions());
  ASSERT_TRUE(forest.ok() && tree.ok());
  double forest_err = 0, tree_err = 0;
  for (const Eigen::Vector2f& q : xq) {
    forest_err += (forest->Predict(q) - truth(q.x(), q.y())).norm() / xq.size();
    tree_err += (tree->Predict(q) - truth(q.x(), q.y())).norm() / xq.size();
  }
  // 100k samples over 1.1 M pixels: neighbours ~3 px apart; at v = 500 one pixel is 0.7 m deep.
  EXPECT_LT(forest_err, 0.15);
  EXPECT_LT(forest_err, tree_err);
  RecordProperty("forest_mean_error_m", testing::PrintToString(forest_err));
  RecordProperty("tree_mean_error_m", testing::PrintToString(tree_err));
  RecordProperty("forest_nodes", testing::PrintToString(forest->num_nodes()));
}

TEST(ForestTest, SameSeedSameForestAndMinLeafIsHonoured) {
  std::vector<Eigen::Vector2f> x;
  std::vector<Eigen::Vector3f> y;
  for (int i = 0; i < 1000; ++i) {
    x.emplace_back(i % 37, i / 37);
    y.emplace_back(std::sin(i * 0.1f), i * 0.01f, 0);
  }
  ForestOptions o;
  o.trees = 3;
  o.min_samples_leaf = 5;
  absl::StatusOr<RegressionForest> a = RegressionForest::Train(x, y, o);
  absl::StatusOr<RegressionForest> b = RegressionForest::Train(x, y, o);
  o.seed = 2;
  absl::StatusOr<RegressionForest> c = RegressionForest::Train(x, y, o);
  ASSERT_TRUE(a.ok() && b.ok() && c.ok());
  EXPECT_EQ(a->Serialize(), b->Serialize());
  EXPECT_NE(a->Serialize(), c->Serialize());
  // Each leaf holds >= 5 bootstrap draws, so a tree has at most 1000 / 5 leaves.
  EXPECT_LE(a->num_leaves(), 3 * 1000 / 5);
}

TEST(ForestTest, SerialisationRoundTripsAndRejectsDamage) {
  std::vector<Eigen::Vector2f> x;
  std::vector<Eigen::Vector3f> y;
  for (int i = 0; i < 500; ++i) {
    x.emplace_back(i * 0.7f, (i * 37) % 101);
    y.emplace_back(i, -i, i * 0.5f);
  }
  ForestOptions o;
  o.trees = 4;
  absl::StatusOr<RegressionForest> f = RegressionForest::Train(x, y, o);
  ASSERT_TRUE(f.ok());
  const std::string blob = f->Serialize();
  EXPECT_EQ(blob.size(), 28 + 4 * 4 + f->num_nodes() * 8 + f->num_leaves() * 12);
  absl::StatusOr<RegressionForest> g = RegressionForest::Deserialize(blob);
  ASSERT_TRUE(g.ok()) << g.status();
  for (const Eigen::Vector2f& p : x) EXPECT_EQ(f->Predict(p), g->Predict(p));

  EXPECT_FALSE(RegressionForest::Deserialize("").ok());
  EXPECT_FALSE(RegressionForest::Deserialize(blob.substr(0, blob.size() - 1)).ok());
  std::string bad_magic = blob;
  bad_magic[0] = 'X';
  EXPECT_FALSE(RegressionForest::Deserialize(bad_magic).ok());
  // A split pointing backwards (a loop) or past the end is refused, not walked.
  const size_t first_node = 28 + 4 * 4;
  std::string loop = blob;
  const uint32_t zero = 0;
  std::memcpy(&loop[first_node + 4], &zero, 4);
  absl::StatusOr<RegressionForest> l = RegressionForest::Deserialize(loop);
  EXPECT_FALSE(l.ok());
  EXPECT_NE(l.status().message().find("node 0"), std::string::npos) << l.status();
  // Random damage anywhere: an error or a model whose walks all end (never a crash or a hang).
  std::mt19937 rng(1);
  for (int k = 0; k < 2000; ++k) {
    std::string d = blob;
    d[rng() % d.size()] ^= static_cast<char>(1 + rng() % 255);
    absl::StatusOr<RegressionForest> m = RegressionForest::Deserialize(d);
    if (m.ok()) (void)m->Predict(x[k % x.size()]);
  }
}

TEST(ForestTest, BadInputsAndOptionsAreRefused) {
  std::vector<Eigen::Vector2f> x = {{0, 0}, {1, 1}};
  std::vector<Eigen::Vector3f> y = {{0, 0, 0}};
  EXPECT_EQ(RegressionForest::Train(x, y, ForestOptions()).status().code(),
            absl::StatusCode::kInvalidArgument);
  y.emplace_back(std::nanf(""), 0, 0);
  absl::StatusOr<RegressionForest> nan = RegressionForest::Train(x, y, ForestOptions());
  EXPECT_EQ(nan.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(nan.status().message().find("[1]"), std::string::npos);
  ForestOptions stop;
  stop.cancelled = [] { return true; };
  x.push_back({2, 2});
  y.push_back({0, 0, 0});
  y.back() = Eigen::Vector3f(1, 2, 3);
  EXPECT_EQ(RegressionForest::Train(
                x, std::vector<Eigen::Vector3f>(x.size(), Eigen::Vector3f::Zero()), stop)
                .status()
                .code(),
            absl::StatusCode::kCancelled);
  ForestOptions o;
  o.min_samples_leaf = 0;
  EXPECT_FALSE(ValidateForestOptions(o).ok());
  o = ForestOptions();
  o.max_depth = 0;
  EXPECT_FALSE(ValidateForestOptions(o).ok());
  o = ForestOptions();
  o.trees = 0;
  EXPECT_FALSE(ValidateForestOptions(o).ok());
}

}  // namespace
}  // namespace roadcalib
