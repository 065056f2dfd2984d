// The offline trainer (paper Sec. IV-B). Image-based models train on shuffled samples for
// stage1 + stage2 epochs. Recurrent models train in two stages:
//   stage 1: every sample starts from the learned initial state (H0, C0), a parameter that starts at
//            zero and receives gradients; shuffled samples (t-1, t, t+1);
//   stage 2: H0/C0 frozen; B sub-sequences of L frames step forward one frame per batch, the state
//            carried between steps and detached after each (truncated BPTT with a window of 1), the
//            weights updated after every frame.
// Checkpoints hold weights, pose network, Adam state, the CPU RNG state, the carried stage-2 state and
// the schedule position, so a resumed run continues bit-identically.
#pragma once

#include <torch/torch.h>

#include <atomic>
#include <cstdint>
#include <fstream>
#include <functional>
#include <memory>
#include <optional>
#include <string>

#include "absl/status/statusor.h"
#include "core/data/batch_loader.h"
#include "core/eval/metrics.h"
#include "core/losses/objectives.h"
#include "core/model/depth_net.h"
#include "core/model/pose_net.h"
#include "core/train/training_config.h"
#include "depth/v1/training.pb.h"

namespace depth {

// Where the schedule stands: stage (1 or 2), epoch within the stage, batch within the epoch.
struct SchedulePosition {
  int stage = 1;
  int epoch = 0;
  int batch = 0;
};

struct ValidationSummary {
  DepthMetrics metrics;  // mean over validation frames
  int frames = 0;
};

class Trainer {
 public:
  // `config` after WithDefaults and ValidateTrainingConfig. Seeds LibTorch's generator with config.seed
  // so that the initial weights, and so the whole run, are reproducible.
  static absl::StatusOr<std::unique_ptr<Trainer>> Create(const v1::TrainingConfig& config, SourceList train,
                                                         SourceList validation);

  // Restores weights, optimizer, RNG, carried state and position from a checkpoint this trainer wrote.
  absl::Status Resume(const std::string& checkpoint_path);

  // Runs the rest of the schedule with progress output, CSV logs, validation and checkpoints in
  // out_dir. When `stop` returns true (checked between steps), saves out_dir/last.ckpt and returns
  // CANCELLED. Writes out_dir/final.ckpt at the end.
  absl::Status Run(const std::function<bool()>& stop = {});

  // One optimisation step on a batch at the given stage (stage 2 freezes H0/C0).
  absl::StatusOr<LossBreakdown> Step(const Batch& batch, int stage);

  absl::Status Save(const std::string& path);
  absl::StatusOr<ValidationSummary> Validate();

  const SourceList& train_sources() const { return train_; }
  DepthNet& net() { return net_; }
  PoseNet& pose() { return pose_; }
  int64_t step() const { return step_; }
  const SchedulePosition& position() const { return position_; }
  LoaderOptions loader_options() const;
  // The batches of one epoch of a stage (truncated to max_steps_per_epoch).
  absl::StatusOr<std::vector<BatchSpec>> EpochPlan(int stage, int epoch) const;
  int Stage1EpochCount() const;
  int Stage2EpochCount() const;
  int64_t TotalSteps() const;

 private:
  Trainer() = default;
  void BuildOptimizer();
  void SetInitialStateTrainable(bool trainable);

  v1::TrainingConfig config_;
  SourceList train_, validation_;
  std::vector<int> train_lengths_;
  torch::Device device_{torch::kCPU};
  DepthNet net_{nullptr};
  PoseNet pose_{nullptr};
  std::unique_ptr<torch::optim::Adam> optimizer_;
  LossOptions loss_options_;
  LstmState carried_;  // stage 2: the state after the previous step
  int64_t step_ = 0;
  SchedulePosition position_;
  std::ofstream loss_csv_, validation_csv_;
};

}  // namespace depth
