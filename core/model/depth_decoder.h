// Monodepth2-style depth decoder: five up-convolution stages (channels 256, 128, 64, 32, 16),
// each a reflection-padded 3x3 conv + ELU, nearest x2 upsampling, concatenation with the encoder
// skip feature, another conv + ELU; sigmoid disparity heads at scales 0-3 (full, 1/2, 1/4, 1/8).
// With a 512-channel bottleneck it has 3,152,724 parameters.
#pragma once

#include <torch/torch.h>

#include <array>
#include <optional>
#include <vector>

#include "core/model/fast_kernels.h"
#include "core/model/packed_conv.h"

namespace depth {

// Pads [B, C, H, W] by one pixel on each side, mirroring (as PyTorch's reflection padding), in any dtype.
torch::Tensor ReflectionPad1(const torch::Tensor& x);
// ReflectionPad1(cat(upsample_nearest2d(x, 2x), skip)) in one pass; skip may be undefined.
torch::Tensor UpsampleConcatPad(const torch::Tensor& x, const torch::Tensor& skip);
// ReflectionPad1(elu(x)) in one pass.
torch::Tensor EluPad(const torch::Tensor& x);

// Reflection-padded 3x3 convolution followed (optionally) by ELU.
class ConvBlockImpl : public torch::nn::Module {
 public:
  ConvBlockImpl(int64_t in_channels, int64_t out_channels, bool elu = true);
  torch::Tensor forward(const torch::Tensor& x);
  // The same on an input padded already.
  torch::Tensor ForwardPadded(const torch::Tensor& padded);
  // ReflectionPad1(ForwardPadded(padded)), for a block with ELU whose output the next block reads
  // padded: the activation is written straight into the padded tensor.
  torch::Tensor ForwardPaddedToPadded(const torch::Tensor& padded);
  int64_t Macs(int64_t h, int64_t w) const { return conv_->weight.numel() * h * w; }
  const torch::Tensor& weight() const { return conv_->weight; }
  // Inference only: the convolution as a PackedConv for inputs of `dtype` (eval mode runs it).
  void PackForInference(PackTarget target);

 private:
  torch::Tensor Convolve(const torch::Tensor& padded);

  bool elu_;
  PackedConv packed_;
  std::optional<HeadWeights> head_;  // a one-channel bf16 head's weights for SingleChannelConv3x3
  torch::nn::Conv2d conv_{nullptr};
};
TORCH_MODULE(ConvBlock);

class DepthDecoderImpl : public torch::nn::Module {
 public:
  static constexpr int kNumScales = 4;

  // encoder_channels: the five feature levels' channels; the last is the bottleneck (the ConvLSTM
  // hidden size in the recurrent variant).
  explicit DepthDecoderImpl(std::array<int64_t, 5> encoder_channels);

  // features: the five levels, finest first. Returns sigmoid disparities (float32), index = scale
  // (0: full input resolution, 3: 1/8); in eval mode only scale 0 (the others are undefined). prior_logit ([B, 1, H, W]
  // at full resolution), when given, is added (resized) to each head's logit, scaled by correction_scale, before the
  // sigmoid.
  std::vector<torch::Tensor> forward(const std::vector<torch::Tensor>& features, const torch::Tensor& prior_logit = {},
                                     double correction_scale = 1.0);

  // The dtype its convolutions run in.
  torch::ScalarType ComputeDtype() const;

  // Zeroes the heads' last convolutions, so that with a prior the untrained decoder answers it.
  void ZeroHeads();

  int64_t Macs(int64_t h, int64_t w) const;

 private:
  // Eval mode's path: the full-resolution disparity only.
  torch::Tensor InferFullResolution(const std::vector<torch::Tensor>& features, const torch::Tensor& prior_logit,
                                    double correction_scale);

  std::array<ConvBlock, 5> upconv0_{nullptr, nullptr, nullptr, nullptr, nullptr};
  std::array<ConvBlock, 5> upconv1_{nullptr, nullptr, nullptr, nullptr, nullptr};
  std::array<ConvBlock, kNumScales> dispconv_{nullptr, nullptr, nullptr, nullptr};
};
TORCH_MODULE(DepthDecoder);

}  // namespace depth
