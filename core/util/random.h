// Portable seeded random numbers: identical sequences on every platform and standard library (the
// std distributions are implementation-defined), so generated data and sample plans are reproducible.
#pragma once

#include <cstdint>

namespace depth {

// splitmix64.
struct SplitMix64 {
  uint64_t state;
  uint64_t Next();
  double Uniform(double lo = 0, double hi = 1);  // [lo, hi)
  uint64_t Below(uint64_t n);                    // [0, n)
  bool Chance(double p) { return Uniform() < p; }
};

// A seed derived from a base seed and labels (epoch, sequence, ...), for independent streams.
uint64_t MixSeed(uint64_t seed, uint64_t a, uint64_t b = 0, uint64_t c = 0);

}  // namespace depth
