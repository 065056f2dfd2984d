// Data-parallel training: the process group's collectives, the sharded plan, and
// depth_trainer run as 2 ranks against 1 process on the same samples, resumed, and with a rank that
// is missing or dies. Loopback only; every wait is bounded.
#include <arpa/inet.h>
#include <fcntl.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <signal.h>
#include <spawn.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <torch/torch.h>
#include <unistd.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <thread>

#include "core/model/checkpoint.h"
#include "core/train/batch_loader.h"
#include "core/train/distributed.h"

extern char** environ;

namespace depth {
namespace {
namespace fs = std::filesystem;
using std::chrono::steady_clock;

fs::path Scratch(const std::string& name) {
  const fs::path p = fs::temp_directory_path() / ("distributed_test_" + std::to_string(::getpid()) + "_" + name);
  fs::remove_all(p);
  fs::create_directories(p);
  return p;
}

int FreePort() {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  addr.sin_port = 0;
  socklen_t len = sizeof(addr);
  EXPECT_EQ(::bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)), 0);
  EXPECT_EQ(::getsockname(fd, reinterpret_cast<sockaddr*>(&addr), &len), 0);
  ::close(fd);
  return ntohs(addr.sin_port);
}

std::string ReadFile(const fs::path& p) {
  std::ifstream in(p);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

// depth_trainer with `args`, extra environment variables and its output in `log`.
pid_t SpawnTrainer(const std::vector<std::string>& args, const std::vector<std::string>& env, const fs::path& log) {
  std::vector<std::string> argv_s{DEPTH_TRAINER_BINARY};
  argv_s.insert(argv_s.end(), args.begin(), args.end());
  std::vector<char*> argv;
  for (std::string& a : argv_s) argv.push_back(a.data());
  argv.push_back(nullptr);
  std::vector<std::string> env_s;
  for (char** e = environ; *e != nullptr; ++e) env_s.emplace_back(*e);
  env_s.insert(env_s.end(), env.begin(), env.end());
  std::vector<char*> envp;
  for (std::string& e : env_s) envp.push_back(e.data());
  envp.push_back(nullptr);
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_addopen(&actions, 1, log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  posix_spawn_file_actions_adddup2(&actions, 1, 2);
  pid_t pid = -1;
  EXPECT_EQ(posix_spawn(&pid, argv[0], &actions, nullptr, argv.data(), envp.data()), 0);
  posix_spawn_file_actions_destroy(&actions);
  return pid;
}

// Exit status, or -1 (and the process killed) if it runs past `limit`.
int WaitExit(pid_t pid, std::chrono::seconds limit, double* seconds = nullptr) {
  const auto start = steady_clock::now();
  for (;;) {
    int status = 0;
    if (::waitpid(pid, &status, WNOHANG) == pid) {
      if (seconds) *seconds = std::chrono::duration<double>(steady_clock::now() - start).count();
      return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
    }
    if (steady_clock::now() - start > limit) {
      ::kill(pid, SIGKILL);
      ::waitpid(pid, &status, 0);
      return -1;
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
}

// A self-supervised recurrent model small enough for seconds per run: stage 1 then stage 2 (carried
// state across steps), the pose network and BatchNorm everywhere.
fs::path WriteConfig(const fs::path& dir, int batch_size, int micro_batch_size, int stage1_epochs = 1) {
  const fs::path path = dir / ("config_b" + std::to_string(batch_size) + ".textproto");
  std::ofstream(path) << "model { input_height: 64 input_width: 96 lstm_hidden_channels: 16 setting: SELF_SUPERVISED "
                         "variant: RECURRENT }\n"
                         "train { synthetic { sequences: 2 frames: 12 seed: 40 } }\n"
                      << "batch_size: " << batch_size << "\nmicro_batch_size: " << micro_batch_size
                      << "\nstage1_epochs: " << stage1_epochs
                      << "\nstage2_epochs: 1\nsubsequence_length: 3\nmax_steps_per_epoch: 2\n"
                         "learning_rate: 0.0005\nworkers: 1\nthreads: 1\n"
                         "checkpoint_every: 1000\n";  // only final.ckpt, or last.ckpt on a stop
  return path;
}

std::vector<std::string> RankEnv(int rank, int world, int port) {
  return {"RANK=" + std::to_string(rank), "WORLD_SIZE=" + std::to_string(world), "LOCAL_RANK=" + std::to_string(rank),
          "MASTER_ADDR=127.0.0.1", "MASTER_PORT=" + std::to_string(port)};
}

// Runs `world` ranks of depth_trainer (world 1: a plain process) and returns their exit codes.
std::vector<int> RunRanks(int world, const std::vector<std::string>& args, const fs::path& dir,
                          const std::string& tag) {
  const int port = FreePort();
  std::vector<pid_t> pids;
  for (int r = 0; r < world; ++r) {
    pids.push_back(SpawnTrainer(args, world > 1 ? RankEnv(r, world, port) : std::vector<std::string>{},
                                dir / (tag + "_rank" + std::to_string(r) + ".log")));
  }
  std::vector<int> codes;
  for (pid_t pid : pids) codes.push_back(WaitExit(pid, std::chrono::seconds(240)));
  return codes;
}

// Largest absolute difference between the trained parameters (depth and pose networks) of two checkpoints.
double MaxParameterDifference(const fs::path& a, const fs::path& b, double* scale) {
  auto ca = LoadCheckpoint(a.string());
  auto cb = LoadCheckpoint(b.string());
  EXPECT_TRUE(ca.ok()) << ca.status();
  EXPECT_TRUE(cb.ok()) << cb.status();
  if (!ca.ok() || !cb.ok()) return 1e9;
  std::vector<torch::Tensor> pa = ca->net->parameters(), pb = cb->net->parameters();
  for (const auto& p : ca->pose->parameters()) pa.push_back(p);
  for (const auto& p : cb->pose->parameters()) pb.push_back(p);
  EXPECT_EQ(pa.size(), pb.size());
  double worst = 0, largest = 0;
  for (size_t i = 0; i < std::min(pa.size(), pb.size()); ++i) {
    worst = std::max(worst, (pa[i] - pb[i]).abs().max().item<double>());
    largest = std::max(largest, pa[i].abs().max().item<double>());
  }
  if (scale) *scale = largest;
  return worst;
}

TEST(ShardBatches, EveryRankGetsItsSliceAndTogetherTheyCoverTheGlobalPlan) {
  LoaderOptions lo;
  lo.seed = 3;
  const std::vector<BatchSpec> global = Stage1Batches({20, 15}, 6, lo, 0);
  ASSERT_FALSE(global.empty());
  const std::vector<BatchSpec> r0 = ShardBatches(global, 0, 3), r1 = ShardBatches(global, 1, 3),
                               r2 = ShardBatches(global, 2, 3);
  ASSERT_EQ(r0.size(), global.size());
  for (size_t i = 0; i < global.size(); ++i) {
    std::vector<const BatchItem*> joined;
    for (const auto* shard : {&r0, &r1, &r2}) {
      ASSERT_EQ((*shard)[i].items.size(), 2u);
      for (const BatchItem& item : (*shard)[i].items) joined.push_back(&item);
    }
    for (size_t j = 0; j < global[i].items.size(); ++j) {
      EXPECT_EQ(joined[j]->ref.sequence, global[i].items[j].ref.sequence);
      EXPECT_EQ(joined[j]->ref.frame, global[i].items[j].ref.frame);
      EXPECT_EQ(joined[j]->sparse_seed, global[i].items[j].sparse_seed);
    }
  }
}

TEST(DistributedOptions, EnvironmentIsReadAndCheckedNamingTheVariable) {
  ::setenv("RANK", "1", 1);
  ::setenv("WORLD_SIZE", "3", 1);
  ::setenv("MASTER_ADDR", "10.0.0.7", 1);
  ::setenv("MASTER_PORT", "29999", 1);
  auto o = DistributedOptionsFromEnv();
  ASSERT_TRUE(o.ok()) << o.status();
  EXPECT_EQ(o->rank, 1);
  EXPECT_EQ(o->world_size, 3);
  EXPECT_EQ(o->master_addr, "10.0.0.7");
  EXPECT_EQ(o->master_port, 29999);
  ::setenv("RANK", "3", 1);
  EXPECT_NE(DistributedOptionsFromEnv().status().message().find("RANK 3"), std::string::npos);
  ::setenv("RANK", "one", 1);
  EXPECT_NE(DistributedOptionsFromEnv().status().message().find("RANK=one"), std::string::npos);
  ::setenv("RANK", "0", 1);
  ::setenv("MASTER_PORT", "70000", 1);
  EXPECT_NE(DistributedOptionsFromEnv().status().message().find("MASTER_PORT"), std::string::npos);
  for (const char* v : {"RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"}) ::unsetenv(v);
  auto single = DistributedOptionsFromEnv();
  ASSERT_TRUE(single.ok());
  EXPECT_EQ(single->world_size, 1);
}

// Two ranks as two threads of this process (Gloo does not mind): the collectives' arithmetic.
TEST(DistributedGroup, BucketedMeanBroadcastAndGatherAcrossTwoRanks) {
  const int port = FreePort();
  std::vector<torch::Tensor> results[2];
  torch::Tensor gathered[2];
  absl::Status status[2];
  int64_t calls[2] = {0, 0};
  auto rank_main = [&](int rank) {
    DistributedOptions o;
    o.rank = rank;
    o.world_size = 2;
    o.master_port = port;
    o.timeout = std::chrono::seconds(30);
    o.bucket_bytes = 64;  // 16 floats: several buckets, one tensor larger than a bucket
    auto g = DistributedGroup::Connect(o);
    if (!g.ok()) {
      status[rank] = g.status();
      return;
    }
    std::vector<torch::Tensor> t{torch::full({3}, 1.0f + rank), torch::full({40}, 10.0f * rank),
                                 torch::full({2, 2}, -2.0f * rank), torch::full({5}, 4.0 + rank, torch::kFloat64)};
    status[rank] = (*g)->AllReduceMean(t);
    std::vector<torch::Tensor> b{torch::full({7}, 5.0f + rank)};
    if (status[rank].ok()) status[rank] = (*g)->Broadcast(b);
    t.push_back(b[0]);
    results[rank] = t;
    auto all = (*g)->AllGather(torch::full({1, 2}, static_cast<float>(rank)));
    if (status[rank].ok() && !all.ok()) status[rank] = all.status();
    if (all.ok()) gathered[rank] = *all;
    calls[rank] = (*g)->stats().calls;
  };
  std::thread r1(rank_main, 1);
  rank_main(0);
  r1.join();
  for (int r = 0; r < 2; ++r) {
    ASSERT_TRUE(status[r].ok()) << status[r];
    EXPECT_TRUE(results[r][0].allclose(torch::full({3}, 1.5f)));
    EXPECT_TRUE(results[r][1].allclose(torch::full({40}, 5.0f)));
    EXPECT_TRUE(results[r][2].allclose(torch::full({2, 2}, -1.0f)));
    EXPECT_TRUE(results[r][3].allclose(torch::full({5}, 4.5, torch::kFloat64)));
    EXPECT_TRUE(results[r][4].allclose(torch::full({7}, 5.0f))) << "broadcast is rank 0's value";
    EXPECT_TRUE(gathered[r].equal(torch::tensor({{0.0f, 0.0f}, {1.0f, 1.0f}})));
    // Buckets of 64 B: {3} (adding the 40 would overflow it), {40} alone (larger than a bucket), {2x2},
    // {5 doubles} (another dtype); then the broadcast and the gather: 6 calls.
    EXPECT_EQ(calls[r], 6);
  }
}

TEST(DistributedGroup, SingleProcessIsANoOp) {
  auto g = DistributedGroup::Single();
  torch::Tensor t = torch::full({4}, 3.0f);
  ASSERT_TRUE(g->AllReduceMean({t}).ok());
  EXPECT_TRUE(t.equal(torch::full({4}, 3.0f)));
  EXPECT_EQ(g->stats().calls, 0);
}

// depth_trainer runs. Stage 1: 2 steps; stage 2: one sub-sequence group of 3 steps (4 lanes).
class DistributedTrainer : public ::testing::Test {
 protected:
  // 2 ranks of batch 2, run once for the suite: the reference of the equivalence and resume tests.
  static void SetUpTestSuite() {
    dir_ = new fs::path(Scratch("suite"));
    two_codes_ = RunRanks(2, {"--config=" + WriteConfig(*dir_, 2, 0).string(), "--out_dir=" + (*dir_ / "two").string()},
                          *dir_, "two");
  }
  static void TearDownTestSuite() {
    fs::remove_all(*dir_);
    delete dir_;
  }
  void SetUp() override {
    ASSERT_EQ(two_codes_, std::vector<int>({0, 0}))
        << ReadFile(*dir_ / "two_rank0.log") << ReadFile(*dir_ / "two_rank1.log");
  }
  static fs::path* dir_;
  static std::vector<int> two_codes_;
};
fs::path* DistributedTrainer::dir_ = nullptr;
std::vector<int> DistributedTrainer::two_codes_;

// Data-parallel training's acceptance test: 2 ranks of batch 2 = 1 process of batch 4 on the same
// samples. BatchNorm normalises over each rank's batch (as in PyTorch DDP without SyncBatchNorm), so the
// single process runs its batch of 4 as micro-batches of 2: the same samples, statistics and averaged
// gradient.
TEST_F(DistributedTrainer, TwoRanksMatchOneProcessWithTheDoubleBatch) {
  const fs::path& dir = *dir_;
  ASSERT_EQ(
      RunRanks(1, {"--config=" + WriteConfig(dir, 4, 2).string(), "--out_dir=" + (dir / "one").string()}, dir, "one"),
      std::vector<int>({0}))
      << ReadFile(dir / "one_rank0.log");
  double scale = 0;
  const double diff = MaxParameterDifference(dir / "one" / "final.ckpt", dir / "two" / "final.ckpt", &scale);
  std::printf("5 steps (2 stage 1, 3 stage 2): max |w_1proc - w_2ranks| = %.3g (largest weight %.3g)\n", diff, scale);
  EXPECT_LE(diff, 1e-6);
  // And the comparison can fail: a single process of batch 4 without micro-batches differs.
  ASSERT_EQ(RunRanks(1, {"--config=" + WriteConfig(dir, 4, 0).string(), "--out_dir=" + (dir / "whole").string()}, dir,
                     "whole"),
            std::vector<int>({0}));
  EXPECT_GT(MaxParameterDifference(dir / "whole" / "final.ckpt", dir / "two" / "final.ckpt", nullptr), 1e-4);
}

// Stopped mid stage 2 (each rank's carried state gathered into rank 0's checkpoint) and resumed by
// both ranks: the same weights as without the stop.
TEST_F(DistributedTrainer, ResumeMidStageTwoContinuesOnEveryRank) {
  const fs::path& dir = *dir_;
  const std::string config = "--config=" + WriteConfig(dir, 2, 0).string();
  const std::string out = "--out_dir=" + (dir / "stopped").string();
  ASSERT_EQ(RunRanks(2, {config, out, "--stop_after_step=3"}, dir, "stop"), std::vector<int>({130, 130}))
      << ReadFile(dir / "stop_rank0.log") << ReadFile(dir / "stop_rank1.log");
  auto header = ReadCheckpointHeader((dir / "stopped" / "last.ckpt").string());
  ASSERT_TRUE(header.ok()) << header.status();
  EXPECT_EQ(header->training().notes().at("position"), "2 0 1");
  fs::copy_file(dir / "stopped" / "last.ckpt", dir / "mid_stage2.ckpt");
  const std::string resume = "--resume=" + (dir / "mid_stage2.ckpt").string();
  ASSERT_EQ(RunRanks(2, {config, out, resume}, dir, "resumed"), std::vector<int>({0, 0}))
      << ReadFile(dir / "resumed_rank0.log") << ReadFile(dir / "resumed_rank1.log");
  EXPECT_LE(MaxParameterDifference(dir / "two" / "final.ckpt", dir / "stopped" / "final.ckpt", nullptr), 1e-6);
  // Mid-epoch with another number of ranks is refused, not silently resumed on other samples.
  EXPECT_EQ(RunRanks(1, {config, "--out_dir=" + (dir / "other").string(), resume}, dir, "other"),
            std::vector<int>({1}));
  EXPECT_NE(ReadFile(dir / "other_rank0.log").find("same ranks and batch size"), std::string::npos)
      << ReadFile(dir / "other_rank0.log");
}

TEST(DistributedFailures, AMissingRankFailsTheRendezvousWithinTheTimeout) {
  const fs::path dir = Scratch("missing");
  const int port = FreePort();
  const pid_t pid = SpawnTrainer(
      {"--config=" + WriteConfig(dir, 2, 0).string(), "--out_dir=" + (dir / "o").string(), "--dist_timeout_s=3"},
      RankEnv(0, 2, port), dir / "rank0.log");
  double seconds = 0;
  EXPECT_EQ(WaitExit(pid, std::chrono::seconds(60), &seconds), 1);
  EXPECT_LT(seconds, 30);
  const std::string log = ReadFile(dir / "rank0.log");
  EXPECT_NE(log.find("rendezvous at 127.0.0.1:" + std::to_string(port) + " failed"), std::string::npos) << log;
  EXPECT_EQ(log.find("frame #"), std::string::npos) << "no C++ backtrace in the message: " << log;
  fs::remove_all(dir);
}

TEST(DistributedFailures, ARankThatDiesMakesTheOtherFailNotHang) {
  const fs::path dir = Scratch("dies");
  const int port = FreePort();
  const std::vector<std::string> args{"--config=" + WriteConfig(dir, 2, 0, /*stage1_epochs=*/40).string(),
                                      "--out_dir=" + (dir / "o").string(), "--dist_timeout_s=60"};
  const pid_t r0 = SpawnTrainer(args, RankEnv(0, 2, port), dir / "rank0.log");
  const pid_t r1 = SpawnTrainer(args, RankEnv(1, 2, port), dir / "rank1.log");
  // Wait for training to be under way (rank 0 reports its first step), then kill rank 1.
  const auto start = steady_clock::now();
  while (ReadFile(dir / "rank0.log").find("step 1/") == std::string::npos &&
         steady_clock::now() - start < std::chrono::seconds(120)) {
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
  }
  ::kill(r1, SIGKILL);
  EXPECT_EQ(WaitExit(r1, std::chrono::seconds(10)), 128 + SIGKILL);
  double seconds = 0;
  EXPECT_EQ(WaitExit(r0, std::chrono::seconds(90), &seconds), 1) << ReadFile(dir / "rank0.log");
  EXPECT_LT(seconds, 60) << "rank 0 should notice the closed connection, not wait for the timeout";
  const std::string log = ReadFile(dir / "rank0.log");
  EXPECT_NE(log.find("rank 0 of 2: all-reduce failed"), std::string::npos) << log;
  fs::remove_all(dir);
}

}  // namespace
}  // namespace depth
