#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>

#include "core/geometry/camera.h"
#include "core/losses/berhu.h"
#include "core/losses/objectives.h"
#include "core/losses/photometric.h"

namespace depth {
namespace {

TEST(Photometric, IdenticalImagesGiveZeroLoss) {
  const torch::Tensor x = torch::rand({2, 3, 16, 20});
  EXPECT_NEAR(SsimDissimilarity(x, x).max().item<float>(), 0.0f, 1e-6);
  EXPECT_NEAR(PhotometricError(x, x).max().item<float>(), 0.0f, 1e-6);
  const torch::Tensor y = torch::rand({2, 3, 16, 20});
  EXPECT_GT(PhotometricError(x, y).mean().item<float>(), 0.05f);
  EXPECT_EQ(PhotometricError(x, y).sizes(), (std::vector<int64_t>{2, 1, 16, 20}));
}

TEST(Photometric, BoxMeanIsAvgPoolWithItsGradient) {
  torch::manual_seed(3);
  const torch::Tensor x = torch::rand({2, 3, 9, 13}, torch::TensorOptions().dtype(torch::kFloat64).requires_grad(true));
  const torch::Tensor weights = torch::rand({2, 3, 7, 11}, torch::kFloat64);
  const torch::Tensor ours = BoxMean3(x), reference = torch::avg_pool2d(x, 3, 1);
  EXPECT_TRUE(torch::allclose(ours, reference, 1e-12, 1e-12));
  const torch::Tensor grad = torch::autograd::grad({(ours * weights).sum()}, {x})[0];
  const torch::Tensor reference_grad = torch::autograd::grad({(reference * weights).sum()}, {x})[0];
  EXPECT_TRUE(torch::allclose(grad, reference_grad, 1e-12, 1e-12));
}

// SSIM as Monodepth2 writes it, with avg_pool2d: what the shared-statistics version must equal.
torch::Tensor ReferenceSsim(const torch::Tensor& x_in, const torch::Tensor& y_in) {
  const auto pool = [](const torch::Tensor& t) { return torch::avg_pool2d(t, 3, 1); };
  const torch::Tensor x = torch::reflection_pad2d(x_in, {1, 1, 1, 1}), y = torch::reflection_pad2d(y_in, {1, 1, 1, 1});
  const torch::Tensor mu_x = pool(x), mu_y = pool(y);
  const torch::Tensor sx = pool(x * x) - mu_x * mu_x, sy = pool(y * y) - mu_y * mu_y, sxy = pool(x * y) - mu_x * mu_y;
  const torch::Tensor n = (2 * mu_x * mu_y + 1e-4) * (2 * sxy + 9e-4);
  const torch::Tensor d = (mu_x * mu_x + mu_y * mu_y + 1e-4) * (sx + sy + 9e-4);
  return torch::clamp((1 - n / d) / 2, 0, 1);
}

TEST(Photometric, SsimWithSharedTargetStatisticsIsTheReferenceWithItsGradient) {
  torch::manual_seed(4);
  const torch::Tensor x =
      torch::rand({2, 3, 12, 16}, torch::TensorOptions().dtype(torch::kFloat64).requires_grad(true));
  const torch::Tensor y = torch::rand({2, 3, 12, 16}, torch::kFloat64);
  const PhotometricTarget target(y);
  const torch::Tensor ours = SsimDissimilarity(x, target), reference = ReferenceSsim(x, y);
  EXPECT_GT(reference.mean().item<double>(), 0.1);
  EXPECT_TRUE(torch::allclose(ours, reference, 1e-10, 1e-12));
  const torch::Tensor grad = torch::autograd::grad({ours.sum()}, {x})[0];
  const torch::Tensor reference_grad = torch::autograd::grad({reference.sum()}, {x})[0];
  EXPECT_GT(reference_grad.abs().mean().item<double>(), 1e-3);
  EXPECT_TRUE(torch::allclose(grad, reference_grad, 1e-9, 1e-12));
}

TEST(Photometric, L1PartHasWeightOneMinusAlpha) {
  // Constant images: SSIM's structure terms vanish; only the luminance term and L1 remain.
  const torch::Tensor a = torch::full({1, 3, 8, 8}, 0.5, torch::kFloat64),
                      b = torch::full({1, 3, 8, 8}, 0.7, torch::kFloat64);
  const double ssim = (1 - (2 * 0.5 * 0.7 + 1e-4) / (0.25 + 0.49 + 1e-4)) / 2;
  EXPECT_NEAR(PhotometricError(a, b)[0][0][4][4].item<double>(), 0.85 * ssim + 0.15 * 0.2, 1e-6);
}

TEST(BerHu, MatchesItsFormulaAtHandPickedResiduals) {
  // Residuals 1, 2, 3, 10 (and one masked out): c = 0.2 * 10 = 2.
  const torch::Tensor pred = torch::tensor({1.0f, 2.0f, 3.0f, 10.0f, 50.0f});
  const torch::Tensor target = torch::zeros({5});
  const torch::Tensor mask = torch::tensor({true, true, true, true, false});
  const double expected = (1.0 + 2.0 + (9.0 + 4.0) / 4.0 + (100.0 + 4.0) / 4.0) / 4.0;
  EXPECT_NEAR(BerHuLoss(pred, target, mask).item<double>(), expected, 1e-5);
}

TEST(BerHu, ZeroResidualsAndEmptyMaskHaveFiniteGradients) {
  const torch::Tensor pred = torch::ones({4}, torch::requires_grad());
  torch::Tensor loss = BerHuLoss(pred, torch::ones({4}), torch::ones({4}));
  loss.backward();
  EXPECT_EQ(loss.item<float>(), 0.0f);
  EXPECT_FALSE(torch::isnan(pred.grad()).any().item<bool>());
  const torch::Tensor empty = BerHuLoss(pred, torch::ones({4}), torch::zeros({4}));
  EXPECT_EQ(empty.item<float>(), 0.0f);
}

TEST(LogDepthL1, WeighsErrorsRelativeToDepthWhereBerHuWeighsMetres) {
  // 2 m against 1 m and 40 m against 20 m: the same log error (log 2), 1 m against 20 m in metres.
  const torch::Tensor pred = torch::tensor({2.0f, 40.0f, 7.0f});
  const torch::Tensor target = torch::tensor({1.0f, 20.0f, 3.0f});
  const torch::Tensor mask = torch::tensor({true, true, false});
  EXPECT_NEAR(LogDepthL1Loss(pred, target, mask).item<double>(), std::log(2.0), 1e-6);
  const torch::Tensor near_only = torch::tensor({true, false, false}), far_only = torch::tensor({false, true, false});
  EXPECT_NEAR(LogDepthL1Loss(pred, target, near_only).item<double>(),
              LogDepthL1Loss(pred, target, far_only).item<double>(), 1e-6);
  EXPECT_GT(BerHuLoss(pred, target, far_only).item<double>(), 10 * BerHuLoss(pred, target, near_only).item<double>());
  EXPECT_EQ(LogDepthL1Loss(pred, target, torch::zeros({3})).item<float>(), 0.0f);
}

TEST(BerHu, SparseWeightRampsLinearlyOverTheFirstThousandIterations) {
  EXPECT_DOUBLE_EQ(SparseBerHuWeight(0), 0.0);
  EXPECT_DOUBLE_EQ(SparseBerHuWeight(500), 5e-3);
  EXPECT_DOUBLE_EQ(SparseBerHuWeight(1000), 1e-2);
  EXPECT_DOUBLE_EQ(SparseBerHuWeight(100000), 1e-2);
  EXPECT_DOUBLE_EQ(SparseBerHuWeight(50, 100), 5e-3);
  EXPECT_DOUBLE_EQ(SparseBerHuWeight(200, 100), 1e-2);
}

TEST(AutoMask, StaticPixelsAreMaskedOut) {
  const torch::Tensor target = torch::rand({1, 3, 16, 16});
  const torch::Tensor other = torch::rand({1, 3, 16, 16});
  // Unwarped source identical to the target (a static scene): identity error wins everywhere.
  MinReprojection m = MinReprojectionError(target, {other}, {target}, /*automask=*/true);
  EXPECT_GT(m.automask_ratio.item<float>(), 0.99f);
  EXPECT_LT(m.loss.max().item<float>(), 1e-4);
  // A perfect warp beats an unrelated unwarped source.
  m = MinReprojectionError(target, {target}, {other}, /*automask=*/true);
  EXPECT_LT(m.automask_ratio.item<float>(), 0.01f);
  // Without auto-masking the identity error does not take part.
  m = MinReprojectionError(target, {other}, {target}, /*automask=*/false);
  EXPECT_EQ(m.automask_ratio.item<float>(), 0.0f);
  EXPECT_GT(m.loss.mean().item<float>(), 0.05f);
}

TEST(Smoothness, ConstantDisparityIsFreeAndEdgesDiscountGradients) {
  const torch::Tensor image = torch::rand({1, 3, 16, 16});
  EXPECT_NEAR(EdgeAwareSmoothness(torch::full({1, 1, 16, 16}, 0.3), image).item<float>(), 0.0f, 1e-7);
  const torch::Tensor ramp = torch::linspace(0.1, 0.9, 16).view({1, 1, 1, 16}).expand({1, 1, 16, 16});
  const double flat = EdgeAwareSmoothness(ramp, torch::zeros({1, 3, 16, 16})).item<double>();
  const double textured = EdgeAwareSmoothness(ramp, image).item<double>();
  EXPECT_GT(flat, textured);  // image gradients down-weight disparity gradients
  // Scale invariance from the mean normalisation.
  EXPECT_NEAR(EdgeAwareSmoothness(ramp * 0.5, image).item<double>(), textured, 1e-6);
}

// Disparity (sigmoid output) that maps to `depth` metres.
torch::Tensor DispFor(const torch::Tensor& depth, double min_d, double max_d) {
  return (1.0 / depth - 1.0 / max_d) / (1.0 / min_d - 1.0 / max_d);
}

TEST(Objectives, SelfSupervisedLossPrefersTheTrueDepth) {
  constexpr int64_t h = 32, w = 64;
  const torch::Tensor K = IntrinsicsMatrix({0.6f, 1.2f, 0.5f, 0.5f}, w, h).unsqueeze(0);
  // Smooth random texture, so photometric error varies smoothly with misalignment.
  const torch::Tensor texture = torch::upsample_bilinear2d(torch::rand({1, 3, 8, 16}), {h, w}, false);
  const torch::Tensor true_depth = torch::full({1, 1, h, w}, 6.0);
  torch::Tensor T = torch::eye(4).unsqueeze(0).clone();
  T[0][0][3] = 0.3;  // source camera displaced sideways
  // The target is the source seen through the true geometry.
  const torch::Tensor target = WarpWithDepth(texture, true_depth, K, torch::inverse(K), T);
  ViewSynthesisBatch batch{target, {texture}, {T}, K, torch::inverse(K), {}};
  LossOptions options;
  options.automask = false;
  auto loss_at = [&](double depth_m) {
    std::vector<torch::Tensor> disps;
    for (int s = 0; s < 4; ++s) disps.push_back(DispFor(torch::full({1, 1, h >> s, w >> s}, depth_m), 0.1, 100));
    return SelfSupervisedLoss(disps, batch, options).total.item<double>();
  };
  EXPECT_LT(loss_at(6.0), 1e-3);
  EXPECT_LT(loss_at(6.0), loss_at(3.0));
  EXPECT_LT(loss_at(6.0), loss_at(12.0));
}

TEST(Objectives, PaddingAndSamplesFromItStayOutOfTheViewSynthesisTerm) {
  constexpr int64_t h = 32, w = 64;
  const torch::Tensor K = IntrinsicsMatrix({0.6f, 1.2f, 0.5f, 0.5f}, w, h).unsqueeze(0);
  const torch::Tensor texture = torch::upsample_bilinear2d(torch::rand({1, 3, 8, 16}), {h, w}, false);
  torch::Tensor T = torch::eye(4).unsqueeze(0).clone();
  T[0][0][3] = 0.3;
  const torch::Tensor target = WarpWithDepth(texture, torch::full({1, 1, h, w}, 6.0), K, torch::inverse(K), T);
  torch::Tensor seen = torch::ones({1, 1, h, w});
  seen.narrow(3, 0, 12).zero_();  // the left 12 columns are padding
  LossOptions options;
  options.automask = false;
  std::vector<torch::Tensor> disps;
  for (int s = 0; s < 4; ++s) disps.push_back(DispFor(torch::full({1, 1, h >> s, w >> s}, 6.0), 0.1, 100));
  auto photometric = [&](const torch::Tensor& tgt, const torch::Tensor& source, const torch::Tensor& mask) {
    ViewSynthesisBatch batch{tgt, {source}, {T}, K, torch::inverse(K), mask};
    return SelfSupervisedLoss(disps, batch, options).photometric.item<double>();
  };
  // Noise in the padding of the target and of the source changes nothing once it is masked.
  torch::Tensor noisy_target = target.clone(), noisy_source = texture.clone();
  noisy_target.narrow(3, 0, 12).copy_(torch::rand({1, 3, h, 12}));
  noisy_source.narrow(3, 0, 12).copy_(torch::rand({1, 3, h, 12}));
  const double masked = photometric(target, texture, seen);
  EXPECT_NEAR(photometric(noisy_target, noisy_source, seen), masked, 1e-6);
  EXPECT_GT(photometric(noisy_target, noisy_source, torch::Tensor()), masked + 1e-3);  // unmasked it counts
  // Seen everywhere is the plain mean.
  EXPECT_NEAR(photometric(noisy_target, noisy_source, torch::ones({1, 1, h, w})),
              photometric(noisy_target, noisy_source, torch::Tensor()), 1e-6);
}

TEST(Objectives, SupervisedIsZeroForAPerfectPredictionAndCompletionRampsTheSparseTerm) {
  constexpr int64_t h = 32, w = 64;
  const torch::Tensor gt = torch::rand({2, 1, h, w}) * 40 + 2;
  const torch::Tensor gt_sparse = gt * (torch::rand({2, 1, h, w}) > 0.9);
  std::vector<torch::Tensor> disps;
  for (int s = 0; s < 4; ++s) disps.push_back(DispFor(ResizeBilinear(gt, h >> s, w >> s), 0.1, 100));
  const LossBreakdown sup = SupervisedLoss({disps[0]}, gt_sparse, LossOptions{});
  EXPECT_LT(sup.total.item<float>(), 1e-3);
  const LossBreakdown wrong = SupervisedLoss({DispFor(gt * 2, 0.1, 100)}, gt_sparse, LossOptions{});
  EXPECT_GT(wrong.total.item<float>(), 1.0f);

  const torch::Tensor K = IntrinsicsMatrix({0.6f, 1.2f, 0.5f, 0.5f}, w, h).unsqueeze(0).expand({2, 4, 4});
  const torch::Tensor frame = torch::rand({2, 3, h, w});
  ViewSynthesisBatch batch{frame, {frame}, {torch::eye(4).expand({2, 4, 4})}, K, torch::inverse(K), {}};
  std::vector<torch::Tensor> off;
  for (int s = 0; s < 4; ++s) off.push_back(DispFor(torch::full({2, 1, h >> s, w >> s}, 10.0), 0.1, 100));
  const LossBreakdown early = CompletionLoss(off, batch, gt_sparse, 0, LossOptions{});
  const LossBreakdown late = CompletionLoss(off, batch, gt_sparse, 5000, LossOptions{});
  EXPECT_DOUBLE_EQ(early.sparse_weight, 0.0);
  EXPECT_DOUBLE_EQ(late.sparse_weight, 1e-2);
  EXPECT_NEAR(late.total.item<double>() - early.total.item<double>(), 1e-2 * late.sparse_berhu.item<double>(), 1e-5);
}

TEST(Objectives, TheSupervisedTermIsBerHuOrLogL1AsConfigured) {
  const torch::Tensor gt = torch::full({1, 1, 8, 8}, 10.0);
  const std::vector<torch::Tensor> twice = {DispFor(gt * 2, 0.1, 100)};
  LossOptions log_l1;
  log_l1.supervised_term = SupervisedTerm::kLogL1;
  EXPECT_NEAR(SupervisedLoss(twice, gt, log_l1).berhu.item<double>(), std::log(2.0), 1e-3);
  // berHu with every residual 10 m: c = 2, (10^2 + 2^2) / (2 * 2) = 26.
  EXPECT_NEAR(SupervisedLoss(twice, gt, LossOptions{}).berhu.item<double>(), 26.0, 0.1);
}

}  // namespace
}  // namespace depth
