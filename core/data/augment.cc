#include "core/data/augment.h"

#include <opencv2/imgproc.hpp>

#include <cmath>

#include "absl/strings/str_format.h"
#include "core/data/sampler.h"

namespace depth {

std::string AugmentParams::ToString() const {
  return absl::StrFormat("flip=%d jitter=%d b=%.3f c=%.3f s=%.3f h=%.3f zoom=%.3f", flip, jitter, brightness, contrast,
                         saturation, hue, zoom);
}

bool AugmentParams::operator==(const AugmentParams& o) const {
  return flip == o.flip && jitter == o.jitter && brightness == o.brightness && contrast == o.contrast &&
         saturation == o.saturation && hue == o.hue && zoom == o.zoom;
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
  if (options.zoom_probability > 0) {
    // Its own stream, so that the other draws do not depend on whether zoom is configured.
    SplitMix64 z{MixSeed(seed, 0x200e)};
    if (z.Chance(options.zoom_probability)) p.zoom = static_cast<float>(z.Uniform(1, options.zoom_max));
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

Frame ZoomFrame(const Frame& frame, double zoom) {
  if (zoom == 1) return frame;
  Frame out = frame;
  out.rgb = cv::Mat();  // fresh buffers (the copy shares pixels with `frame`)
  out.depth = cv::Mat();
  out.moving_mask = cv::Mat();
  out.seen = cv::Mat();
  const double cx = frame.camera.cx, cy = frame.camera.cy;
  // Output pixel p' = zoom * (p - c) + c.
  const cv::Matx23d to_zoomed(zoom, 0, cx * (1 - zoom), 0, zoom, cy * (1 - zoom));
  const cv::Size size = frame.rgb.size();
  cv::warpAffine(frame.rgb, out.rgb, to_zoomed, size, cv::INTER_LINEAR, cv::BORDER_REPLICATE);
  if (!frame.moving_mask.empty())
    cv::warpAffine(frame.moving_mask, out.moving_mask, to_zoomed, size, cv::INTER_NEAREST);
  // Zooming out shows replicated border: unseen.
  const cv::Mat seen = frame.seen.empty() ? cv::Mat(size, CV_8UC1, cv::Scalar(255)) : frame.seen;
  cv::warpAffine(seen, out.seen, to_zoomed, size, cv::INTER_NEAREST, cv::BORDER_CONSTANT, cv::Scalar(0));
  if (frame.seen.empty() && cv::countNonZero(out.seen) == static_cast<int>(out.seen.total())) out.seen = cv::Mat();
  out.lidar.clear();
  const float z = static_cast<float>(zoom);
  for (ProjectedPoint p : frame.lidar) {
    p.u = static_cast<float>(zoom * (p.u - cx) + cx);
    p.v = static_cast<float>(zoom * (p.v - cy) + cy);
    p.depth /= z;
    if (p.u > -0.5f && p.v > -0.5f && p.u < size.width - 0.5f && p.v < size.height - 0.5f) out.lidar.push_back(p);
  }
  if (!frame.depth.empty()) {
    if (frame.dense_depth || frame.lidar.empty()) {
      cv::warpAffine(frame.depth, out.depth, to_zoomed, frame.depth.size(), cv::INTER_NEAREST);
      out.depth /= zoom;
    } else {
      out.depth = RasterizePoints(out.lidar, frame.camera, frame.depth.cols, frame.depth.rows);
    }
  }
  out.camera.fx *= zoom;
  out.camera.fy *= zoom;
  if (frame.camera_to_world) {
    for (int r = 0; r < 3; ++r) out.camera_to_world->operator()(r, 3) /= zoom;
  }
  if (frame.speed_mps) *out.speed_mps /= zoom;
  return out;
}

Frame FlipFrame(const Frame& frame) {
  Frame out = frame;
  // Fresh buffers: the copy shares pixels with `frame` (possibly a cached frame), and cv::flip would
  // write into them.
  out.rgb = cv::Mat();
  out.depth = cv::Mat();
  out.moving_mask = cv::Mat();
  out.seen = cv::Mat();
  cv::flip(frame.rgb, out.rgb, 1);
  if (!frame.seen.empty()) cv::flip(frame.seen, out.seen, 1);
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
