#include "core/model/pose_net.h"

#include <c10/core/impl/LocalDispatchKeySet.h>

#include "core/geometry/pose.h"

namespace depth {
namespace nn = torch::nn;

PoseNetImpl::PoseNetImpl() {
  encoder_ = register_module("encoder", ResNetEncoder(6));
  squeeze_ = register_module("squeeze", nn::Conv2d(nn::Conv2dOptions(512, 256, 1)));
  pose0_ = register_module("pose0", nn::Conv2d(nn::Conv2dOptions(256, 256, 3).padding(1)));
  pose1_ = register_module("pose1", nn::Conv2d(nn::Conv2dOptions(256, 256, 3).padding(1)));
  pose2_ = register_module("pose2", nn::Conv2d(nn::Conv2dOptions(256, 6, 1)));
}

std::pair<torch::Tensor, torch::Tensor> PoseNetImpl::forward(const torch::Tensor& earlier, const torch::Tensor& later) {
  const torch::Tensor bottleneck = encoder_->forward(torch::cat({earlier, later}, 1)).back();
  torch::Tensor x = torch::relu(squeeze_(bottleneck));
  x = torch::relu(pose0_(x));
  x = torch::relu(pose1_(x));
  // The x0.01 keeps initial motions small, so early training sees near-identity warps.
  // Float32 whatever the network runs in (a bf16 pose would round the motion).
  const torch::Tensor out = 0.01 * pose2_(x).mean({2, 3}).to(torch::kFloat32);  // [B, 6]
  return {out.narrow(1, 0, 3), out.narrow(1, 3, 3)};
}

torch::Tensor PoseNetImpl::TargetToSource(const torch::Tensor& target, const torch::Tensor& source, int source_offset) {
  const bool earlier = source_offset < 0;
  auto [axis_angle, translation] = earlier ? forward(source, target) : forward(target, source);
  // The rotation in float32 even under mixed-precision training's autocast (which would run its
  // matrix products in bf16).
  const c10::impl::ExcludeDispatchKeyGuard no_autocast(c10::DispatchKey::AutocastCPU);
  return TransformFromParameters(axis_angle.to(torch::kFloat32), translation.to(torch::kFloat32), /*invert=*/earlier);
}

torch::Tensor PoseNetImpl::TranslationNorm(const torch::Tensor& earlier, const torch::Tensor& later) {
  return forward(earlier, later).second.norm(2, {1});
}

int64_t PoseNetImpl::Macs(int64_t h, int64_t w) const {
  const int64_t bh = h / 32, bw = w / 32;
  return encoder_->Macs(h, w) +
         (squeeze_->weight.numel() + pose0_->weight.numel() + pose1_->weight.numel() + pose2_->weight.numel()) * bh *
             bw;
}

}  // namespace depth
