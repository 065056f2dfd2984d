// Frames to LibTorch tensors (the only torch-dependent part of core/data).
#pragma once

#include <opencv2/core.hpp>
#include <torch/torch.h>

namespace depth {

// CV_8UC3 RGB -> float [3, H, W] in [0, 1].
torch::Tensor ImageToTensor(const cv::Mat& rgb);
// CV_32FC1 (or CV_8UC1 mask, as 0/1) -> float [1, H, W].
torch::Tensor MapToTensor(const cv::Mat& map);
// float [3, H, W] in [0, 1] -> CV_8UC3 RGB.
cv::Mat TensorToImage(const torch::Tensor& chw);
// float [1, H, W] or [H, W] -> CV_32FC1.
cv::Mat TensorToMap(const torch::Tensor& map);

}  // namespace depth
