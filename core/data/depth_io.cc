#include "core/data/depth_io.h"

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"

namespace depth {

absl::Status WriteKittiDepthPng(const std::string& path, const cv::Mat& depth_m) {
  if (depth_m.type() != CV_32FC1) return absl::InvalidArgumentError("WriteKittiDepthPng: depth must be CV_32FC1");
  cv::Mat out(depth_m.size(), CV_16UC1);
  for (int y = 0; y < depth_m.rows; ++y) {
    const float* src = depth_m.ptr<float>(y);
    uint16_t* dst = out.ptr<uint16_t>(y);
    for (int x = 0; x < depth_m.cols; ++x) {
      const float d = src[x];
      dst[x] = (d > 0 && std::isfinite(d)) ? static_cast<uint16_t>(std::clamp(std::lround(d * 256.0f), 1L, 65535L)) : 0;
    }
  }
  try {
    if (!cv::imwrite(path, out)) return absl::InternalError(absl::StrCat("cannot write ", path));
  } catch (const cv::Exception& e) {
    return absl::InternalError(absl::StrCat("cannot write ", path, ": ", e.what()));
  }
  return absl::OkStatus();
}

absl::StatusOr<cv::Mat> ReadKittiDepthPng(const std::string& path) {
  cv::Mat raw = cv::imread(path, cv::IMREAD_ANYDEPTH | cv::IMREAD_GRAYSCALE);
  if (raw.empty()) return absl::NotFoundError(absl::StrCat("cannot read depth PNG ", path));
  if (raw.type() != CV_16UC1) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": not a 16-bit single-channel KITTI depth PNG"));
  }
  cv::Mat depth;
  raw.convertTo(depth, CV_32FC1, 1.0 / 256.0);
  return depth;
}

cv::Mat ColorizeDepth(const cv::Mat& depth_m, const ColorizeOptions& options) {
  // Log scale: equal colour steps per depth ratio, so near and far structure both stay visible.
  const float log_far = std::log(options.max_depth), log_range = log_far - std::log(options.min_depth);
  auto level_of = [&](float d) { return std::clamp((log_far - std::log(d)) / log_range, 0.0f, 1.0f); };
  cv::Mat level(depth_m.size(), CV_8UC1, cv::Scalar(0));
  cv::Mat valid(depth_m.size(), CV_8UC1, cv::Scalar(0));
  for (int y = 0; y < depth_m.rows; ++y) {
    for (int x = 0; x < depth_m.cols; ++x) {
      const float d = depth_m.at<float>(y, x);
      if (!(d > 0) || !std::isfinite(d)) continue;
      const float t = level_of(d);
      level.at<uint8_t>(y, x) = static_cast<uint8_t>(std::lround(t * 255));
      valid.at<uint8_t>(y, x) = 255;
    }
  }
  cv::Mat colour;
  cv::applyColorMap(level, colour, cv::COLORMAP_MAGMA);
  cv::Mat black(colour.size(), CV_8UC3, cv::Scalar(0, 0, 0));
  black.copyTo(colour, ~valid);
  if (!options.colour_bar) return colour;

  // Bar: log-depth ramp from near (top) to far (bottom), labelled in metres.
  const int bar_w = std::max(60, depth_m.cols / 12), h = depth_m.rows;
  cv::Mat bar(h, bar_w, CV_8UC3, cv::Scalar(255, 255, 255));
  cv::Mat ramp(h, 1, CV_8UC1);
  for (int y = 0; y < h; ++y) ramp.at<uint8_t>(y) = static_cast<uint8_t>(255 - (255 * y) / std::max(1, h - 1));
  cv::Mat ramp_colour;
  cv::applyColorMap(ramp, ramp_colour, cv::COLORMAP_MAGMA);
  for (int y = 0; y < h; ++y) {
    cv::line(bar, {0, y}, {bar_w / 3, y}, ramp_colour.at<cv::Vec3b>(y), 1);
  }
  const double scale = std::clamp(h / 400.0, 0.3, 1.0);
  if (options.relative) {
    cv::putText(bar, "near", {bar_w / 3 + 3, 14}, cv::FONT_HERSHEY_SIMPLEX, 0.8 * scale, cv::Scalar(0, 0, 0), 1,
                cv::LINE_AA);
    cv::putText(bar, "far", {bar_w / 3 + 3, h - 4}, cv::FONT_HERSHEY_SIMPLEX, 0.8 * scale, cv::Scalar(0, 0, 0), 1,
                cv::LINE_AA);
    cv::Mat out;
    cv::hconcat(colour, bar, out);
    return out;
  }
  int last_label_y = -1000;  // labels closer than a text line to the previous one are dropped
  for (float d : {options.min_depth, 3.0f, 5.0f, 10.0f, 20.0f, 40.0f, options.max_depth}) {
    if (d < options.min_depth || d > options.max_depth) continue;
    const float t = level_of(d);
    const int y = std::clamp(static_cast<int>((1.0f - t) * (h - 1)) + 4, 12, h - 3);
    if (std::abs(y - last_label_y) < 12) continue;
    last_label_y = y;
    cv::putText(bar, absl::StrFormat("%gm", d), {bar_w / 3 + 3, y}, cv::FONT_HERSHEY_SIMPLEX, 0.8 * scale,
                cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  }
  cv::Mat out;
  cv::hconcat(colour, bar, out);
  return out;
}

}  // namespace depth
