// ResNet-18 encoder in torchvision's layout (module names conv1, bn1, layer1..layer4, so that
// torchvision weights load by name), without the classifier. Five feature levels:
// 64@H/2, 64@H/4, 128@H/8, 256@H/16, 512@H/32. Used by the depth network (3 channels, optionally
// with the sparse-depth stem of the completion setting) and by the pose network (6 channels).
#pragma once

#include <torch/torch.h>

#include <vector>

#include "core/model/packed_conv.h"

namespace depth {

// torchvision's BasicBlock: two 3x3 conv + BN, identity or 1x1-conv shortcut.
class BasicBlockImpl : public torch::nn::Module {
 public:
  BasicBlockImpl(int64_t in_channels, int64_t out_channels, int64_t stride);
  torch::Tensor forward(const torch::Tensor& x);
  // Multiply-accumulates for an input of h x w pixels.
  int64_t Macs(int64_t h, int64_t w) const;
  // Inference only: each convolution with its batch norm (and ReLU) as one PackedConv for inputs of
  // `dtype`; forward in eval mode then runs those. Training must not follow.
  void PackForInference(PackTarget target);

 private:
  int64_t stride_;
  PackedConv packed1_, packed2_, packed_downsample_;
  torch::nn::Conv2d conv1_{nullptr}, conv2_{nullptr};
  torch::nn::BatchNorm2d bn1_{nullptr}, bn2_{nullptr};
  torch::nn::Sequential downsample_{nullptr};  // null when the shortcut is the identity
};
TORCH_MODULE(BasicBlock);

class ResNetEncoderImpl : public torch::nn::Module {
 public:
  // in_channels: 3 for one RGB frame, 6 for two stacked frames (pose network).
  // sparse_stem_channels > 0 adds the completion setting's sparse-depth stem: the RGB stem then
  // gives 64 - sparse_stem_channels channels and the sparse stem the rest, concatenated at H/2.
  // sparse_inputs: channels of the sparse input (2: scaled depth and mask; 3: plus a dense fill).
  explicit ResNetEncoderImpl(int64_t in_channels = 3, int64_t sparse_stem_channels = 0, int64_t sparse_inputs = 2);

  // image: [B, in_channels, H, W], values in [0, 1] (normalised inside as (x - 0.45) / 0.225).
  // sparse: [B, sparse_inputs, H, W] (scaled depth, validity mask[, scaled fill]); required iff the
  // sparse stem exists.
  // Returns the five feature levels, finest first.
  std::vector<torch::Tensor> forward(const torch::Tensor& image, const torch::Tensor& sparse = {});

  int64_t Macs(int64_t h, int64_t w) const;
  bool has_sparse_stem() const { return !sparse_conv1_.is_empty(); }
  // Inference only: the stems as PackedConvs (the blocks pack themselves; see BasicBlockImpl).
  void PackForInference(PackTarget target);

 private:
  // conv + bn + ReLU of a stem, packed or not.
  torch::Tensor Stem(const torch::Tensor& x, const PackedConv& packed, torch::nn::Conv2d& conv,
                     torch::nn::BatchNorm2d& bn);

  PackedConv packed_stem_, packed_sparse1_, packed_sparse2_;
  torch::nn::Conv2d conv1_{nullptr};
  torch::nn::BatchNorm2d bn1_{nullptr};
  torch::nn::Conv2d sparse_conv1_{nullptr}, sparse_conv2_{nullptr};
  torch::nn::BatchNorm2d sparse_bn1_{nullptr}, sparse_bn2_{nullptr};
  torch::nn::Sequential layer1_{nullptr}, layer2_{nullptr}, layer3_{nullptr}, layer4_{nullptr};
};
TORCH_MODULE(ResNetEncoder);

// He (fan-out, ReLU) initialisation for every convolution in `module`, BN to (1, 0): torchvision's.
void InitResNetWeights(torch::nn::Module& module);

}  // namespace depth
