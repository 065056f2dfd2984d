#include "core/geometry/camera.h"

namespace depth {

torch::Tensor IntrinsicsMatrix(const NormalizedIntrinsics& k, int64_t width, int64_t height) {
  torch::Tensor K = torch::eye(4, torch::kFloat32);
  K[0][0] = k.fx * static_cast<float>(width);
  K[1][1] = k.fy * static_cast<float>(height);
  K[0][2] = k.cx * static_cast<float>(width);
  K[1][2] = k.cy * static_cast<float>(height);
  return K;
}

torch::Tensor IntrinsicsForScale(const NormalizedIntrinsics& k, int64_t width, int64_t height, int scale) {
  return IntrinsicsMatrix(k, width >> scale, height >> scale);
}

torch::Tensor BackprojectDepth(const torch::Tensor& depth, const torch::Tensor& inv_K) {
  const int64_t b = depth.size(0), h = depth.size(2), w = depth.size(3);
  const auto opts = depth.options();
  const torch::Tensor ys = torch::arange(h, opts).view({h, 1}).expand({h, w});
  const torch::Tensor xs = torch::arange(w, opts).view({1, w}).expand({h, w});
  const torch::Tensor pix = torch::stack({xs.reshape(-1), ys.reshape(-1), torch::ones({h * w}, opts)}, 0);  // [3, N]
  const torch::Tensor rays =
      torch::matmul(inv_K.index({torch::indexing::Slice(), torch::indexing::Slice(0, 3), torch::indexing::Slice(0, 3)}),
                    pix.unsqueeze(0).expand({b, 3, h * w}));
  const torch::Tensor points = rays * depth.reshape({b, 1, h * w});
  return torch::cat({points, torch::ones({b, 1, h * w}, opts)}, 1);
}

torch::Tensor ProjectToGrid(const torch::Tensor& points, const torch::Tensor& K, const torch::Tensor& T, int64_t height,
                            int64_t width) {
  using torch::indexing::Slice;
  const int64_t b = points.size(0);
  const torch::Tensor P = torch::matmul(K, T).index({Slice(), Slice(0, 3), Slice()});  // [B, 3, 4]
  const torch::Tensor cam = torch::matmul(P, points);                                  // [B, 3, N]
  // Points behind or on the camera plane land far outside the image (border-padded).
  const torch::Tensor z = cam.index({Slice(), Slice(2, 3), Slice()}) + 1e-7;
  torch::Tensor uv = cam.index({Slice(), Slice(0, 2), Slice()}) / z;  // [B, 2, N]
  uv = uv.view({b, 2, height, width}).permute({0, 2, 3, 1});
  const torch::Tensor scale = torch::tensor({2.0 / (width - 1), 2.0 / (height - 1)}, points.options());
  return uv * scale - 1.0;
}

torch::Tensor WarpImage(const torch::Tensor& source, const torch::Tensor& grid) {
  return torch::grid_sampler(source, grid.to(source.dtype()), /*interpolation_mode=*/0, /*padding_mode=border*/ 1,
                             /*align_corners=*/true);
}

torch::Tensor WarpWithDepth(const torch::Tensor& source, const torch::Tensor& target_depth, const torch::Tensor& K,
                            const torch::Tensor& inv_K, const torch::Tensor& T) {
  const torch::Tensor points = BackprojectDepth(target_depth, inv_K);
  return WarpImage(source, ProjectToGrid(points, K, T, target_depth.size(2), target_depth.size(3)));
}

torch::Tensor DisparityToDepth(const torch::Tensor& sigmoid_disp, double min_depth, double max_depth) {
  const double min_disp = 1.0 / max_depth, max_disp = 1.0 / min_depth;
  return 1.0 / (min_disp + (max_disp - min_disp) * sigmoid_disp);
}

}  // namespace depth
