// Inference precision, a serving choice (the model file stays float32/float16/int8 storage):
//   fp32  float32 convolutions
//   bf16  bfloat16 convolutions (oneDNN's), needs the CPU's AVX512-BF16 instructions (detected at
//         run time). Batch norm statistics, the recurrent state and the disparity heads' sigmoid
//         stay float32.
//   int8  int8 convolutions (oneDNN's, on AVX512-VNNI: core/model/int8_conv.h), everything else as bf16
//         (needs AVX512-BF16 too); the disparity heads stay bf16.
// All run channels_last activations through convolutions packed once at load (PackedConv).
#pragma once

#include <torch/torch.h>

#include <string>

#include "absl/status/statusor.h"
#include "core/model/packed_conv.h"

namespace depth {

enum class InferencePrecision { kFloat32, kBFloat16, kInt8 };

absl::StatusOr<InferencePrecision> ParseInferencePrecision(const std::string& name);  // "fp32", "bf16", "int8"
std::string PrecisionName(InferencePrecision precision);
// FAILED_PRECONDITION when this CPU cannot run `precision` fast.
absl::Status CheckPrecisionSupported(InferencePrecision precision);
// The precision `auto` chooses, the fastest this CPU supports: int8 (within 1 % of bf16's abs_rel on
// the drives, docs/PERFORMANCE.md), else bf16, else fp32.
InferencePrecision FastestPrecision();

// Packs the module's convolutions for the precision (PackForInference) and, for bf16 and int8, casts the
// rest to bf16 once, so that no forward pass converts or reorders weights. An inference-only
// change: do not train the module after it (eval mode would keep answering with the packed weights).
void PrepareModule(torch::nn::Module& module, InferencePrecision precision);
// Every encoder block, stem, decoder block and ConvLSTM in `module` packs its convolutions for
// eval-mode inputs of `dtype` in channels_last layout (core/model/packed_conv.h).
void PackForInference(torch::nn::Module& module, PackTarget target);
// An input batch [B, C, H, W] in the precision's dtype and layout.
torch::Tensor PrepareInput(const torch::Tensor& x, InferencePrecision precision);

}  // namespace depth
