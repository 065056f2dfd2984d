// Inference precision, a serving choice (the model file stays float32/float16/int8 storage):
//   fp32  float32, contiguous (NCHW) tensors
//   bf16  bfloat16 autocast with channels_last tensors: oneDNN's bf16 convolutions, needs the
//         CPU's AVX512-BF16 instructions (detected at run time)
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

// Lays the module's 4-D weights out as the precision wants (channels_last for bf16). Values unchanged.
void PrepareModule(torch::nn::Module& module, InferencePrecision precision);
// The same for an input batch [B, C, H, W].
torch::Tensor PrepareInput(const torch::Tensor& x, InferencePrecision precision);

// Turns bf16 autocast on for this thread while it lives (no-op for fp32). Autocast state is
// thread-local: take it on the thread that runs the forward pass.
class PrecisionGuard {
 public:
  explicit PrecisionGuard(InferencePrecision precision);
  ~PrecisionGuard();
  PrecisionGuard(const PrecisionGuard&) = delete;
  PrecisionGuard& operator=(const PrecisionGuard&) = delete;

 private:
  bool enabled_ = false;
  bool was_enabled_ = false;
  at::ScalarType was_dtype_ = at::kBFloat16;
};

}  // namespace depth
