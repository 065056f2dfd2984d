#include "core/util/random.h"

namespace depth {

uint64_t SplitMix64::Next() {
  uint64_t z = (state += 0x9E3779B97F4A7C15ull);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

double SplitMix64::Uniform(double lo, double hi) {
  return lo + (hi - lo) * static_cast<double>(Next() >> 11) * 0x1.0p-53;
}

uint64_t SplitMix64::Below(uint64_t n) { return n == 0 ? 0 : Next() % n; }

uint64_t MixSeed(uint64_t seed, uint64_t a, uint64_t b, uint64_t c) {
  SplitMix64 g{seed};
  uint64_t h = g.Next() ^ (a * 0xD6E8FEB86659FD93ull);
  g.state = h;
  h = g.Next() ^ (b * 0xA0761D6478BD642Full);
  g.state = h;
  h = g.Next() ^ (c * 0xE7037ED1A0B428DBull);
  g.state = h;
  return g.Next();
}

}  // namespace depth
