// One log line per interval for an error that can repeat every frame of every session (a session
// store that is down): the line that passes says how many were suppressed since the last one.
#pragma once

#include <cstdint>
#include <optional>

#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"

namespace depth {

class LogLimiter {
 public:
  explicit LogLimiter(absl::Duration every) : every_(every) {}
  // The count of lines suppressed since the last one that passed, when this one may be logged now;
  // nullopt when it is to be suppressed.
  std::optional<int64_t> Admit(absl::Time now) {
    absl::MutexLock lock(&mu_);
    if (now - last_ < every_) {
      ++suppressed_;
      return std::nullopt;
    }
    last_ = now;
    const int64_t n = suppressed_;
    suppressed_ = 0;
    return n;
  }

 private:
  const absl::Duration every_;
  absl::Mutex mu_;
  absl::Time last_ ABSL_GUARDED_BY(mu_) = absl::InfinitePast();
  int64_t suppressed_ ABSL_GUARDED_BY(mu_) = 0;
};

}  // namespace depth
