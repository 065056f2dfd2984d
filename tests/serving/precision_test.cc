// The bf16 and int8 fast paths (core/model/inference_precision.h) against fp32: each shipped model
// (deploy/models: self-supervised, supervised, and completion with its fill prior from 8 LiDAR lines)
// through the batcher on a fixed synthetic sequence, both precisions, the recurrent state carried;
// depth must agree within the stated tolerance.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <algorithm>
#include <cstdio>
#include <tuple>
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

// Tolerance, relative depth difference per pixel: bf16 median below 1 %, 99th percentile below 5 %;
// int8 median below 3 %, 99th percentile below 10 % (measured: self-supervised 0.1 % / 1.0 %,
// completion 0.4 % / 3.5 %, supervised 2.4 % / 9.6 % on these synthetic frames; on the drives every
// shipped model's abs_rel stays within 1 % of bf16's but the supervised one's on sfnd, docs/PERFORMANCE.md).
double MedianTolerance(InferencePrecision p) { return p == InferencePrecision::kInt8 ? 0.03 : 0.01; }
double P99Tolerance(InferencePrecision p) { return p == InferencePrecision::kInt8 ? 0.10 : 0.05; }

class InferencePrecisionTest : public testing::TestWithParam<std::tuple<const char*, InferencePrecision>> {};

TEST_P(InferencePrecisionTest, DepthMatchesFp32OnASyntheticSequence) {
  const auto [model_file, precision] = GetParam();
  if (absl::Status s = CheckPrecisionSupported(precision); !s.ok()) GTEST_SKIP() << s.message();
  const std::string path = std::string(DEPTH_SOURCE_DIR) + "/deploy/models/" + model_file;
  auto fp32 = LoadServedModel(path, "m", torch::kCPU, InferencePrecision::kFloat32);
  auto bf16 = LoadServedModel(path, "m", torch::kCPU, precision);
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
  std::printf("%s: %s vs fp32 relative depth difference over %zu pixels: median %.4f, p99 %.4f, max %.4f\n", model_file,
              PrecisionName(precision).c_str(), relative.size(), median, p99, relative.back());
  EXPECT_LT(median, MedianTolerance(precision));
  EXPECT_LT(p99, P99Tolerance(precision));
}

INSTANTIATE_TEST_SUITE_P(ShippedModels, InferencePrecisionTest,
                         testing::Combine(testing::Values("selfsup-recurrent.ckpt", "completion-recurrent.ckpt",
                                                          "supervised-recurrent.ckpt"),
                                          testing::Values(InferencePrecision::kBFloat16, InferencePrecision::kInt8)));

}  // namespace
}  // namespace depth
