// Pinhole camera geometry on batched tensors: intrinsics per decoder scale, backprojection of a
// depth map to 3-D points, projection with a relative pose, bilinear warping, disparity to depth.
// Conventions: intrinsics as 4x4 matrices (Monodepth2's), poses map points of the target camera
// into the source camera, pixel coordinates with (0, 0) at the centre of the top-left pixel.
#pragma once

#include <torch/torch.h>

namespace depth {

// Intrinsics normalised by image size: fx, cx in units of the width, fy, cy of the height.
struct NormalizedIntrinsics {
  float fx = 0.58f;  // KITTI's average, as Monodepth2 uses
  float fy = 1.92f;
  float cx = 0.5f;
  float cy = 0.5f;
};

// 4x4 K for an image of width x height pixels.
torch::Tensor IntrinsicsMatrix(const NormalizedIntrinsics& k, int64_t width, int64_t height);

// K for decoder scale s of a width x height input: the image is 2^s times smaller.
torch::Tensor IntrinsicsForScale(const NormalizedIntrinsics& k, int64_t width, int64_t height, int scale);

// depth: [B, 1, H, W] metres; inv_K: [B, 4, 4]. Returns homogeneous camera points [B, 4, H*W].
torch::Tensor BackprojectDepth(const torch::Tensor& depth, const torch::Tensor& inv_K);

// points: [B, 4, N] with N = height * width; K, T: [B, 4, 4]. Returns the sampling grid
// [B, height, width, 2] in grid_sample's normalised coordinates for align_corners = true
// (x_norm = 2 * u / (width - 1) - 1), the convention Monodepth2's normalisation assumes.
torch::Tensor ProjectToGrid(const torch::Tensor& points, const torch::Tensor& K, const torch::Tensor& T, int64_t height,
                            int64_t width);

// Bilinear sampling of `source` at `grid` with border padding and align_corners = true.
torch::Tensor WarpImage(const torch::Tensor& source, const torch::Tensor& grid);

// Full warp: source image seen from the target camera, given target depth and T (target -> source).
torch::Tensor WarpWithDepth(const torch::Tensor& source, const torch::Tensor& target_depth, const torch::Tensor& K,
                            const torch::Tensor& inv_K, const torch::Tensor& T);

// Monodepth2's mapping from sigmoid output to depth: disparity spans [1/max_depth, 1/min_depth].
torch::Tensor DisparityToDepth(const torch::Tensor& sigmoid_disp, double min_depth, double max_depth);

}  // namespace depth
