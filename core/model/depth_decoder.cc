#include "core/model/depth_decoder.h"

#include <ATen/Parallel.h>

#include <cmath>
#include <cstring>
#include <string>

#include "core/model/fast_kernels.h"

namespace depth {
namespace {
constexpr int64_t kDecoderChannels[5] = {16, 32, 64, 128, 256};
}  // namespace

ConvBlockImpl::ConvBlockImpl(int64_t in_channels, int64_t out_channels, bool elu) : elu_(elu) {
  conv_ = register_module("conv", torch::nn::Conv2d(torch::nn::Conv2dOptions(in_channels, out_channels, 3)));
}

namespace {

// ReflectBorder for a dense channels_last tensor outside autograd, by pointer: each border pixel is
// C contiguous values. At the shipped size the generic version's 4 copies and 12 views per tensor
// cost more in dispatch than in bytes, a noticeable part of the step (docs/PERFORMANCE.md).
bool ReflectBorderChannelsLast(torch::Tensor& padded) {
  if (padded.requires_grad() || !padded.is_contiguous(torch::MemoryFormat::ChannelsLast)) return false;
  const int64_t batch = padded.size(0), rows = padded.size(2), cols = padded.size(3);
  const int64_t h = rows - 2, w = cols - 2;
  const size_t pixel = static_cast<size_t>(padded.size(1)) * padded.element_size();
  char* const data = static_cast<char*>(padded.data_ptr());
  for (int64_t n = 0; n < batch; ++n) {
    char* const image = data + static_cast<size_t>(n * rows * cols) * pixel;
    const auto at = [&](int64_t y, int64_t x) { return image + static_cast<size_t>(y * cols + x) * pixel; };
    std::memcpy(at(0, 1), at(2, 1), static_cast<size_t>(w) * pixel);
    std::memcpy(at(h + 1, 1), at(h - 1, 1), static_cast<size_t>(w) * pixel);
    for (int64_t y = 0; y < rows; ++y) {
      std::memcpy(at(y, 0), at(y, 2), pixel);
      std::memcpy(at(y, w + 1), at(y, w - 1), pixel);
    }
  }
  return true;
}

// Fills the one-pixel border of `padded` ([B, C, H + 2, W + 2]) by mirroring its interior, as
// reflection padding does: the two border rows first, then (from the padded rows, so that the
// corners reflect too) the two border columns.
void ReflectBorder(torch::Tensor& padded) {
  if (ReflectBorderChannelsLast(padded)) return;
  const int64_t h = padded.size(2) - 2, w = padded.size(3) - 2;
  padded.narrow(2, 0, 1).narrow(3, 1, w).copy_(padded.narrow(2, 2, 1).narrow(3, 1, w));
  padded.narrow(2, h + 1, 1).narrow(3, 1, w).copy_(padded.narrow(2, h - 1, 1).narrow(3, 1, w));
  padded.narrow(3, 0, 1).copy_(padded.narrow(3, 2, 1));
  padded.narrow(3, w + 1, 1).copy_(padded.narrow(3, w - 1, 1));
}

torch::Tensor EmptyPadded(const torch::Tensor& like, int64_t channels, int64_t h, int64_t w) {
  return torch::empty({like.size(0), channels, h + 2, w + 2},
                      like.options().memory_format(like.suggest_memory_format()));
}

}  // namespace

torch::Tensor ReflectionPad1(const torch::Tensor& x) {
  if (x.scalar_type() == torch::kFloat32) return torch::reflection_pad2d(x, {1, 1, 1, 1});
  // LibTorch 1.13 has no bf16 reflection padding on the CPU: one copy into the interior, then the border.
  const int64_t h = x.size(2), w = x.size(3);
  TORCH_CHECK(h >= 2 && w >= 2, "reflection padding needs at least 2x2, got ", x.sizes());
  torch::Tensor out = EmptyPadded(x, x.size(1), h, w);
  out.narrow(2, 1, h).narrow(3, 1, w).copy_(x);
  ReflectBorder(out);
  return out;
}

namespace {

// UpsampleConcatPad's interior for dense channels_last tensors outside autograd, by pointer: each
// output pixel is its input pixel's channels then its skip pixel's, written once. LibTorch's
// broadcast copy through a 6-d view runs far below memory speed (docs/PERFORMANCE.md).
bool UpsampleConcatChannelsLast(const torch::Tensor& x, const torch::Tensor& skip, torch::Tensor& out) {
  const auto cl = torch::MemoryFormat::ChannelsLast;
  if (x.requires_grad() || !x.is_contiguous(cl) || !out.is_contiguous(cl) ||
      (skip.defined() && (skip.requires_grad() || !skip.is_contiguous(cl) || skip.scalar_type() != x.scalar_type()))) {
    return false;
  }
  const int64_t b = x.size(0), h = x.size(2), w = x.size(3), cols = out.size(3);
  const size_t es = x.element_size();
  const size_t up_bytes = static_cast<size_t>(x.size(1)) * es;
  const size_t skip_bytes = skip.defined() ? static_cast<size_t>(skip.size(1)) * es : 0;
  const size_t out_pixel = up_bytes + skip_bytes;
  const char* const src = static_cast<const char*>(x.data_ptr());
  const char* const skip_src = skip.defined() ? static_cast<const char*>(skip.data_ptr()) : nullptr;
  char* const dst = static_cast<char*>(out.data_ptr());
  at::parallel_for(0, b * 2 * h, 8, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {  // r: an output row of the interior
      const int64_t n = r / (2 * h), y = r % (2 * h);
      const char* in_row = src + static_cast<size_t>((n * h + y / 2) * w) * up_bytes;
      const char* skip_row = skip_src ? skip_src + static_cast<size_t>((n * 2 * h + y) * 2 * w) * skip_bytes : nullptr;
      char* out_row = dst + (static_cast<size_t>((n * (2 * h + 2) + y + 1) * cols) + 1) * out_pixel;
      for (int64_t xo = 0; xo < 2 * w; ++xo) {
        std::memcpy(out_row + xo * out_pixel, in_row + (xo / 2) * up_bytes, up_bytes);
        if (skip_row) std::memcpy(out_row + xo * out_pixel + up_bytes, skip_row + xo * skip_bytes, skip_bytes);
      }
    }
  });
  return true;
}

}  // namespace

torch::Tensor UpsampleConcatPad(const torch::Tensor& x, const torch::Tensor& skip) {
  const int64_t b = x.size(0), c = x.size(1), h = x.size(2), w = x.size(3);
  const int64_t skip_channels = skip.defined() ? skip.size(1) : 0;
  TORCH_CHECK(!skip.defined() || (skip.size(0) == b && skip.size(2) == 2 * h && skip.size(3) == 2 * w), "skip feature ",
              skip.sizes(), " does not fit twice ", x.sizes());
  torch::Tensor out = EmptyPadded(x, c + skip_channels, 2 * h, 2 * w);
  if (UpsampleConcatChannelsLast(x, skip, out)) {
    ReflectBorder(out);
    return out;
  }
  torch::Tensor interior = out.narrow(2, 1, 2 * h).narrow(3, 1, 2 * w);
  // The upsampled channels seen as [B, C, h, 2, w, 2]: each input pixel broadcast to its 2x2 block.
  torch::Tensor up = interior.narrow(1, 0, c);
  const std::vector<int64_t> blocks = {b, c, h, 2, w, 2};
  const auto st = up.strides();
  up.as_strided(blocks, {st[0], st[1], 2 * st[2], st[2], 2 * st[3], st[3]})
      .copy_(x.unsqueeze(3).unsqueeze(5).expand(blocks));
  if (skip.defined()) interior.narrow(1, c, skip_channels).copy_(skip);
  ReflectBorder(out);
  return out;
}

namespace {

// A head's disparity from its logits, in float32 whatever the convolutions ran in; with a prior
// (completion), the logits are a correction to the prior's, pooled to the head's resolution.
torch::Tensor Disparity(const torch::Tensor& head, const torch::Tensor& prior_logit, double correction_scale) {
  torch::Tensor logit = head.to(torch::kFloat32);
  if (prior_logit.defined()) {
    if (correction_scale != 1.0) logit = logit * correction_scale;
    const bool same_size = prior_logit.size(2) == logit.size(2) && prior_logit.size(3) == logit.size(3);
    logit = logit + (same_size ? prior_logit : torch::adaptive_avg_pool2d(prior_logit, {logit.size(2), logit.size(3)}));
  }
  return torch::sigmoid(logit);
}

}  // namespace

torch::Tensor EluPad(const torch::Tensor& x) {
  if (x.requires_grad()) return ReflectionPad1(torch::elu(x));  // out= functions do not record autograd
  const int64_t h = x.size(2), w = x.size(3);
  TORCH_CHECK(h >= 2 && w >= 2, "reflection padding needs at least 2x2, got ", x.sizes());
  torch::Tensor out = EmptyPadded(x, x.size(1), h, w);
  torch::Tensor interior = out.narrow(2, 1, h).narrow(3, 1, w);
  EluOut(interior, x);
  ReflectBorder(out);
  return out;
}

torch::Tensor ConvBlockImpl::forward(const torch::Tensor& x) { return ForwardPadded(ReflectionPad1(x)); }

void ConvBlockImpl::PackForInference(PackTarget target) {
  packed_ = PackedConv::Pack(*conv_, nullptr, /*relu=*/false, target);
  head_ = target.dtype == torch::kBFloat16 ? HeadWeights::Pack(conv_->weight, conv_->bias) : std::nullopt;
}

torch::Tensor ConvBlockImpl::Convolve(const torch::Tensor& padded) {
  if (is_training()) return conv_(padded);
  // A disparity head in bf16 gives float32 logits (its sums are float32 anyway; Disparity wants them).
  if (head_ && SingleChannelConv3x3Applies(padded)) return SingleChannelConv3x3(padded, *head_);
  return packed_.Accepts(padded) ? packed_(padded) : conv_(padded);
}

torch::Tensor ConvBlockImpl::ForwardPadded(const torch::Tensor& padded) {
  torch::Tensor y = Convolve(padded);
  if (!elu_) return y;
  if (y.requires_grad()) return torch::elu(y);
  torch::Tensor out = torch::empty_like(y);
  EluOut(out, y);
  return out;
}

torch::Tensor ConvBlockImpl::ForwardPaddedToPadded(const torch::Tensor& padded) {
  TORCH_CHECK(elu_, "ForwardPaddedToPadded is for blocks with ELU");
  return EluPad(Convolve(padded));
}

DepthDecoderImpl::DepthDecoderImpl(std::array<int64_t, 5> enc) {
  for (int i = 4; i >= 0; --i) {
    const int64_t in0 = (i == 4) ? enc[4] : kDecoderChannels[i + 1];
    upconv0_[i] = register_module("upconv_" + std::to_string(i) + "_0", ConvBlock(in0, kDecoderChannels[i]));
    const int64_t in1 = kDecoderChannels[i] + (i > 0 ? enc[i - 1] : 0);
    upconv1_[i] = register_module("upconv_" + std::to_string(i) + "_1", ConvBlock(in1, kDecoderChannels[i]));
  }
  for (int s = 0; s < kNumScales; ++s) {
    dispconv_[s] = register_module("dispconv_" + std::to_string(s), ConvBlock(kDecoderChannels[s], 1, /*elu=*/false));
  }
  // Initialisation as Monodepth2's decoder (PyTorch's default: Kaiming-uniform with a = sqrt(5),
  // i.e. bound 1/sqrt(fan_in)). Full He initialisation here makes the ELU stack's activations grow so
  // that the sigmoid heads start saturated (a large share of pixels at disparity near 0 or 1), which
  // starves the photometric loss of gradient and lets self-supervised training collapse to a
  // constant disparity.
  torch::NoGradGuard no_grad;
  for (auto& p : named_parameters()) {
    if (p.key().find("weight") != std::string::npos) {
      torch::nn::init::kaiming_uniform_(p.value(), std::sqrt(5.0), torch::kFanIn, torch::kLeakyReLU);
    } else {
      p.value().zero_();
    }
  }
}

torch::ScalarType DepthDecoderImpl::ComputeDtype() const { return dispconv_[0]->weight().scalar_type(); }

void DepthDecoderImpl::ZeroHeads() {
  torch::NoGradGuard no_grad;
  for (auto& head : dispconv_)
    for (auto& p : head->parameters()) p.zero_();
}

std::vector<torch::Tensor> DepthDecoderImpl::forward(const std::vector<torch::Tensor>& features,
                                                     const torch::Tensor& prior_logit, double correction_scale) {
  TORCH_CHECK(features.size() == 5, "decoder expects 5 feature levels, got ", features.size());
  std::vector<torch::Tensor> disparities(kNumScales);
  if (!is_training()) {
    disparities[0] = InferFullResolution(features, prior_logit, correction_scale);
    return disparities;
  }
  torch::Tensor x = features[4];
  for (int i = 4; i >= 0; --i) {
    x = upconv0_[i]->forward(x);
    const torch::Tensor skip = i > 0 ? features[i - 1] : torch::Tensor();
    x = torch::upsample_nearest2d(x, {x.size(2) * 2, x.size(3) * 2});
    if (skip.defined()) x = torch::cat({x, skip}, 1);
    x = upconv1_[i]->forward(x);
    if (i < kNumScales) {
      disparities[i] = Disparity(dispconv_[i]->forward(x), prior_logit, correction_scale);
    }
  }
  return disparities;
}

torch::Tensor DepthDecoderImpl::InferFullResolution(const std::vector<torch::Tensor>& features,
                                                    const torch::Tensor& prior_logit, double correction_scale) {
  // The same values as training's path, with fewer passes over memory: every tensor a convolution
  // reads is written padded in the pass that produces it (upsample + concatenate + pad in one,
  // ELU + pad in one), and only the full-resolution head is computed.
  torch::Tensor padded = ReflectionPad1(features[4]);
  for (int i = 4; i >= 0; --i) {
    const torch::Tensor skip = i > 0 ? features[i - 1] : torch::Tensor();
    padded = upconv1_[i]->ForwardPaddedToPadded(UpsampleConcatPad(upconv0_[i]->ForwardPadded(padded), skip));
  }
  return Disparity(dispconv_[0]->ForwardPadded(padded), prior_logit, correction_scale);
}

int64_t DepthDecoderImpl::Macs(int64_t h, int64_t w) const {
  int64_t macs = 0;
  for (int i = 4; i >= 0; --i) {
    const int64_t in_div = int64_t{1} << (i + 1), out_div = int64_t{1} << i;
    macs += upconv0_[i]->Macs(h / in_div, w / in_div) + upconv1_[i]->Macs(h / out_div, w / out_div);
    if (i < kNumScales) macs += dispconv_[i]->Macs(h / out_div, w / out_div);
  }
  return macs;
}

}  // namespace depth
