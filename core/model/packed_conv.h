// A convolution prepared once for inference through LibTorch's oneDNN prepacked operators
// (mkldnn_prepacked::conv2d_prepack / conv2d_run): its weights are reordered into oneDNN's blocked
// layout at load instead of at every call (at 96x320 the ResNet-18 encoder's late layers would spend
// more time reordering weights than computing), a batch norm that follows it is folded into its weight
// and bias, and a ReLU that follows it runs inside the convolution. Inference only: no autograd.
#pragma once

#include <torch/torch.h>

namespace depth {

class PackedConv {
 public:
  PackedConv() = default;

  // The convolution `conv` (float32 weights), optionally followed by `bn` (eval mode; may be null)
  // and a ReLU, packed for inputs of `dtype` in channels_last layout.
  static PackedConv Pack(const torch::nn::Conv2dImpl& conv, const torch::nn::BatchNorm2dImpl* bn, bool relu,
                         torch::ScalarType dtype);

  bool defined() const { return !context_.isNone(); }
  // Whether x can run here (the packed dtype); otherwise the caller runs its unpacked modules.
  bool Accepts(const torch::Tensor& x) const { return defined() && x.scalar_type() == dtype_; }
  // x: [B, C, H, W] in the packed dtype, any layout (computed channels_last); the output is channels_last.
  torch::Tensor operator()(const torch::Tensor& x) const;

 private:
  c10::IValue context_;  // a torch.classes.mkldnn.ConvOpContext
  torch::ScalarType dtype_ = torch::kFloat32;
};

}  // namespace depth
