#include "core/util/thread_count_chooser.h"

#include <dirent.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <string>

namespace depth {
namespace {
// Weight of a new sample: a neighbour that keeps running shows within a few samples (a tenth of a
// second), one that runs for an instant barely moves the count.
constexpr double kSmoothing = 0.2;

// Threads of this process in state R (running or runnable).
int RunnableTasksOfThisProcess() {
  DIR* tasks = ::opendir("/proc/self/task");
  if (tasks == nullptr) return -1;
  int runnable = 0;
  char path[64], buffer[512];
  while (const dirent* entry = ::readdir(tasks)) {
    if (entry->d_name[0] == '.') continue;
    std::snprintf(path, sizeof(path), "/proc/self/task/%s/stat", entry->d_name);
    FILE* f = std::fopen(path, "r");
    if (f == nullptr) continue;  // the thread ended
    const size_t n = std::fread(buffer, 1, sizeof(buffer) - 1, f);
    std::fclose(f);
    buffer[n] = '\0';
    // "tid (name) S ...": the state follows the last ')' (a name may hold parentheses).
    const char* close = std::strrchr(buffer, ')');
    if (close != nullptr && close[1] == ' ' && close[2] == 'R') ++runnable;
  }
  ::closedir(tasks);
  return runnable;
}
}  // namespace

int RunnableTasksOfOtherProcesses() {
  // "0.52 0.58 0.59 3/412 12345": the fourth field is runnable / all tasks of the machine.
  std::ifstream loadavg("/proc/loadavg");
  std::string a, b, c, running_total;
  if (!(loadavg >> a >> b >> c >> running_total)) return -1;
  const int all = std::atoi(running_total.c_str());
  const int ours = RunnableTasksOfThisProcess();
  if (ours < 0) return -1;
  return std::max(0, all - ours);
}

ThreadCountChooser::ThreadCountChooser(int cpus, int max_threads, std::function<int()> others,
                                       absl::Duration sample_period)
    : cpus_(std::max(1, cpus)), max_threads_(std::max(1, max_threads)), others_(std::move(others)) {
  if (max_threads_ == 1 || sample_period <= absl::ZeroDuration()) return;
  sampler_ = std::thread([this, sample_period] {
    for (;;) {
      {
        absl::MutexLock lock(&mutex_);
        if (mutex_.AwaitWithTimeout(absl::Condition(&stopping_), sample_period)) return;
      }
      Sample();  // outside the lock: reading /proc takes a while, and Next() must not wait for it
    }
  });
}

ThreadCountChooser::~ThreadCountChooser() {
  {
    absl::MutexLock lock(&mutex_);
    stopping_ = true;
  }
  if (sampler_.joinable()) sampler_.join();
}

void ThreadCountChooser::Sample() {
  const int others = others_();
  if (others < 0) return;  // /proc unreadable: the last estimate stands
  absl::MutexLock lock(&mutex_);
  others_smoothed_ = (1 - kSmoothing) * others_smoothed_ + kSmoothing * others;
}

int ThreadCountChooser::Next() const {
  if (max_threads_ == 1) return 1;
  absl::MutexLock lock(&mutex_);
  const int free_cpus = static_cast<int>(std::lround(cpus_ - others_smoothed_));
  return std::clamp(free_cpus, 1, max_threads_);
}

}  // namespace depth
