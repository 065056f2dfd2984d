#include "core/data/augment.h"

#include <opencv2/imgproc.hpp>

#include <cmath>

#include "absl/strings/str_format.h"
#include "core/data/sampler.h"

namespace depth {

std::string AugmentParams::ToString() const {
  return absl::StrFormat("flip=%d jitter=%d b=%.3f c=%.3f s=%.3f h=%.3f", flip, jitter, brightness, contrast,
                         saturation, hue);
}

bool AugmentParams::operator==(const AugmentParams& o) const {
  return flip == o.flip && jitter == o.jitter && brightness == o.brightness && contrast == o.contrast &&
         saturation == o.saturation && hue == o.hue;
}

AugmentParams DrawAugmentParams(const AugmentOptions& options, uint64_t seed) {
  AugmentParams p;
  if (!options.enabled) return p;
  SplitMix64 g{seed};
  p.jitter = g.Uniform() < options.jitter_probability;
  p.flip = g.Uniform() < options.flip_probability;
  if (p.jitter) {
    p.brightness = static_cast<float>(g.Uniform(1 - options.brightness, 1 + options.brightness));
    p.contrast = static_cast<float>(g.Uniform(1 - options.contrast, 1 + options.contrast));
    p.saturation = static_cast<float>(g.Uniform(1 - options.saturation, 1 + options.saturation));
    p.hue = static_cast<float>(g.Uniform(-options.hue, options.hue));
  }
  return p;
}

cv::Mat ApplyColorJitter(const cv::Mat& rgb, const AugmentParams& p) {
  if (!p.jitter) return rgb.clone();
  cv::Mat f;
  rgb.convertTo(f, CV_32FC3, 1.0 / 255.0);
  f *= p.brightness;
  cv::min(f, 1.0, f);
  cv::Mat grey;
  cv::cvtColor(f, grey, cv::COLOR_RGB2GRAY);
  const double mean_grey = cv::mean(grey)[0];
  f = f * p.contrast + cv::Scalar::all((1 - p.contrast) * mean_grey);
  cv::min(cv::max(f, 0.0), 1.0, f);
  cv::cvtColor(f, grey, cv::COLOR_RGB2GRAY);
  cv::Mat grey3;
  cv::cvtColor(grey, grey3, cv::COLOR_GRAY2RGB);
  f = f * p.saturation + grey3 * (1 - p.saturation);
  cv::min(cv::max(f, 0.0), 1.0, f);
  if (p.hue != 0) {
    cv::Mat hsv;
    cv::cvtColor(f, hsv, cv::COLOR_RGB2HSV);  // float: H in [0, 360)
    const float shift = p.hue * 360.0f;
    for (int y = 0; y < hsv.rows; ++y) {
      cv::Vec3f* row = hsv.ptr<cv::Vec3f>(y);
      for (int x = 0; x < hsv.cols; ++x) row[x][0] = std::fmod(row[x][0] + shift + 360.0f, 360.0f);
    }
    cv::cvtColor(hsv, f, cv::COLOR_HSV2RGB);
  }
  cv::Mat out;
  f.convertTo(out, CV_8UC3, 255.0);
  return out;
}

Frame FlipFrame(const Frame& frame) {
  Frame out = frame;
  // Fresh buffers: the copy shares pixels with `frame` (possibly a cached frame), and cv::flip would
  // write into them.
  out.rgb = cv::Mat();
  out.depth = cv::Mat();
  out.moving_mask = cv::Mat();
  cv::flip(frame.rgb, out.rgb, 1);
  if (!frame.depth.empty()) cv::flip(frame.depth, out.depth, 1);
  if (!frame.moving_mask.empty()) cv::flip(frame.moving_mask, out.moving_mask, 1);
  const float w1 = static_cast<float>(frame.rgb.cols - 1);
  for (ProjectedPoint& p : out.lidar) p.u = w1 - p.u;
  out.camera.cx = w1 - frame.camera.cx;
  // A mirrored trajectory is not a rigid motion of the original world: drop it.
  out.camera_to_world.reset();
  return out;
}

}  // namespace depth
