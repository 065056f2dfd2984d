// Shared by the metric-scale and motion-alignment tests: a rendered depth map made into an
// up-to-scale "prediction" (depth / scale, with 5 % multiplicative noise per pixel).
#pragma once

#include <opencv2/core.hpp>

#include <cmath>
#include <cstdint>
#include <random>

namespace depth::testing_util {

inline cv::Mat UpToScalePrediction(const cv::Mat& depth, double scale, uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::normal_distribution<float> noise(0.0f, 0.05f);
  cv::Mat p(depth.size(), CV_32FC1);
  for (int y = 0; y < depth.rows; ++y) {
    for (int x = 0; x < depth.cols; ++x) {
      const float d = depth.at<float>(y, x);
      p.at<float>(y, x) = d > 0 ? static_cast<float>(d / scale) * std::exp(noise(rng)) : 0.0f;
    }
  }
  return p;
}

}  // namespace depth::testing_util
