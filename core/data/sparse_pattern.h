// The sparse-depth inputs of the completion setting (paper Sec. III-C): N random ground-truth pixels,
// L of the 64 LiDAR scan lines, or the full ground-truth map.
#pragma once

#include <opencv2/core.hpp>

#include <cstdint>
#include <string>

#include "absl/status/statusor.h"
#include "core/data/frame.h"

namespace depth {

struct SparsePattern {
  // kMix (training): each sample draws its own pattern, half the time randN with N log-uniform in
  // [100, 2000], otherwise linesL with L one of 4, 8, 16, 32, 64 (randN where a frame has no LiDAR).
  enum class Kind { kRandom, kLines, kFull, kMix };
  Kind kind = Kind::kRandom;
  int count = 500;  // pixels for kRandom, scan lines for kLines (a divisor of 64)

  // "rand500", "lines8", "lines64", "full", "mix".
  static absl::StatusOr<SparsePattern> Parse(const std::string& text);
  std::string ToString() const;
};

constexpr int kLidarRings = 64;

// The sparse depth map (CV_32FC1 metres, 0 = missing) at the frame's resolution. kRandom draws from
// the frame's ground truth with `seed`; kLines keeps the LiDAR points of every (64 / L)-th ring and
// rasterises them (nearest wins); kFull is the ground truth itself.
absl::StatusOr<cv::Mat> MakeSparseDepth(const Frame& frame, const SparsePattern& pattern, uint64_t seed);

// Number of distinct rings among the points that fall inside the frame.
int CountRings(const std::vector<ProjectedPoint>& points);

}  // namespace depth
