#include "core/model/packed_conv.h"

#include <ATen/Parallel.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <omp.h>

#include "core/model/int8_conv.h"

#include <atomic>
#include <string>
#include <utility>
#include <vector>

namespace depth {
namespace {

// LibTorch registers these operators (ATen/native/mkldnn/ConvPrepack) but installs no C++ header
// for their context type, so they are called boxed, the context held as an IValue.
const c10::OperatorHandle& PrepackOp() {
  static const c10::OperatorHandle op =
      c10::Dispatcher::singleton().findSchemaOrThrow("mkldnn_prepacked::conv2d_prepack", "");
  return op;
}

const c10::OperatorHandle& RunOp() {
  static const c10::OperatorHandle op =
      c10::Dispatcher::singleton().findSchemaOrThrow("mkldnn_prepacked::conv2d_run", "");
  return op;
}

std::vector<int64_t> Pair(const torch::ExpandingArray<2>& a) { return {(*a)[0], (*a)[1]}; }

// The weight and bias of `conv` followed by `bn` in eval mode as one convolution, in float32:
// w' = w * gamma / sqrt(var + eps), b' = (b - mean) * gamma / sqrt(var + eps) + beta.
std::pair<torch::Tensor, torch::Tensor> FoldBatchNorm(const torch::nn::Conv2dImpl& conv,
                                                      const torch::nn::BatchNorm2dImpl& bn) {
  torch::NoGradGuard no_grad;
  const int64_t channels = conv.weight.size(0);
  TORCH_CHECK(bn.running_mean.defined() && bn.running_mean.numel() == channels, "batch norm of ",
              bn.running_mean.numel(), " channels after a convolution of ", channels);
  const auto f32 = [](const torch::Tensor& t) { return t.detach().to(torch::kFloat32); };
  const torch::Tensor gamma = bn.weight.defined() ? f32(bn.weight) : torch::ones({channels});
  const torch::Tensor beta = bn.bias.defined() ? f32(bn.bias) : torch::zeros({channels});
  const torch::Tensor scale = gamma * torch::rsqrt(f32(bn.running_var) + bn.options.eps());
  const torch::Tensor bias = conv.bias.defined() ? f32(conv.bias) : torch::zeros({channels});
  return {f32(conv.weight) * scale.view({-1, 1, 1, 1}), (bias - f32(bn.running_mean)) * scale + beta};
}

}  // namespace

PackedConv PackedConv::Pack(const torch::nn::Conv2dImpl& conv, const torch::nn::BatchNorm2dImpl* bn, bool relu,
                            PackTarget target) {
  const torch::ScalarType dtype = target.dtype;
  torch::NoGradGuard no_grad;
  const torch::nn::detail::ConvNdOptions<2>& o = conv.options;
  TORCH_CHECK(!o.transposed() && c10::holds_alternative<torch::enumtype::kZeros>(o.padding_mode()) &&
                  c10::holds_alternative<torch::ExpandingArray<2>>(o.padding()),
              "PackedConv packs plain zero-padded convolutions");
  torch::Tensor weight = conv.weight.detach().to(torch::kFloat32);
  torch::Tensor bias = conv.bias.defined() ? conv.bias.detach().to(torch::kFloat32) : torch::Tensor();
  if (bn != nullptr) std::tie(weight, bias) = FoldBatchNorm(conv, *bn);

  if (target.int8) {
    TORCH_CHECK(dtype == torch::kBFloat16 && o.groups() == 1, "int8 convolutions take bf16 inputs, no groups");
    Int8Conv::Geometry g;
    g.out_channels = o.out_channels();
    g.in_channels = o.in_channels();
    g.kernel_h = (*o.kernel_size())[0];
    g.kernel_w = (*o.kernel_size())[1];
    g.stride_h = (*o.stride())[0];
    g.stride_w = (*o.stride())[1];
    const auto& padding = c10::get<torch::ExpandingArray<2>>(o.padding());
    g.pad_h = (*padding)[0];
    g.pad_w = (*padding)[1];
    g.dilation_h = (*o.dilation())[0];
    g.dilation_w = (*o.dilation())[1];
    const torch::Tensor w = weight.contiguous();
    const torch::Tensor b = bias.defined() ? bias.contiguous() : torch::Tensor();
    // For a shape oneDNN has no int8 kernel for: LibTorch's bf16 convolution (not prepacked: a
    // second packed copy of every convolution measurably slows the int8 ones down).
    PackedConv packed;
    packed.dtype_ = dtype;
    packed.fallback_weight_ = w.to(dtype);
    packed.fallback_bias_ = b.defined() ? b.to(dtype) : torch::Tensor();
    packed.stride_ = Pair(o.stride());
    packed.padding_ = Pair(padding);
    packed.dilation_ = Pair(o.dilation());
    packed.relu_ = relu;
    packed.int8_ =
        std::make_shared<const Int8Conv>(g, w.data_ptr<float>(), b.defined() ? b.data_ptr<float>() : nullptr, relu);
    return packed;
  }
  // The planned input size only picks oneDNN's weight layout, which at these shapes does not depend
  // on the image size (a 16x16 plan runs as fast as one for the real 3x10 ... 96x320 input).
  const int64_t plan = 32;
  torch::jit::Stack stack;
  stack.emplace_back(weight.to(dtype).contiguous(torch::MemoryFormat::ChannelsLast));
  // The bias stays float32: oneDNN adds it to the float32 accumulator, so a folded batch norm's
  // shift is not rounded to bf16.
  stack.emplace_back(bias.defined() ? c10::IValue(bias) : c10::IValue());
  stack.emplace_back(Pair(o.stride()));
  stack.emplace_back(Pair(c10::get<torch::ExpandingArray<2>>(o.padding())));
  stack.emplace_back(Pair(o.dilation()));
  stack.emplace_back(o.groups());
  stack.emplace_back(std::vector<int64_t>{1, o.in_channels(), plan, plan});
  stack.emplace_back(std::string(relu ? "relu" : "none"));
  PrepackOp().callBoxed(&stack);
  PackedConv packed;
  packed.context_ = std::move(stack.at(0));
  packed.dtype_ = dtype;
  return packed;
}

torch::Tensor PackedConv::operator()(const torch::Tensor& x) const {
  TORCH_CHECK(Accepts(x), "PackedConv for ", dtype_, " got a ", x.scalar_type(), " input");
  if (int8_) {
    TORCH_CHECK(x.size(1) == int8_->geometry().in_channels, "int8 convolution of ", int8_->geometry().in_channels,
                " channels got ", x.size(1));
    const torch::Tensor in = x.contiguous(torch::MemoryFormat::ChannelsLast);
    const int64_t n = in.size(0), h = in.size(2), w = in.size(3);
    const auto [oh, ow] = int8_->OutputSize(h, w);
    torch::Tensor out = torch::empty({n, int8_->geometry().out_channels, oh, ow},
                                     in.options().memory_format(torch::MemoryFormat::ChannelsLast));
    const auto* src = reinterpret_cast<const uint16_t*>(in.data_ptr<at::BFloat16>());
    auto* dst = reinterpret_cast<uint16_t*>(out.data_ptr<at::BFloat16>());
    // One image at a time: each has its own input scale, whatever the batch holds. A batch runs a
    // whole image on each thread (one-thread kernels: no barrier inside a convolution, which costs
    // more than the small layers' work), the remainder that does not fill every thread on all of them.
    const int64_t in_size = h * w * in.size(1), out_size = oh * ow * int8_->geometry().out_channels;
    const int threads = Int8ThreadsOfThisThread();
    const int64_t apart = threads > 1 ? n / threads * threads : 0;
    std::atomic<bool> ran{true};
    if (apart > 0) {
      at::parallel_for(0, apart, 1, [&](int64_t begin, int64_t end) {
        omp_set_num_threads(1);  // this thread's task only: oneDNN builds and runs one-thread kernels here
        for (int64_t i = begin; i < end && ran; ++i) {
          if (!int8_->Run(src + i * in_size, h, w, dst + i * out_size)) ran = false;
        }
      });
    }
    for (int64_t i = apart; i < n && ran; ++i) {
      if (!int8_->Run(src + i * in_size, h, w, dst + i * out_size)) ran = false;
    }
    if (ran) return out;
    torch::Tensor y = torch::conv2d(in, fallback_weight_, fallback_bias_, stride_, padding_, dilation_);
    return relu_ ? torch::relu(y) : y;
  }
  // LibTorch's NCHW branch of this operator runs oneDNN in its blocked layout and converts back:
  // far slower than one copy to channels_last first (docs/PERFORMANCE.md).
  torch::jit::Stack stack{x.contiguous(torch::MemoryFormat::ChannelsLast), context_};
  RunOp().callBoxed(&stack);
  return stack.at(0).toTensor();
}

}  // namespace depth
