// core/serving/batcher.h: batch fill, the delay bound, one model version and one request per
// session per forward pass, batched equal to unbatched.
#include "core/serving/batcher.h"

#include <gtest/gtest.h>
#include <torch/torch.h>
#include <unistd.h>

#include <atomic>
#include <condition_variable>
#include <filesystem>
#include <mutex>
#include <set>
#include <string>
#include <vector>

#include "core/data/synthetic.h"
#include "core/geometry/motion_alignment.h"
#include "core/model/tensors.h"
#include "core/serving/model_registry.h"
#include "core/serving/session.h"
#include "tests/serving_test_util.h"

namespace depth {
namespace {
namespace fs = std::filesystem;

std::shared_ptr<const ServedModel> Model(const std::string& version) {
  const fs::path dir = fs::temp_directory_path() / ("batcher_test_" + std::to_string(::getpid()) + version);
  fs::create_directories(dir);
  testing_util::WriteTinyModel(dir, "m", v1::SELF_SUPERVISED, version, 3);
  auto model = LoadServedModel((dir / "m.ckpt").string(), "m", torch::kCPU).value();
  fs::remove_all(dir);
  return model;
}

// Collects answers from the batcher's thread.
struct Answers {
  std::mutex m;
  std::condition_variable cv;
  std::vector<absl::StatusOr<InferenceResult>> got;
  std::vector<std::string> versions;  // the model each answer came from
  std::function<void(absl::StatusOr<InferenceResult>)> Collect(const std::string& version) {
    return [this, version](absl::StatusOr<InferenceResult> r) {
      std::lock_guard<std::mutex> l(m);
      got.push_back(std::move(r));
      versions.push_back(version);
      cv.notify_all();
    };
  }
  void WaitFor(size_t n) {
    std::unique_lock<std::mutex> l(m);
    cv.wait(l, [&] { return got.size() >= n; });
  }
};

TEST(Batcher, OneModelVersionPerForwardPassAndOneRequestPerSession) {
  auto v1 = Model("v1"), v2 = Model("v2");
  SessionManager sessions({});
  BatcherOptions bo;
  bo.max_queue_delay = absl::Milliseconds(300);
  bo.max_batch = 8;
  Answers answers;
  {
    Batcher batcher(bo);
    // Six sessions, alternating versions, submitted together: two passes of three, never mixed.
    for (int i = 0; i < 6; ++i) {
      const auto& model = i % 2 == 0 ? v1 : v2;
      InferenceRequest r;
      r.session = sessions.Create(model, "").value();
      r.image = torch::rand({3, 64, 96});
      r.done = answers.Collect(model->version);
      batcher.Submit(std::move(r));
    }
    answers.WaitFor(6);
    for (size_t i = 0; i < 6; ++i) {
      ASSERT_TRUE(answers.got[i].ok()) << answers.got[i].status();
      EXPECT_EQ(answers.got[i]->batch_size, 3) << "a pass holds the three requests of its version, only those";
    }
    EXPECT_EQ(batcher.batches(), 2);

    // A second request for a session whose first is still queued is refused, not run out of order.
    auto session = sessions.Create(v1, "").value();
    for (int i = 0; i < 2; ++i) {
      InferenceRequest r;
      r.session = session;
      r.image = torch::rand({3, 64, 96});
      r.done = answers.Collect("twice");
      batcher.Submit(std::move(r));
    }
    answers.WaitFor(8);
    int refused = 0;
    for (size_t i = 6; i < 8; ++i) {
      if (!answers.got[i].ok()) {
        ++refused;
        EXPECT_EQ(answers.got[i].status().code(), absl::StatusCode::kFailedPrecondition);
      }
    }
    EXPECT_EQ(refused, 1);
  }
}

// The delay bound and the lone-frame rule, on a fake clock (queue times are exact, whatever else
// runs on the machine): with a 200 ms max_queue_delay, a lone request whose batcher knows only one
// stream is open goes at once; with 3 streams open, 2 queued requests wait for the third until the
// clock has moved by the delay, and 3 queued go together as one batch.
TEST(Batcher, LoneFrameGoesAtOnceAndBatchesFillUpToTheDelay) {
  auto model = Model("v");
  SessionManager sessions({});
  std::atomic<int> streams{1};
  absl::Mutex clock_mu;
  absl::Time now = absl::FromUnixSeconds(100);
  BatcherOptions bo;
  bo.max_queue_delay = absl::Milliseconds(200);
  bo.concurrency = [&] { return streams.load(); };
  bo.clock = [&] {
    absl::MutexLock l(&clock_mu);
    return now;
  };
  auto advance = [&](absl::Duration d) {
    absl::MutexLock l(&clock_mu);
    now += d;
  };
  Batcher batcher(bo);
  struct Answer {
    std::mutex m;
    std::condition_variable cv;
    std::vector<InferenceResult> got;
  } answer;
  auto submit = [&] {
    InferenceRequest r;
    r.session = sessions.Create(model, "").value();
    r.image = torch::rand({3, 64, 96});
    r.done = [&answer](absl::StatusOr<InferenceResult> res) {
      std::lock_guard<std::mutex> l(answer.m);
      answer.got.push_back(*res);
      answer.cv.notify_all();
    };
    batcher.Submit(std::move(r));
  };
  // Whether n answers arrived within `within` of real time.
  auto wait_for = [&](size_t n, std::chrono::milliseconds within) {
    std::unique_lock<std::mutex> l(answer.m);
    return answer.cv.wait_for(l, within, [&] { return answer.got.size() >= n; });
  };
  constexpr std::chrono::seconds kBound(60);  // a failure, not a timing
  submit();
  ASSERT_TRUE(wait_for(1, kBound)) << "a lone stream's frame waited for company";
  EXPECT_EQ(answer.got[0].queue_us, 0);
  EXPECT_EQ(answer.got[0].batch_size, 1);
  streams = 3;
  submit();
  submit();
  EXPECT_FALSE(wait_for(2, std::chrono::milliseconds(200))) << "two of three streams went before the delay";
  advance(absl::Milliseconds(200));
  ASSERT_TRUE(wait_for(3, kBound));
  EXPECT_EQ(answer.got[1].queue_us, 200000) << "two of three streams: they wait for the delay";
  EXPECT_EQ(answer.got[1].batch_size, 2);
  submit();
  submit();
  submit();
  ASSERT_TRUE(wait_for(6, kBound)) << "a full set of streams waited on a clock that stands still";
  EXPECT_EQ(answer.got[5].batch_size, 3);
  EXPECT_EQ(answer.got[5].queue_us, 0);
}

TEST(Batcher, BatchedEqualsUnbatched) {
  auto model = Model("v");
  SessionManager sessions({});
  Batcher batcher({});
  std::vector<std::shared_ptr<Session>> batched, single;
  for (int i = 0; i < 4; ++i) {
    batched.push_back(sessions.Create(model, "").value());
    single.push_back(sessions.Create(model, "").value());
  }
  torch::manual_seed(1);
  for (int step = 0; step < 3; ++step) {
    std::vector<torch::Tensor> images;
    for (int i = 0; i < 4; ++i) images.push_back(torch::rand({3, 64, 96}));
    std::vector<torch::Tensor> out_b(4), out_s(4);
    std::vector<InferenceRequest> batch;
    for (int i = 0; i < 4; ++i) {
      InferenceRequest r;
      r.session = batched[static_cast<size_t>(i)];
      r.image = images[static_cast<size_t>(i)];
      r.done = [&out_b, i](absl::StatusOr<InferenceResult> res) { out_b[static_cast<size_t>(i)] = res->depth; };
      batch.push_back(std::move(r));
    }
    batcher.RunBatch(std::move(batch));
    for (int i = 0; i < 4; ++i) {
      InferenceRequest r;
      r.session = single[static_cast<size_t>(i)];
      r.image = images[static_cast<size_t>(i)];
      r.done = [&out_s, i](absl::StatusOr<InferenceResult> res) {
        EXPECT_EQ(res->batch_size, 1);
        out_s[static_cast<size_t>(i)] = res->depth;
      };
      std::vector<InferenceRequest> one;
      one.push_back(std::move(r));
      batcher.RunBatch(std::move(one));
    }
    for (int i = 0; i < 4; ++i) {
      EXPECT_LT((out_b[static_cast<size_t>(i)] - out_s[static_cast<size_t>(i)]).abs().max().item<double>(), 1e-5)
          << "step " << step << " session " << i;
    }
  }
}

// A self-supervised session that sends sparse depth gets metric depth: the answer is
// scaled so that it agrees with the points (median of ratios), and says so.
// One frame of `session` through the batcher, alone in its forward pass.
std::optional<InferenceResult> RunAlone(Batcher& batcher, const std::shared_ptr<Session>& session,
                                        const torch::Tensor& image, const torch::Tensor& sparse = {},
                                        std::optional<OdometryReading> odometry = std::nullopt) {
  std::optional<InferenceResult> answer;
  InferenceRequest r;
  r.session = session;
  r.image = image;
  r.sparse = sparse;
  r.odometry = odometry;
  r.done = [&answer](absl::StatusOr<InferenceResult> res) { answer = *res; };
  std::vector<InferenceRequest> one;
  one.push_back(std::move(r));
  batcher.RunBatch(std::move(one));
  return answer;
}

TEST(Batcher, ASelfSupervisedSessionWithSparseDepthAnswersMetricDepth) {
  auto model = Model("v");
  SessionManager sessions({});
  Batcher batcher({});
  auto session = sessions.Create(model, "").value();
  torch::manual_seed(2);
  const torch::Tensor image = torch::rand({3, 64, 96});
  // 150 points at 12 m, 30 of them wrong (at 60 m): outliers the estimator must reject.
  torch::Tensor sparse = torch::zeros({1, 64, 96});
  for (int i = 0; i < 150; ++i) sparse[0][(i * 7) % 64][(i * 13) % 96] = i % 5 == 0 ? 60.0f : 12.0f;
  const std::optional<InferenceResult> answer = RunAlone(batcher, session, image, sparse);
  ASSERT_TRUE(answer.has_value() && answer->scale.has_value());
  EXPECT_EQ(answer->scale->source, ScaleSource::kSparse);
  const torch::Tensor points = sparse[0] == 12.0f;
  const double median_at_points = answer->depth.masked_select(points).median().item<double>();
  EXPECT_NEAR(median_at_points / 12.0, 1.0, 0.15) << "scaled to the points";
  // Without sparse depth (and no camera height) nothing backs a scale: the tracker keeps the last
  // one, with less confidence.
  const std::optional<InferenceResult> unscaled = RunAlone(batcher, session, image);
  ASSERT_TRUE(unscaled.has_value() && unscaled->scale.has_value());
  EXPECT_EQ(unscaled->scale->measurements, 1);
  EXPECT_LT(unscaled->scale->confidence, answer->scale->confidence);
}

// Odometry: a self-supervised session sending its odometer with each frame is scaled by the
// travelled distance over the motion found by aligning its previous frame with this one through this
// frame's predicted depth (two consecutive frames of a synthetic drive); the first frame, and the first
// after a reset, have no previous frame and measure nothing.
TEST(Batcher, ASelfSupervisedSessionWithOdometryIsScaledByTheAlignedMotion) {
  auto model = Model("v");
  ASSERT_TRUE(model->odometry()) << "every self-supervised model";
  SessionManager sessions({});
  Batcher batcher({});
  auto session = sessions.Create(model, "").value();
  SyntheticOptions o;
  o.seed = 305;
  o.num_frames = 4;
  o.width = model->width();
  o.height = model->height();
  auto scene = SyntheticSequence::Create(o).value();
  std::vector<cv::Mat> rgb;
  std::vector<torch::Tensor> images;
  for (int i = 0; i < 3; ++i) {
    rgb.push_back(scene->LoadFrame(i).value().rgb);
    images.push_back(ImageToTensor(rgb.back()));
  }
  const auto reading = [](double t, double odometer) { return OdometryReading{t, odometer, std::nullopt}; };

  std::optional<InferenceResult> first = RunAlone(batcher, session, images[0], {}, reading(0.0, 100.0));
  ASSERT_TRUE(first.has_value() && first->scale.has_value());
  EXPECT_EQ(first->scale->weight, 0) << "no previous frame: nothing measured";
  // The frame is kept for the next one, as the small grey image the alignment compares (and counted).
  auto plain = sessions.Create(model, "").value();
  ASSERT_TRUE(RunAlone(batcher, plain, images[0]).has_value());
  EXPECT_EQ(session->state_bytes() - plain->state_bytes(),
            static_cast<int64_t>(AlignmentImage(rgb[0]).total() * sizeof(float)));

  std::optional<InferenceResult> second = RunAlone(batcher, session, images[1], {}, reading(0.1, 101.5));
  ASSERT_TRUE(second.has_value() && second->scale.has_value());
  ASSERT_EQ(second->scale->source, ScaleSource::kOdometry);
  // The same alignment on the answer's depth before the scale, at the model resolution.
  const double scale = std::exp(second->scale->log_scale);
  const torch::Tensor unscaled = (second->depth / scale).contiguous();
  const cv::Mat predicted(static_cast<int>(unscaled.size(0)), static_cast<int>(unscaled.size(1)), CV_32FC1,
                          unscaled.data_ptr<float>());
  const std::optional<AlignedMotion> motion = AlignForwardMotion(
      predicted, rgb[0], rgb[1], SessionIntrinsics(*model, session->camera(), model->width(), model->height()));
  ASSERT_TRUE(motion.has_value());
  EXPECT_NEAR(scale / (1.5 / motion->forward), 1.0, 0.02);

  // Reset: the previous frame goes with the state.
  session->ResetState();
  std::optional<InferenceResult> after_reset = RunAlone(batcher, session, images[2], {}, reading(0.2, 103.0));
  ASSERT_TRUE(after_reset.has_value() && after_reset->scale.has_value());
  EXPECT_EQ(after_reset->scale->weight, 0);
}

}  // namespace
}  // namespace depth
