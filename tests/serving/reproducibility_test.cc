// Does a session's answer depend on the server's thread count, or on which other
// sessions share its forward pass? Each shipped model (deploy/models), fp32, through the batcher, on
// a synthetic sequence with the state carried (a completion model gets 8 LiDAR lines per frame):
// 1 LibTorch thread against 2, and alone in its forward pass against batched with two other sessions
// streaming other scenes.
//
// Asserted: over a 300-frame stream the answers agree to 1e-5 (relative, every pixel): only
// summation order differs (float32 rounding), no session's state leaks into another's, and the
// recurrence does not grow those differences. The last holds because the shipped models were trained
// with the stage-2 contraction penalty (TrainingConfig.contraction_weight); a recurrence trained
// without it can grow them frame by frame into visibly different answers (docs/RELIABILITY.md;
// REPRO_MODEL=<checkpoint> measures another model, REPRO_FRAMES=N another length).
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <algorithm>
#include <cstdio>
#include <cstdlib>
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

constexpr int kCheckedFrames = 300;
constexpr double kTolerance = 1e-5;  // max relative difference per pixel, every frame

torch::Tensor Step(Batcher& batcher, const std::vector<std::shared_ptr<Session>>& sessions,
                   const std::vector<ModelInput>& inputs) {
  std::vector<torch::Tensor> out(sessions.size());
  std::vector<InferenceRequest> batch;
  for (size_t i = 0; i < sessions.size(); ++i) {
    InferenceRequest r;
    r.session = sessions[i];
    r.image = inputs[i].image;
    r.sparse = inputs[i].sparse;
    r.done = [&out, i](absl::StatusOr<InferenceResult> res) {
      ASSERT_TRUE(res.ok()) << res.status();
      out[i] = res->depth;
    };
    batch.push_back(std::move(r));
  }
  batcher.RunBatch(std::move(batch));
  return out[0];
}

struct Spread {
  std::vector<float> relative;
  void Add(const torch::Tensor& a, const torch::Tensor& b) {
    torch::Tensor rel = ((a - b).abs() / b).flatten().contiguous();
    relative.insert(relative.end(), rel.data_ptr<float>(), rel.data_ptr<float>() + rel.numel());
  }
  std::pair<double, double> MedianP99() {
    std::sort(relative.begin(), relative.end());
    return {relative[relative.size() / 2], relative[relative.size() * 99 / 100]};
  }
};

class ShippedModel : public ::testing::TestWithParam<const char*> {};

TEST_P(ShippedModel, ThreadCountAndBatchCompanyChangeOnlySummationOrder) {
  const char* env = std::getenv("REPRO_FRAMES");
  const int kFrames = env ? std::max(1, std::atoi(env)) : kCheckedFrames;
  // REPRO_MODEL=<checkpoint> measures another model instead (docs/RELIABILITY.md compares a few).
  const char* model_env = std::getenv("REPRO_MODEL");
  if (model_env && std::string(GetParam()) != "selfsup-recurrent") GTEST_SKIP() << "REPRO_MODEL: measured once";
  const std::string path =
      model_env ? model_env : std::string(DEPTH_SOURCE_DIR) + "/deploy/models/" + GetParam() + ".ckpt";
  auto model = LoadServedModel(path, "m", torch::kCPU, InferencePrecision::kFloat32);
  ASSERT_TRUE(model.ok()) << model.status();
  // A completion model gets 8 of the synthetic LiDAR's 64 lines with each frame.
  const bool completion = (*model)->header.model().setting() == v1::COMPLETION;
  const SparsePattern lines8 = SparsePattern::Parse("lines8").value();
  auto scene = [&](uint64_t seed) {
    SyntheticOptions o;
    o.width = (*model)->width();
    o.height = (*model)->height();
    o.num_frames = kFrames;
    o.seed = seed;
    o.lidar = completion;
    return SyntheticSequence::Create(o).value();
  };
  auto main_scene = scene(301), other_a = scene(302), other_b = scene(303);
  auto input = [&](SyntheticSequence& s, int i) {
    const Frame f = s.LoadFrame(i).value();
    const cv::Mat sparse = completion ? MakeSparseDepth(f, lines8, 0).value() : cv::Mat();
    return PrepareModelInput(f.rgb, sparse, (*model)->width(), (*model)->height());
  };
  SessionManager sessions({});
  auto one_thread = sessions.Create(*model, "").value();
  auto two_threads = sessions.Create(*model, "").value();
  auto batched = sessions.Create(*model, "").value();
  auto company_a = sessions.Create(*model, "").value();
  auto company_b = sessions.Create(*model, "").value();
  Batcher batcher({});
  const int threads_before = torch::get_num_threads();
  Spread threads, company;
  double last_threads = 0, last_company = 0;
  for (int i = 0; i < kFrames; ++i) {
    const ModelInput image = input(*main_scene, i);
    torch::set_num_threads(1);
    const torch::Tensor d1 = Step(batcher, {one_thread}, {image});
    torch::set_num_threads(2);
    const torch::Tensor d2 = Step(batcher, {two_threads}, {image});
    const torch::Tensor db =
        Step(batcher, {batched, company_a, company_b}, {image, input(*other_a, i), input(*other_b, i)});
    threads.Add(d2, d1);
    company.Add(db, d2);
    if (i < kCheckedFrames) {
      EXPECT_LT(((d2 - d1).abs() / d1).max().item<double>(), kTolerance) << "1 vs 2 threads, frame " << i;
      EXPECT_LT(((db - d2).abs() / d2).max().item<double>(), kTolerance) << "alone vs batched, frame " << i;
    }
    if (i % 25 == 0 || i == kFrames - 1) {
      std::printf("frame %3d: threads median %.2e max %.2e; company median %.2e max %.2e\n", i,
                  ((d2 - d1).abs() / d1).median().item<double>(), ((d2 - d1).abs() / d1).max().item<double>(),
                  ((db - d2).abs() / d2).median().item<double>(), ((db - d2).abs() / d2).max().item<double>());
    }
    if (i == kFrames - 1) {
      last_threads = ((d2 - d1).abs() / d1).max().item<double>();
      last_company = ((db - d2).abs() / d2).max().item<double>();
    }
  }
  torch::set_num_threads(threads_before);
  const auto [tm, tp] = threads.MedianP99();
  const auto [cm, cp] = company.MedianP99();
  std::printf(
      "over %d frames: 1 vs 2 threads median %.2e p99 %.2e (frame %d max %.2e); "
      "alone vs batched with 2 others median %.2e p99 %.2e (max %.2e)\n",
      kFrames, tm, tp, kFrames - 1, last_threads, cm, cp, last_company);
}
INSTANTIATE_TEST_SUITE_P(Reproducibility, ShippedModel,
                         ::testing::Values("selfsup-recurrent", "completion-recurrent", "supervised-recurrent"),
                         [](const ::testing::TestParamInfo<const char*>& p) {
                           const std::string name = p.param;
                           return name == "selfsup-recurrent"      ? "SelfSupervised"
                                  : name == "completion-recurrent" ? "Completion"
                                                                   : "Supervised";
                         });

}  // namespace
}  // namespace depth
