// depth_trainer: trains a depth network from a text-proto config (proto/depth/v1/training.proto).
//   depth_trainer --config=configs/selfsup_recurrent.textproto [--out_dir=...] [--resume=out/last.ckpt]
// Flags override config fields. Ctrl-C saves out_dir/last.ckpt and exits; --resume continues exactly.
#include <csignal>
#include <cstdio>
#include <string>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "core/data/synthetic.h"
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
  const int threads = depth::ConfigureTorchThreads(config.threads());
  auto train = depth::OpenSources(config.train(), config.model());
  if (!train.ok()) return Fail(train.status());
  auto validation = depth::OpenSources(config.validation(), config.model());
  if (!validation.ok()) return Fail(validation.status());
  auto trainer = depth::Trainer::Create(config, *train, *validation);
  if (!trainer.ok()) return Fail(trainer.status());
  if (const std::string resume = absl::GetFlag(FLAGS_resume); !resume.empty()) {
    if (absl::Status s = (*trainer)->Resume(resume); !s.ok()) return Fail(s);
    std::fprintf(stderr, "resumed %s at step %lld (stage %d, epoch %d, batch %d)\n", resume.c_str(),
                 static_cast<long long>((*trainer)->step()), (*trainer)->position().stage, (*trainer)->position().epoch,
                 (*trainer)->position().batch);
  }
  std::fprintf(stderr,
               "training %s at %dx%d on %s (%d threads, %d loader workers): %zu training sequences, %zu validation; "
               "%lld steps planned\n",
               config.model_version().c_str(), config.model().input_width(), config.model().input_height(),
               config.device().c_str(), threads, config.workers(), train->size(), validation->size(),
               static_cast<long long>((*trainer)->TotalSteps()));
  std::signal(SIGINT, OnSignal);
  std::signal(SIGTERM, OnSignal);
  absl::Status s = (*trainer)->Run([] { return g_interrupted != 0; });
  if (absl::IsCancelled(s)) return 130;
  if (!s.ok()) return Fail(s);
  return 0;
}
