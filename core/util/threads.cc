#include "core/util/threads.h"

#include <ATen/Parallel.h>

#include <thread>

namespace depth {

int ConfigureTorchThreads(int n) {
  if (n <= 0) n = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  at::set_num_threads(n);
  return at::get_num_threads();
}

}  // namespace depth
