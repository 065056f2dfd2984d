#include <gtest/gtest.h>
#include <torch/torch.h>

#include <ATen/Parallel.h>
#include <ATen/autocast_mode.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <mutex>
#include <optional>
#include <set>
#include <thread>
#include <vector>

#include "core/data/depth_fill.h"
#include "core/model/depth_decoder.h"
#include "core/model/depth_net.h"
#include "core/model/fast_kernels.h"
#include "core/model/inference_precision.h"
#include "core/model/model_config.h"
#include "core/model/packed_conv.h"
#include "core/model/pose_net.h"
#include "core/model/resnet_encoder.h"
#include "core/model/tensors.h"
#include "core/model/torch_threads.h"
#include "core/util/threads.h"

namespace depth {
namespace {

v1::ModelConfig SmallConfig(v1::Setting setting, v1::Variant variant) {
  v1::ModelConfig c;
  c.set_setting(setting);
  c.set_variant(variant);
  c.set_input_height(64);
  c.set_input_width(128);
  c.set_lstm_hidden_channels(32);
  return WithDefaults(c);
}

TEST(ResNetEncoder, HasTorchvisionParameterCountWithoutClassifier) {
  ResNetEncoder encoder;
  EXPECT_EQ(CountParameters(*encoder), 11176512);
}

TEST(ResNetEncoder, MacsMatchResNet18At224) {
  // Torchvision's ResNet-18 is 1.8136 GMACs at 224x224 with the classifier (0.5M of them).
  ResNetEncoder encoder;
  EXPECT_EQ(encoder->Macs(224, 224), 1813561344);
}

TEST(ResNetEncoder, GivesFiveFeatureLevels) {
  ResNetEncoder encoder;
  encoder->eval();
  const auto features = encoder->forward(torch::rand({2, 3, 64, 96}));
  ASSERT_EQ(features.size(), 5u);
  const int64_t channels[5] = {64, 64, 128, 256, 512};
  for (int i = 0; i < 5; ++i) {
    EXPECT_EQ(features[i].sizes(), (std::vector<int64_t>{2, channels[i], 64 >> (i + 1), 96 >> (i + 1)}))
        << "level " << i;
  }
}

TEST(ResNetEncoder, SparseStemFusesToSixtyFourChannels) {
  ResNetEncoder encoder(3, 16);
  encoder->eval();
  const auto features = encoder->forward(torch::rand({1, 3, 64, 64}), torch::rand({1, 2, 64, 64}));
  EXPECT_EQ(features[0].size(1), 64);
  EXPECT_THROW(encoder->forward(torch::rand({1, 3, 64, 64})), c10::Error);
}

TEST(DepthDecoder, HasMonodepth2ParameterCount) {
  DepthDecoder decoder(std::array<int64_t, 5>{64, 64, 128, 256, 512});
  EXPECT_EQ(CountParameters(*decoder), 3152724);
}

TEST(ConvLstm, PaperSizedCellHas18Point9MParameters) {
  ConvLstmCell cell(512, 512, 3, v1::LSTM_ELU);
  EXPECT_EQ(CountParameters(*cell), (512 + 512) * 4 * 512 * 9 + 4 * 512);
  EXPECT_EQ(CountParameters(*cell), 18876416);
}

TEST(PoseNet, SixChannelEncoderAndPoseDecoder) {
  PoseNet pose;
  // Encoder with a 6-channel first convolution (+3 * 64 * 7 * 7), squeeze, two 3x3, 1x1 to 6.
  const int64_t decoder = (512 * 256 + 256) + 2 * (256 * 256 * 9 + 256) + (256 * 6 + 6);
  EXPECT_EQ(CountParameters(*pose), 11176512 + 3 * 64 * 49 + decoder);
  pose->eval();
  const torch::Tensor a = torch::rand({2, 3, 64, 96}), b = torch::rand({2, 3, 64, 96});
  const torch::Tensor T = pose->TargetToSource(a, b, +1);
  EXPECT_EQ(T.sizes(), (std::vector<int64_t>{2, 4, 4}));
  // The previous-frame transform is the inverse of the one the network predicts for (b, a).
  const torch::Tensor T_prev = pose->TargetToSource(b, a, -1);
  EXPECT_TRUE(torch::allclose(torch::matmul(T, T_prev), torch::eye(4).expand({2, 4, 4}), 1e-5, 1e-5));
  // Under bf16 autocast (mixed-precision training) the network runs in bf16, the rotation in float32:
  // the transform of the predicted motion is still a rigid one to float32 precision.
  {
    torch::NoGradGuard no_grad;  // rotations of tenths of a radian, where bf16 rounding would show
    for (auto& p : pose->named_parameters())
      if (p.key().rfind("pose2.", 0) == 0) p.value().mul_(300);
  }
  at::autocast::set_autocast_cpu_dtype(at::kBFloat16);
  at::autocast::set_cpu_enabled(true);
  const torch::Tensor T_mixed = pose->TargetToSource(a, b, +1);
  at::autocast::set_cpu_enabled(false);
  at::autocast::clear_cache();
  EXPECT_EQ(T_mixed.scalar_type(), torch::kFloat32);
  const torch::Tensor R = T_mixed.narrow(1, 0, 3).narrow(2, 0, 3);
  EXPECT_GT((R - torch::eye(3)).abs().max().item<float>(), 0.05f);
  EXPECT_TRUE(torch::allclose(torch::matmul(R, R.transpose(1, 2)), torch::eye(3).expand({2, 3, 3}), 1e-5, 1e-5));
}

class DepthNetShapes : public testing::TestWithParam<std::tuple<v1::Setting, v1::Variant>> {};

TEST_P(DepthNetShapes, OutputsFourDisparityScalesAndState) {
  const auto [setting, variant] = GetParam();
  const v1::ModelConfig config = SmallConfig(setting, variant);
  ASSERT_TRUE(ValidateModelConfig(config).ok());
  DepthNet net(config);
  const int64_t b = 2;
  const torch::Tensor image = torch::rand({b, 3, 64, 128});
  torch::Tensor sparse;
  if (setting == v1::COMPLETION) sparse = torch::rand({b, 1, 64, 128}) * (torch::rand({b, 1, 64, 128}) > 0.95) * 50;
  // Training reads every scale; inference only the full-resolution one, so eval mode skips the rest.
  const DepthNetOutput trained = net->forward(image, sparse, net->InitialState(b));
  ASSERT_EQ(trained.disparities.size(), 4u);
  for (int s = 0; s < 4; ++s) {
    EXPECT_EQ(trained.disparities[s].sizes(), (std::vector<int64_t>{b, 1, 64 >> s, 128 >> s})) << "scale " << s;
    EXPECT_GT(trained.disparities[s].min().item<float>(), 0.0f);
    EXPECT_LT(trained.disparities[s].max().item<float>(), 1.0f);
  }
  net->eval();
  const DepthNetOutput out = net->forward(image, sparse, net->InitialState(b));
  ASSERT_EQ(out.disparities.size(), 4u);
  EXPECT_EQ(out.disparities[0].sizes(), (std::vector<int64_t>{b, 1, 64, 128}));
  for (int s = 1; s < 4; ++s) EXPECT_FALSE(out.disparities[s].defined()) << "scale " << s;
  if (variant == v1::RECURRENT) {
    ASSERT_TRUE(out.state.defined());
    EXPECT_EQ(out.state.h.sizes(), (std::vector<int64_t>{b, 32, 2, 4}));
    EXPECT_EQ(out.state.c.sizes(), (std::vector<int64_t>{b, 32, 2, 4}));
  } else {
    EXPECT_FALSE(out.state.defined());
  }
  const torch::Tensor depth = net->ToDepth(out.disparities[0]);
  EXPECT_GE(depth.min().item<float>(), 0.1f);
  EXPECT_LE(depth.max().item<float>(), 100.0f);
}

INSTANTIATE_TEST_SUITE_P(AllSettingsAndVariants, DepthNetShapes,
                         testing::Combine(testing::Values(v1::SUPERVISED, v1::SELF_SUPERVISED, v1::COMPLETION),
                                          testing::Values(v1::IMAGE_BASED, v1::RECURRENT)));

TEST(DepthDecoder, ReflectionPaddingIsTheSameInEveryDtypeAndLayout) {
  const torch::Tensor x = torch::rand({2, 5, 4, 7});
  const torch::Tensor expected = torch::reflection_pad2d(x, {1, 1, 1, 1});
  for (const auto format : {torch::MemoryFormat::Contiguous, torch::MemoryFormat::ChannelsLast}) {
    const torch::Tensor half = x.to(torch::kBFloat16).contiguous(format);
    const torch::Tensor padded = ReflectionPad1(half);
    EXPECT_EQ(padded.sizes(), expected.sizes());
    EXPECT_TRUE(padded.is_contiguous(format)) << "keeps the input's layout";
    EXPECT_TRUE(torch::equal(padded, expected.to(torch::kBFloat16))) << "format " << static_cast<int>(format);
    // In training (bf16 autocast) the border copies carry gradients as reflection_pad2d's do.
    const torch::Tensor leaf = half.detach().requires_grad_(true);
    const torch::Tensor weights = torch::rand(expected.sizes()).to(torch::kBFloat16);
    (ReflectionPad1(leaf).to(torch::kFloat32) * weights.to(torch::kFloat32)).sum().backward();
    const torch::Tensor reference = x.detach().requires_grad_(true);
    (torch::reflection_pad2d(reference, {1, 1, 1, 1}) * weights.to(torch::kFloat32)).sum().backward();
    EXPECT_TRUE(torch::allclose(leaf.grad().to(torch::kFloat32), reference.grad(), 2e-2, 2e-2));
  }
  // Batches, one channel (where both layouts are the same bytes) and the smallest 2x2 interior.
  for (const auto& sizes : {std::vector<int64_t>{3, 1, 2, 2}, std::vector<int64_t>{2, 16, 2, 9}}) {
    const torch::Tensor y = torch::rand(sizes).to(torch::kBFloat16).contiguous(torch::MemoryFormat::ChannelsLast);
    EXPECT_TRUE(torch::equal(ReflectionPad1(y).to(torch::kFloat32),
                             torch::reflection_pad2d(y.to(torch::kFloat32), {1, 1, 1, 1})));
  }
}

TEST(DepthDecoder, UpsampleConcatPadIsTheThreeStepsInOne) {
  const torch::Tensor x = torch::rand({2, 3, 4, 6});
  const torch::Tensor skip = torch::rand({2, 5, 8, 12});
  for (const auto dtype : {torch::kFloat32, torch::kBFloat16}) {
    for (const auto format : {torch::MemoryFormat::Contiguous, torch::MemoryFormat::ChannelsLast}) {
      const torch::Tensor a = x.to(dtype).contiguous(format), s = skip.to(dtype).contiguous(format);
      const torch::Tensor up = torch::upsample_nearest2d(a.to(torch::kFloat32), {8, 12});
      const torch::Tensor with_skip = torch::reflection_pad2d(torch::cat({up, s.to(torch::kFloat32)}, 1), {1, 1, 1, 1});
      EXPECT_TRUE(torch::equal(UpsampleConcatPad(a, s).to(torch::kFloat32), with_skip));
      EXPECT_TRUE(
          torch::equal(UpsampleConcatPad(a, {}).to(torch::kFloat32), torch::reflection_pad2d(up, {1, 1, 1, 1})));
      EXPECT_TRUE(UpsampleConcatPad(a, s).is_contiguous(format)) << "keeps the input's layout";
    }
  }
}

// The fast bf16 ELU against LibTorch's: the same bf16 value for nearly every element, never more
// than one bf16 step (2^-7 relative) apart; special values as ELU defines them; strided outputs.
TEST(FastElu, MatchesLibTorchInBf16WithinOneLastBit) {
  torch::manual_seed(5);
  torch::Tensor x = torch::cat({torch::randn({2, 32, 9, 11}) * 4, torch::randn({2, 32, 9, 11}) * 1e-3}, 2);
  x.view(-1).narrow(0, 0, 8).copy_(
      torch::tensor({0.0f, -0.0f, 1e-30f, -1e-30f, -100.0f, std::nanf(""), -std::numeric_limits<float>::infinity(),
                     std::numeric_limits<float>::infinity()}));
  const torch::Tensor a = x.to(torch::kBFloat16).contiguous(torch::MemoryFormat::ChannelsLast);
  torch::Tensor out = torch::empty_like(a);
  if (!FastEluApplies(out, a)) GTEST_SKIP() << "this CPU has no AVX512BW/VL: EluOut is at::elu_out here";
  EluOut(out, a);
  // The reference: ELU in float64 of the same bf16 inputs, rounded to bf16. (LibTorch's float32 and
  // bf16 ELU are further off for |x| < 1e-5: their vector path rounds exp(x) - 1 in float32.)
  const torch::Tensor expected = torch::elu(a.to(torch::kFloat64)).to(torch::kBFloat16).to(torch::kFloat32);
  const torch::Tensor got = out.to(torch::kFloat32);
  const torch::Tensor finite = torch::isfinite(expected);
  EXPECT_TRUE(torch::equal(torch::isnan(got), torch::isnan(expected)));
  EXPECT_TRUE(torch::equal(got.masked_select(torch::isinf(expected)), expected.masked_select(torch::isinf(expected))));
  // (LibTorch flushes elu(-1e-30) to 0; the kernel keeps -1e-30: both right to 1e-20.)
  const torch::Tensor rel = ((got - expected).abs() / expected.abs().clamp_min(1e-20)).masked_select(finite);
  EXPECT_LE(rel.max().item<float>(), 1.0f / 128) << "at most one bf16 step apart";
  EXPECT_GE((rel == 0).to(torch::kFloat32).mean().item<float>(), 0.99f) << "the same bf16 value nearly always";
  EXPECT_EQ(got[0][0][0][0].item<float>(), 0.0f);
  EXPECT_EQ(got.reshape(-1)[4].item<float>(), -1.0f) << "elu(-100)";

  // Into the interior of a padded tensor (the decoder's use); the border is left alone.
  torch::Tensor padded = torch::zeros({2, 32, 20, 13}, a.options()).contiguous(torch::MemoryFormat::ChannelsLast);
  torch::Tensor interior = padded.narrow(2, 1, 18).narrow(3, 1, 11);
  ASSERT_TRUE(FastEluApplies(interior, a));
  EluOut(interior, a);
  const torch::Tensor same =
      torch::nan_to_num(interior.to(torch::kFloat32)) == torch::nan_to_num(out.to(torch::kFloat32));
  EXPECT_TRUE(same.all().item<bool>()) << (~same).sum().item<int64_t>() << " differ";
  EXPECT_EQ(padded.narrow(2, 0, 1).abs().sum().item<float>(), 0.0f);
  EXPECT_EQ(padded.narrow(3, 12, 1).abs().sum().item<float>(), 0.0f);
}

TEST(FastElu, OtherTensorsTakeLibTorchsElu) {
  const torch::Tensor f = torch::randn({1, 16, 4, 5});
  torch::Tensor out = torch::empty_like(f);
  EXPECT_FALSE(FastEluApplies(out, f)) << "float32";
  EluOut(out, f);
  EXPECT_TRUE(torch::equal(out, torch::elu(f)));
  const torch::Tensor nchw = f.to(torch::kBFloat16);
  torch::Tensor out16 = torch::empty_like(nchw);
  EXPECT_FALSE(FastEluApplies(out16, nchw)) << "channels not contiguous";
  EluOut(out16, nchw);
  EXPECT_TRUE(torch::equal(out16, torch::elu(nchw)));
}

// The disparity head's kernel against a float64 convolution of the same bf16 values: float32 sums
// of 144 products, so equal to float32 rounding; widths with and without a scalar tail, two images.
TEST(FastKernels, SingleChannelConv3x3IsTheHeadsConvolution) {
  torch::manual_seed(11);
  for (const int64_t width : {32, 37}) {
    const torch::Tensor padded =
        (torch::randn({2, 16, 7, width + 2}) * 2).to(torch::kBFloat16).contiguous(torch::MemoryFormat::ChannelsLast);
    const torch::Tensor weight = (torch::randn({1, 16, 3, 3}) * 0.1).to(torch::kBFloat16);
    const torch::Tensor bias = torch::tensor({0.25f});
    if (!SingleChannelConv3x3Applies(padded)) GTEST_SKIP() << "this CPU has no AVX512_BF16";
    const std::optional<HeadWeights> packed = HeadWeights::Pack(weight, bias);
    ASSERT_TRUE(packed.has_value());
    const torch::Tensor got = SingleChannelConv3x3(padded, *packed);
    ASSERT_EQ(got.sizes(), (std::vector<int64_t>{2, 1, 5, width}));
    EXPECT_EQ(got.scalar_type(), torch::kFloat32);
    const torch::Tensor expected =
        torch::conv2d(padded.to(torch::kFloat64), weight.to(torch::kFloat64), bias.to(torch::kFloat64));
    const float worst = (got.to(torch::kFloat64) - expected).abs().max().item<float>();
    EXPECT_LT(worst, 1e-5f) << "width " << width;
  }
  const torch::Tensor nchw = torch::randn({1, 16, 5, 5}).to(torch::kBFloat16);
  EXPECT_FALSE(SingleChannelConv3x3Applies(nchw)) << "channels not contiguous";
  const torch::Tensor eight =
      torch::randn({1, 8, 5, 5}).to(torch::kBFloat16).contiguous(torch::MemoryFormat::ChannelsLast);
  EXPECT_FALSE(SingleChannelConv3x3Applies(eight)) << "8 channels";
  EXPECT_FALSE(HeadWeights::Pack(torch::randn({1, 8, 3, 3}), {}).has_value()) << "8 channels";
}

// The stem's max pooling: exactly LibTorch's values (a maximum rounds nothing), negative values,
// odd and even sizes, channel counts with a masked tail.
TEST(FastKernels, MaxPool3x3Stride2IsLibTorchs) {
  torch::manual_seed(12);
  for (const int64_t channels : {64, 40}) {
    for (const int64_t h : {6, 7}) {
      const torch::Tensor x =
          torch::randn({2, channels, h, 9}).to(torch::kBFloat16).contiguous(torch::MemoryFormat::ChannelsLast);
      if (!MaxPool3x3Stride2Applies(x)) GTEST_SKIP() << "this CPU has no AVX512BW";
      const torch::Tensor got = MaxPool3x3Stride2(x);
      const torch::Tensor expected = torch::max_pool2d(x.to(torch::kFloat32), 3, 2, 1);
      ASSERT_EQ(got.sizes(), expected.sizes());
      EXPECT_TRUE(got.is_contiguous(torch::MemoryFormat::ChannelsLast));
      EXPECT_TRUE(torch::equal(got.to(torch::kFloat32), expected)) << channels << " channels, height " << h;
    }
  }
  EXPECT_FALSE(MaxPool3x3Stride2Applies(torch::randn({1, 4, 5, 5}))) << "float32";
}

// The fused ConvLSTM cell against LibTorch's eleven operators on the same bf16 gates, for each
// activation it takes; hidden sizes with and without a masked tail, saturating gates.
TEST(FastKernels, FusedLstmCellIsTheCellsArithmetic) {
  torch::manual_seed(13);
  for (const int64_t hidden : {32, 20}) {
    torch::Tensor g = torch::randn({2, 4 * hidden, 3, 5}) * 3;
    g.view(-1).narrow(0, 0, 4).copy_(torch::tensor({100.0f, -100.0f, 0.0f, -1e-6f}));
    const torch::Tensor gates = g.to(torch::kBFloat16).contiguous(torch::MemoryFormat::ChannelsLast);
    const torch::Tensor cell = torch::randn({2, hidden, 3, 5});  // NCHW: the kernel takes any layout
    if (!FusedLstmCellApplies(gates, cell)) GTEST_SKIP() << "this CPU has no AVX512BW/VL";
    const auto chunks = gates.to(torch::kFloat32).chunk(4, 1);
    for (const auto kind : {LstmActivationKind::kElu, LstmActivationKind::kRelu, LstmActivationKind::kIdentity}) {
      const auto act = [kind](const torch::Tensor& x) {
        return kind == LstmActivationKind::kElu    ? torch::elu(x)
               : kind == LstmActivationKind::kRelu ? torch::relu(x)
                                                   : x;
      };
      const torch::Tensor c = torch::sigmoid(chunks[1]) * cell + torch::sigmoid(chunks[0]) * act(chunks[3]);
      const torch::Tensor h = torch::sigmoid(chunks[2]) * act(c);
      const LstmCellResult got = FusedLstmCell(gates, cell, kind);
      EXPECT_TRUE(got.c.is_contiguous(torch::MemoryFormat::ChannelsLast));
      EXPECT_TRUE(torch::allclose(got.c, c, 1e-5, 1e-6)) << (got.c - c).abs().max().item<float>();
      EXPECT_TRUE(torch::allclose(got.h, h, 1e-5, 1e-6)) << (got.h - h).abs().max().item<float>();
    }
  }
  EXPECT_FALSE(FusedLstmCellApplies(torch::randn({1, 64, 2, 2}), torch::randn({1, 16, 2, 2}))) << "float32 gates";
}

// A residual block's end: the same bf16 values as LibTorch's add_ then relu_ (one rounding each way).
TEST(FastKernels, AddReluInPlaceIsAddThenRelu) {
  torch::manual_seed(14);
  const auto cl = torch::MemoryFormat::ChannelsLast;
  const torch::Tensor a = torch::randn({2, 24, 5, 7}).to(torch::kBFloat16).contiguous(cl);
  const torch::Tensor b = torch::randn({2, 24, 5, 7}).to(torch::kBFloat16).contiguous(cl);
  torch::Tensor expected = a.clone();
  expected.add_(b).relu_();
  torch::Tensor got = a.clone();
  AddReluInPlace(got, b);
  EXPECT_TRUE(torch::equal(got.to(torch::kFloat32), expected.to(torch::kFloat32)));
  torch::Tensor f = a.to(torch::kFloat32);  // float32 takes LibTorch's operators
  AddReluInPlace(f, b.to(torch::kFloat32));
  EXPECT_TRUE(torch::equal(f, (a.to(torch::kFloat32) + b.to(torch::kFloat32)).relu()));
}

TEST(DepthDecoder, EluPadIsEluThenPaddingInOne) {
  torch::manual_seed(7);
  const torch::Tensor x = torch::randn({2, 6, 5, 7}) * 3;
  for (const auto dtype : {torch::kFloat32, torch::kBFloat16}) {
    for (const auto format : {torch::MemoryFormat::Contiguous, torch::MemoryFormat::ChannelsLast}) {
      const torch::Tensor a = x.to(dtype).contiguous(format);
      torch::Tensor activated = torch::empty_like(a);
      EluOut(activated, a);
      const torch::Tensor expected = ReflectionPad1(activated);
      const torch::Tensor fused = EluPad(a);
      // The fast kernel gives the same bits into a strided view as into a dense tensor; LibTorch's ELU
      // may differ in the last bit (a strided row's tail takes its scalar expm1, not the vector one).
      EXPECT_TRUE(FastEluApplies(activated, a)
                      ? torch::equal(fused, expected)
                      : torch::allclose(fused, expected, dtype == torch::kBFloat16 ? 1e-2 : 1e-6,
                                        /*atol=*/1e-7))
          << "dtype " << dtype << " format " << static_cast<int>(format);
      EXPECT_TRUE(torch::allclose(fused.to(torch::kFloat32), ReflectionPad1(torch::elu(x)), 1e-2, 1e-2));
      EXPECT_TRUE(fused.is_contiguous(format)) << "keeps the input's layout";
    }
  }
}

// Inference takes the one-pass path; training the three-step one. Their full-resolution
// disparities agree to float rounding (only copies differ, and ELU's vector or scalar expm1).
TEST(DepthDecoder, InferenceAndTrainingPathsGiveTheSameDisparity) {
  torch::manual_seed(3);
  DepthDecoder decoder(std::array<int64_t, 5>{64, 64, 128, 256, 512});
  std::vector<torch::Tensor> features;
  for (int i = 0; i < 5; ++i) {
    const int64_t c = i == 0 ? 64 : (i == 1 ? 64 : (i == 2 ? 128 : (i == 3 ? 256 : 512)));
    features.push_back(torch::rand({1, c, 64 >> (i + 1), 128 >> (i + 1)}));
  }
  torch::NoGradGuard no_grad;
  decoder->train();
  const torch::Tensor trained = decoder->forward(features)[0];
  decoder->eval();
  const torch::Tensor served = decoder->forward(features)[0];
  EXPECT_TRUE(torch::allclose(trained, served, /*rtol=*/1e-5, /*atol=*/1e-6));
  const torch::Tensor prior = torch::randn({1, 1, 64, 128});
  decoder->train();
  const torch::Tensor trained_with_prior = decoder->forward(features, prior, 0.5)[0];
  decoder->eval();
  EXPECT_TRUE(torch::allclose(trained_with_prior, decoder->forward(features, prior, 0.5)[0], 1e-5, 1e-6));
  EXPECT_FALSE(torch::equal(served, trained_with_prior)) << "the prior is used";
}

// Batch norms with statistics and affine parameters away from their initial (1, 0), so that folding
// them into the convolutions is actually exercised.
void RandomizeBatchNorms(torch::nn::Module& module) {
  torch::NoGradGuard no_grad;
  for (const auto& m : module.modules()) {
    if (auto* bn = m->as<torch::nn::BatchNorm2dImpl>()) {
      bn->running_mean.uniform_(-0.5, 0.5);
      bn->running_var.uniform_(0.5, 2.0);
      bn->weight.uniform_(0.5, 1.5);
      bn->bias.uniform_(-0.2, 0.2);
    }
  }
}

TEST(PackedConv, IsConvolutionBatchNormAndReluInOne) {
  torch::manual_seed(5);
  torch::nn::Conv2d conv(torch::nn::Conv2dOptions(8, 16, 3).stride(2).padding(1).bias(false));
  torch::nn::BatchNorm2d bn(16);
  RandomizeBatchNorms(*bn);
  bn->eval();
  torch::NoGradGuard no_grad;
  const torch::Tensor x = torch::randn({2, 8, 20, 30}).contiguous(torch::MemoryFormat::ChannelsLast);
  const torch::Tensor expected = torch::relu(bn(conv(x)));
  const PackedConv packed = PackedConv::Pack(*conv, bn.get(), /*relu=*/true, torch::kFloat32);
  ASSERT_TRUE(packed.Accepts(x));
  const torch::Tensor got = packed(x);
  EXPECT_TRUE(got.is_contiguous(torch::MemoryFormat::ChannelsLast));
  EXPECT_TRUE(torch::allclose(got, expected, 1e-4, 1e-5)) << (got - expected).abs().max().item<float>();
  EXPECT_GT((expected == 0).sum().item<int64_t>(), 0) << "the ReLU clips something";
  const torch::Tensor from_nchw = packed(x.contiguous());
  EXPECT_TRUE(from_nchw.is_contiguous(torch::MemoryFormat::ChannelsLast))
      << "computed channels_last whatever the input";
  EXPECT_TRUE(torch::allclose(from_nchw, expected, 1e-4, 1e-5));

  // With a bias and no batch norm or ReLU (the decoder's blocks), and in bf16 (the serving path).
  torch::nn::Conv2d biased(torch::nn::Conv2dOptions(8, 4, 3));
  const PackedConv plain = PackedConv::Pack(*biased, nullptr, /*relu=*/false, torch::kFloat32);
  EXPECT_TRUE(torch::allclose(plain(x), biased(x), 1e-4, 1e-5));
  const PackedConv half = PackedConv::Pack(*conv, bn.get(), /*relu=*/true, torch::kBFloat16);
  EXPECT_FALSE(half.Accepts(x)) << "a float32 input is not the packed dtype";
  const torch::Tensor from_half = half(x.to(torch::kBFloat16)).to(torch::kFloat32);
  EXPECT_TRUE(torch::allclose(from_half, expected, 3e-2, 3e-2)) << (from_half - expected).abs().max().item<float>();
}

// A packed network in eval mode answers what the unpacked one does (float32, so up to rounding),
// for every setting and variant; training mode keeps the unpacked modules (autograd needs them).
TEST(PackedConv, APackedDepthNetAnswersAsTheUnpackedOne) {
  for (const auto setting : {v1::SELF_SUPERVISED, v1::COMPLETION}) {
    for (const auto variant : {v1::IMAGE_BASED, v1::RECURRENT}) {
      torch::manual_seed(11);
      DepthNet net(SmallConfig(setting, variant));
      RandomizeBatchNorms(*net);
      net->eval();
      const torch::Tensor image = torch::rand({2, 3, 64, 128}).contiguous(torch::MemoryFormat::ChannelsLast);
      torch::Tensor sparse;
      if (setting == v1::COMPLETION) sparse = torch::rand({2, 1, 64, 128}) * (torch::rand({2, 1, 64, 128}) > 0.9) * 50;
      torch::NoGradGuard no_grad;
      const DepthNetOutput before = net->forward(image, sparse, net->InitialState(2));
      PackForInference(*net, torch::kFloat32);
      // Every convolution must now run packed: the modules' own weights no longer matter.
      for (const auto& m : net->modules()) {
        if (auto* conv = m->as<torch::nn::Conv2dImpl>()) conv->weight.zero_();
      }
      const DepthNetOutput after = net->forward(image, sparse, net->InitialState(2));
      const std::string what = std::to_string(setting) + "/" + std::to_string(variant);
      EXPECT_TRUE(torch::allclose(after.disparities[0], before.disparities[0], 1e-4, 1e-5))
          << what << ": " << (after.disparities[0] - before.disparities[0]).abs().max().item<float>();
      if (variant == v1::RECURRENT) {
        EXPECT_TRUE(torch::allclose(after.state.h, before.state.h, 1e-4, 1e-5)) << what;
        EXPECT_TRUE(torch::allclose(after.state.c, before.state.c, 1e-4, 1e-5)) << what;
      }
      net->train();
      EXPECT_FALSE(torch::allclose(net->forward(image, sparse, net->InitialState(2)).disparities[0],
                                   before.disparities[0], 1e-2, 1e-3))
          << what << ": training mode runs the modules (zeroed here), not the packed copies";
    }
  }
}

TEST(DepthNet, RejectsWrongResolutionAndMissingInputs) {
  DepthNet net(SmallConfig(v1::COMPLETION, v1::RECURRENT));
  net->eval();
  EXPECT_THROW(net->forward(torch::rand({1, 3, 64, 96}), torch::zeros({1, 1, 64, 96}), net->InitialState(1)),
               c10::Error);
  EXPECT_THROW(net->forward(torch::rand({1, 3, 64, 128}), {}, net->InitialState(1)), c10::Error);
  EXPECT_THROW(net->forward(torch::rand({1, 3, 64, 128}), torch::zeros({1, 1, 64, 128}), {}), c10::Error);
}

// The prior follows the fill version the model names: with scattered_points_nearest_fill an untrained
// network answers the fill that treats scattered points as such (nearest fill, median-blurred);
// without it, the line pipeline for every input. The two differ.
TEST(DepthNet, CompletionPriorOnScatteredPointsIsTheVersionTheModelNames) {
  cv::Mat sparse(64, 128, CV_32FC1, cv::Scalar(0));
  cv::RNG rng(4);
  for (int i = 0; i < 60; ++i)
    sparse.at<float>(rng.uniform(0, 64), rng.uniform(0, 128)) = static_cast<float>(rng.uniform(4.0, 40.0));
  ASSERT_FALSE(LooksLikeScanLines(sparse));
  std::vector<torch::Tensor> answers;
  for (bool scattered_nearest : {false, true}) {
    v1::ModelConfig c = SmallConfig(v1::COMPLETION, v1::IMAGE_BASED);
    c.set_classical_fill_prior(true);
    c.set_scattered_points_nearest_fill(scattered_nearest);
    torch::manual_seed(5);
    DepthNet net(c);
    net->eval();
    ClassicalFillOptions options;
    options.nearest_for_scattered_points = scattered_nearest;
    const torch::Tensor expected = MapToTensor(ClassicalFill(sparse, options))[0];
    torch::NoGradGuard no_grad;
    DepthNetOutput out =
        net->forward(torch::rand({1, 3, 64, 128}), MapToTensor(sparse).unsqueeze(0), net->InitialState(1));
    const torch::Tensor depth = net->ToDepth(out.disparities[0])[0][0];
    EXPECT_LT(((depth - expected).abs() / expected).max().item<double>(), 2e-3) << "nearest " << scattered_nearest;
    answers.push_back(depth);
  }
  EXPECT_GT(((answers[0] - answers[1]).abs() / answers[1]).mean().item<double>(), 0.05);
}

// The completion network with the classical-fill prior starts as good as the fill: untrained, it
// answers ClassicalFill of its input (within float rounding of the disparity mapping), for both
// variants; and a training step moves it away from the fill (the heads are not stuck at zero).
TEST(DepthNet, CompletionWithFillPriorStartsAtTheClassicalFill) {
  for (v1::Variant variant : {v1::IMAGE_BASED, v1::RECURRENT}) {
    v1::ModelConfig c = SmallConfig(v1::COMPLETION, variant);
    c.set_classical_fill_prior(true);
    torch::manual_seed(5);
    DepthNet net(c);
    net->eval();
    // Eight "scan lines" of depths between 4 and 40 m over a 64 x 128 image.
    cv::Mat sparse(64, 128, CV_32FC1, cv::Scalar(0));
    cv::RNG rng(3);
    for (int line = 0; line < 8; ++line)
      for (int x = 0; x < 128; x += 2) sparse.at<float>(4 + 8 * line, x) = static_cast<float>(rng.uniform(4.0, 40.0));
    const cv::Mat fill = ClassicalFill(sparse);
    const torch::Tensor image = torch::rand({1, 3, 64, 128});
    torch::Tensor depth;
    {
      torch::NoGradGuard no_grad;
      DepthNetOutput out = net->forward(image, MapToTensor(sparse).unsqueeze(0), net->InitialState(1));
      depth = net->ToDepth(out.disparities[0])[0][0];
    }
    const torch::Tensor expected = MapToTensor(fill)[0];
    const double rel = ((depth - expected).abs() / expected).max().item<double>();
    EXPECT_LT(rel, 2e-3) << "variant " << variant;
    // One optimiser step on a loss that disagrees with the fill changes the answer.
    net->train();
    torch::optim::Adam adam(net->parameters(), torch::optim::AdamOptions(1e-3));
    DepthNetOutput out = net->forward(image, MapToTensor(sparse).unsqueeze(0), net->InitialState(1));
    const torch::Tensor loss = (net->ToDepth(out.disparities[0]) - 10.0).abs().mean();
    loss.backward();
    adam.step();
    net->eval();
    torch::NoGradGuard no_grad;
    DepthNetOutput after = net->forward(image, MapToTensor(sparse).unsqueeze(0), net->InitialState(1));
    EXPECT_GT((net->ToDepth(after.disparities[0])[0][0] - depth).abs().max().item<double>(), 1e-3);
  }
}

TEST(DepthNet, PaperSizedRecurrentModelCountsAddUp) {
  v1::ModelConfig c;
  c.set_setting(v1::SELF_SUPERVISED);
  c.set_variant(v1::RECURRENT);
  DepthNet net(WithDefaults(c));
  const int64_t state = 2 * 512 * 6 * 20;  // H0 and C0 at 192/32 x 640/32
  EXPECT_EQ(CountParameters(*net), 11176512 + 18876416 + 3152724 + state);
  EXPECT_EQ(net->initial_hidden().sizes(), (std::vector<int64_t>{1, 512, 6, 20}));
}

TEST(ModelConfig, ValidationNamesTheBadField) {
  v1::ModelConfig c = SmallConfig(v1::SUPERVISED, v1::RECURRENT);
  c.set_input_width(100);
  absl::Status s = ValidateModelConfig(c);
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("multiples of 32"), std::string::npos) << s;
  c = SmallConfig(v1::SUPERVISED, v1::RECURRENT);
  c.set_lstm_kernel_size(4);
  EXPECT_NE(ValidateModelConfig(c).message().find("lstm_kernel_size"), std::string::npos);
  c = SmallConfig(v1::SUPERVISED, v1::RECURRENT);
  c.clear_setting();
  EXPECT_NE(ValidateModelConfig(c).message().find("setting"), std::string::npos);
}

}  // namespace
}  // namespace depth

namespace depth {
namespace {

// The intra-op thread count LibTorch's kernels use on the calling thread, read after one has run
// (LibTorch sets a thread's count at its first kernel there).
int ThreadsAfterAKernel() {
  EXPECT_TRUE(torch::allclose((torch::ones({1 << 18}) * 2).sum(), torch::tensor(double(1 << 19))));
  return at::get_num_threads();
}

TEST(Threads, ASerialThreadRunsKernelsAloneAndLeavesTheOthersParallel) {
  ASSERT_EQ(ConfigureTorchThreads(2), 2);  // the test main's count
  int serial = 0, other = 0;
  std::thread([&] {
    RunTorchSeriallyOnThisThread();
    serial = ThreadsAfterAKernel();
  }).join();
  std::thread([&] { other = ThreadsAfterAKernel(); }).join();
  EXPECT_EQ(serial, 1);
  EXPECT_EQ(other, 2) << "a thread that did not ask keeps the process's count";
  EXPECT_EQ(ThreadsAfterAKernel(), 2);
}

// Our own loops on LibTorch's threads: every index once, on two threads where the thread has two. The
// project's GCC build compiles with OpenMP, without which at::parallel_for (a header template) would
// run everything on the caller; the clang sanitizer builds keep it serial.
TEST(Threads, OurParallelLoopsRunOnLibTorchsThreads) {
  ASSERT_EQ(ConfigureTorchThreads(2), 2);
  std::vector<int> visits(64, 0);
  std::mutex mutex;
  std::set<std::thread::id> threads;
  ParallelForOnTorchThreads(static_cast<int>(visits.size()), [&](int begin, int end) {
    {
      std::lock_guard<std::mutex> lock(mutex);
      threads.insert(std::this_thread::get_id());
    }
    for (int i = begin; i < end; ++i) ++visits[static_cast<size_t>(i)];
  });
  EXPECT_EQ(std::count(visits.begin(), visits.end(), 1), 64) << "every index exactly once";
#if defined(__clang__)
  EXPECT_EQ(threads.size(), 1u) << "the clang builds compile without OpenMP: on the calling thread";
#else
  EXPECT_EQ(threads.size(), 2u) << "GCC builds compile with -fopenmp (core/CMakeLists.txt), so "
                                   "at::parallel_for splits the range over LibTorch's two threads";
#endif
  int after = 0;  // a serial thread keeps it on one thread
  std::thread([&] {
    RunTorchSeriallyOnThisThread();
    std::set<std::thread::id> seen;
    ParallelForOnTorchThreads(64, [&](int, int) {
      std::lock_guard<std::mutex> lock(mutex);
      seen.insert(std::this_thread::get_id());
    });
    after = static_cast<int>(seen.size());
  }).join();
  EXPECT_EQ(after, 1);
}

}  // namespace
}  // namespace depth
