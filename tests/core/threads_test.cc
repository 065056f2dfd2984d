// Thread counts sized from the CPUs the process may use, not from the machine's core count.
#include "core/util/threads.h"

#include <gtest/gtest.h>
#include <sched.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <string>
#include <thread>

namespace depth {
namespace {
namespace fs = std::filesystem;

class CgroupFolder : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() / ("threads_test_" + std::to_string(::getpid()));
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }
  void Write(const std::string& name, const std::string& text) { std::ofstream(dir_ / name) << text; }
  fs::path dir_;
};

TEST_F(CgroupFolder, Version2QuotaIsQuotaOverPeriod) {
  Write("cpu.max", "150000 100000\n");
  EXPECT_DOUBLE_EQ(CpuQuotaOfCgroupFolder(dir_.string()), 1.5);
}

TEST_F(CgroupFolder, Version2WithoutALimitSetsNone) {
  Write("cpu.max", "max 100000\n");
  EXPECT_EQ(CpuQuotaOfCgroupFolder(dir_.string()), 0);
}

TEST_F(CgroupFolder, Version1QuotaAndNoQuota) {
  Write("cpu.cfs_quota_us", "50000\n");
  Write("cpu.cfs_period_us", "100000\n");
  EXPECT_DOUBLE_EQ(CpuQuotaOfCgroupFolder(dir_.string()), 0.5);
  Write("cpu.cfs_quota_us", "-1\n");
  EXPECT_EQ(CpuQuotaOfCgroupFolder(dir_.string()), 0);
}

TEST_F(CgroupFolder, AFolderWithoutControllerFilesSetsNone) { EXPECT_EQ(CpuQuotaOfCgroupFolder(dir_.string()), 0); }

// The affinity mask bounds the count: a thread pinned to one CPU may use one.
TEST(UsableCpus, FollowTheAffinityMask) {
  const int all = UsableCpus();
  EXPECT_GE(all, 1);
  EXPECT_LE(all, static_cast<int>(std::thread::hardware_concurrency()));
  cpu_set_t saved;
  ASSERT_EQ(sched_getaffinity(0, sizeof(saved), &saved), 0);
  int first = 0;
  while (!CPU_ISSET(first, &saved)) ++first;
  cpu_set_t one;
  CPU_ZERO(&one);
  CPU_SET(first, &one);
  ASSERT_EQ(sched_setaffinity(0, sizeof(one), &one), 0);
  EXPECT_EQ(UsableCpus(), 1);
  EXPECT_EQ(ConfigureTorchThreads(0), 1) << "0 threads means the usable CPUs";
  ASSERT_EQ(sched_setaffinity(0, sizeof(saved), &saved), 0);
  EXPECT_EQ(UsableCpus(), all);
}

TEST(OmpWaitPolicy, UnknownPoliciesAreRefusedAndInheritChangesNothing) {
  char* argv[] = {nullptr};
  EXPECT_EQ(ReexecWithOmpWaitPolicy("sleepy", argv).code(), absl::StatusCode::kInvalidArgument);
  EXPECT_TRUE(ReexecWithOmpWaitPolicy("inherit", argv).ok());
}

}  // namespace
}  // namespace depth
