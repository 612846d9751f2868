#pragma once
// A digest of a step's result, for the tests that pin each step's algorithm version
// (kRoadFitAlgorithm, kExtrinsicsAlgorithm, ...): a change that moves the result for the same
// inputs and options changes the digest, and the test asks for the version to be bumped.
//
// Values are rounded to a stated unit (a millimetre, a microradian) before they are mixed, so
// that last-bit differences do not count; a value within a hair of a half unit may still round
// the other way on another compiler or CPU. FNV-1a, 64 bits, little-endian: the same hash of the
// same rounded values on every platform. Header-only; no dependencies.
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <limits>
#include <string>

namespace roadcalib {

class ResultDigest {
 public:
  void Add(int64_t v) {
    for (int i = 0; i < 8; ++i) {
      hash_ =
          (hash_ ^ static_cast<uint8_t>(static_cast<uint64_t>(v) >> (8 * i))) * 1099511628211ull;
    }
  }
  // `v` in multiples of `unit` (> 0), rounded; a non-finite value as a marker of its own.
  void Add(double v, double unit) {
    Add(std::isfinite(v) ? std::llround(v / unit) : std::numeric_limits<int64_t>::min());
  }
  std::string Hex() const {
    char hex[17];
    std::snprintf(hex, sizeof(hex), "%016llx", static_cast<unsigned long long>(hash_));
    return hex;
  }

 private:
  uint64_t hash_ = 1469598103934665603ull;
};

}  // namespace roadcalib
