// Inference precision, a serving choice (the model file stays float32/float16/int8 storage):
//   fp32  float32, contiguous (NCHW) tensors
//   bf16  convolution weights cast to bfloat16 once, channels_last activations: oneDNN's bf16
//         convolutions, needs the CPU's AVX512-BF16 instructions (detected at run time). Batch norm
//         statistics, the recurrent state and the disparity heads' sigmoid stay float32.
#pragma once

#include <torch/torch.h>

#include <string>

#include "absl/status/statusor.h"

namespace depth {

enum class InferencePrecision { kFloat32, kBFloat16 };

absl::StatusOr<InferencePrecision> ParseInferencePrecision(const std::string& name);  // "fp32", "bf16"
std::string PrecisionName(InferencePrecision precision);
// FAILED_PRECONDITION when this CPU cannot run `precision` fast.
absl::Status CheckPrecisionSupported(InferencePrecision precision);
// The fastest precision this CPU supports.
InferencePrecision FastestPrecision();

// Casts the module's convolutions to the precision once (bf16, channels_last; no-op for fp32), so
// that no forward pass converts weights. An inference-only change: do not train the module after it.
void PrepareModule(torch::nn::Module& module, InferencePrecision precision);
// An input batch [B, C, H, W] in the precision's dtype and layout.
torch::Tensor PrepareInput(const torch::Tensor& x, InferencePrecision precision);

}  // namespace depth
