#include "core/model/inference_precision.h"

#include "absl/strings/str_cat.h"
#include "core/model/conv_lstm.h"
#include "core/model/depth_decoder.h"
#include "core/model/fast_kernels.h"
#include "core/model/resnet_encoder.h"

namespace depth {
absl::StatusOr<InferencePrecision> ParseInferencePrecision(const std::string& name) {
  if (name == "fp32") return InferencePrecision::kFloat32;
  if (name == "bf16") return InferencePrecision::kBFloat16;
  return absl::InvalidArgumentError(absl::StrCat("precision '", name, "' is not fp32 or bf16"));
}

std::string PrecisionName(InferencePrecision precision) {
  return precision == InferencePrecision::kBFloat16 ? "bf16" : "fp32";
}

absl::Status CheckPrecisionSupported(InferencePrecision precision) {
  if (precision == InferencePrecision::kBFloat16 && !CpuHasAvx512Bf16()) {
    return absl::FailedPreconditionError("bf16 needs a CPU with AVX512-BF16; this one has none");
  }
  return absl::OkStatus();
}

InferencePrecision FastestPrecision() {
  return CpuHasAvx512Bf16() ? InferencePrecision::kBFloat16 : InferencePrecision::kFloat32;
}

void PackForInference(torch::nn::Module& module, torch::ScalarType dtype) {
  torch::NoGradGuard no_grad;
  for (const std::shared_ptr<torch::nn::Module>& m : module.modules()) {
    if (auto* block = m->as<BasicBlockImpl>()) block->PackForInference(dtype);
    if (auto* encoder = m->as<ResNetEncoderImpl>()) encoder->PackForInference(dtype);
    if (auto* conv_block = m->as<ConvBlockImpl>()) conv_block->PackForInference(dtype);
    if (auto* lstm = m->as<ConvLstmCellImpl>()) lstm->PackForInference(dtype);
  }
}

void PrepareModule(torch::nn::Module& module, InferencePrecision precision) {
  torch::NoGradGuard no_grad;
  // Packing first, from the float32 weights (a folded batch norm is rounded to bf16 once).
  PackForInference(module, precision == InferencePrecision::kBFloat16 ? torch::kBFloat16 : torch::kFloat32);
  if (precision != InferencePrecision::kBFloat16) return;
  // The modules' own weights too: the pose decoder is not packed, and the network reads the dtype it
  // runs in from them (DepthDecoder::ComputeDtype).
  for (const std::shared_ptr<torch::nn::Module>& m : module.modules()) {
    auto* conv = m->as<torch::nn::Conv2dImpl>();
    if (conv == nullptr) continue;
    conv->weight.set_data(conv->weight.to(torch::kBFloat16).contiguous(torch::MemoryFormat::ChannelsLast));
    if (conv->bias.defined()) conv->bias.set_data(conv->bias.to(torch::kBFloat16));
  }
}

torch::Tensor PrepareInput(const torch::Tensor& x, InferencePrecision precision) {
  if (x.dim() != 4) return x;
  const torch::ScalarType dtype = precision == InferencePrecision::kBFloat16 ? torch::kBFloat16 : torch::kFloat32;
  return x.to(dtype).contiguous(torch::MemoryFormat::ChannelsLast);
}

}  // namespace depth
