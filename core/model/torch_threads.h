// LibTorch's intra-op threads: its pool defaults to one thread on this platform, so every binary
// and test sets it explicitly, and the threads that are not the forward pass's run serially.
#pragma once

#include <functional>

namespace depth {

// Sets LibTorch's intra-op threads. n <= 0 means UsableCpus(). Returns the count in force.
int ConfigureTorchThreads(int n);

// LibTorch kernels called from this thread from now on run serially (one thread), whatever the
// process's count. For every thread that touches tensors but is not the one running forward passes
// or training steps (request workers, model loading, data loaders). libgomp keeps a thread pool for
// each thread that ever ran a parallel kernel; once its pools hold more threads than the machine has
// CPUs, it stops spinning between parallel regions, and every region of a forward pass then wakes
// its worker through the kernel: on a machine with few cores one more pool in the process makes the
// shipped model's step markedly slower, with thousands of context switches where there were a
// handful (docs/PERFORMANCE.md).
void RunTorchSeriallyOnThisThread();

// LibTorch kernels called from this thread from now on run on n threads (this thread's OpenMP
// team; the process's count and other threads' stay as they are).
void SetTorchThreadsOfThisThread(int n);

// Runs body(begin, end) over disjoint chunks covering [0, n) on this thread's LibTorch intra-op threads
// (its OpenMP pool; serially where it has one thread, or inside a parallel region), returning when all
// are done: for work of our own between forward passes, on the threads that would spin idle then.
void ParallelForOnTorchThreads(int n, const std::function<void(int begin, int end)>& body);

}  // namespace depth
