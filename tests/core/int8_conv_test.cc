// int8 convolutions (core/model/int8_conv.h) against float32 arithmetic, and the int8 precision's
// promise: a network's answer depends neither on the thread count nor on its batch company.
#include "core/model/int8_conv.h"

#include <gtest/gtest.h>
#include <torch/torch.h>

#include <omp.h>

#include <cmath>
#include <vector>

#include "core/model/depth_net.h"
#include "core/model/inference_precision.h"
#include "core/model/model_config.h"
#include "core/model/packed_conv.h"

namespace depth {
namespace {

bool Int8Runs() { return CheckPrecisionSupported(InferencePrecision::kInt8).ok(); }

// Relative RMS error of a packed int8 convolution (with its batch norm and ReLU) against float32,
// for inputs with and without negative values, at a stride and a padding.
TEST(Int8Conv, AConvolutionIsWithinOneAndAHalfPercentOfFloat32) {
  if (!Int8Runs()) GTEST_SKIP() << "this CPU has no AVX512-VNNI";
  torch::NoGradGuard no_grad;
  torch::manual_seed(5);
  for (const bool relu : {false, true}) {
    for (const bool negative : {false, true}) {
      torch::nn::Conv2d conv(torch::nn::Conv2dOptions(48, 32, 3).stride(2).padding(1));
      torch::nn::BatchNorm2d bn(32);
      bn->running_mean.uniform_(-0.5, 0.5);
      bn->running_var.uniform_(0.5, 2);
      bn->eval();
      torch::Tensor x = torch::randn({2, 48, 13, 17});
      if (!negative) x = x.abs();
      torch::Tensor want = bn(conv(x));
      if (relu) want = torch::relu(want);
      const PackedConv packed = PackedConv::Pack(*conv, bn.get(), relu, {torch::kBFloat16, true});
      const torch::Tensor in = x.to(torch::kBFloat16).contiguous(torch::MemoryFormat::ChannelsLast);
      const torch::Tensor got = packed(in).to(torch::kFloat32);
      ASSERT_EQ(got.sizes(), want.sizes());
      // Against the float32 convolution of the bf16-rounded input: what int8 itself costs.
      torch::Tensor reference = bn(conv(in.to(torch::kFloat32)));
      if (relu) reference = torch::relu(reference);
      const double error =
          std::sqrt((got - reference).pow(2).sum().item<double>() / reference.pow(2).sum().item<double>());
      EXPECT_LT(error, 0.015) << "relu " << relu << " negative " << negative;
      EXPECT_GT(error, 0) << "no quantisation happened";
    }
  }
}

// Each image carries its own input scale: an image's answer is the same alone and beside others of
// a very different range, and at one thread or two.
// oneDNN fixes a kernel's thread count when it builds it: one built on a serial thread (a model
// loading) must not serve a two-thread caller (the batcher) serially. Each count gets its own kernels,
// a thread inside a parallel region (a batch's images split over threads) one-thread ones, and every
// count answers alike.
TEST(Int8Conv, KernelsAreBuiltForTheCallingThreadsCount) {
  if (!Int8Runs()) GTEST_SKIP() << "this CPU has no AVX512-VNNI";
  Int8Conv::Geometry g;
  g.out_channels = 32;
  g.in_channels = 32;
  g.kernel_h = g.kernel_w = 3;
  g.pad_h = g.pad_w = 1;
  torch::manual_seed(9);
  const torch::Tensor weight = torch::randn({32, 32, 3, 3}).contiguous();
  const Int8Conv conv(g, weight.data_ptr<float>(), nullptr, /*relu=*/false);
  const torch::Tensor x = torch::randn({24, 40, 32}).to(torch::kBFloat16).contiguous();
  const auto* in = reinterpret_cast<const uint16_t*>(x.data_ptr<at::BFloat16>());
  auto run = [&] {
    torch::Tensor out = torch::empty({24, 40, 32}, torch::kBFloat16);
    EXPECT_TRUE(conv.Run(in, 24, 40, reinterpret_cast<uint16_t*>(out.data_ptr<at::BFloat16>())));
    return out;
  };
  const int own = omp_get_max_threads();
  omp_set_num_threads(1);
  const torch::Tensor serial = run();
  EXPECT_EQ(conv.built_thread_counts(), std::vector<int>({1}));
  omp_set_num_threads(2);
  EXPECT_TRUE(torch::equal(run(), serial));
  EXPECT_EQ(conv.built_thread_counts(), std::vector<int>({1, 2}));
  std::vector<torch::Tensor> in_region(2);
  at::parallel_for(0, 2, 1, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) in_region[static_cast<size_t>(i)] = run();
  });
  for (const torch::Tensor& t : in_region) EXPECT_TRUE(torch::equal(t, serial));
  EXPECT_EQ(conv.built_thread_counts(), std::vector<int>({1, 2}));
  omp_set_num_threads(own);
}

TEST(Int8Conv, AnImagesAnswerIsItsOwnWhateverTheBatchAndTheThreads) {
  if (!Int8Runs()) GTEST_SKIP() << "this CPU has no AVX512-VNNI";
  torch::NoGradGuard no_grad;
  torch::manual_seed(6);
  v1::ModelConfig c;
  c.set_setting(v1::SELF_SUPERVISED);
  c.set_variant(v1::RECURRENT);
  c.set_input_height(64);
  c.set_input_width(128);
  c.set_lstm_hidden_channels(32);
  DepthNet net(WithDefaults(c));
  net->eval();
  PrepareModule(*net, InferencePrecision::kInt8);
  const torch::Tensor a = torch::rand({1, 3, 64, 128}), b = torch::rand({1, 3, 64, 128}) * 0.1;
  auto run = [&](const torch::Tensor& images) {
    return net->forward(PrepareInput(images, InferencePrecision::kInt8), {}, net->InitialState(images.size(0)))
        .disparities[0]
        .to(torch::kFloat32);
  };
  const int threads = torch::get_num_threads();
  torch::set_num_threads(1);
  const torch::Tensor alone_one_thread = run(a);
  torch::set_num_threads(2);
  const torch::Tensor alone = run(a);
  const torch::Tensor together = run(torch::cat({b, a, b}));
  torch::set_num_threads(threads);
  EXPECT_TRUE(torch::equal(alone, alone_one_thread)) << "the thread count changed the answer";
  EXPECT_TRUE(torch::equal(alone, together[1].unsqueeze(0))) << "the batch company changed the answer";
  // The same network in bf16 answers close to it, not equal (the convolutions did run in int8).
  torch::manual_seed(6);
  DepthNet bf16(WithDefaults(c));
  bf16->eval();
  PrepareModule(*bf16, InferencePrecision::kBFloat16);
  const torch::Tensor reference =
      bf16->forward(PrepareInput(a, InferencePrecision::kBFloat16), {}, bf16->InitialState(1))
          .disparities[0]
          .to(torch::kFloat32);
  EXPECT_FALSE(torch::equal(alone, reference));
  EXPECT_LT(((alone - reference).abs() / reference).mean().item<double>(), 0.02);
}

}  // namespace
}  // namespace depth
