// Sizes each forward pass's thread team to the CPUs other processes leave free. On an idle machine
// the parallel pass is the faster; beside CPU-bound neighbours (another replica, a batch job) a
// parallel pass waits at every barrier for a thread that lost its core, and one thread is faster
// by far (docs/PERFORMANCE.md, "Serving on a shared machine"). The count is the usable CPUs minus
// the tasks of other processes that are runnable, smoothed over a few samples, within [1, max].
#pragma once

#include <functional>
#include <thread>

#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"

namespace depth {

// Tasks (threads) of other processes that are runnable now: the kernel's count of runnable tasks
// (/proc/loadavg) less this process's own (/proc/self/task/*/stat in state R). -1 when unreadable.
int RunnableTasksOfOtherProcesses();

class ThreadCountChooser {
 public:
  // cpus: the CPUs this process may use; max_threads: the count of an idle machine. others: how many
  // tasks of other processes are runnable, asked every sample_period on a thread of the chooser's
  // own (a sample taken as a frame arrives would count the client that just sent it); a zero
  // period starts no thread, and the caller samples (tests).
  ThreadCountChooser(int cpus, int max_threads, std::function<int()> others = RunnableTasksOfOtherProcesses,
                     absl::Duration sample_period = absl::Milliseconds(25));
  ~ThreadCountChooser();

  // The thread count for the next forward pass.
  int Next() const;
  // Takes one sample of the other processes' runnable tasks.
  void Sample();

 private:
  const int cpus_, max_threads_;
  const std::function<int()> others_;
  mutable absl::Mutex mutex_;
  double others_smoothed_ ABSL_GUARDED_BY(mutex_) = 0;
  bool stopping_ ABSL_GUARDED_BY(mutex_) = false;
  std::thread sampler_;
};

}  // namespace depth
