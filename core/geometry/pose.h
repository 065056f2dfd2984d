// Rigid transforms from the pose network's 6-vector (axis-angle, translation).
#pragma once

#include <torch/torch.h>

namespace depth {

// Rodrigues' formula: axis-angle [B, 3] (angle = norm) to a homogeneous rotation [B, 4, 4].
torch::Tensor AxisAngleToMatrix(const torch::Tensor& axis_angle);

// [R | t] as [B, 4, 4], or its inverse [R^T | -R^T t] when invert is true (Monodepth2's
// transformation_from_parameters: the network is run on (earlier, later) frame order, so the
// transform for a previous source frame is inverted).
torch::Tensor TransformFromParameters(const torch::Tensor& axis_angle, const torch::Tensor& translation, bool invert);

}  // namespace depth
