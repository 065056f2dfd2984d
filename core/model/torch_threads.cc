#include "core/model/torch_threads.h"

#include <ATen/Parallel.h>
#include <omp.h>

#include <algorithm>

#include "core/util/threads.h"

namespace depth {

int ConfigureTorchThreads(int n) {
  if (n <= 0) n = UsableCpus();
  at::set_num_threads(n);
  return at::get_num_threads();
}

void RunTorchSeriallyOnThisThread() {
  // LibTorch sets the thread's OpenMP thread count from the process's at its first kernel on each
  // thread; do that first, so that it cannot undo the count of one set after it.
  at::internal::lazy_init_num_threads();
  omp_set_num_threads(1);
}

void SetTorchThreadsOfThisThread(int n) {
  at::internal::lazy_init_num_threads();
  omp_set_num_threads(std::max(1, n));
}

void ParallelForOnTorchThreads(int n, const std::function<void(int begin, int end)>& body) {
  at::parallel_for(0, n, 1, [&](int64_t begin, int64_t end) { body(static_cast<int>(begin), static_cast<int>(end)); });
}

}  // namespace depth
