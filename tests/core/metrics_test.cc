#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <vector>

#include "core/eval/metrics.h"

namespace depth {
namespace {

DepthView View(const std::vector<float>& v, int h, int w) { return {v.data(), h, w}; }

TEST(Metrics, HandComputedValues) {
  // 2x2: one missing ground-truth pixel.
  const std::vector<float> gt = {10, 20, 0, 40};
  const std::vector<float> pred = {12, 18, 5, 40};
  absl::StatusOr<DepthMetrics> m = ComputeDepthMetrics(View(gt, 2, 2), View(pred, 2, 2), MetricsOptions{});
  ASSERT_TRUE(m.ok()) << m.status();
  EXPECT_EQ(m->num_pixels, 3);
  EXPECT_NEAR(m->abs_rel, (2.0 / 10 + 2.0 / 20 + 0) / 3, 1e-9);
  EXPECT_NEAR(m->sq_rel, (4.0 / 10 + 4.0 / 20 + 0) / 3, 1e-9);
  EXPECT_NEAR(m->rmse, std::sqrt(8.0 / 3), 1e-9);
  const double l1 = std::log(10.0) - std::log(12.0), l2 = std::log(20.0) - std::log(18.0);
  EXPECT_NEAR(m->rmse_log, std::sqrt((l1 * l1 + l2 * l2) / 3), 1e-7);
  EXPECT_DOUBLE_EQ(m->a1, 1.0);
  // A 1.3x error fails delta < 1.25 but passes 1.25^2.
  const std::vector<float> pred2 = {13, 20, 0, 40};
  m = ComputeDepthMetrics(View(gt, 2, 2), View(pred2, 2, 2), MetricsOptions{});
  EXPECT_NEAR(m->a1, 2.0 / 3, 1e-9);
  EXPECT_NEAR(m->a2, 1.0, 1e-9);
}

TEST(Metrics, MedianScalingRecoversScaleAndClampCapsAt80) {
  const std::vector<float> gt = {5, 10, 15, 30};
  std::vector<float> pred = {0.5f, 1.0f, 1.5f, 3.0f};  // right shape, wrong scale
  MetricsOptions o;
  o.median_scaling = true;
  absl::StatusOr<DepthMetrics> m = ComputeDepthMetrics(View(gt, 2, 2), View(pred, 2, 2), o);
  ASSERT_TRUE(m.ok());
  EXPECT_NEAR(m->scale, 10.0, 1e-6);
  EXPECT_NEAR(m->rmse, 0.0, 1e-5);
  // Without scaling a prediction of 1000 m is clamped to 80.
  const std::vector<float> far = {1000, 1000, 1000, 1000};
  m = ComputeDepthMetrics(View(gt, 2, 2), View(far, 2, 2), MetricsOptions{});
  EXPECT_NEAR(m->rmse, std::sqrt(((75.0 * 75) + 70 * 70 + 65 * 65 + 50 * 50) / 4), 1e-6);
}

TEST(Metrics, GargCropAndRangeSelectPixels) {
  const int h = 100, w = 100;
  std::vector<float> gt(h * w, 10.0f), pred(h * w, 10.0f);
  gt[0] = 90.0f;             // beyond 80 m: not evaluated
  pred[5 * w + 50] = 20.0f;  // row 5 is above the Garg crop
  MetricsOptions o;
  absl::StatusOr<DepthMetrics> m = ComputeDepthMetrics(View(gt, h, w), View(pred, h, w), o);
  EXPECT_EQ(m->num_pixels, h * w - 1);
  EXPECT_GT(m->rmse, 0.0);
  o.garg_crop = true;
  m = ComputeDepthMetrics(View(gt, h, w), View(pred, h, w), o);
  EXPECT_EQ(m->num_pixels, (99 - 40) * (96 - 3));
  EXPECT_DOUBLE_EQ(m->rmse, 0.0);
}

TEST(Metrics, ClearErrors) {
  const std::vector<float> gt = {10, 20, 30, 40}, small = {1, 2};
  EXPECT_EQ(ComputeDepthMetrics(View(gt, 2, 2), View(small, 1, 2), {}).status().code(),
            absl::StatusCode::kInvalidArgument);
  const std::vector<float> nan = {1, std::numeric_limits<float>::quiet_NaN(), 3, 4};
  EXPECT_EQ(ComputeDepthMetrics(View(gt, 2, 2), View(nan, 2, 2), {}).status().code(),
            absl::StatusCode::kInvalidArgument);
  const std::vector<float> empty = {0, 0, 0, 0};
  EXPECT_EQ(ComputeDepthMetrics(View(empty, 2, 2), View(gt, 2, 2), {}).status().code(),
            absl::StatusCode::kFailedPrecondition);
}

TEST(Metrics, MeanIsPerImage) {
  DepthMetrics a, b;
  a.rmse = 1.0;
  a.num_pixels = 10;
  b.rmse = 3.0;
  b.num_pixels = 1000;
  EXPECT_DOUBLE_EQ(MeanMetrics({a, b}).rmse, 2.0);
  EXPECT_EQ(MeanMetrics({a, b}).num_pixels, 1010);
}

TEST(Arte, HandComputedPair) {
  // Pixel 0: truth changes by 1, prediction by 1.5. Pixel 1: truth 0, prediction 0.2.
  // Pixel 2 is missing in the current ground truth.
  const std::vector<float> gt0 = {10, 20, 30}, gt1 = {11, 20, 0};
  const std::vector<float> p0 = {10, 20, 30}, p1 = {11.5f, 20.2f, 31};
  absl::StatusOr<ArtePair> a = ComputeArtePair(View(gt0, 1, 3), View(gt1, 1, 3), View(p0, 1, 3), View(p1, 1, 3), {});
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ(a->num_pixels, 2);
  EXPECT_NEAR(a->arte, (0.5 + 0.2) / (1.001 + 0.001), 1e-5);
  EXPECT_NEAR(a->literal, (0.5 / 1.001 + 0.2 / 0.001) / 2, 1e-2);
}

TEST(SequenceEvaluator, AccumulatesRmseAndArte) {
  SequenceEvaluator eval(MetricsOptions{});
  const std::vector<float> gt = {10, 10, 10, 10};
  const std::vector<float> off1 = {11, 11, 11, 11}, off3 = {13, 13, 13, 13};
  ASSERT_TRUE(eval.AddFrame(View(gt, 2, 2), View(off1, 2, 2)).ok());
  ASSERT_TRUE(eval.AddFrame(View(gt, 2, 2), View(off3, 2, 2)).ok());
  ASSERT_EQ(eval.accumulated_rmse().size(), 2u);
  EXPECT_NEAR(eval.accumulated_rmse()[0], 1.0, 1e-6);
  EXPECT_NEAR(eval.accumulated_rmse()[1], 2.0, 1e-6);
  EXPECT_NEAR(eval.Mean().rmse, 2.0, 1e-6);
  // Truth is static; the prediction jumps by 2 m at every pixel.
  ASSERT_EQ(eval.arte_pairs().size(), 1u);
  EXPECT_NEAR(eval.MeanArte().arte, 2.0 / 0.001, 1e-3);
}

}  // namespace
}  // namespace depth
