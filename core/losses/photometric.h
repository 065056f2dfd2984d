// Image terms of the self-supervised objective (paper Eqs. 5-7, Monodepth2's formulation):
// SSIM, the photometric reprojection error, the per-pixel minimum over source frames with
// auto-masking, and edge-aware smoothness.
#pragma once

#include <torch/torch.h>

#include <vector>

namespace depth {

// The mean of each 3x3 window ("valid": [B, C, H, W] -> [B, C, H-2, W-2]), equal to
// avg_pool2d(x, 3, 1) up to rounding. Computed as two separable sums of shifted views, with a
// backward of its own (the same sums over the zero-padded gradient): much faster than LibTorch's
// avg_pool2d forward and backward on CPU, which would be a large share of a training step
// (docs/PERFORMANCE.md).
torch::Tensor BoxMean3(const torch::Tensor& x);

// A frame every warped source is compared with, and the SSIM statistics of it that each comparison
// shares (its reflection-padded 3x3 mean and variance), computed once.
struct PhotometricTarget {
  explicit PhotometricTarget(const torch::Tensor& image);
  torch::Tensor image;     // [B, C, H, W] in [0, 1]
  torch::Tensor padded;    // reflection-padded by 1
  torch::Tensor mean;      // 3x3 mean of `padded`: [B, C, H, W]
  torch::Tensor variance;  // 3x3 variance of `padded`
};

// (1 - SSIM) / 2 per pixel and channel, clamped to [0, 1]: 3x3 mean pooling over a reflection-padded
// image, C1 = 0.01^2, C2 = 0.03^2. x, y: [B, C, H, W] in [0, 1].
torch::Tensor SsimDissimilarity(const torch::Tensor& x, const PhotometricTarget& y);
torch::Tensor SsimDissimilarity(const torch::Tensor& x, const torch::Tensor& y);

// alpha * (1 - SSIM) / 2 + (1 - alpha) * |x - y|, averaged over channels: [B, 1, H, W].
torch::Tensor PhotometricError(const torch::Tensor& predicted, const PhotometricTarget& target, double alpha = 0.85);
torch::Tensor PhotometricError(const torch::Tensor& predicted, const torch::Tensor& target, double alpha = 0.85);

struct MinReprojection {
  torch::Tensor loss;            // [B, 1, H, W] per-pixel minimum
  torch::Tensor automask_ratio;  // scalar: fraction of pixels where an unwarped source won (masked out)
};

// The photometric errors of the unwarped sources against the target, [B, 1, H, W] each: the
// auto-mask's terms, which do not depend on the predicted depth, so one computation serves every scale.
std::vector<torch::Tensor> IdentityErrors(const PhotometricTarget& target,
                                          const std::vector<torch::Tensor>& raw_sources, double alpha = 0.85);

// Per-pixel minimum of the reprojection errors of the warped sources. With auto-masking
// (`identity_errors` not empty), the errors of the unwarped sources, plus tiny noise drawn here to
// break ties, join the minimum, so pixels that do not change between frames (static camera,
// objects moving with it) drop out.
// tie_noise false: ties go to the unwarped sources, with no random draw (answers that must not depend
// on a shared random generator: online adaptation).
// unseen_samples (empty, or one per warped source): [B, 1, H, W], > 0 where the warped sample came from
// padding (a view's unseen pixels); such a sample loses to any other (kUnseenSampleError is added).
MinReprojection MinReprojectionError(const PhotometricTarget& target, const std::vector<torch::Tensor>& warped_sources,
                                     const std::vector<torch::Tensor>& identity_errors, double alpha = 0.85,
                                     bool tie_noise = true, const std::vector<torch::Tensor>& unseen_samples = {});
// Larger than any photometric error (SSIM and L1 terms are each at most 1).
inline constexpr double kUnseenSampleError = 10;
MinReprojection MinReprojectionError(const torch::Tensor& target, const std::vector<torch::Tensor>& warped_sources,
                                     const std::vector<torch::Tensor>& raw_sources, bool automask, double alpha = 0.85);

// Edge-aware smoothness of mean-normalised disparity: |d_x D*| e^{-|d_x I|} + |d_y D*| e^{-|d_y I|}.
// disparity: [B, 1, h, w]; image: [B, 3, h, w] at the same resolution. Returns a scalar.
torch::Tensor EdgeAwareSmoothness(const torch::Tensor& disparity, const torch::Tensor& image);

}  // namespace depth
