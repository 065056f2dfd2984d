#include "core/geometry/pose.h"

namespace depth {

torch::Tensor AxisAngleToMatrix(const torch::Tensor& axis_angle) {
  using torch::indexing::Slice;
  const int64_t b = axis_angle.size(0);
  const torch::Tensor angle = axis_angle.norm(2, /*dim=*/1, /*keepdim=*/true);  // [B, 1]
  const torch::Tensor axis = axis_angle / (angle + 1e-7);
  const torch::Tensor x = axis.select(1, 0), y = axis.select(1, 1), z = axis.select(1, 2);
  const torch::Tensor zero = torch::zeros_like(x);
  // Skew-symmetric cross-product matrix of the unit axis.
  const torch::Tensor k = torch::stack({zero, -z, y, z, zero, -x, -y, x, zero}, 1).view({b, 3, 3});
  const torch::Tensor s = torch::sin(angle).view({b, 1, 1}), c = torch::cos(angle).view({b, 1, 1});
  const torch::Tensor eye = torch::eye(3, axis_angle.options()).expand({b, 3, 3});
  const torch::Tensor r = eye + s * k + (1 - c) * torch::matmul(k, k);
  torch::Tensor out = torch::zeros({b, 4, 4}, axis_angle.options());
  out.index_put_({Slice(), Slice(0, 3), Slice(0, 3)}, r);
  out.index_put_({Slice(), 3, 3}, 1.0);
  return out;
}

torch::Tensor TransformFromParameters(const torch::Tensor& axis_angle, const torch::Tensor& translation, bool invert) {
  using torch::indexing::Slice;
  torch::Tensor r = AxisAngleToMatrix(axis_angle).index({Slice(), Slice(0, 3), Slice(0, 3)});
  torch::Tensor t = translation.unsqueeze(2);  // [B, 3, 1]
  if (invert) {
    r = r.transpose(1, 2);
    t = -torch::matmul(r, t);
  }
  const int64_t b = axis_angle.size(0);
  torch::Tensor out = torch::zeros({b, 4, 4}, axis_angle.options());
  out.index_put_({Slice(), Slice(0, 3), Slice(0, 3)}, r);
  out.index_put_({Slice(), Slice(0, 3), Slice(3, 4)}, t);
  out.index_put_({Slice(), 3, 3}, 1.0);
  return out;
}

}  // namespace depth
