#include "core/model/inference_precision.h"

#include "absl/strings/str_cat.h"
#include "core/model/conv_lstm.h"
#include "core/model/depth_decoder.h"
#include "core/model/fast_kernels.h"
#include "core/model/int8_conv.h"
#include "core/model/resnet_encoder.h"

namespace depth {
absl::StatusOr<InferencePrecision> ParseInferencePrecision(const std::string& name) {
  if (name == "fp32") return InferencePrecision::kFloat32;
  if (name == "bf16") return InferencePrecision::kBFloat16;
  if (name == "int8") return InferencePrecision::kInt8;
  return absl::InvalidArgumentError(absl::StrCat("precision '", name, "' is not fp32, bf16 or int8"));
}

std::string PrecisionName(InferencePrecision precision) {
  switch (precision) {
    case InferencePrecision::kBFloat16:
      return "bf16";
    case InferencePrecision::kInt8:
      return "int8";
    default:
      return "fp32";
  }
}

absl::Status CheckPrecisionSupported(InferencePrecision precision) {
  if (precision != InferencePrecision::kFloat32 && !CpuHasAvx512Bf16()) {
    return absl::FailedPreconditionError(
        absl::StrCat(PrecisionName(precision), " needs a CPU with AVX512-BF16; this one has none"));
  }
  if (precision == InferencePrecision::kInt8 && !CpuHasAvx512Vnni()) {
    return absl::FailedPreconditionError("int8 needs a CPU with AVX512-VNNI; this one has none");
  }
  return absl::OkStatus();
}

InferencePrecision FastestPrecision() {
  if (CheckPrecisionSupported(InferencePrecision::kInt8).ok()) return InferencePrecision::kInt8;
  return CpuHasAvx512Bf16() ? InferencePrecision::kBFloat16 : InferencePrecision::kFloat32;
}

void PackForInference(torch::nn::Module& module, PackTarget target) {
  torch::NoGradGuard no_grad;
  for (const std::shared_ptr<torch::nn::Module>& m : module.modules()) {
    if (auto* block = m->as<BasicBlockImpl>()) block->PackForInference(target);
    if (auto* encoder = m->as<ResNetEncoderImpl>()) encoder->PackForInference(target);
    if (auto* conv_block = m->as<ConvBlockImpl>()) conv_block->PackForInference(target);
    if (auto* lstm = m->as<ConvLstmCellImpl>()) lstm->PackForInference(target);
  }
}

void PrepareModule(torch::nn::Module& module, InferencePrecision precision) {
  torch::NoGradGuard no_grad;
  // Packing first, from the float32 weights (a folded batch norm is rounded to bf16 or int8 once).
  const bool float32 = precision == InferencePrecision::kFloat32;
  PackForInference(module, {float32 ? torch::kFloat32 : torch::kBFloat16, precision == InferencePrecision::kInt8});
  if (float32) return;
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
  const torch::ScalarType dtype = precision == InferencePrecision::kFloat32 ? torch::kFloat32 : torch::kBFloat16;
  return x.to(dtype).contiguous(torch::MemoryFormat::ChannelsLast);
}

}  // namespace depth
