// A convolution prepared once for inference through LibTorch's oneDNN prepacked operators
// (mkldnn_prepacked::conv2d_prepack / conv2d_run): its weights are reordered into oneDNN's blocked
// layout at load instead of at every call (at 96x320 the ResNet-18 encoder's late layers would spend
// more time reordering weights than computing), a batch norm that follows it is folded into its weight
// and bias, and a ReLU that follows it runs inside the convolution. Inference only: no autograd.
// With `int8`, the convolution runs in int8 instead (core/model/int8_conv.h), its input and output bf16.
#pragma once

#include <torch/torch.h>

#include <memory>
#include <vector>

namespace depth {

class Int8Conv;

// What a module packs its convolutions for: the activations' dtype, and whether the convolutions
// compute in int8 (bf16 activations only).
struct PackTarget {
  PackTarget(torch::ScalarType dtype = torch::kFloat32, bool int8 = false) : dtype(dtype), int8(int8) {}  // NOLINT
  torch::ScalarType dtype;
  bool int8;
};

class PackedConv {
 public:
  PackedConv() = default;

  // The convolution `conv` (float32 weights), optionally followed by `bn` (eval mode; may be null)
  // and a ReLU, packed for inputs of `target.dtype` in channels_last layout.
  static PackedConv Pack(const torch::nn::Conv2dImpl& conv, const torch::nn::BatchNorm2dImpl* bn, bool relu,
                         PackTarget target);

  bool defined() const { return !context_.isNone() || int8_ != nullptr; }
  // Whether x can run here (the packed dtype); otherwise the caller runs its unpacked modules.
  bool Accepts(const torch::Tensor& x) const { return defined() && x.scalar_type() == dtype_; }
  // x: [B, C, H, W] in the packed dtype, any layout (computed channels_last); the output is channels_last.
  torch::Tensor operator()(const torch::Tensor& x) const;

 private:
  c10::IValue context_;  // a torch.classes.mkldnn.ConvOpContext
  std::shared_ptr<const Int8Conv> int8_;
  torch::Tensor fallback_weight_, fallback_bias_;  // int8: for shapes without an int8 kernel
  std::vector<int64_t> stride_, padding_, dilation_;
  bool relu_ = false;
  torch::ScalarType dtype_ = torch::kFloat32;
};

}  // namespace depth
