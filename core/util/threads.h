// LibTorch's intra-op thread pool defaults to one thread on this platform: every binary and test
// sets it explicitly.
#pragma once

namespace depth {

// Sets LibTorch's intra-op threads. n <= 0 means "all hardware threads". Returns the count in force.
int ConfigureTorchThreads(int n);

}  // namespace depth
