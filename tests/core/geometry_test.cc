#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>

#include "core/geometry/camera.h"
#include "core/geometry/pose.h"

namespace depth {
namespace {

using torch::indexing::Slice;

constexpr int64_t kH = 48, kW = 64;

torch::Tensor Batch(const torch::Tensor& m, int64_t b) { return m.unsqueeze(0).expand({b, 4, 4}).contiguous(); }

TEST(Intrinsics, ScaleWithImageSize) {
  const NormalizedIntrinsics k{0.5f, 1.0f, 0.5f, 0.5f};
  const torch::Tensor K0 = IntrinsicsForScale(k, 640, 192, 0);
  const torch::Tensor K2 = IntrinsicsForScale(k, 640, 192, 2);
  EXPECT_FLOAT_EQ(K0[0][0].item<float>(), 320.0f);
  EXPECT_FLOAT_EQ(K0[1][1].item<float>(), 192.0f);
  EXPECT_FLOAT_EQ(K2[0][0].item<float>(), 80.0f);
  EXPECT_FLOAT_EQ(K2[0][2].item<float>(), 80.0f);
  EXPECT_FLOAT_EQ(K2[1][2].item<float>(), 24.0f);
}

TEST(Warping, IdentityPoseReproducesTheSource) {
  const torch::Tensor K = Batch(IntrinsicsMatrix({0.6f, 0.9f, 0.5f, 0.5f}, kW, kH), 2);
  const torch::Tensor source = torch::rand({2, 3, kH, kW});
  const torch::Tensor depth = torch::rand({2, 1, kH, kW}) * 50 + 1;
  const torch::Tensor warped = WarpWithDepth(source, depth, K, torch::inverse(K), Batch(torch::eye(4), 2));
  EXPECT_LT((warped - source).abs().max().item<float>(), 1e-4);
}

TEST(Warping, TranslationOverFrontoParallelPlaneShiftsByFocalTimesBaselineOverDepth) {
  const float fx = 0.5f;  // 32 px at width 64
  const torch::Tensor K = Batch(IntrinsicsMatrix({fx, 0.8f, 0.5f, 0.5f}, kW, kH), 1);
  const double z = 8.0, tx = 1.0;         // source camera 1 m to the left: points move +1 m in x
  const double shift = fx * kW * tx / z;  // 4 px
  // A horizontal ramp: bilinear interpolation reproduces a linear image exactly.
  const torch::Tensor ramp = torch::arange(kW, torch::kFloat32).view({1, 1, 1, kW}).expand({1, 3, kH, kW}).contiguous();
  torch::Tensor T = torch::eye(4);
  T[0][3] = tx;
  const torch::Tensor depth = torch::full({1, 1, kH, kW}, z);
  const torch::Tensor warped = WarpWithDepth(ramp, depth, K, torch::inverse(K), Batch(T, 1));
  // Wherever the shifted coordinate is inside the source, the warp reads ramp(u + shift).
  const int64_t inside = kW - static_cast<int64_t>(std::ceil(shift));
  const torch::Tensor got = warped.index({Slice(), Slice(), Slice(), Slice(0, inside)});
  const torch::Tensor want = ramp.index({Slice(), Slice(), Slice(), Slice(0, inside)}) + shift;
  EXPECT_LT((got - want).abs().max().item<float>(), 1e-3);
  // Beyond the border the sample clamps to the last column (border padding).
  EXPECT_NEAR(warped[0][0][0][kW - 1].item<float>(), kW - 1, 1e-3);
}

TEST(Geometry, BackprojectThenProjectIsTheIdentityGrid) {
  const torch::Tensor K = Batch(IntrinsicsMatrix({0.7f, 1.1f, 0.45f, 0.55f}, kW, kH), 1);
  const torch::Tensor depth = torch::rand({1, 1, kH, kW}) * 10 + 0.5;
  const torch::Tensor points = BackprojectDepth(depth, torch::inverse(K));
  EXPECT_TRUE(torch::allclose(points.index({Slice(), 2, Slice()}), depth.view({1, -1}), 1e-5, 1e-5));
  const torch::Tensor grid = ProjectToGrid(points, K, Batch(torch::eye(4), 1), kH, kW);
  // Normalised with align_corners = true: column 0 is -1, column W-1 is +1.
  EXPECT_NEAR(grid[0][0][0][0].item<float>(), -1.0f, 1e-4);
  EXPECT_NEAR(grid[0][0][kW - 1][0].item<float>(), 1.0f, 1e-4);
  EXPECT_NEAR(grid[0][kH - 1][0][1].item<float>(), 1.0f, 1e-4);
}

TEST(Pose, RodriguesAndInverse) {
  const torch::Tensor aa = torch::tensor({{0.0f, 0.0f, static_cast<float>(M_PI / 2)}});
  const torch::Tensor R = AxisAngleToMatrix(aa);
  // A quarter turn about z maps x to y.
  const torch::Tensor x = torch::tensor({1.0f, 0.0f, 0.0f, 1.0f}).view({1, 4, 1});
  const torch::Tensor y = torch::matmul(R, x).view({4});
  EXPECT_NEAR(y[0].item<float>(), 0.0f, 1e-6);
  EXPECT_NEAR(y[1].item<float>(), 1.0f, 1e-6);

  const torch::Tensor axis_angle = torch::randn({5, 3}) * 0.3, t = torch::randn({5, 3});
  const torch::Tensor M = TransformFromParameters(axis_angle, t, false);
  const torch::Tensor M_inv = TransformFromParameters(axis_angle, t, true);
  EXPECT_TRUE(torch::allclose(torch::matmul(M, M_inv), torch::eye(4).expand({5, 4, 4}), 1e-5, 1e-5));
  const torch::Tensor Rm = M.index({Slice(), Slice(0, 3), Slice(0, 3)});
  EXPECT_TRUE(torch::allclose(torch::matmul(Rm, Rm.transpose(1, 2)), torch::eye(3).expand({5, 3, 3}), 1e-5, 1e-5));
  EXPECT_TRUE(torch::allclose(M.index({Slice(), Slice(0, 3), 3}), t));
  // Zero rotation is the identity, with no NaN from the normalisation.
  EXPECT_TRUE(torch::allclose(AxisAngleToMatrix(torch::zeros({1, 3})), torch::eye(4).unsqueeze(0)));
}

TEST(Geometry, DisparityToDepthSpansTheConfiguredRange) {
  const torch::Tensor d = DisparityToDepth(torch::tensor({0.0f, 1.0f}), 0.1, 100.0);
  EXPECT_NEAR(d[0].item<float>(), 100.0f, 1e-3);
  EXPECT_NEAR(d[1].item<float>(), 0.1f, 1e-6);
}

}  // namespace
}  // namespace depth
