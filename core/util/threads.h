// The CPUs a process may use and the OpenMP wait policy it runs with (no LibTorch here: its thread
// settings are core/model/torch_threads.h).
#pragma once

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

// libgomp reads OMP_WAIT_POLICY once, when the process loads it, so a policy chosen by
// configuration takes effect by starting the program again with the variable set: for "passive"
// or "active", unless the environment already sets OMP_WAIT_POLICY (which wins), this sets it and
// re-executes /proc/self/exe with argv, and returns only if that fails. "inherit" changes nothing.
absl::Status ReexecWithOmpWaitPolicy(const std::string& policy, char** argv);
// OK for the policies ReexecWithOmpWaitPolicy knows (passive, active, inherit).
absl::Status CheckOmpWaitPolicy(const std::string& policy);

}  // namespace depth
