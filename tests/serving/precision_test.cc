// The bf16 fast path (core/model/inference_precision.h) against fp32: each shipped model
// (deploy/models: self-supervised, and completion with its fill prior from 8 LiDAR lines) through the
// batcher on a fixed synthetic sequence, both precisions, the recurrent state carried; depth must
// agree within the stated tolerance.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <algorithm>
#include <cstdio>
#include <vector>

#include "core/data/sparse_pattern.h"
#include "core/data/synthetic.h"
#include "core/model/inference_precision.h"
#include "core/model/tensors.h"
#include "core/serving/batcher.h"
#include "core/serving/model_registry.h"
#include "core/serving/session.h"

namespace depth {
namespace {

// Tolerance, relative depth difference per pixel: median below 1 %, 99th percentile below 5 %.
constexpr double kMedianTolerance = 0.01, kP99Tolerance = 0.05;

class InferencePrecisionTest : public testing::TestWithParam<const char*> {};

TEST_P(InferencePrecisionTest, Bf16DepthMatchesFp32OnASyntheticSequence) {
  if (!CheckPrecisionSupported(InferencePrecision::kBFloat16).ok()) {
    GTEST_SKIP() << "this CPU has no AVX512-BF16: the bf16 path is not offered here";
  }
  const std::string path = std::string(DEPTH_SOURCE_DIR) + "/deploy/models/" + GetParam();
  auto fp32 = LoadServedModel(path, "m", torch::kCPU, InferencePrecision::kFloat32);
  auto bf16 = LoadServedModel(path, "m", torch::kCPU, InferencePrecision::kBFloat16);
  ASSERT_TRUE(fp32.ok()) << fp32.status();
  ASSERT_TRUE(bf16.ok()) << bf16.status();
  SessionManager sessions({});
  auto s32 = sessions.Create(*fp32, "").value();
  auto s16 = sessions.Create(*bf16, "").value();
  SyntheticOptions o;
  o.width = 640;
  o.height = 192;
  o.num_frames = 8;
  o.seed = 77;
  const bool completion = (*fp32)->header.model().setting() == v1::COMPLETION;
  o.lidar = completion;
  auto sequence = SyntheticSequence::Create(o);
  ASSERT_TRUE(sequence.ok()) << sequence.status();
  Batcher batcher({});
  std::vector<float> relative;
  for (int i = 0; i < o.num_frames; ++i) {
    Frame frame = (*sequence)->LoadFrame(i).value();
    cv::Mat sparse;
    if (completion) sparse = MakeSparseDepth(frame, SparsePattern::Parse("lines8").value(), 1).value();
    const ModelInput input = PrepareModelInput(frame.rgb, sparse, (*fp32)->width(), (*fp32)->height());
    torch::Tensor d32, d16;
    for (const auto& [session, answer] : {std::make_pair(s32, &d32), std::make_pair(s16, &d16)}) {
      torch::Tensor* out = answer;  // C++17 lambdas cannot capture a structured binding (clang)
      InferenceRequest r;
      r.session = session;
      r.image = input.image;
      r.sparse = input.sparse;
      r.done = [out](absl::StatusOr<InferenceResult> res) {
        ASSERT_TRUE(res.ok()) << res.status();
        *out = res->depth;
      };
      std::vector<InferenceRequest> one;
      one.push_back(std::move(r));
      batcher.RunBatch(std::move(one));
    }
    ASSERT_EQ(d16.scalar_type(), torch::kFloat32) << "answers are float32 whatever the precision";
    torch::Tensor rel = ((d16 - d32).abs() / d32).flatten();
    relative.insert(relative.end(), rel.data_ptr<float>(), rel.data_ptr<float>() + rel.numel());
  }
  std::sort(relative.begin(), relative.end());
  const double median = relative[relative.size() / 2], p99 = relative[relative.size() * 99 / 100];
  std::printf("%s: bf16 vs fp32 relative depth difference over %zu pixels: median %.4f, p99 %.4f, max %.4f\n",
              GetParam(), relative.size(), median, p99, relative.back());
  EXPECT_LT(median, kMedianTolerance);
  EXPECT_LT(p99, kP99Tolerance);
}

INSTANTIATE_TEST_SUITE_P(ShippedModels, InferencePrecisionTest,
                         testing::Values("selfsup-recurrent.ckpt", "completion-recurrent.ckpt",
                                         "supervised-recurrent.ckpt"));

}  // namespace
}  // namespace depth
