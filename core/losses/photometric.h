// Image terms of the self-supervised objective (paper Eqs. 5-7, Monodepth2's formulation):
// SSIM, the photometric reprojection error, the per-pixel minimum over source frames with
// auto-masking, and edge-aware smoothness.
#pragma once

#include <torch/torch.h>

#include <vector>

namespace depth {

// (1 - SSIM) / 2 per pixel and channel, clamped to [0, 1]: 3x3 mean pooling over a reflection-padded
// image, C1 = 0.01^2, C2 = 0.03^2. x, y: [B, C, H, W] in [0, 1].
torch::Tensor SsimDissimilarity(const torch::Tensor& x, const torch::Tensor& y);

// alpha * (1 - SSIM) / 2 + (1 - alpha) * |x - y|, averaged over channels: [B, 1, H, W].
torch::Tensor PhotometricError(const torch::Tensor& predicted, const torch::Tensor& target, double alpha = 0.85);

struct MinReprojection {
  torch::Tensor loss;            // [B, 1, H, W] per-pixel minimum
  torch::Tensor automask_ratio;  // scalar: fraction of pixels where an unwarped source won (masked out)
};

// Per-pixel minimum of the reprojection errors of the warped sources. With automask, the
// errors of the unwarped sources (plus tiny noise to break ties) join the minimum, so pixels
// that do not change between frames (static camera, objects moving with it) drop out.
MinReprojection MinReprojectionError(const torch::Tensor& target, const std::vector<torch::Tensor>& warped_sources,
                                     const std::vector<torch::Tensor>& raw_sources, bool automask, double alpha = 0.85);

// Edge-aware smoothness of mean-normalised disparity: |d_x D*| e^{-|d_x I|} + |d_y D*| e^{-|d_y I|}.
// disparity: [B, 1, h, w]; image: [B, 3, h, w] at the same resolution. Returns a scalar.
torch::Tensor EdgeAwareSmoothness(const torch::Tensor& disparity, const torch::Tensor& image);

}  // namespace depth
