#include "core/serving/work_pool.h"

#include <algorithm>
#include <exception>
#include <iostream>
#include <utility>

#include "core/model/torch_threads.h"
#include "core/util/threads.h"

namespace depth {

WorkPool::WorkPool(int threads, std::string name) : name_(std::move(name)) {
  for (int i = 0; i < std::max(1, threads); ++i) threads_.emplace_back([this] { Work(); });
}

WorkPool::~WorkPool() {
  {
    absl::MutexLock lock(&mutex_);
    stopping_ = true;
    wake_.SignalAll();
  }
  for (std::thread& t : threads_) t.join();
}

void WorkPool::Post(std::function<void()> task) {
  absl::MutexLock lock(&mutex_);
  tasks_.push_back(std::move(task));
  wake_.Signal();
}

void WorkPool::Work() {
  RunTorchSeriallyOnThisThread();  // frames' tensors; the batcher's threads run the forward passes
  for (;;) {
    std::function<void()> task;
    {
      absl::MutexLock lock(&mutex_);
      while (!stopping_ && tasks_.empty()) wake_.Wait(&mutex_);
      if (tasks_.empty()) return;
      task = std::move(tasks_.front());
      tasks_.pop_front();
    }
    // Tasks turn their own errors into statuses; this only keeps an escaped exception from
    // terminating the process (and every session with it).
    try {
      task();
    } catch (const std::exception& e) {
      std::cerr << name_ << ": a worker task threw: " << e.what() << "\n";
    } catch (...) {
      std::cerr << name_ << ": a worker task threw a non-standard exception\n";
    }
  }
}

}  // namespace depth
