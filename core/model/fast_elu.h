// ELU for the bf16 inference path. LibTorch 1.13's bf16 ELU evaluates a full-precision expm1 per
// element and costs about eight ReLU passes (1.2 ms on 16x192x640, 6 % of the paper-size step);
// bfloat16 keeps 8 significant bits, so a short exp polynomial (AVX512, chosen at run time) gives
// the same bf16 values but for an occasional last-bit rounding difference.
#pragma once

#include <torch/torch.h>

namespace depth {

// out = elu(x) (alpha 1), `out` of x's shape, possibly a strided view (the interior of a padded
// tensor). The fast kernel runs for bf16 tensors whose channels are contiguous (channels_last) on a
// CPU with AVX512F/BW/VL; anything else goes to at::elu_out.
void EluOut(torch::Tensor& out, const torch::Tensor& x);

// Whether EluOut would take the fast kernel for these tensors on this CPU.
bool FastEluApplies(const torch::Tensor& out, const torch::Tensor& x);

}  // namespace depth
