// The offline trainer (paper Sec. IV-B). Image-based models train on shuffled samples for
// stage1 + stage2 epochs. Recurrent models train in two stages:
//   stage 1: every sample starts from the learned initial state (H0, C0), a parameter that starts at
//            zero and receives gradients; shuffled samples (t-1, t, t+1);
//   stage 2: H0/C0 frozen; B sub-sequences of L frames step forward one frame per batch, the state
//            carried between steps and detached after each (truncated BPTT with a window of 1), the
//            weights updated after every frame.
// Checkpoints hold weights, pose network, Adam state, the CPU RNG state, the carried stage-2 state and
// the schedule position, so a resumed run continues bit-identically.
// Data-parallel (a DistributedGroup of N ranks): batch_size is per rank, every global batch of N x
// batch_size samples is shared out by ShardBatches, gradients are averaged after each backward pass,
// BatchNorm running statistics averaged before each checkpoint and validation, and only rank 0
// validates and writes files. Save, Validate and Run are collective: every rank calls them.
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
#include "core/eval/metrics.h"
#include "core/losses/objectives.h"
#include "core/model/depth_net.h"
#include "core/model/pose_net.h"
#include "core/train/batch_loader.h"
#include "core/train/distributed.h"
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
  // `group` (default: a single process) is shared with the caller, who may read its stats.
  static absl::StatusOr<std::unique_ptr<Trainer>> Create(const v1::TrainingConfig& config, SourceList train,
                                                         SourceList validation,
                                                         std::shared_ptr<DistributedGroup> group = nullptr);

  // Restores weights, optimizer, RNG, carried state and position from a checkpoint this trainer wrote.
  absl::Status Resume(const std::string& checkpoint_path);

  // Runs the rest of the schedule with progress output, CSV logs, validation and checkpoints in
  // out_dir. When `stop` returns true (checked between steps), saves out_dir/last.ckpt and returns
  // CANCELLED. Writes out_dir/final.ckpt at the end.
  absl::Status Run(const std::function<bool()>& stop = {});

  // One optimisation step on this rank's part of a batch at the given stage (stage 2 freezes H0/C0), in
  // micro-batches when configured; the losses returned are this rank's, detached.
  absl::StatusOr<LossBreakdown> Step(const Batch& batch, int stage);

  absl::Status Save(const std::string& path);
  absl::StatusOr<ValidationSummary> Validate();

  const SourceList& train_sources() const { return train_; }
  DepthNet& net() { return net_; }
  PoseNet& pose() { return pose_; }
  int64_t step() const { return step_; }
  const SchedulePosition& position() const { return position_; }
  LoaderOptions loader_options() const;
  // The global batches of one epoch of a stage (world x batch_size samples each, truncated to
  // max_steps_per_epoch); this rank's part is ShardBatches(plan, rank, world).
  absl::StatusOr<std::vector<BatchSpec>> EpochPlan(int stage, int epoch) const;
  int GlobalBatchSize() const { return config_.batch_size() * group_->world_size(); }
  const DistributedGroup& group() const { return *group_; }
  int Stage1EpochCount() const;
  int Stage2EpochCount() const;
  int64_t TotalSteps() const;

 private:
  Trainer() = default;
  void BuildOptimizer();
  void SetInitialStateTrainable(bool trainable);
  std::vector<torch::Tensor> TrainedParameters() const;
  // Rank 0's weights and buffers into every rank (at start and after a resume).
  absl::Status BroadcastWeights();
  // BatchNorm running statistics averaged over ranks, so that rank 0's checkpoint describes them all.
  absl::Status AverageBuffers();
  // One micro-batch forward pass and its loss. Stage 2: `carried` is its lanes' state from the
  // previous step and `probe` the contraction probe's direction; `next` and `next_probe` receive them
  // for the next step.
  LossBreakdown Forward(const Batch& batch, int stage, const LstmState& carried, const LstmState& probe,
                        LstmState* next, LstmState* next_probe);

  v1::TrainingConfig config_;
  SourceList train_, validation_;
  std::vector<int> train_lengths_;
  std::shared_ptr<DistributedGroup> group_;
  torch::Device device_{torch::kCPU};
  DepthNet net_{nullptr};
  PoseNet pose_{nullptr};
  std::unique_ptr<torch::optim::Adam> optimizer_;
  LossOptions loss_options_;
  LstmState carried_;  // stage 2: this rank's lanes' state after the previous step
  LstmState probe_;    // stage 2 with contraction_weight: the probe's direction per lane
  int64_t step_ = 0;
  SchedulePosition position_;
  std::ofstream loss_csv_, validation_csv_;
};

}  // namespace depth
