// ThreadSanitizer builds only (scripts/sanitize.sh thread): happens-before edges for abseil's Mutex
// and CondVar. Debian's libabsl is not built with TSan, so its lock and unlock are atomics TSan
// never sees, and every ABSL_GUARDED_BY member would be reported as a race. These definitions take
// the place of the shared library's (the executable's symbols win), call the real functions
// (dlsym RTLD_NEXT) and tell TSan that an unlock happens before the next lock of the same mutex.
// Lock-order (deadlock) checking is not modelled; data races are.
#include <dlfcn.h>
#include <sanitizer/tsan_interface.h>

#include <cstdio>
#include <cstdlib>
#include <string>

#include "absl/synchronization/mutex.h"

#define DEPTH_STR2(x) #x
#define DEPTH_STR(x) DEPTH_STR2(x)
// absl's inline namespace (Debian: "debian3") spelled as the Itanium ABI mangles it.
#define DEPTH_NS DEPTH_STR(ABSL_OPTION_INLINE_NAMESPACE_NAME)

namespace {

template <typename Fn>
Fn Real(const char* mangled) {
  void* f = dlsym(RTLD_NEXT, mangled);
  if (f == nullptr) {
    std::fprintf(stderr, "tsan_absl_sync: %s not found in libabsl\n", mangled);
    std::abort();
  }
  return reinterpret_cast<Fn>(f);
}

std::string Mangle(const char* cls, const char* rest) {
  const std::string ns = DEPTH_NS;
  return "_ZN4absl" + std::to_string(ns.size()) + ns + cls + rest;
}

}  // namespace

namespace absl {
ABSL_NAMESPACE_BEGIN

void Mutex::Lock() {
  static auto real = Real<void (*)(Mutex*)>(Mangle("5Mutex", "4LockEv").c_str());
  real(this);
  __tsan_acquire(this);
}

void Mutex::Unlock() {
  static auto real = Real<void (*)(Mutex*)>(Mangle("5Mutex", "6UnlockEv").c_str());
  __tsan_release(this);
  real(this);
}

void CondVar::Wait(Mutex* mu) {
  static auto real = Real<void (*)(CondVar*, Mutex*)>(Mangle("7CondVar", "4WaitEPNS0_5MutexE").c_str());
  __tsan_release(mu);
  real(this, mu);
  __tsan_acquire(mu);
}

bool CondVar::WaitWithDeadline(Mutex* mu, absl::Time deadline) {
  static auto real = Real<bool (*)(CondVar*, Mutex*, absl::Time)>(
      Mangle("7CondVar", "16WaitWithDeadlineEPNS0_5MutexENS0_4TimeE").c_str());
  __tsan_release(mu);
  const bool timed_out = real(this, mu, deadline);
  __tsan_acquire(mu);
  return timed_out;
}

ABSL_NAMESPACE_END
}  // namespace absl
