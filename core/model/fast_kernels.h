// Hand-written kernels for the bf16 inference path, where LibTorch 1.13 has none or a slow one
// (each measured in docs/PERFORMANCE.md). Every one runs only for bf16, channels_last tensors
// outside autograd on a CPU with the AVX512 extensions it needs (checked at run time); its
// `...Applies` function says whether it would, and the callers keep LibTorch's operator otherwise.
#pragma once

#include <torch/torch.h>

#include <array>
#include <cstdint>
#include <optional>

namespace depth {

// Whether this CPU has AVX512_BF16 (CPUID leaf 7, sub-leaf 1).
bool CpuHasAvx512Bf16();

// ELU. LibTorch's bf16 ELU evaluates a full-precision expm1 per element and costs several ReLU
// passes, a visible part of the paper-size step; bfloat16 keeps 8 significant bits, so
// a short exp polynomial gives the same bf16 values but for an occasional last-bit rounding difference.
// out = elu(x) (alpha 1), `out` of x's shape, possibly a strided view (the interior of a padded
// tensor); anything the kernel does not take goes to at::elu_out.
void EluOut(torch::Tensor& out, const torch::Tensor& x);
bool FastEluApplies(const torch::Tensor& out, const torch::Tensor& x);

// A 3x3 convolution to one channel over an already padded input (the decoder's disparity head):
// padded [B, 16, H + 2, W + 2] bf16 channels_last -> float32 logits [B, 1, H, W], accumulated in
// float32 by AVX512_BF16 dot products. oneDNN runs this shape far slower than the same convolution
// to 16 output channels. Its weights are laid out once, when a model is packed.
struct HeadWeights {
  // nullopt unless weight is [1, 16, 3, 3]; weights rounded to bf16 as the packed convolutions' are.
  static std::optional<HeadWeights> Pack(const torch::Tensor& weight, const torch::Tensor& bias);
  std::array<uint16_t, 9 * 32> taps;     // per tap its 16 channels' bf16 bits, twice (two pixels a dot product)
  std::array<float, 9 * 16> taps_float;  // the same weights as floats, for a row's scalar tail
  float bias = 0;
};
torch::Tensor SingleChannelConv3x3(const torch::Tensor& padded, const HeadWeights& weights);
bool SingleChannelConv3x3Applies(const torch::Tensor& padded);

// max_pool2d(x, 3, stride 2, padding 1), the ResNet stem's, on a dense bf16 channels_last tensor
// (LibTorch's own kernel for it runs well below memory speed). NaN does not propagate.
torch::Tensor MaxPool3x3Stride2(const torch::Tensor& x);
bool MaxPool3x3Stride2Applies(const torch::Tensor& x);

// out = relu(out + residual) in one pass (a ResNet block's end) for dense bf16 channels_last tensors
// of one shape; the sum is rounded to bf16 once, as LibTorch's add_ rounds it. Otherwise add_ and relu_.
void AddReluInPlace(torch::Tensor& out, const torch::Tensor& residual);

// The ConvLSTM cell's arithmetic after its gate convolution, in one pass: gates [B, 4H, h, w] bf16
// channels_last (input, forget, output gates, candidate), cell [B, H, h, w] float32 -> the new
// hidden and cell states, float32 channels_last. LibTorch needs eleven operator calls for it, whose
// cost on tensors this small is mostly dispatch.
enum class LstmActivationKind { kIdentity, kRelu, kElu };
struct LstmCellResult {
  torch::Tensor h, c;
};
LstmCellResult FusedLstmCell(const torch::Tensor& gates, const torch::Tensor& cell, LstmActivationKind activation);
bool FusedLstmCellApplies(const torch::Tensor& gates, const torch::Tensor& cell);

}  // namespace depth
