// The serving core without gRPC: a fake session store whose writes can be held (a store that
// stalls), a fake clock, a tiny model. What a stalled store may delay (a hand-off) and what it
// must not (frames, Predict, the periodic snapshots' callers).
#include "core/serving/serving_core.h"

#include "core/serving/session_stream.h"

#include <gtest/gtest.h>
#include <opencv2/imgcodecs.hpp>

#include <unistd.h>
#include <filesystem>
#include <future>
#include <map>

#include "absl/synchronization/notification.h"
#include "tests/serving_test_util.h"

namespace depth {
namespace {

constexpr absl::Duration kWait = absl::Seconds(60);  // a generous bound: a failure, not a timing

// An in-memory store whose Put waits while `held` (Redis under DEBUG SLEEP, or SIGSTOPped).
class FakeStore final : public SessionStore {
 public:
  std::string Describe() const override { return "fake store"; }
  bool shared() const override { return true; }
  absl::Status Put(const std::string& id, const std::string& blob) override {
    absl::MutexLock lock(&mu_);
    ++puts_started_;
    started_.SignalAll();
    while (held_) released_.Wait(&mu_);
    blobs_[id] = blob;
    return fail_ ? absl::UnavailableError("fake store refuses") : absl::OkStatus();
  }
  absl::StatusOr<std::string> Get(const std::string& id) override {
    absl::MutexLock lock(&mu_);
    auto it = blobs_.find(id);
    if (it == blobs_.end()) return absl::NotFoundError("no snapshot");
    return it->second;
  }
  absl::Status Remove(const std::string& id) override {
    absl::MutexLock lock(&mu_);
    blobs_.erase(id);
    return absl::OkStatus();
  }
  absl::StatusOr<std::vector<std::string>> Ids() override {
    absl::MutexLock lock(&mu_);
    std::vector<std::string> ids;
    for (const auto& [id, blob] : blobs_) ids.push_back(id);
    return ids;
  }
  void Hold(bool held) {
    absl::MutexLock lock(&mu_);
    held_ = held;
    released_.SignalAll();
  }
  void Fail(bool fail) {
    absl::MutexLock lock(&mu_);
    fail_ = fail;
  }
  int puts_started() {
    absl::MutexLock lock(&mu_);
    return puts_started_;
  }
  // Whether `n` writes have reached the store within the wait (an event, not a sleep).
  bool WaitForPutsStarted(int n) {
    absl::MutexLock lock(&mu_);
    const absl::Time until = absl::Now() + kWait;
    while (puts_started_ < n) {
      if (started_.WaitWithDeadline(&mu_, until)) break;
    }
    return puts_started_ >= n;
  }
  bool Holds(const std::string& id) {
    absl::MutexLock lock(&mu_);
    return blobs_.count(id) > 0;
  }

 private:
  absl::Mutex mu_;
  absl::CondVar started_, released_;  // CondVars: the sanitizer build's abseil shim sees them
  bool held_ ABSL_GUARDED_BY(mu_) = false;
  bool fail_ ABSL_GUARDED_BY(mu_) = false;
  int puts_started_ ABSL_GUARDED_BY(mu_) = 0;
  std::map<std::string, std::string> blobs_ ABSL_GUARDED_BY(mu_);
};

class ServingCoreTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::filesystem::temp_directory_path() / ("serving_core_test_" + std::to_string(::getpid()));
    std::filesystem::create_directories(dir_);
    testing_util::WriteTinyModel(dir_, "m", v1::SUPERVISED, "v1", 5);
  }
  void TearDown() override {
    core_.reset();
    std::filesystem::remove_all(dir_);
  }

  void StartCore(ServingCoreOptions options, bool with_store) {
    auto registry = std::make_unique<ModelRegistry>(dir_.string(), torch::kCPU);
    ASSERT_TRUE(registry->Rescan().ok());
    std::unique_ptr<SessionStore> store;
    if (with_store) {
      auto fake = std::make_unique<FakeStore>();
      store_ = fake.get();
      store = std::move(fake);
    }
    options.housekeeping_every = absl::ZeroDuration();  // the test calls Housekeep
    SnapshotKeys keys{{std::string(40, 'k')}};
    auto core =
        ServingCore::Create(options, std::move(registry), keys, std::move(store), nullptr, [this] { return Now(); });
    ASSERT_TRUE(core.ok()) << core.status();
    core_ = std::move(*core);
  }

  static std::shared_ptr<const v1::Frame> Frame(int64_t index) {
    cv::Mat rgb(64, 96, CV_8UC3);
    cv::randu(rgb, 0, 255);
    std::vector<uchar> png;
    cv::imencode(".png", rgb, png);
    auto frame = std::make_shared<v1::Frame>();
    frame->set_frame_index(index);
    frame->mutable_image()->set_png(std::string(png.begin(), png.end()));
    return frame;
  }

  // One frame of a stream through the core, committed as the gRPC layer's stream commits it.
  FrameResult RunFrame(const std::shared_ptr<Session>& session, int64_t index) {
    std::promise<FrameResult> answered;
    auto stream = std::make_shared<SessionStream<int>>(session, 2);
    EXPECT_TRUE(stream->Admit(index, 0).ok());
    core_->RunStreamFrame(
        session, Frame(index), [](int, int) { return absl::OkStatus(); },
        [&](FrameResult r) {
          if (r.status.ok()) {
            stream->CommitAnswer(r.answer, r.depth_at_model);
            core_->SnapshotIfDue(*session);
          }
          answered.set_value(std::move(r));
        });
    auto future = answered.get_future();
    EXPECT_EQ(future.wait_for(std::chrono::seconds(60)), std::future_status::ready);
    return future.get();
  }

  std::filesystem::path dir_;
  absl::Time Now() {
    absl::MutexLock lock(&clock_mu_);
    return now_;
  }
  void Advance(absl::Duration d) {
    absl::MutexLock lock(&clock_mu_);
    now_ += d;
  }
  absl::Mutex clock_mu_;
  absl::Time now_ ABSL_GUARDED_BY(clock_mu_) = absl::FromUnixSeconds(1000);
  FakeStore* store_ = nullptr;  // owned by the core
  std::unique_ptr<ServingCore> core_;
};

TEST_F(ServingCoreTest, AStalledStoreDelaysNeitherFramesNorPredictAndGetsTheNewestSnapshotAfter) {
  ServingCoreOptions options;
  options.snapshot_every_frames = 1;
  StartCore(options, /*with_store=*/true);
  auto session = core_->Open(v1::SessionOptions(), "owner").value();
  store_->Hold(true);
  for (int i = 0; i < 5; ++i) {
    FrameResult r = RunFrame(session, i);
    ASSERT_TRUE(r.status.ok()) << r.status;
    EXPECT_EQ(r.answer.frame_index(), i);
    if (i == 0) {
      ASSERT_TRUE(store_->WaitForPutsStarted(1));  // the first copy is stuck in the store
    }
  }
  std::promise<FrameResult> predicted;
  auto request = std::make_shared<v1::PredictRequest>();
  *request->mutable_frame() = *Frame(0);
  core_->Predict(request, [&](FrameResult r) { predicted.set_value(std::move(r)); });
  auto future = predicted.get_future();
  ASSERT_EQ(future.wait_for(std::chrono::seconds(60)), std::future_status::ready);
  EXPECT_TRUE(future.get().status.ok());
  EXPECT_EQ(store_->puts_started(), 1) << "one write waits in the store; the newer copies queue behind it";
  EXPECT_EQ(core_->snapshot_writer()->queued(), 1) << "later copies of one session replace each other";

  store_->Hold(false);
  core_->snapshot_writer()->Flush();
  EXPECT_EQ(store_->puts_started(), 2);
  // The stored copy is the newest: another replica resumes the session at frame 5.
  auto blob = store_->Get(session->id()).value();
  SessionManager replica(
      SessionLimits(), [] { return absl::Now(); }, SnapshotKeys{{std::string(40, 'k')}});
  auto restored = replica.Import(blob, core_->registry(), std::nullopt);
  ASSERT_TRUE(restored.ok()) << restored.status();
  EXPECT_EQ((*restored)->progress().next_frame_index, 5);
}

TEST_F(ServingCoreTest, TheSnapshotQueueIsBoundedAndAFailingStoreIsCountedNotFatal) {
  ServingCoreOptions options;
  options.snapshot_every_frames = 1;
  options.max_queued_snapshots = 1;
  StartCore(options, true);
  auto a = core_->Open(v1::SessionOptions(), "owner").value();
  auto b = core_->Open(v1::SessionOptions(), "owner").value();
  auto c = core_->Open(v1::SessionOptions(), "owner").value();
  store_->Hold(true);
  ASSERT_TRUE(RunFrame(a, 0).status.ok());  // a's copy: being written (held)
  ASSERT_TRUE(store_->WaitForPutsStarted(1));
  ASSERT_TRUE(RunFrame(b, 0).status.ok());  // b's copy: queued (the bound is 1)
  ASSERT_TRUE(RunFrame(c, 0).status.ok());  // c's copy: turned away, the frame answered anyway
  EXPECT_EQ(core_->snapshot_writer()->dropped(), 1);
  store_->Fail(true);
  store_->Hold(false);
  core_->snapshot_writer()->Flush();
  EXPECT_EQ(core_->snapshot_writer()->failed(), 2);
  EXPECT_NE(core_->metrics().Render().find("depth_store_errors_total 3"), std::string::npos)
      << core_->metrics().Render();
  EXPECT_TRUE(RunFrame(a, 1).status.ok()) << "a store that is down fails snapshots, never a stream";
}

TEST_F(ServingCoreTest, AHandOffWaitsForTheStoreWithoutBlockingAndReleasesTheSessionOnlyOnceStored) {
  StartCore(ServingCoreOptions(), true);
  auto session = core_->Open(v1::SessionOptions(), "owner").value();
  ASSERT_TRUE(RunFrame(session, 0).status.ok());
  store_->Hold(true);
  absl::Notification handed_off;
  absl::Status result;
  core_->StartDraining();
  core_->HandOff(session, [&](absl::Status s) {
    result = s;
    handed_off.Notify();
  });  // returns at once
  EXPECT_FALSE(handed_off.HasBeenNotified());
  EXPECT_TRUE(core_->sessions().Get(session->id(), "owner").ok()) << "held here until the store has it";
  store_->Hold(false);
  ASSERT_TRUE(handed_off.WaitForNotificationWithTimeout(kWait));
  EXPECT_TRUE(result.ok()) << result;
  EXPECT_TRUE(store_->Holds(session->id()));
  EXPECT_NE(core_->sessions().Get(session->id(), "owner").status().message().find("handed off"), std::string::npos);
  EXPECT_EQ(core_->FinishDrain(), 1);
}

TEST_F(ServingCoreTest, AStoreThatRefusesAHandOffKeepsTheSessionServedHere) {
  StartCore(ServingCoreOptions(), true);
  auto session = core_->Open(v1::SessionOptions(), "owner").value();
  store_->Fail(true);
  absl::Notification done;
  absl::Status result;
  core_->HandOff(session, [&](absl::Status s) {
    result = s;
    done.Notify();
  });
  ASSERT_TRUE(done.WaitForNotificationWithTimeout(kWait));
  EXPECT_TRUE(absl::IsUnavailable(result)) << result;
  EXPECT_TRUE(core_->sessions().Get(session->id(), "owner").ok());
  EXPECT_TRUE(RunFrame(session, 0).status.ok());
}

TEST_F(ServingCoreTest, ResumeAndExportContinueOnceTheFrameInFlightIsCommitted) {
  StartCore(ServingCoreOptions(), false);
  auto session = core_->Open(v1::SessionOptions(), "owner").value();
  // A frame whose commit the test holds: the resume and the export must wait for it, on no thread.
  absl::Notification release, committed;
  auto stream = std::make_shared<SessionStream<int>>(session, 2);
  ASSERT_TRUE(stream->Admit(0, 0).ok());
  core_->RunStreamFrame(
      session, Frame(0), [](int, int) { return absl::OkStatus(); },
      [&](FrameResult r) {
        release.WaitForNotification();
        stream->CommitAnswer(r.answer, r.depth_at_model);
        committed.Notify();
      });
  std::promise<int64_t> resumed_at;
  std::promise<bool> exported_after_commit;
  core_->Resume(session->id(), session->resume_token(), "owner", [&](absl::StatusOr<ServingCore::Resumed> r) {
    resumed_at.set_value(r.ok() ? r->session->progress().next_frame_index : -1);
  });
  core_->Export(session->id(), "owner", [&](absl::StatusOr<v1::SessionSnapshot> s) {
    exported_after_commit.set_value(s.ok() && committed.HasBeenNotified());
  });
  auto resumed = resumed_at.get_future();
  EXPECT_EQ(resumed.wait_for(std::chrono::milliseconds(300)), std::future_status::timeout)
      << "the resume answered before the frame in flight was committed";
  release.Notify();
  ASSERT_EQ(resumed.wait_for(std::chrono::seconds(60)), std::future_status::ready);
  EXPECT_EQ(resumed.get(), 1) << "the resume reports the state after the frame";
  auto exported = exported_after_commit.get_future();
  ASSERT_EQ(exported.wait_for(std::chrono::seconds(60)), std::future_status::ready);
  EXPECT_TRUE(exported.get()) << "the export carries the frame that was in flight";
}

TEST_F(ServingCoreTest, IdleSessionsAreEvictedOnTheFakeClock) {
  ServingCoreOptions options;
  options.sessions.idle_timeout = absl::Seconds(30);
  StartCore(options, false);
  auto session = core_->Open(v1::SessionOptions(), "owner").value();
  core_->Housekeep();
  EXPECT_TRUE(core_->sessions().Get(session->id(), "owner").ok());
  Advance(absl::Seconds(31));
  core_->Housekeep();
  EXPECT_NE(core_->sessions().Get(session->id(), "owner").status().message().find("idle"), std::string::npos);
}

TEST_F(ServingCoreTest, BadInputsEndTheFrameWithAStatusNamingTheProblem) {
  StartCore(ServingCoreOptions(), false);
  auto session = core_->Open(v1::SessionOptions(), "owner").value();
  std::promise<FrameResult> answered;
  auto frame = std::make_shared<v1::Frame>();
  frame->mutable_image()->set_jpeg("not a jpeg");
  core_->RunStreamFrame(
      session, frame, [](int, int) { return absl::OkStatus(); }, [&](FrameResult r) { answered.set_value(r); });
  FrameResult r = answered.get_future().get();  // NOLINT: the pipeline always answers
  EXPECT_TRUE(absl::IsInvalidArgument(r.status)) << r.status;
  EXPECT_FALSE(r.state_advanced);
  v1::SessionOptions bad;
  bad.set_output_width(-1);
  EXPECT_TRUE(absl::IsInvalidArgument(core_->Open(bad, "owner").status()));
  auto request = std::make_shared<v1::PredictRequest>();
  request->set_format(static_cast<v1::DepthFormat>(99));
  std::promise<FrameResult> predicted;
  core_->Predict(request, [&](FrameResult p) { predicted.set_value(p); });
  EXPECT_NE(predicted.get_future().get().status.message().find("not a DepthFormat"), std::string::npos);
}

}  // namespace
}  // namespace depth
