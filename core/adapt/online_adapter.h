// Online adaptation of one stream's depth network to its own road: a private copy of the decoder's
// finest levels learns from the frames the stream has already been answered for, while the shared
// network (encoder, ConvLSTM, the rest of the decoder, every other stream) never changes.
//
// Causal and deterministic by construction. The adapter counts the frames it answers (0, 1, ...).
// After every `every_n_frames`-th a step is due; it learns from the last `window_frames` answered
// frames (view synthesis of each inner frame from its two neighbours, with the model's pose network;
// plus berHu on sparse points the step kept out of the input, when the stream sends any) and its
// weights answer from frame (newest frame it learned from + lag_frames) on: never earlier, never
// "whenever it finished". Answers therefore depend on the frames alone, not on timing, load or thread
// count, and a frame's answer never depends on itself. Steps may run on another thread (RunStep);
// a frame whose step has not finished waits for it (WaitReady).
#pragma once

#include <torch/torch.h>

#include <atomic>
#include <cstdint>
#include <deque>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"
#include "core/adapt/adaptation_options.h"
#include "core/data/frame.h"
#include "core/model/depth_net.h"
#include "core/model/inference_precision.h"
#include "core/model/pose_net.h"

namespace depth {

// The decoder's float32 weights by parameter name: what every session's adaptation starts from and
// is anchored to. Taken from a network before PrepareModule casts or packs it.
using DecoderWeights = std::map<std::string, torch::Tensor>;
DecoderWeights CopyDecoderWeights(DepthNetImpl& net);

// One answered frame, as the adapter keeps it.
struct AdaptationFrame {
  int64_t index = 0;        // the adapter's count (Observe sets it)
  torch::Tensor image;      // [1, 3, H, W] float32 in [0, 1] at the network's input size
  torch::Tensor sparse;     // [1, 1, H, W] metres, 0 = none; undefined without sparse depth
  LstmState state_before;   // the recurrent state the frame was answered from (undefined: initial)
  CameraIntrinsics camera;  // at the network's input size
};

// Everything an adapter has learned and holds, as named float32 tensors and numbers: what a session
// snapshot carries so that a session that moves keeps it (Restore answers bit-identically).
struct AdaptationSnapshot {
  AdaptationOptions options;
  int64_t next_index = 0, frames_seen = 0, steps = 0, adam_step = 0;
  std::vector<StateTensor> tensors;  // "trainable.<w>", "exp_avg.<w>", "exp_avg_sq.<w>", "answering.<w>",
                                     // "frame.<i>.image|sparse|hidden|cell", "step.<k>.<w>"
  struct FrameMeta {
    int64_t index = 0;
    CameraIntrinsics camera;
  };
  std::vector<FrameMeta> frames;  // every frame a window or a queued step holds
  struct StepMeta {
    int64_t effect_index = 0;
    std::vector<int64_t> frame_indices;
    bool ran = false;
  };
  std::vector<StepMeta> queued;
  std::vector<int64_t> window;  // frame indices of the current window
  bool answering = false;       // "answering.*" present
};

class OnlineAdapter {
 public:
  // `net`: the shared network, in its serving precision (`precision`), only read. `initial`: its
  // decoder's float32 weights. `pose`: the pose network trained with the depth network, prepared
  // for `precision` too (PrepareModule), only read (null: no view synthesis; then only a completion
  // model adapts, from its sparse input).
  static absl::StatusOr<std::unique_ptr<OnlineAdapter>> Create(DepthNet net,
                                                               std::shared_ptr<const DecoderWeights> initial,
                                                               PoseNet pose, InferencePrecision precision,
                                                               const AdaptationOptions& options);

  // --- The answering thread ----------------------------------------------------------------------
  // The index the next answered frame gets.
  int64_t next_index() const ABSL_LOCKS_EXCLUDED(mutex_);
  // Whether every step whose weights answer frame `index` has run.
  bool ReadyFor(int64_t index) const ABSL_LOCKS_EXCLUDED(mutex_);
  // Blocks until ReadyFor(index) (a worker runs the steps), or `timeout` passes (false).
  bool WaitReady(int64_t index, absl::Duration timeout) const ABSL_LOCKS_EXCLUDED(mutex_);
  // The decoder frame `index` is answered with: the newest step's whose weights take effect at or
  // before `index`, or null for the shared decoder. FAILED_PRECONDITION if such a step has not run.
  // The pointer stays valid while the caller holds the returned handle.
  struct Answering {
    std::shared_ptr<DepthDecoderImpl> decoder;  // null: the shared one
    uint64_t generation = 0;                    // for Observe
  };
  absl::StatusOr<Answering> DecoderFor(int64_t index) ABSL_LOCKS_EXCLUDED(mutex_);
  // Keeps an answered frame (it gets next_index()), unless Reset came since DecoderFor gave
  // `generation`. True when this frame made a step due (RunStep).
  bool Observe(AdaptationFrame frame, uint64_t generation) ABSL_LOCKS_EXCLUDED(mutex_);

  // --- The worker --------------------------------------------------------------------------------
  // Runs the oldest due step: one Adam step on the adapted weights, from the window it was due on.
  // Steps run in order, one at a time; OK and nothing done when none is due.
  absl::Status RunStep() ABSL_LOCKS_EXCLUDED(step_mutex_, mutex_);
  bool StepDue() const ABSL_LOCKS_EXCLUDED(mutex_);

  // Drops everything learned: the shared decoder answers again, counting restarts at 0.
  void Reset() ABSL_LOCKS_EXCLUDED(step_mutex_, mutex_);

  // A copy of everything learned, and the adapter back from one (INVALID_ARGUMENT if it does not
  // fit this network). Take the snapshot with no frame in progress.
  AdaptationSnapshot Save() const ABSL_LOCKS_EXCLUDED(step_mutex_, mutex_);
  absl::Status Restore(const AdaptationSnapshot& snapshot) ABSL_LOCKS_EXCLUDED(step_mutex_, mutex_);

  const AdaptationOptions& options() const { return options_; }
  int64_t steps() const ABSL_LOCKS_EXCLUDED(mutex_);
  double last_loss() const ABSL_LOCKS_EXCLUDED(mutex_);  // NaN before any step
  // Bytes this stream's adaptation holds (its weights, optimiser moments, frames), without a lock.
  int64_t Bytes() const { return bytes_.load(std::memory_order_relaxed); }

 private:
  using Weights = std::map<std::string, torch::Tensor>;  // the adapted weights only, by name
  struct Step {
    int64_t effect_index = 0;
    std::vector<AdaptationFrame> frames;        // the window it learns from, in order
    std::optional<Weights> weights;             // after it ran
    std::shared_ptr<DepthDecoderImpl> decoder;  // and packed, ready to answer
  };

  OnlineAdapter(DepthNet net, std::shared_ptr<const DecoderWeights> initial, PoseNet pose, InferencePrecision precision,
                const AdaptationOptions& options);
  // The step's loss; `encoded`: the window's targets through the shared encoder.
  torch::Tensor StepLoss(const std::vector<AdaptationFrame>& window, EncodedFrame* encoded)
      ABSL_EXCLUSIVE_LOCKS_REQUIRED(step_mutex_);
  void BuildWorkLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(step_mutex_);
  // A decoder of the shared shape with `adapted` over the initial weights, packed for answers.
  std::shared_ptr<DepthDecoderImpl> AnsweringDecoder(const Weights& adapted);
  void ClearLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_);
  void CountBytesLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_);
  bool ReadyForLocked(int64_t index) const ABSL_SHARED_LOCKS_REQUIRED(mutex_);

  // Only read (forward passes, which LibTorch declares non-const).
  DepthNet net_;
  const std::shared_ptr<const DecoderWeights> initial_;
  PoseNet pose_;
  const InferencePrecision precision_;
  const AdaptationOptions options_;
  std::vector<std::string> adapted_names_;  // the decoder weights that adapt

  // One step at a time, in order; held across a step (never by the answering thread).
  mutable absl::Mutex step_mutex_ ABSL_ACQUIRED_BEFORE(mutex_);
  // The optimiser: a float32 decoder in train mode whose adapted weights (trainable_: the same
  // tensors) and Adam's moments only steps change.
  DepthDecoder work_ ABSL_GUARDED_BY(step_mutex_){nullptr};
  Weights trainable_ ABSL_GUARDED_BY(step_mutex_);
  Weights exp_avg_ ABSL_GUARDED_BY(step_mutex_), exp_avg_sq_ ABSL_GUARDED_BY(step_mutex_);
  int64_t adam_step_ ABSL_GUARDED_BY(step_mutex_) = 0;

  mutable absl::Mutex mutex_;  // short: never held during a step's computation
  mutable absl::CondVar step_done_;
  uint64_t generation_ ABSL_GUARDED_BY(mutex_) = 0;
  int64_t next_index_ ABSL_GUARDED_BY(mutex_) = 0;
  int64_t frames_seen_ ABSL_GUARDED_BY(mutex_) = 0;
  std::deque<AdaptationFrame> window_ ABSL_GUARDED_BY(mutex_);
  std::deque<Step> queued_ ABSL_GUARDED_BY(mutex_);  // due or run, not yet in effect, in order
  std::optional<Weights> answering_weights_ ABSL_GUARDED_BY(mutex_);
  std::shared_ptr<DepthDecoderImpl> answering_ ABSL_GUARDED_BY(mutex_);  // null: the shared decoder
  int64_t steps_ ABSL_GUARDED_BY(mutex_) = 0;
  double last_loss_ ABSL_GUARDED_BY(mutex_);
  std::atomic<int64_t> bytes_{0};
};

}  // namespace depth
