// Depth maps on disk and on screen: the KITTI depth-completion PNG format (uint16, depth = value / 256,
// 0 = invalid) and colourised previews with a labelled colour bar.
#pragma once

#include <opencv2/core.hpp>

#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace depth {

// CV_32FC1 metres (0 = invalid) -> uint16 PNG. Depths beyond 255.99 m are clamped; negative or NaN
// values are written as invalid.
absl::Status WriteKittiDepthPng(const std::string& path, const cv::Mat& depth_m);
// uint16 PNG -> CV_32FC1 metres. Errors on a missing file or a PNG that is not single-channel 16-bit.
absl::StatusOr<cv::Mat> ReadKittiDepthPng(const std::string& path);

struct ColorizeOptions {
  float min_depth = 2.0f, max_depth = 80.0f;  // colour range, metres (log scale between)
  bool colour_bar = true;                     // append a labelled bar on the right
  bool relative = false;                      // depth known only up to scale: the bar says "near" and "far", not metres
};
// CV_32FC1 metres -> CV_8UC3 BGR preview: magma on log depth (near = bright), invalid = black.
cv::Mat ColorizeDepth(const cv::Mat& depth_m, const ColorizeOptions& options = {});

}  // namespace depth
