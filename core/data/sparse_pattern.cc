#include "core/data/sparse_pattern.h"

#include <cmath>
#include <random>
#include <set>

#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"

namespace depth {

absl::StatusOr<SparsePattern> SparsePattern::Parse(const std::string& text) {
  SparsePattern p;
  int n = 0;
  if (text == "full") {
    p.kind = Kind::kFull;
    p.count = 0;
    return p;
  }
  if (text == "mix") {
    p.kind = Kind::kMix;
    p.count = 0;
    return p;
  }
  if (absl::StartsWith(text, "rand") && absl::SimpleAtoi(text.substr(4), &n) && n > 0) {
    p.kind = Kind::kRandom;
    p.count = n;
    return p;
  }
  if (absl::StartsWith(text, "lines") && absl::SimpleAtoi(text.substr(5), &n) && n > 0) {
    if (kLidarRings % n != 0) {
      return absl::InvalidArgumentError(absl::StrCat("sparse pattern '", text, "': lines must divide 64"));
    }
    p.kind = Kind::kLines;
    p.count = n;
    return p;
  }
  return absl::InvalidArgumentError(
      absl::StrCat("unknown sparse pattern '", text, "' (expected randN, linesL with L dividing 64, full or mix)"));
}

std::string SparsePattern::ToString() const {
  switch (kind) {
    case Kind::kRandom:
      return absl::StrCat("rand", count);
    case Kind::kLines:
      return absl::StrCat("lines", count);
    case Kind::kFull:
      return "full";
    case Kind::kMix:
      return "mix";
  }
  return "?";
}

absl::StatusOr<cv::Mat> MakeSparseDepth(const Frame& frame, const SparsePattern& pattern, uint64_t seed) {
  const int w = frame.rgb.cols, h = frame.rgb.rows;
  switch (pattern.kind) {
    case SparsePattern::Kind::kMix: {
      std::mt19937_64 rng(seed ^ 0x9e3779b97f4a7c15ull);
      SparsePattern drawn;
      if (std::uniform_int_distribution<int>(0, 1)(rng) == 0 && !frame.lidar.empty()) {
        static constexpr int kLines[] = {4, 8, 16, 32, 64};
        drawn.kind = SparsePattern::Kind::kLines;
        drawn.count = kLines[std::uniform_int_distribution<int>(0, 4)(rng)];
      } else {
        drawn.kind = SparsePattern::Kind::kRandom;
        drawn.count = static_cast<int>(
            std::lround(std::exp(std::uniform_real_distribution<double>(std::log(100.0), std::log(2000.0))(rng))));
      }
      return MakeSparseDepth(frame, drawn, seed);
    }
    case SparsePattern::Kind::kFull:
      if (frame.depth.empty()) return absl::FailedPreconditionError(absl::StrCat(frame.id, ": no ground truth"));
      return frame.depth.clone();
    case SparsePattern::Kind::kRandom: {
      if (frame.depth.empty()) return absl::FailedPreconditionError(absl::StrCat(frame.id, ": no ground truth"));
      std::vector<int> valid;
      const float* d = frame.depth.ptr<float>();
      for (int i = 0; i < w * h; ++i) {
        if (d[i] > 0) valid.push_back(i);
      }
      std::mt19937_64 rng(seed);
      const size_t n = std::min<size_t>(static_cast<size_t>(pattern.count), valid.size());
      for (size_t i = 0; i < n; ++i) {  // partial Fisher-Yates: the first n are a uniform sample
        std::uniform_int_distribution<size_t> pick(i, valid.size() - 1);
        std::swap(valid[i], valid[pick(rng)]);
      }
      cv::Mat sparse(h, w, CV_32FC1, cv::Scalar(0));
      float* s = sparse.ptr<float>();
      for (size_t i = 0; i < n; ++i) s[valid[i]] = d[valid[i]];
      return sparse;
    }
    case SparsePattern::Kind::kLines: {
      if (frame.lidar.empty()) return absl::FailedPreconditionError(absl::StrCat(frame.id, ": no LiDAR points"));
      const int stride = kLidarRings / pattern.count;
      std::vector<ProjectedPoint> kept;
      kept.reserve(frame.lidar.size() / static_cast<size_t>(stride));
      for (const ProjectedPoint& p : frame.lidar) {
        if (p.ring < 0) return absl::FailedPreconditionError(absl::StrCat(frame.id, ": LiDAR points carry no ring"));
        if (p.ring % stride == 0) kept.push_back(p);
      }
      return RasterizePoints(kept, frame.camera, w, h);
    }
  }
  return absl::InternalError("unreachable");
}

int CountRings(const std::vector<ProjectedPoint>& points) {
  std::set<int> rings;
  for (const ProjectedPoint& p : points) rings.insert(p.ring);
  return static_cast<int>(rings.size());
}

}  // namespace depth
