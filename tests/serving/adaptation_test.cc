// Online adaptation through the serving core (no gRPC), on tiny models: which models adapt, bad
// options, the cap, what a step changes and when, reset, and a session that moves (export, import)
// answering exactly as one that never moved.
#include <gtest/gtest.h>
#include <torch/torch.h>
#include <opencv2/imgcodecs.hpp>

#include <unistd.h>

#include <cstring>
#include <filesystem>
#include <future>
#include <string>
#include <vector>

#include "core/adapt/online_adapter.h"
#include "core/serving/serving_core.h"
#include "core/serving/session_stream.h"
#include "tests/serving_test_util.h"

namespace depth {
namespace {

class AdaptationTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::filesystem::temp_directory_path() / ("adaptation_test_" + std::to_string(::getpid()));
    std::filesystem::create_directories(dir_);
    testing_util::WriteTinyModel(dir_, "posed", v1::SELF_SUPERVISED, "v1", 3, /*with_pose=*/true);
    testing_util::WriteTinyModel(dir_, "plain", v1::SELF_SUPERVISED, "v1", 3);
    testing_util::WriteTinyModel(dir_, "fill", v1::COMPLETION, "v1", 4);
  }
  void TearDown() override {
    cores_.clear();
    std::filesystem::remove_all(dir_);
  }

  ServingCore& StartCore(int max_adapting = 2, double cpu_share = 1.0) {
    auto registry = std::make_unique<ModelRegistry>(dir_.string(), torch::kCPU);
    EXPECT_TRUE(registry->Rescan().ok());
    ServingCoreOptions options;
    options.housekeeping_every = absl::ZeroDuration();
    options.sessions.max_adapting_sessions = max_adapting;
    options.adaptation.cpu_share = cpu_share;  // 1: no rests (the test's frames wait for steps anyway)
    auto core = ServingCore::Create(options, std::move(registry), SnapshotKeys{{std::string(40, 'k')}});
    EXPECT_TRUE(core.ok()) << core.status();
    cores_.push_back(std::move(*core));
    return *cores_.back();
  }

  static v1::SessionOptions Options(const std::string& model, bool adapt) {
    v1::SessionOptions o;
    o.set_model(model);
    o.set_format(v1::DEPTH_FLOAT32);
    if (adapt) {
      o.mutable_adaptation()->set_enabled(true);
      o.mutable_adaptation()->set_every_n_frames(2);
      o.mutable_adaptation()->set_lag_frames(2);
      o.mutable_adaptation()->set_learning_rate(1e-3);  // large: a tiny untrained model must visibly move
    }
    return o;
  }

  // Frame `index` of a scene that slides sideways (the same for every session), with sparse depth
  // for the completion model.
  static std::shared_ptr<const v1::Frame> Frame(int64_t index, bool sparse = false) {
    cv::Mat wide(64, 160, CV_8UC3);
    cv::RNG rng(7);
    rng.fill(wide, cv::RNG::UNIFORM, 0, 255);
    cv::Mat rgb = wide(cv::Rect(static_cast<int>(2 * index % 60), 0, 96, 64)).clone();
    std::vector<uchar> png;
    cv::imencode(".png", rgb, png);
    auto frame = std::make_shared<v1::Frame>();
    frame->set_frame_index(index);
    frame->mutable_image()->set_png(std::string(png.begin(), png.end()));
    if (sparse) {
      v1::SparsePoints* s = frame->mutable_sparse()->mutable_points();
      for (int y = 8; y < 64; y += 8) {
        for (int x = 0; x < 96; x += 3) {
          v1::SparsePoint* p = s->add_points();
          p->set_u(x);
          p->set_v(y);
          p->set_depth_m(5.0f + 0.3f * static_cast<float>(y) + 0.01f * static_cast<float>(index));
        }
      }
    }
    return frame;
  }

  // The answer (float32 metres at the model's size) to one frame of a stream.
  static std::vector<float> Answer(ServingCore& core, const std::shared_ptr<Session>& session, int64_t index,
                                   bool sparse = false) {
    std::promise<FrameResult> answered;
    auto stream = std::make_shared<SessionStream<int>>(session, 2);
    EXPECT_TRUE(stream->Admit(index, 0).ok());
    core.RunStreamFrame(
        session, Frame(index, sparse), [](int, int) { return absl::OkStatus(); },
        [&](FrameResult r) {
          if (r.status.ok()) stream->CommitAnswer(r.answer, r.depth_at_model);
          answered.set_value(std::move(r));
        });
    auto future = answered.get_future();
    EXPECT_EQ(future.wait_for(std::chrono::seconds(120)), std::future_status::ready);
    FrameResult r = future.get();
    EXPECT_TRUE(r.status.ok()) << r.status;
    const std::string& data = r.answer.data();
    std::vector<float> out(data.size() / sizeof(float));
    std::memcpy(out.data(), data.data(), out.size() * sizeof(float));
    return out;
  }

  std::filesystem::path dir_;
  std::vector<std::unique_ptr<ServingCore>> cores_;
};

TEST_F(AdaptationTest, ModelsSayWhetherTheyAdaptAndOnlyThoseThatDoAcceptIt) {
  ServingCore& core = StartCore();
  v1::ModelInfo info;
  core.Describe(*core.registry().Latest("posed").value(), &info);
  EXPECT_TRUE(info.adaptation()) << "a self-supervised model with its pose network";
  core.Describe(*core.registry().Latest("fill").value(), &info);
  EXPECT_TRUE(info.adaptation()) << "a completion model learns from its sparse input";
  core.Describe(*core.registry().Latest("plain").value(), &info);
  EXPECT_FALSE(info.adaptation()) << "no pose network, no view synthesis";
  auto refused = core.Open(Options("plain", true), "owner");
  EXPECT_EQ(refused.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(refused.status().message().find("pose network"), std::string::npos) << refused.status();
  EXPECT_TRUE(core.Open(Options("plain", false), "owner").ok());
}

TEST_F(AdaptationTest, BadOptionsAreInvalidArgumentNamingTheField) {
  ServingCore& core = StartCore();
  auto expect_bad = [&](v1::SessionOptions o, const std::string& field) {
    auto s = core.Open(o, "owner");
    EXPECT_EQ(s.status().code(), absl::StatusCode::kInvalidArgument) << field;
    EXPECT_NE(s.status().message().find(field), std::string::npos) << s.status();
  };
  v1::SessionOptions o = Options("posed", true);
  o.mutable_adaptation()->set_every_n_frames(-1);
  expect_bad(o, "options.adaptation.every_n_frames");
  o = Options("posed", true);
  o.mutable_adaptation()->set_window_frames(2);
  expect_bad(o, "options.adaptation.window_frames");
  o = Options("posed", true);
  o.mutable_adaptation()->set_learning_rate(0.5);
  expect_bad(o, "options.adaptation.learning_rate");
  o = Options("posed", true);
  o.mutable_adaptation()->set_enabled(false);
  expect_bad(o, "enabled");
}

TEST_F(AdaptationTest, TheCapAnswersResourceExhaustedAndFrozenSessionsStillOpen) {
  ServingCore& core = StartCore(/*max_adapting=*/1);
  auto first = core.Open(Options("posed", true), "owner");
  ASSERT_TRUE(first.ok()) << first.status();
  auto second = core.Open(Options("posed", true), "owner");
  EXPECT_EQ(second.status().code(), absl::StatusCode::kResourceExhausted);
  EXPECT_NE(second.status().message().find("max_adapting_sessions"), std::string::npos) << second.status();
  EXPECT_TRUE(core.Open(Options("posed", false), "owner").ok());
}

TEST_F(AdaptationTest, StepsTakeEffectAtTheirFrameAndAMovedSessionAnswersBitIdentically) {
  ServingCore& core = StartCore();
  auto frozen = core.Open(Options("posed", false), "owner").value();
  auto adapting = core.Open(Options("posed", true), "owner").value();
  constexpr int kFrames = 12;
  std::vector<std::vector<float>> frozen_answers, adapted_answers;
  for (int i = 0; i < kFrames; ++i) {
    frozen_answers.push_back(Answer(core, frozen, i));
    adapted_answers.push_back(Answer(core, adapting, i));
  }
  // Every 2nd frame from the third (a full window of 3): the first step is due after frame 3 and
  // answers from frame 3 + lag 2 = 5 on.
  for (int i = 0; i < 5; ++i) EXPECT_EQ(adapted_answers[i], frozen_answers[i]) << "frame " << i;
  for (int i = 5; i < kFrames; ++i) EXPECT_NE(adapted_answers[i], frozen_answers[i]) << "frame " << i;
  v1::SessionInfo info;
  core.Describe(*adapting, false, &info);
  EXPECT_GE(info.adaptation_steps(), 4);
  EXPECT_GT(info.adaptation_bytes(), 0);
  EXPECT_NE(core.metrics().Render().find("depth_adapting_sessions 1"), std::string::npos);

  // The same stream, moved to another server after frame 5: the step due after frame 3 answers
  // there, the one due after frame 5 has not run yet (this server's worker rests 99 times as long as
  // a step took) and goes with the session. The answers go on exactly as the session's that never moved.
  ServingCore& slow = StartCore(/*max_adapting=*/2, /*cpu_share=*/0.01);
  auto moving = slow.Open(Options("posed", true), "owner").value();
  for (int i = 0; i < 6; ++i) ASSERT_EQ(Answer(slow, moving, i), adapted_answers[i]) << "frame " << i;
  EXPECT_TRUE(moving->adapter()->StepDue()) << "the step due after frame 5 waits for the resting worker";
  std::promise<absl::StatusOr<v1::SessionSnapshot>> exported;
  slow.Export(moving->id(), "owner", [&](absl::StatusOr<v1::SessionSnapshot> s) { exported.set_value(std::move(s)); });
  absl::StatusOr<v1::SessionSnapshot> snapshot = exported.get_future().get();
  ASSERT_TRUE(snapshot.ok()) << snapshot.status();
  ServingCore& other = StartCore();
  auto imported = other.Import(snapshot->blob(), "owner");
  ASSERT_TRUE(imported.ok()) << imported.status();
  for (int i = 6; i < kFrames; ++i) EXPECT_EQ(Answer(other, *imported, i), adapted_answers[i]) << "frame " << i;

  // Reset drops what was learned: until a new step takes effect the answers are a new frozen
  // session's on the same frames.
  ASSERT_TRUE(core.sessions().Reset(adapting->id(), "owner").ok());
  core.Describe(*adapting, false, &info);
  EXPECT_EQ(info.adaptation_steps(), 0);
  auto new_frozen = core.Open(Options("posed", false), "owner").value();
  for (int i = 0; i < 5; ++i) {
    EXPECT_EQ(Answer(core, adapting, kFrames + i), Answer(core, new_frozen, kFrames + i)) << "frame " << kFrames + i;
  }
}

TEST_F(AdaptationTest, ACompletionSessionLearnsFromItsSparseInputAlone) {
  ServingCore& core = StartCore();
  auto frozen = core.Open(Options("fill", false), "owner").value();
  auto adapting = core.Open(Options("fill", true), "owner").value();
  bool differs = false;
  for (int i = 0; i < 10; ++i) {
    const std::vector<float> a = Answer(core, frozen, i, true), b = Answer(core, adapting, i, true);
    if (i < 5) {
      EXPECT_EQ(a, b) << "frame " << i << ": no step is in effect yet";
    }
    differs |= a != b;
  }
  EXPECT_TRUE(differs);
  v1::SessionInfo info;
  core.Describe(*adapting, false, &info);
  EXPECT_GE(info.adaptation_steps(), 3);
}

}  // namespace
}  // namespace depth
