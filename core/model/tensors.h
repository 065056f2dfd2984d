// Frames to LibTorch tensors (the only torch-dependent part of core/data).
#pragma once

#include <torch/torch.h>
#include <opencv2/core.hpp>

namespace depth {

// CV_8UC3 RGB -> float [3, H, W] in [0, 1].
torch::Tensor ImageToTensor(const cv::Mat& rgb);
// CV_32FC1 (or CV_8UC1 mask, as 0/1) -> float [1, H, W].
torch::Tensor MapToTensor(const cv::Mat& map);
// float [3, H, W] in [0, 1] -> CV_8UC3 RGB.
cv::Mat TensorToImage(const torch::Tensor& chw);
// float [1, H, W] or [H, W] -> CV_32FC1.
cv::Mat TensorToMap(const torch::Tensor& map);

// The network's input, prepared the one way training, evaluation and serving share.
struct ModelInput {
  torch::Tensor image;   // [3, height, width] RGB in [0, 1]
  torch::Tensor sparse;  // [1, height, width] metres (0 = none), or undefined without sparse depth
};
// rgb: CV_8UC3 at the camera's resolution, or smaller (a JPEG decoded reduced); sparse: CV_32FC1
// metres at the camera's resolution (0 = no point), or empty. Resized as ResizeFrame does for
// training: colour with INTER_AREA, sparse points re-rasterised at the network resolution with the
// nearest point winning (RasterizePoints).
ModelInput PrepareModelInput(const cv::Mat& rgb, const cv::Mat& sparse, int width, int height);

}  // namespace depth
