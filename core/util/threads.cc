#include "core/util/threads.h"

#include <sched.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <sstream>
#include <thread>

#include "absl/strings/str_cat.h"

namespace depth {

double CpuQuotaOfCgroupFolder(const std::string& dir) {
  std::ifstream v2(dir + "/cpu.max");
  std::string quota;
  double period = 0;
  if (v2 >> quota >> period) return quota == "max" || period <= 0 ? 0 : std::atof(quota.c_str()) / period;
  std::ifstream q(dir + "/cpu.cfs_quota_us"), p(dir + "/cpu.cfs_period_us");
  double quota_us = 0, period_us = 0;
  if (q >> quota_us && p >> period_us && quota_us > 0 && period_us > 0) return quota_us / period_us;
  return 0;
}

namespace {

// The smallest quota on the way from this process's cgroup up to the hierarchy's root.
double CgroupQuotaOfThisProcess() {
  std::ifstream cgroups("/proc/self/cgroup");
  std::string line;
  double smallest = 0;
  while (std::getline(cgroups, line)) {
    // "0::/path" (v2) or "N:cpu,cpuacct:/path" (v1).
    const size_t first = line.find(':'), second = line.find(':', first + 1);
    if (first == std::string::npos || second == std::string::npos) continue;
    const std::string controllers = line.substr(first + 1, second - first - 1);
    std::string path = line.substr(second + 1);
    std::string root;
    if (controllers.empty()) {
      root = "/sys/fs/cgroup";
    } else if (controllers.find("cpu") != std::string::npos && controllers.find("cpuset") == std::string::npos) {
      root = "/sys/fs/cgroup/" + controllers;
    } else {
      continue;
    }
    while (true) {
      const double quota = CpuQuotaOfCgroupFolder(root + path);
      if (quota > 0 && (smallest == 0 || quota < smallest)) smallest = quota;
      if (path.empty() || path == "/") break;
      path = path.substr(0, path.rfind('/'));
    }
  }
  return smallest;
}

}  // namespace

int UsableCpus() {
  int cpus = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  cpu_set_t set;
  CPU_ZERO(&set);
  if (sched_getaffinity(0, sizeof(set), &set) == 0) cpus = std::max(1, CPU_COUNT(&set));
  if (const double quota = CgroupQuotaOfThisProcess(); quota > 0) {
    cpus = std::min(cpus, std::max(1, static_cast<int>(quota)));
  }
  return cpus;
}

absl::Status CheckOmpWaitPolicy(const std::string& policy) {
  if (policy == "passive" || policy == "active" || policy == "inherit") return absl::OkStatus();
  return absl::InvalidArgumentError(
      absl::StrCat("omp_wait_policy must be passive, active or inherit, not '", policy, "'"));
}

absl::Status ReexecWithOmpWaitPolicy(const std::string& policy, char** argv) {
  if (absl::Status s = CheckOmpWaitPolicy(policy); !s.ok()) return s;
  if (policy == "inherit") return absl::OkStatus();
  if (std::getenv("OMP_WAIT_POLICY") != nullptr) return absl::OkStatus();
  ::setenv("OMP_WAIT_POLICY", policy == "passive" ? "PASSIVE" : "ACTIVE", 1);
  ::execv("/proc/self/exe", argv);
  return absl::InternalError(absl::StrCat("could not start again with OMP_WAIT_POLICY set: ", std::strerror(errno)));
}

}  // namespace depth
