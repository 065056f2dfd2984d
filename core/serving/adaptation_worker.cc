#include "core/serving/adaptation_worker.h"

#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <iostream>

#include "core/model/torch_threads.h"

namespace depth {

AdaptationWorker::AdaptationWorker(AdaptationWorkerOptions options) : options_(options) {
  thread_ = std::thread([this] { Work(); });
}

AdaptationWorker::~AdaptationWorker() {
  {
    absl::MutexLock lock(&mutex_);
    stopping_ = true;
    wake_.SignalAll();
  }
  thread_.join();
}

void AdaptationWorker::Schedule(std::shared_ptr<Session> session) {
  absl::MutexLock lock(&mutex_);
  queue_.push_back(session);
  wake_.Signal();
}

int AdaptationWorker::queued() const {
  absl::MutexLock lock(&mutex_);
  return static_cast<int>(queue_.size());
}

void AdaptationWorker::Work() {
  // Below the frames: a step never takes a core from a forward pass the scheduler could run.
  (void)setpriority(PRIO_PROCESS, static_cast<id_t>(syscall(SYS_gettid)), options_.nice);
  SetTorchThreadsOfThisThread(std::max(1, options_.threads));
  const double share = std::clamp(options_.cpu_share, 0.01, 1.0);
  for (;;) {
    std::shared_ptr<Session> session;
    {
      absl::MutexLock lock(&mutex_);
      while (!stopping_ && queue_.empty()) wake_.Wait(&mutex_);
      if (stopping_) return;
      session = queue_.front().lock();
      queue_.pop_front();
    }
    if (session == nullptr || session->adapter() == nullptr) continue;  // closed meanwhile
    const auto start = std::chrono::steady_clock::now();
    const absl::Status status = session->adapter()->RunStep();
    const auto busy = std::chrono::steady_clock::now() - start;
    busy_us_ += std::chrono::duration_cast<std::chrono::microseconds>(busy).count();
    if (options_.on_step) options_.on_step(status.ok());
    if (status.ok()) {
      ++steps_;
    } else {
      ++failures_;
      std::cerr << "session " << ShortId(session->id()) << ": adaptation step failed: " << status << "\n";
    }
    session.reset();
    if (share < 1.0) {
      // Rest in proportion, waking early only to stop.
      const absl::Time until = absl::Now() + absl::FromChrono(busy) * (1.0 / share - 1.0);
      absl::MutexLock lock(&mutex_);
      while (!stopping_ && absl::Now() < until) wake_.WaitWithDeadline(&mutex_, until);
      if (stopping_) return;
    }
  }
}

}  // namespace depth
