// depth_trainer: trains a depth network from a text-proto config (proto/depth/v1/training.proto).
//   depth_trainer --config=configs/selfsup_recurrent.textproto [--out_dir=...] [--resume=out/last.ckpt]
// Flags override config fields. Ctrl-C saves out_dir/last.ckpt and exits; --resume continues exactly.
// Data-parallel: one process per rank with torchrun's variables (RANK, WORLD_SIZE, LOCAL_RANK,
// MASTER_ADDR, MASTER_PORT; the flags below override them), batch_size per rank; see
// scripts/train_distributed.sh.
#include <csignal>
#include <cstdio>
#include <string>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "core/data/synthetic.h"
#include "core/model/torch_threads.h"
#include "core/train/trainer.h"
#include "core/train/training_config.h"
#include "core/util/threads.h"
#include "google/protobuf/text_format.h"

ABSL_FLAG(std::string, config, "", "Training config (text proto); required");
ABSL_FLAG(std::string, resume, "", "Resume from this checkpoint (written by depth_trainer)");
ABSL_FLAG(std::string, out_dir, "", "Override out_dir");
ABSL_FLAG(std::string, device, "", "Override device (cpu, cuda, cuda:N)");
ABSL_FLAG(int, threads, -1, "Override LibTorch intra-op threads (0 = all cores)");
ABSL_FLAG(int, batch_size, 0, "Override batch_size");
ABSL_FLAG(int, stage1_epochs, -1, "Override stage1_epochs");
ABSL_FLAG(int, stage2_epochs, -1, "Override stage2_epochs");
ABSL_FLAG(int, max_steps_per_epoch, -1, "Override max_steps_per_epoch");
ABSL_FLAG(double, learning_rate, 0, "Override learning_rate");
ABSL_FLAG(bool, print_config, false, "Print the effective config (defaults filled) and exit");
ABSL_FLAG(int64_t, stop_after_step, 0,
          "Stop after this step (counted from the start of training), saving out_dir/last.ckpt as Ctrl-C does: "
          "for sessions with a time budget; continue with --resume");
ABSL_FLAG(int, rank, -1, "Distributed: this process's rank (default $RANK, else 0)");
ABSL_FLAG(int, world_size, 0, "Distributed: number of ranks (default $WORLD_SIZE, else 1)");
ABSL_FLAG(std::string, master_addr, "", "Distributed: rank 0's address (default $MASTER_ADDR, else 127.0.0.1)");
ABSL_FLAG(int, master_port, 0, "Distributed: rank 0's rendezvous port (default $MASTER_PORT, else 29500)");
ABSL_FLAG(int, dist_timeout_s, 600,
          "Distributed: seconds a rank waits for the others (rendezvous, every collective) before failing; must "
          "cover a validation pass on rank 0");

namespace {
volatile std::sig_atomic_t g_interrupted = 0;
void OnSignal(int) { g_interrupted = 1; }

int Fail(const absl::Status& s) {
  std::fprintf(stderr, "depth_trainer: %s\n", std::string(s.message()).c_str());
  return s.code() == absl::StatusCode::kInvalidArgument ? 2 : 1;
}
}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage("depth_trainer --config=FILE [overrides]; see README.md");
  absl::ParseCommandLine(argc, argv);
  if (absl::GetFlag(FLAGS_config).empty()) return Fail(absl::InvalidArgumentError("--config is required"));
  absl::StatusOr<depth::v1::TrainingConfig> parsed = depth::ReadTrainingConfig(absl::GetFlag(FLAGS_config));
  if (!parsed.ok()) return Fail(parsed.status());
  depth::v1::TrainingConfig config = *parsed;
  if (!absl::GetFlag(FLAGS_out_dir).empty()) config.set_out_dir(absl::GetFlag(FLAGS_out_dir));
  if (!absl::GetFlag(FLAGS_device).empty()) config.set_device(absl::GetFlag(FLAGS_device));
  if (absl::GetFlag(FLAGS_threads) >= 0) config.set_threads(absl::GetFlag(FLAGS_threads));
  if (absl::GetFlag(FLAGS_batch_size) > 0) config.set_batch_size(absl::GetFlag(FLAGS_batch_size));
  if (absl::GetFlag(FLAGS_stage1_epochs) >= 0) config.set_stage1_epochs(absl::GetFlag(FLAGS_stage1_epochs));
  if (absl::GetFlag(FLAGS_stage2_epochs) >= 0) config.set_stage2_epochs(absl::GetFlag(FLAGS_stage2_epochs));
  if (absl::GetFlag(FLAGS_max_steps_per_epoch) >= 0)
    config.set_max_steps_per_epoch(absl::GetFlag(FLAGS_max_steps_per_epoch));
  if (absl::GetFlag(FLAGS_learning_rate) > 0) config.set_learning_rate(absl::GetFlag(FLAGS_learning_rate));
  config = depth::WithDefaults(config);
  if (absl::Status s = depth::ValidateTrainingConfig(config); !s.ok()) {
    return Fail(absl::InvalidArgumentError(absl::StrCat(absl::GetFlag(FLAGS_config), ": ", s.message())));
  }
  if (absl::GetFlag(FLAGS_print_config)) {
    std::string text;
    google::protobuf::TextFormat::PrintToString(config, &text);
    std::printf("%s", text.c_str());
    return 0;
  }
  absl::StatusOr<depth::DistributedOptions> dist = depth::DistributedOptionsFromEnv();
  if (!dist.ok()) return Fail(dist.status());
  if (absl::GetFlag(FLAGS_rank) >= 0) dist->rank = absl::GetFlag(FLAGS_rank);
  if (absl::GetFlag(FLAGS_world_size) > 0) dist->world_size = absl::GetFlag(FLAGS_world_size);
  if (!absl::GetFlag(FLAGS_master_addr).empty()) dist->master_addr = absl::GetFlag(FLAGS_master_addr);
  if (absl::GetFlag(FLAGS_master_port) > 0) dist->master_port = absl::GetFlag(FLAGS_master_port);
  dist->timeout = std::chrono::seconds(absl::GetFlag(FLAGS_dist_timeout_s));
  if (absl::Status s = depth::ValidateDistributedOptions(*dist); !s.ok()) return Fail(s);
  if (dist->world_size > 1 && config.device() == "cuda") {
    config.set_device(absl::StrCat("cuda:", dist->local_rank));  // one process per device
  }
  const int threads = depth::ConfigureTorchThreads(config.threads());
  if (dist->world_size > 1) {
    std::fprintf(stderr, "rank %d of %d: rendezvous at %s:%d\n", dist->rank, dist->world_size,
                 dist->master_addr.c_str(), dist->master_port);
  }
  absl::StatusOr<std::unique_ptr<depth::DistributedGroup>> group = depth::DistributedGroup::Connect(*dist);
  if (!group.ok()) return Fail(group.status());
  std::shared_ptr<depth::DistributedGroup> shared_group = std::move(*group);
  auto train = depth::OpenSources(config.train(), config.model());
  if (!train.ok()) return Fail(train.status());
  auto validation = depth::OpenSources(config.validation(), config.model());
  if (!validation.ok()) return Fail(validation.status());
  auto trainer = depth::Trainer::Create(config, *train, *validation, shared_group);
  if (!trainer.ok()) return Fail(trainer.status());
  if (const std::string resume = absl::GetFlag(FLAGS_resume); !resume.empty()) {
    if (absl::Status s = (*trainer)->Resume(resume); !s.ok()) return Fail(s);
    std::fprintf(stderr, "resumed %s at step %lld (stage %d, epoch %d, batch %d)\n", resume.c_str(),
                 static_cast<long long>((*trainer)->step()), (*trainer)->position().stage, (*trainer)->position().epoch,
                 (*trainer)->position().batch);
  }
  std::fprintf(
      stderr,
      "%straining %s at %dx%d on %s (%d threads, %d loader workers): %zu training sequences, %zu validation; "
      "%lld steps planned, batch %d%s\n",
      dist->world_size > 1 ? absl::StrCat("rank ", dist->rank, ": ").c_str() : "", config.model_version().c_str(),
      config.model().input_width(), config.model().input_height(), config.device().c_str(), threads, config.workers(),
      train->size(), validation->size(), static_cast<long long>((*trainer)->TotalSteps()),
      (*trainer)->GlobalBatchSize(),
      dist->world_size > 1 ? absl::StrCat(" (", dist->world_size, " ranks x ", config.batch_size(), ")").c_str() : "");
  std::signal(SIGINT, OnSignal);
  std::signal(SIGTERM, OnSignal);
  const int64_t stop_after = absl::GetFlag(FLAGS_stop_after_step);
  const int64_t first_step = (*trainer)->step();  // after a resume: the steps of this run only
  depth::Trainer* raw = trainer->get();
  absl::Status s =
      raw->Run([raw, stop_after] { return g_interrupted != 0 || (stop_after > 0 && raw->step() >= stop_after); });
  if (dist->world_size > 1) {
    const depth::CollectiveStats& st = shared_group->stats();
    std::fprintf(stderr, "rank %d: %lld collectives, %.1f MB reduced, %.1f s in them (%.1f ms per step)\n", dist->rank,
                 static_cast<long long>(st.calls), static_cast<double>(st.bytes) / 1e6, st.seconds,
                 (*trainer)->step() > first_step
                     ? 1000 * st.seconds / static_cast<double>((*trainer)->step() - first_step)
                     : 0.0);
  }
  if (absl::IsCancelled(s)) return 130;
  if (!s.ok()) return Fail(s);
  return 0;
}
