// Checks tests/sanitizer/tsan_absl_sync.cc itself (scripts/sanitize.sh thread runs it first): two
// threads increment a counter. Both under one absl::Mutex: TSan must stay silent (without the shim
// it reports a race here: it cannot see Debian's abseil lock). With "racy", one thread skips the
// lock: TSan must report the race, so the shim does not hide real ones.
#include <cstdio>
#include <cstring>
#include <thread>

#include "absl/synchronization/mutex.h"

namespace {
absl::Mutex mu;
int counter = 0;
}  // namespace

int main(int argc, char** argv) {
  const bool racy = argc > 1 && std::strcmp(argv[1], "racy") == 0;
  auto work = [](bool lock) {
    for (int i = 0; i < 1000; ++i) {
      if (lock) {
        absl::MutexLock l(&mu);
        ++counter;
      } else {
        ++counter;
      }
    }
  };
  std::thread a(work, true), b(work, !racy);
  a.join();
  b.join();
  std::printf("counter %d\n", counter);
  return 0;
}
