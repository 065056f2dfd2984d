// LibTorch's intra-op thread pool defaults to one thread on this platform: every binary and test
// sets it explicitly.
#pragma once

#include <functional>
#include <string>

#include "absl/status/status.h"

namespace depth {

// The CPUs this process may run on: its affinity mask, capped by a cgroup CPU quota (a container's
// `--cpus`, a Kubernetes CPU limit; rounded down, at least 1). Not the machine's core count: a
// thread count above this only makes threads wait for each other's time slices.
int UsableCpus();

// The CPU quota one cgroup folder sets, in CPUs (cgroup v2 cpu.max "QUOTA PERIOD", or v1's
// cpu.cfs_quota_us / cpu.cfs_period_us), or 0 when it sets none.
double CpuQuotaOfCgroupFolder(const std::string& dir);

// Sets LibTorch's intra-op threads. n <= 0 means UsableCpus(). Returns the count in force.
int ConfigureTorchThreads(int n);

// libgomp reads OMP_WAIT_POLICY once, when the process loads it, so a policy chosen by
// configuration takes effect by starting the program again with the variable set: for "passive"
// or "active", unless the environment already sets OMP_WAIT_POLICY (which wins), this sets it and
// re-executes /proc/self/exe with argv, and returns only if that fails. "inherit" changes nothing.
absl::Status ReexecWithOmpWaitPolicy(const std::string& policy, char** argv);
// OK for the policies ReexecWithOmpWaitPolicy knows (passive, active, inherit).
absl::Status CheckOmpWaitPolicy(const std::string& policy);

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
