// Pose network: a separate ResNet-18 over two stacked frames (6 channels) and Monodepth2's pose
// decoder (1x1 squeeze, two 3x3 convs, 1x1 to 6 values, spatial mean, x0.01), giving axis-angle
// and translation of the relative camera motion.
#pragma once

#include <torch/torch.h>

#include "core/model/resnet_encoder.h"

namespace depth {

class PoseNetImpl : public torch::nn::Module {
 public:
  PoseNetImpl();

  // Motion parameters between two frames [B, 3, H, W] given in temporal order (earlier, later).
  // Returns (axis_angle [B, 3], translation [B, 3]).
  std::pair<torch::Tensor, torch::Tensor> forward(const torch::Tensor& earlier, const torch::Tensor& later);

  // The 4x4 transform [B, 4, 4] taking points of the target frame into the source frame at
  // temporal offset `source_offset` (-1: previous, +1: next), following Monodepth2: the network
  // always sees the pair in temporal order, and the previous frame's transform is inverted.
  torch::Tensor TargetToSource(const torch::Tensor& target, const torch::Tensor& source, int source_offset);

  // |translation| [B] of the motion from `earlier` to `later`, in the depth network's units (the two
  // train together): what a session's odometry scale compares with the distance travelled.
  torch::Tensor TranslationNorm(const torch::Tensor& earlier, const torch::Tensor& later);

  int64_t Macs(int64_t h, int64_t w) const;

 private:
  ResNetEncoder encoder_{nullptr};
  torch::nn::Conv2d squeeze_{nullptr}, pose0_{nullptr}, pose1_{nullptr}, pose2_{nullptr};
};
TORCH_MODULE(PoseNet);

}  // namespace depth
