#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "core/model/checkpoint.h"
#include "core/model/inference_precision.h"
#include "core/train/trainer.h"
#include "core/train/training_config.h"

namespace depth {
namespace {
namespace fs = std::filesystem;

fs::path Scratch(const std::string& name) {
  const fs::path p = fs::temp_directory_path() / ("trainer_test_" + std::to_string(::getpid()) + "_" + name);
  fs::remove_all(p);
  return p;
}

v1::TrainingConfig TinyConfig(v1::Setting setting, v1::Variant variant, const fs::path& out) {
  auto c = ParseTrainingConfig(R"(
    model { input_height: 64 input_width: 96 lstm_hidden_channels: 16 }
    train { synthetic { sequences: 2 frames: 10 seed: 40 } }
    batch_size: 2
    stage1_epochs: 1
    subsequence_length: 3
    max_steps_per_epoch: 4
    learning_rate: 0.0005
    disable_augmentation: true
    workers: 1
  )");
  EXPECT_TRUE(c.ok()) << c.status();
  c->mutable_model()->set_setting(setting);
  c->mutable_model()->set_variant(variant);
  if (variant == v1::RECURRENT) c->set_stage2_epochs(1);
  c->set_out_dir(out.string());
  return WithDefaults(*c);
}

std::unique_ptr<Trainer> MakeTrainer(const v1::TrainingConfig& c) {
  auto train = OpenSources(c.train(), c.model());
  EXPECT_TRUE(train.ok()) << train.status();
  auto t = Trainer::Create(c, *train, {});
  EXPECT_TRUE(t.ok()) << t.status();
  return std::move(t).value();
}

Batch FirstBatch(Trainer& t, int stage) {
  auto plan = t.EpochPlan(stage, 0);
  EXPECT_TRUE(plan.ok());
  auto loader = BatchLoader::Start(t.train_sources(), {plan->front()}, t.loader_options());
  EXPECT_TRUE(loader.ok());
  auto b = (*loader)->Next();
  EXPECT_TRUE(b.ok() && b->has_value());
  return std::move(**b);
}

// The total loss of each of `steps` stage-1 steps on one fixed batch (fewer where a step failed).
std::vector<double> LossesOnOneBatch(Trainer& t, int steps) {
  const Batch batch = FirstBatch(t, 1);
  std::vector<double> losses;
  for (int i = 0; i < steps; ++i) {
    auto loss = t.Step(batch, 1);
    EXPECT_TRUE(loss.ok()) << loss.status();
    if (!loss.ok()) break;
    losses.push_back(loss->total.item<double>());
  }
  return losses;
}

class EverySetting : public ::testing::TestWithParam<v1::Setting> {};

TEST_P(EverySetting, AFewIterationsReduceTheTrainingLoss) {
  torch::manual_seed(0);
  auto t = MakeTrainer(TinyConfig(GetParam(), v1::RECURRENT, Scratch("loss")));
  const std::vector<double> losses = LossesOnOneBatch(*t, 8);
  ASSERT_EQ(losses.size(), 8u);
  EXPECT_LT(losses.back(), losses.front())
      << "setting " << GetParam() << ": first " << losses.front() << " last " << losses.back();
}
INSTANTIATE_TEST_SUITE_P(Settings, EverySetting,
                         ::testing::Values(v1::SUPERVISED, v1::SELF_SUPERVISED, v1::COMPLETION));

TEST(Trainer, Bf16MixedPrecisionFollowsTheFp32LossAndKeepsFloat32Weights) {
  if (!CheckPrecisionSupported(InferencePrecision::kBFloat16).ok()) {
    GTEST_SKIP() << "this CPU has no AVX512-BF16: precision bf16 is refused here";
  }
  std::vector<std::vector<double>> losses;
  for (const char* precision : {"fp32", "bf16"}) {
    torch::manual_seed(0);
    v1::TrainingConfig c = TinyConfig(v1::SELF_SUPERVISED, v1::RECURRENT, Scratch(precision));
    c.set_precision(precision);
    auto t = MakeTrainer(c);
    losses.push_back(LossesOnOneBatch(*t, 8));
    for (const torch::Tensor& p : t->net()->parameters()) EXPECT_EQ(p.scalar_type(), torch::kFloat32);
  }
  ASSERT_EQ(losses[1].size(), 8u);
  // The same weights and batch: the first losses differ only by bf16 rounding in the forward pass.
  EXPECT_NEAR(losses[1].front(), losses[0].front(), 0.02 * losses[0].front());
  EXPECT_LT(losses[1].back(), losses[1].front()) << "first " << losses[1].front() << " last " << losses[1].back();
}

TEST(Trainer, LogL1SupervisionIsWhatTheStepMinimises) {
  torch::manual_seed(0);
  v1::TrainingConfig c = TinyConfig(v1::SUPERVISED, v1::IMAGE_BASED, Scratch("log_l1"));
  c.set_supervised_loss("log_l1");
  auto t = MakeTrainer(c);
  const std::vector<double> losses = LossesOnOneBatch(*t, 8);
  ASSERT_EQ(losses.size(), 8u);
  // A log error: of order 1 for an untrained network (initial depth ~0.2 m against 5-50 m), not the
  // tens of metres berHu gives; and it falls.
  EXPECT_LT(losses.front(), 6.0);
  EXPECT_LT(losses.back(), losses.front()) << "first " << losses.front() << " last " << losses.back();
}

// Semi-supervised: the step minimises the ground-truth term plus the weighted view-synthesis
// objective, and the pose network that objective needs is built and trained.
TEST(Trainer, ViewSynthesisWeightAddsTheFramesObjectiveToTheSupervisedOne) {
  torch::manual_seed(0);
  v1::TrainingConfig c = TinyConfig(v1::SUPERVISED, v1::IMAGE_BASED, Scratch("semi"));
  c.set_supervised_loss("log_l1");
  c.set_view_synthesis_weight(2.0);
  auto t = MakeTrainer(c);
  ASSERT_TRUE(t->loader_options().neighbours) << "view synthesis needs the neighbouring frames";
  const Batch batch = FirstBatch(*t, 1);
  ASSERT_TRUE(batch.prev.defined() && batch.next.defined());
  ASSERT_FALSE(t->pose().is_empty());
  const torch::Tensor pose_weight = t->pose()->parameters().front().detach().clone();
  auto first = t->Step(batch, 1);
  ASSERT_TRUE(first.ok()) << first.status();
  ASSERT_TRUE(first->photometric.defined() && first->berhu.defined());
  // The total is the ground-truth term plus twice the frames' objective (photometric + weighted smoothness).
  const double frames = first->photometric.item<double>() + first->smoothness.item<double>();
  EXPECT_NEAR(first->total.item<double>(), first->berhu.item<double>() + 2.0 * frames,
              1e-4 * first->total.item<double>());
  std::vector<double> losses = {first->total.item<double>()};
  for (int i = 0; i < 7; ++i) {
    auto loss = t->Step(batch, 1);
    ASSERT_TRUE(loss.ok()) << loss.status();
    losses.push_back(loss->total.item<double>());
  }
  EXPECT_LT(losses.back(), losses.front()) << "first " << losses.front() << " last " << losses.back();
  EXPECT_FALSE(torch::equal(t->pose()->parameters().front(), pose_weight)) << "the pose network trains";
}

TEST(Trainer, Stage1TrainsTheInitialStateStage2KeepsItAndTrainsTheLstm) {
  auto t = MakeTrainer(TinyConfig(v1::SELF_SUPERVISED, v1::RECURRENT, Scratch("stages")));
  const torch::Tensor h0 = t->net()->initial_hidden().detach().clone();
  EXPECT_EQ(h0.abs().sum().item<double>(), 0.0) << "starts at zero";
  const Batch b1 = FirstBatch(*t, 1);
  ASSERT_TRUE(t->Step(b1, 1).ok());
  ASSERT_TRUE(t->Step(b1, 1).ok());
  const torch::Tensor h0_after_stage1 = t->net()->initial_hidden().detach().clone();
  EXPECT_GT((h0_after_stage1 - h0).abs().max().item<double>(), 0.0) << "stage 1 learns H0";

  const torch::Tensor lstm_before = t->net()->lstm()->gate_conv()->weight.detach().clone();
  const Batch b2 = FirstBatch(*t, 2);
  ASSERT_TRUE(b2.sequence_start);
  ASSERT_TRUE(t->Step(b2, 2).ok());
  ASSERT_TRUE(t->Step(b2, 2).ok());
  EXPECT_TRUE(torch::equal(t->net()->initial_hidden(), h0_after_stage1)) << "stage 2 keeps H0";
  EXPECT_FALSE(t->net()->initial_hidden().requires_grad());
  EXPECT_FALSE(torch::equal(t->net()->lstm()->gate_conv()->weight, lstm_before)) << "stage 2 trains the ConvLSTM";
}

std::vector<std::string> LossRows(const fs::path& csv) {
  std::ifstream in(csv);
  std::vector<std::string> rows;
  std::string line;
  std::getline(in, line);
  while (std::getline(in, line)) rows.push_back(line.substr(0, line.rfind(',')));  // drop the timing column
  return rows;
}

// Recurrent self-supervised: stage 1 then stage 2, interrupted in the middle of stage 2 (carried state
// and, with a contraction weight, the probe's direction).
void ExpectResumeContinuesBitIdentically(double contraction_weight) {
  v1::TrainingConfig c = TinyConfig(v1::SELF_SUPERVISED, v1::RECURRENT, Scratch("resume_a"));
  c.set_max_steps_per_epoch(3);
  c.set_contraction_weight(contraction_weight);
  c.set_checkpoint_every(1000);
  auto uninterrupted = MakeTrainer(c);
  ASSERT_TRUE(uninterrupted->Run().ok());
  const std::vector<std::string> expected = LossRows(fs::path(c.out_dir()) / "losses.csv");
  ASSERT_EQ(expected.size(), 6u);  // 3 stage-1 steps + one 3-frame sub-sequence

  v1::TrainingConfig c2 = c;
  c2.set_out_dir(Scratch("resume_b").string());
  auto first = MakeTrainer(c2);
  Trainer* raw = first.get();
  EXPECT_TRUE(absl::IsCancelled(first->Run([raw] { return raw->step() >= 4; })));
  auto second = MakeTrainer(c2);
  ASSERT_TRUE(second->Resume((fs::path(c2.out_dir()) / "last.ckpt").string()).ok());
  EXPECT_EQ(second->step(), 4);
  EXPECT_EQ(second->position().stage, 2);
  ASSERT_TRUE(second->Run().ok());
  const std::vector<std::string> resumed = LossRows(fs::path(c2.out_dir()) / "losses.csv");
  EXPECT_EQ(resumed, expected);
  fs::remove_all(c.out_dir());
  fs::remove_all(c2.out_dir());
}

TEST(Trainer, ResumeContinuesBitIdentically) { ExpectResumeContinuesBitIdentically(0); }

TEST(Trainer, ResumeWithTheContractionProbeContinuesBitIdentically) { ExpectResumeContinuesBitIdentically(1.0); }

TEST(Trainer, InitCheckpointStartsFromAnotherRunsNetworks) {
  v1::TrainingConfig c = TinyConfig(v1::SELF_SUPERVISED, v1::RECURRENT, Scratch("init_a"));
  c.set_max_steps_per_epoch(2);
  auto first = MakeTrainer(c);
  ASSERT_TRUE(first->Run().ok());
  const std::string ckpt = (fs::path(c.out_dir()) / "final.ckpt").string();

  v1::TrainingConfig tune = c;
  tune.set_out_dir(Scratch("init_b").string());
  tune.set_init_checkpoint(ckpt);
  auto second = MakeTrainer(tune);
  EXPECT_EQ(second->step(), 0) << "a schedule of its own";
  EXPECT_TRUE(torch::equal(second->net()->lstm()->gate_conv()->weight, first->net()->lstm()->gate_conv()->weight));
  EXPECT_TRUE(torch::equal(second->net()->initial_hidden(), first->net()->initial_hidden()));
  auto fresh = MakeTrainer(c);
  EXPECT_FALSE(torch::equal(fresh->net()->lstm()->gate_conv()->weight, first->net()->lstm()->gate_conv()->weight));

  tune.mutable_model()->set_lstm_hidden_channels(8);
  auto train = OpenSources(tune.train(), tune.model());
  ASSERT_TRUE(train.ok());
  auto mismatch = Trainer::Create(tune, *train, {});
  ASSERT_FALSE(mismatch.ok());
  EXPECT_NE(mismatch.status().ToString().find("different depth network"), std::string::npos) << mismatch.status();
  fs::remove_all(c.out_dir());
  fs::remove_all(tune.out_dir());
}

TEST(Trainer, SupervisedAndCompletionRunsMayStartFromASelfSupervisedDepthNetwork) {
  // One depth network serves both camera-only settings, so self-supervised geometry can warm-start
  // supervision; a completion network has the same layers and a sparse stem besides.
  v1::TrainingConfig c = TinyConfig(v1::SELF_SUPERVISED, v1::IMAGE_BASED, Scratch("warm_a"));
  c.set_max_steps_per_epoch(2);
  auto first = MakeTrainer(c);
  ASSERT_TRUE(first->Run().ok());
  const std::string ckpt = (fs::path(c.out_dir()) / "final.ckpt").string();

  v1::TrainingConfig tune = TinyConfig(v1::SUPERVISED, v1::IMAGE_BASED, Scratch("warm_b"));
  tune.set_init_checkpoint(ckpt);
  auto second = MakeTrainer(tune);
  ASSERT_NE(second, nullptr);
  const auto a = first->net()->named_parameters(), b = second->net()->named_parameters();
  ASSERT_EQ(a.size(), b.size());
  for (const auto& p : a) EXPECT_TRUE(torch::equal(p.value(), b[p.key()])) << p.key();
  ASSERT_TRUE(second->Run().ok());
  auto header = ReadCheckpointHeader((fs::path(tune.out_dir()) / "final.ckpt").string());
  ASSERT_TRUE(header.ok()) << header.status();
  EXPECT_EQ(header->model().setting(), v1::SUPERVISED) << "its checkpoints keep the run's own setting";

  v1::TrainingConfig completion = TinyConfig(v1::COMPLETION, v1::IMAGE_BASED, Scratch("warm_c"));
  completion.set_init_checkpoint(ckpt);
  auto train = OpenSources(completion.train(), completion.model());
  ASSERT_TRUE(train.ok());
  auto warm = Trainer::Create(completion, *train, {});
  ASSERT_TRUE(warm.ok()) << warm.status();
  const auto c_params = (*warm)->net()->named_parameters();
  int copied = 0, fresh = 0;
  for (const auto& p : c_params) {
    const torch::Tensor* from = a.find(p.key());
    if (from == nullptr) {
      ++fresh;  // the sparse stem and the fill prior's layers
      continue;
    }
    // Where completion gives part of the image stem's channels to the sparse stem, the leading ones.
    torch::Tensor lead = *from;
    for (int64_t d = 0; d < p.value().dim(); ++d) lead = lead.narrow(d, 0, p.value().size(d));
    EXPECT_TRUE(torch::equal(p.value(), lead)) << p.key();
    ++copied;
  }
  EXPECT_GT(copied, fresh) << "the encoder, ConvLSTM and decoder carry over";
  EXPECT_GT(fresh, 0) << "the sparse stem starts fresh";
  EXPECT_LT(c_params.find("encoder.conv1.weight")->size(0), a.find("encoder.conv1.weight")->size(0))
      << "the completion image stem is narrower (its channels shared with the sparse stem)";
  fs::remove_all(c.out_dir());
  fs::remove_all(tune.out_dir());
  fs::remove_all(completion.out_dir());
}

TEST(Trainer, TheContractionPenaltyIsLoggedAndLowersTheStateGain) {
  // The same stage-2 batch again and again (its state carried): the penalty alone moves the ConvLSTM.
  v1::TrainingConfig c = TinyConfig(v1::SELF_SUPERVISED, v1::RECURRENT, Scratch("contraction"));
  c.set_contraction_weight(100);
  c.set_contraction_target(0.05);
  c.set_learning_rate(0.003);
  auto t = MakeTrainer(c);
  Batch b = FirstBatch(*t, 2);
  std::vector<double> gains;
  for (int i = 0; i < 12; ++i) {
    auto loss = t->Step(b, 2);
    ASSERT_TRUE(loss.ok()) << loss.status();
    ASSERT_TRUE(loss->state_gain.defined());
    gains.push_back(loss->state_gain.item<double>());
    b.sequence_start = false;
  }
  EXPECT_GT(gains.front(), 0.0);
  EXPECT_LT(gains.back(), 0.8 * gains.front()) << "first " << gains.front() << " last " << gains.back();
  fs::remove_all(c.out_dir());
}

TEST(Trainer, ConfigErrorsAreClear) {
  auto bad = ParseTrainingConfig("model { setting: SUPERVISED }\nbatch_size: \"x\"\n", "cfg.textproto");
  ASSERT_FALSE(bad.ok());
  EXPECT_NE(bad.status().message().find("cfg.textproto: line 2"), std::string::npos) << bad.status();
  v1::TrainingConfig c = TinyConfig(v1::SUPERVISED, v1::IMAGE_BASED, "/tmp/x");
  c.set_sparse_pattern("lines8");
  EXPECT_FALSE(ValidateTrainingConfig(c).ok());
  c = TinyConfig(v1::COMPLETION, v1::RECURRENT, "/tmp/x");
  c.set_sparse_pattern("lines7");
  EXPECT_FALSE(ValidateTrainingConfig(c).ok());
  c = TinyConfig(v1::SUPERVISED, v1::IMAGE_BASED, "/tmp/x");
  c.set_stage2_epochs(3);
  EXPECT_FALSE(ValidateTrainingConfig(c).ok()) << "stage 2 is for recurrent models";
  c = TinyConfig(v1::SUPERVISED, v1::IMAGE_BASED, "");
  EXPECT_FALSE(ValidateTrainingConfig(c).ok()) << "out_dir required";
  c = TinyConfig(v1::SELF_SUPERVISED, v1::IMAGE_BASED, "/tmp/x");
  c.set_view_synthesis_weight(1);
  EXPECT_NE(ValidateTrainingConfig(c).ToString().find("supervised training only"), std::string::npos);
  c.clear_view_synthesis_weight();
  c.set_contraction_weight(1);
  EXPECT_NE(ValidateTrainingConfig(c).ToString().find("recurrent models only"), std::string::npos);
  c = TinyConfig(v1::SELF_SUPERVISED, v1::RECURRENT, "/tmp/x");
  c.set_contraction_weight(-1);
  EXPECT_NE(ValidateTrainingConfig(c).ToString().find("contraction_weight -1"), std::string::npos);
  c.set_contraction_weight(1);
  c.set_contraction_target(std::nan(""));
  EXPECT_NE(ValidateTrainingConfig(c).ToString().find("contraction_target nan"), std::string::npos);
  c = TinyConfig(v1::SUPERVISED, v1::IMAGE_BASED, "/tmp/x");
  c.set_supervised_loss("l2");
  EXPECT_NE(ValidateTrainingConfig(c).ToString().find("supervised_loss 'l2'"), std::string::npos);
  c.set_supervised_loss("log_l1");
  EXPECT_TRUE(ValidateTrainingConfig(c).ok());
  c.set_view_synthesis_weight(-1);
  EXPECT_NE(ValidateTrainingConfig(c).ToString().find("view_synthesis_weight -1"), std::string::npos);
  c.set_view_synthesis_weight(0.5);
  EXPECT_TRUE(ValidateTrainingConfig(c).ok());
  c.clear_view_synthesis_weight();
  c.set_zoom_probability(1.5);
  EXPECT_NE(ValidateTrainingConfig(c).ToString().find("zoom_probability 1.5"), std::string::npos);
  c.set_zoom_probability(0.5);
  EXPECT_NE(ValidateTrainingConfig(c).ToString().find("zoom_max 0"), std::string::npos);
  c.set_zoom_max(1.8);
  EXPECT_NE(ValidateTrainingConfig(c).ToString().find("augmentation is off"), std::string::npos);
  c.set_disable_augmentation(false);
  EXPECT_TRUE(ValidateTrainingConfig(c).ok());
  c.set_disable_augmentation(true);
  c.clear_zoom_probability();
  c.clear_zoom_max();
  c.set_precision("fp16");
  EXPECT_NE(ValidateTrainingConfig(c).ToString().find("precision 'fp16'"), std::string::npos);
  c.set_precision("bf16");
  EXPECT_TRUE(ValidateTrainingConfig(c).ok());
  c.clear_precision();
  c.mutable_train(0)->mutable_synthetic()->set_lead_car_min_m(30);
  EXPECT_NE(ValidateTrainingConfig(c).ToString().find("lead car range [30, 25]"), std::string::npos);
  c.mutable_train(0)->mutable_synthetic()->set_lead_car_min_m(5);
  c.mutable_train(0)->mutable_synthetic()->set_lead_car_probability(-0.5);
  EXPECT_NE(ValidateTrainingConfig(c).ToString().find("lead_car_probability -0.5"), std::string::npos);
}

TEST(Trainer, TheDataDescriptionNamesANonDefaultLeadCar) {
  v1::TrainingConfig c = TinyConfig(v1::SUPERVISED, v1::IMAGE_BASED, "/tmp/x");
  std::string licence;
  EXPECT_EQ(DescribeData(c.train(), &licence), "synthetic 2x10 seed 40");
  c.mutable_train(0)->mutable_synthetic()->set_lead_car_probability(0);
  EXPECT_EQ(DescribeData(c.train(), &licence), "synthetic 2x10 seed 40 lead car p 0 at 12-25 m");
  c.mutable_train(0)->mutable_synthetic()->set_lead_car_probability(1);
  c.mutable_train(0)->mutable_synthetic()->set_lead_car_min_m(5);
  EXPECT_EQ(DescribeData(c.train(), &licence), "synthetic 2x10 seed 40 lead car p 1 at 5-25 m");
  EXPECT_EQ(licence, "project synthetic data (no third-party licence)");
}

TEST(Trainer, ZeroEpochsAreKeptUnsetEpochsTakeThePaperSchedule) {
  auto c = ParseTrainingConfig("model { setting: SUPERVISED variant: RECURRENT }\nstage2_epochs: 0\n", "cfg");
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_EQ(WithDefaults(*c).stage1_epochs(), 10);
  EXPECT_EQ(WithDefaults(*c).stage2_epochs(), 0) << "stage 1 only, as written";
  c = ParseTrainingConfig("model { setting: SUPERVISED variant: RECURRENT }\n", "cfg");
  ASSERT_TRUE(c.ok());
  EXPECT_EQ(WithDefaults(*c).stage2_epochs(), 20);
  c = ParseTrainingConfig("model { setting: SUPERVISED variant: RECURRENT }\nstage1_epochs: 0 stage2_epochs: 0\n",
                          "cfg");
  ASSERT_TRUE(c.ok());
  v1::TrainingConfig none = WithDefaults(*c);
  none.set_out_dir("/tmp/x");
  none.add_train()->mutable_synthetic();
  EXPECT_FALSE(ValidateTrainingConfig(none).ok());
}

TEST(DepthEval, TinyCheckpointGivesMetricsCsvAndPlot) {
  v1::TrainingConfig c = TinyConfig(v1::SELF_SUPERVISED, v1::RECURRENT, Scratch("eval"));
  c.set_max_steps_per_epoch(1);
  c.set_subsequence_length(2);
  auto t = MakeTrainer(c);
  ASSERT_TRUE(t->Run().ok());
  const fs::path out = fs::path(c.out_dir()) / "eval";
  const std::string cmd =
      std::string(DEPTH_EVAL_BINARY) + " --checkpoints=" + (fs::path(c.out_dir()) / "final.ckpt").string() +
      " --labels=tiny --synthetic_seeds=77 --synthetic_frames=5 --threads=2 --out_dir=" + out.string() + " > " +
      (fs::path(c.out_dir()) / "eval.txt").string() + " 2>&1";
  ASSERT_EQ(std::system(cmd.c_str()), 0) << cmd;
  std::ifstream text(fs::path(c.out_dir()) / "eval.txt");
  std::stringstream all;
  all << text.rdbuf();
  EXPECT_NE(all.str().find("abs_rel"), std::string::npos) << all.str();
  EXPECT_NE(all.str().find("tiny (median)"), std::string::npos) << all.str();
  EXPECT_NE(all.str().find("baseline: median depth"), std::string::npos);
  EXPECT_TRUE(fs::exists(out / "seed0077__accumulated_rmse.png"));
  const std::vector<std::string> rows = LossRows(out / "seed0077__tiny__median_.csv");
  EXPECT_EQ(rows.size(), 5u);
  fs::remove_all(c.out_dir());
}

}  // namespace
}  // namespace depth
