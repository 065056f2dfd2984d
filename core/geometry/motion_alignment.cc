#include "core/geometry/motion_alignment.h"

#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace depth {
namespace {

cv::Size AlignmentSize(double aspect, const MotionAlignmentOptions& o) {
  const int w = std::max(16, o.width);
  return {w, std::max(8, static_cast<int>(std::lround(w * aspect)))};
}

// A motion the search scores, and its score.
struct Candidate {
  double forward, yaw;
};
struct Score {
  double cost, still_on_inside;
};

// Grey float at `size`; an image already so is used as it is.
cv::Mat Gray(const cv::Mat& image, cv::Size size) {
  if (image.type() == CV_32FC1 && image.size() == size) return image;
  cv::Mat f, g, out;
  image.convertTo(f, CV_32F, image.depth() == CV_8U ? 1.0 / 255 : 1.0);
  if (f.channels() == 3) {
    cv::cvtColor(f, g, cv::COLOR_BGR2GRAY);
  } else {
    g = f;
  }
  cv::resize(g, out, size, 0, 0, cv::INTER_AREA);
  return out;
}

// Monodepth2's photometric error, 0.85 x (1 - SSIM) / 2 over 3x3 windows + 0.15 x |a - b|, of images
// against one target, at chosen pixels. One box filter over (a, a^2, a b) per image: the alignment
// scores some seventy warps per frame pair.
class PhotometricError {
 public:
  explicit PhotometricError(const cv::Mat& target) : b_(target) {
    cv::Mat stats = Stack(b_, b_);  // b, b^2, b^2
    cv::blur(stats, target_stats_, cv::Size(3, 3));
  }
  // Error of `a` at each pixel of `index` (row-major offsets) into `out`.
  void At(const cv::Mat& a, const std::vector<int>& index, std::vector<float>& out) const {
    constexpr float kC1 = 0.01f * 0.01f, kC2 = 0.03f * 0.03f;
    cv::Mat stats = Stack(a, b_), blurred;
    cv::blur(stats, blurred, cv::Size(3, 3));
    const auto* s = blurred.ptr<cv::Vec3f>();
    const auto* t = target_stats_.ptr<cv::Vec3f>();
    const float* av = a.ptr<float>();
    const float* bv = b_.ptr<float>();
    out.resize(index.size());
    for (size_t i = 0; i < index.size(); ++i) {
      const int p = index[i];
      const float mu_a = s[p][0], mu_b = t[p][0];
      const float var_a = s[p][1] - mu_a * mu_a, var_b = t[p][1] - mu_b * mu_b, cov = s[p][2] - mu_a * mu_b;
      const float ssim =
          ((2 * mu_a * mu_b + kC1) * (2 * cov + kC2)) / ((mu_a * mu_a + mu_b * mu_b + kC1) * (var_a + var_b + kC2));
      out[i] = 0.85f * std::clamp((1 - ssim) * 0.5f, 0.0f, 1.0f) + 0.15f * std::abs(av[p] - bv[p]);
    }
  }

 private:
  // (a, a^2, a b) per pixel.
  static cv::Mat Stack(const cv::Mat& a, const cv::Mat& b) {
    cv::Mat out(a.size(), CV_32FC3);
    const float* av = a.ptr<float>();
    const float* bv = b.ptr<float>();
    auto* o = out.ptr<cv::Vec3f>();
    for (int i = 0; i < static_cast<int>(a.total()); ++i) o[i] = {av[i], av[i] * av[i], av[i] * bv[i]};
    return out;
  }
  cv::Mat b_, target_stats_;
};

}  // namespace

cv::Mat AlignmentImage(const cv::Mat& frame, const MotionAlignmentOptions& o) {
  if (frame.empty()) return cv::Mat();
  const cv::Size size = AlignmentSize(static_cast<double>(frame.rows) / frame.cols, o);
  // Gray makes a new image, except from one already so: that one is copied, not shared.
  return frame.type() == CV_32FC1 && frame.size() == size ? frame.clone() : Gray(frame, size);
}

std::optional<AlignedMotion> AlignForwardMotion(const cv::Mat& later_depth, const cv::Mat& earlier,
                                                const cv::Mat& later, const CameraIntrinsics& camera,
                                                const MotionAlignmentOptions& o) {
  if (later_depth.empty() || earlier.empty() || later.empty() || later_depth.type() != CV_32FC1) return std::nullopt;
  if (earlier.size() != later.size() || camera.width <= 0 || camera.height <= 0) return std::nullopt;
  const double aspect = static_cast<double>(later_depth.rows) / later_depth.cols;
  if (std::abs(static_cast<double>(later.rows) / later.cols / aspect - 1) > 0.02) return std::nullopt;
  const cv::Size size = AlignmentSize(aspect, o);
  const int w = size.width, h = size.height;
  const CameraIntrinsics k = camera.Resized(w, h);
  const cv::Mat a = Gray(earlier, {w, h}), b = Gray(later, {w, h});
  cv::Mat depth;
  cv::resize(later_depth, depth, {w, h}, 0, 0, cv::INTER_NEAREST);

  // The later frame's pixels in 3-D (network units); pixels without depth take no part.
  std::vector<cv::Point3f> points;
  std::vector<int> index;
  std::vector<double> depths;
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      const float d = depth.at<float>(y, x);
      if (!(d > 0) || !std::isfinite(d)) continue;
      points.emplace_back(static_cast<float>((x - k.cx) / k.fx * d), static_cast<float>((y - k.cy) / k.fy * d), d);
      index.push_back(y * w + x);
      depths.push_back(d);
    }
  }
  if (points.size() < 64) return std::nullopt;
  std::nth_element(depths.begin(), depths.begin() + static_cast<long>(depths.size() / 2), depths.end());
  const double median = depths[depths.size() / 2];

  const PhotometricError error_against_later(b);
  std::vector<float> still;  // per point: the error of not moving at all
  error_against_later.At(a, index, still);

  struct Scratch {  // a scoring's buffers
    cv::Mat map_x, map_y, warped;
    std::vector<uint8_t> inside;
    std::vector<float> e;
  };
  // Mean over the pixels that land inside the earlier frame of min(warp error, not-moving error):
  // Monodepth2's auto-mask, so that what moves with the camera (or does not move) does not vote.
  auto cost = [&](const Candidate& candidate, Scratch& s) -> Score {
    if (s.map_x.empty()) {
      s.map_x = cv::Mat(h, w, CV_32F, cv::Scalar(-1));
      s.map_y = cv::Mat(h, w, CV_32F, cv::Scalar(-1));
      s.inside.resize(points.size());
    }
    const float c = static_cast<float>(std::cos(candidate.yaw)), sn = static_cast<float>(std::sin(candidate.yaw)),
                f = static_cast<float>(candidate.forward);
    const float fx = static_cast<float>(k.fx), fy = static_cast<float>(k.fy), cx = static_cast<float>(k.cx),
                cy = static_cast<float>(k.cy), max_u = static_cast<float>(w - 1), max_v = static_cast<float>(h - 1);
    float* mx = s.map_x.ptr<float>();
    float* my = s.map_y.ptr<float>();
    for (size_t i = 0; i < points.size(); ++i) {
      const cv::Point3f& p = points[i];
      // The point seen from the earlier camera: turned back by the yaw, and `forward` farther.
      const float xe = c * p.x + sn * p.z, ze = -sn * p.x + c * p.z + f;
      const float inv = ze > 1e-6f ? 1.0f / ze : 0.0f;
      const float u = ze > 1e-6f ? fx * xe * inv + cx : -1.0f, v = ze > 1e-6f ? fy * p.y * inv + cy : -1.0f;
      s.inside[i] = u >= 0 && v >= 0 && u <= max_u && v <= max_v;
      mx[index[i]] = u;
      my[index[i]] = v;
    }
    cv::remap(a, s.warped, s.map_x, s.map_y, cv::INTER_LINEAR, cv::BORDER_REPLICATE);
    error_against_later.At(s.warped, index, s.e);
    double sum = 0, still_sum = 0;
    int n = 0;
    for (size_t i = 0; i < points.size(); ++i) {
      if (!s.inside[i]) continue;
      sum += std::min(s.e[i], still[i]);
      still_sum += still[i];
      ++n;
    }
    const double still_on_inside = n > 0 ? still_sum / n : 0;
    return {n > static_cast<int>(points.size() / 4) ? sum / n : std::numeric_limits<double>::infinity(),
            still_on_inside};
  };
  // Scores every candidate (perhaps in parallel), then takes the best in the order given.
  double best_forward = 0, best_yaw = 0, best = std::numeric_limits<double>::infinity(), best_still = 0;
  auto consider = [&](const std::vector<Candidate>& candidates) {
    std::vector<Score> scores(candidates.size());
    auto score = [&](int begin, int end) {
      Scratch scratch;  // one per chunk: chunks may run at once
      for (int i = begin; i < end; ++i)
        scores[static_cast<size_t>(i)] = cost(candidates[static_cast<size_t>(i)], scratch);
    };
    if (o.parallel_for) {
      o.parallel_for(static_cast<int>(candidates.size()), score);
    } else {
      score(0, static_cast<int>(candidates.size()));
    }
    for (size_t i = 0; i < candidates.size(); ++i) {
      if (scores[i].cost < best) {
        best = scores[i].cost;
        best_forward = candidates[i].forward;
        best_yaw = candidates[i].yaw;
        best_still = scores[i].still_on_inside;
      }
    }
  };
  const int coarse = std::max(2, o.coarse_steps);
  const double lo = std::log(o.min_motion * median), hi = std::log(o.max_motion * median);
  const double step = (hi - lo) / (coarse - 1);
  std::vector<Candidate> candidates;
  for (int i = 0; i < coarse; ++i) candidates.push_back({std::exp(lo + step * i), 0});
  consider(candidates);
  if (!std::isfinite(best)) return std::nullopt;
  double log_span = step, yaw_span = o.max_yaw_rad;
  for (int r = 0; r < o.refinements; ++r) {
    candidates.clear();
    for (int j = -4; j <= 4; ++j)
      if (j != 0) candidates.push_back({best_forward, best_yaw + yaw_span * j / 4});
    consider(candidates);
    candidates.clear();
    for (int j = -4; j <= 4; ++j)
      if (j != 0) candidates.push_back({best_forward * std::exp(log_span * j / 4), best_yaw});
    consider(candidates);
    log_span /= 4;
    yaw_span /= 2;
  }
  AlignedMotion m;
  m.forward = best_forward;
  m.yaw_rad = best_yaw;
  m.improvement = best_still > 0 ? 1 - best / best_still : 0;
  if (m.improvement < o.min_improvement) return std::nullopt;
  return m;
}

}  // namespace depth
