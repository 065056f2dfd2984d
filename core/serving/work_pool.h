// A fixed set of threads running posted tasks in the order they were posted (decode, encode and the
// other per-frame work of the serving engine, and its store I/O on a pool of its own).
#pragma once

#include <deque>
#include <functional>
#include <string>
#include <thread>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/synchronization/mutex.h"

namespace depth {

class WorkPool {
 public:
  // `name` prefixes the log line of a task that throws.
  WorkPool(int threads, std::string name);
  ~WorkPool();  // runs the tasks already posted, then joins
  void Post(std::function<void()> task) ABSL_LOCKS_EXCLUDED(mutex_);

 private:
  void Work() ABSL_LOCKS_EXCLUDED(mutex_);

  const std::string name_;
  // A CondVar, not Mutex::Await: the sanitizer build's abseil shim makes Lock, Unlock and CondVar
  // waits visible to ThreadSanitizer, not Await's internal re-locking.
  absl::Mutex mutex_;
  absl::CondVar wake_;
  std::deque<std::function<void()>> tasks_ ABSL_GUARDED_BY(mutex_);
  bool stopping_ ABSL_GUARDED_BY(mutex_) = false;
  std::vector<std::thread> threads_;
};

}  // namespace depth
