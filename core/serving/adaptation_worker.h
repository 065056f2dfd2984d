// The background worker that runs adapting sessions' steps (core/adapt/online_adapter.h): one thread
// below the frames' priority, with its own LibTorch thread count, that rests after each step so
// that it works at most `cpu_share` of its time. A session's frames never wait for it unless the
// step whose weights answer that frame (a fixed frame index) has not finished yet.
#pragma once

#include <atomic>
#include <cstdint>
#include <deque>
#include <functional>
#include <memory>
#include <thread>

#include "absl/base/thread_annotations.h"
#include "absl/synchronization/mutex.h"
#include "core/serving/session.h"

namespace depth {

struct AdaptationWorkerOptions {
  int threads = 1;         // LibTorch intra-op threads of a step
  double cpu_share = 0.5;  // of the worker's time at most busy: after a step of t, it rests t (1 / share - 1)
  int nice = 19;           // the worker thread's niceness (Linux: per thread), above the frames' 0
  std::function<void(bool ok)> on_step;  // after each step (metrics)
};

class AdaptationWorker {
 public:
  explicit AdaptationWorker(AdaptationWorkerOptions options);
  ~AdaptationWorker();  // stops after the step in progress; sessions keep their due steps

  // `session` has a step due (OnlineAdapter::Observe said so). Never blocks.
  void Schedule(std::shared_ptr<Session> session) ABSL_LOCKS_EXCLUDED(mutex_);

  int64_t steps() const { return steps_.load(std::memory_order_relaxed); }
  int64_t failures() const { return failures_.load(std::memory_order_relaxed); }
  int64_t busy_us() const { return busy_us_.load(std::memory_order_relaxed); }
  int queued() const ABSL_LOCKS_EXCLUDED(mutex_);

 private:
  void Work();

  const AdaptationWorkerOptions options_;
  mutable absl::Mutex mutex_;
  absl::CondVar wake_;
  std::deque<std::weak_ptr<Session>> queue_ ABSL_GUARDED_BY(mutex_);
  bool stopping_ ABSL_GUARDED_BY(mutex_) = false;
  std::atomic<int64_t> steps_{0}, failures_{0}, busy_us_{0};
  std::thread thread_;
};

}  // namespace depth
