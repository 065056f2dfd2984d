// Thread counts sized from the CPUs the process may use, not from the machine's core count.
#include "core/util/threads.h"
#include "core/model/torch_threads.h"

#include "absl/synchronization/mutex.h"
#include "core/util/thread_count_chooser.h"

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

// The chooser with a made-up count of other processes' runnable tasks, sampled by the test: all
// threads on an idle machine, one once neighbours keep the CPUs busy (within a few samples, not at
// one sample's blip), all again after they leave.
TEST(ThreadCountChooser, LeavesTheCpusThatNeighboursUse) {
  int others = 0;
  ThreadCountChooser chooser(/*cpus=*/2, /*max_threads=*/2, [&] { return others; }, absl::ZeroDuration());
  auto sample = [&](int n) {
    others = n;
    chooser.Sample();
    return chooser.Next();
  };
  for (int i = 0; i < 5; ++i) EXPECT_EQ(sample(0), 2) << "an idle machine";
  EXPECT_EQ(sample(2), 2) << "one sample is not yet a neighbour";
  EXPECT_EQ(sample(0), 2);
  int samples = 0;
  while (sample(2) == 2 && samples < 20) ++samples;
  EXPECT_LE(samples, 3) << "two busy neighbours take the team down to one thread within a few samples";
  for (int i = 0; i < 10; ++i) EXPECT_EQ(sample(1), 1) << "one busy neighbour leaves one CPU";
  samples = 0;
  while (sample(0) == 1 && samples < 20) ++samples;
  EXPECT_LE(samples, 6) << "the team grows back once they leave";
  EXPECT_EQ(chooser.Next(), 2);
}

TEST(ThreadCountChooser, KeepsItsCountWhenTheSamplerFailsAndSamplesOnItsOwnThread) {
  int others = 5;
  ThreadCountChooser chooser(
      8, 8, [&] { return others; }, absl::ZeroDuration());
  for (int i = 0; i < 40; ++i) chooser.Sample();
  EXPECT_EQ(chooser.Next(), 3) << "8 CPUs less 5 busy neighbours";
  others = -1;  // /proc unreadable: the last estimate stands
  for (int i = 0; i < 40; ++i) chooser.Sample();
  EXPECT_EQ(chooser.Next(), 3);
  EXPECT_EQ(ThreadCountChooser(2, 1, [] { return 0; }).Next(), 1) << "one thread: nothing to choose";

  absl::Mutex m;
  int asked = 0;
  {
    ThreadCountChooser sampled(
        2, 2,
        [&] {
          absl::MutexLock l(&m);
          ++asked;
          return 0;
        },
        absl::Milliseconds(1));
    absl::MutexLock l(&m);
    m.Await(absl::Condition(
        +[](int* n) { return *n >= 3; }, &asked));
  }
  absl::MutexLock l(&m);
  EXPECT_GE(asked, 3) << "its own thread samples, and stops with the chooser";
}

// The real sampler on this machine: a count, not an error (its value depends on what else runs).
TEST(ThreadCountChooser, RunnableTasksOfOtherProcessesReadsProc) { EXPECT_GE(RunnableTasksOfOtherProcesses(), 0); }

}  // namespace
}  // namespace depth
