// Training batches as tensors, built by worker threads ahead of the trainer. A plan (the list of
// BatchSpecs for an epoch) comes from the samplers; the loader renders or reads the frames, resizes
// them to the network resolution, draws the sparse input, applies the sample's augmentation and
// stacks tensors, keeping a few batches ready in plan order.
#pragma once

#include <torch/torch.h>

#include <condition_variable>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/statusor.h"
#include "core/data/augment.h"
#include "core/data/frame.h"
#include "core/data/sampler.h"
#include "core/data/sparse_pattern.h"

namespace depth {

struct LoaderOptions {
  int width = 320, height = 96;         // network resolution
  bool neighbours = true;               // also load t-1 and t+1 (self-supervised losses)
  std::optional<SparsePattern> sparse;  // sparse input (completion setting)
  AugmentOptions augment;
  uint64_t seed = 0;
  int workers = 2;
  int prefetch_batches = 4;  // ready batches kept ahead of the consumer
  int cache_frames = 96;     // resized frames shared between batches (stage 2 reuses them)
  // Stage 1 with neighbours: each sample's neighbours are t-k and t+k with k drawn in
  // 1..max_frame_stride (within the sequence), so the pose network sees motions of several lengths
  // instead of one drive's typical frame-to-frame step. 1 = Monodepth2's t-1, t+1.
  int max_frame_stride = 1;
};

struct BatchItem {
  FrameRef ref;
  AugmentParams augment;
  uint64_t sparse_seed = 0;
  int stride = 1;  // the neighbours are ref.frame -+ stride
};

struct BatchSpec {
  std::vector<BatchItem> items;
  bool sequence_start = true;  // stage 2: the first step of its sub-sequences (reset the ConvLSTM state)
  int step = 0;                // stage 2: frame index within the sub-sequences
};

struct Batch {
  torch::Tensor image;                     // [B, 3, H, W] network input (augmented)
  torch::Tensor target;                    // [B, 3, H, W] the same frame without colour jitter, for the losses
  torch::Tensor prev, next;                // [B, 3, H, W] neighbours as network input (augmented), when loaded
  torch::Tensor prev_target, next_target;  // neighbours for the losses
  torch::Tensor depth;                     // [B, 1, H, W] ground truth, metres, 0 = missing
  torch::Tensor sparse;                    // [B, 1, H, W] sparse input, when configured
  torch::Tensor moving;                    // [B, 1, H, W] 1 on independently moving objects (synthetic only)
  torch::Tensor seen;                      // [B, 1, H, W] 0 on a view's padding (Frame::seen); undefined: all seen
  torch::Tensor K;                         // [B, 4, 4] intrinsics at the network resolution
  // [B, 4, 4] known target-to-neighbour camera motions (target camera coordinates -> neighbour's),
  // mirrored for flipped samples; undefined unless every frame of the batch has a pose.
  torch::Tensor target_to_prev, target_to_next;
  std::vector<std::string> ids;
  bool sequence_start = true;
  int step = 0;
};

// Stage 1: the epoch's shuffled samples in batches of batch_size (the last partial batch dropped), each
// sample with its own augmentation.
std::vector<BatchSpec> Stage1Batches(const std::vector<int>& sequence_lengths, int batch_size,
                                     const LoaderOptions& options, int epoch);
// Stage 2: for each group, `length` batches stepping its sub-sequences forward; one augmentation per
// sub-sequence, the same for all its frames.
std::vector<BatchSpec> Stage2Batches(const Stage2Epoch& plan, const LoaderOptions& options, int epoch);

// Data-parallel training: rank r of `world` takes samples [r*b, (r+1)*b) of every global batch of
// world*b (b = items / world), so the ranks together see the global plan once, and in stage 2 each
// sub-sequence (lane) stays on one rank for its whole length. Global batches must divide evenly.
std::vector<BatchSpec> ShardBatches(const std::vector<BatchSpec>& global, int rank, int world);

// Samples [start, start + count) of a batch (micro-batches); undefined tensors stay undefined.
Batch SliceBatch(const Batch& batch, int64_t start, int64_t count);

class BatchLoader {
 public:
  using Sources = std::vector<std::shared_ptr<const SequenceSource>>;
  static absl::StatusOr<std::unique_ptr<BatchLoader>> Start(Sources sources, std::vector<BatchSpec> plan,
                                                            const LoaderOptions& options);
  ~BatchLoader();

  // The next batch in plan order, nullopt after the last; an error if one of its frames fails to load.
  absl::StatusOr<std::optional<Batch>> Next();
  int size() const { return static_cast<int>(plan_.size()); }

  // Builds one batch on the calling thread (what the workers run).
  absl::StatusOr<Batch> Build(const BatchSpec& spec);

 private:
  BatchLoader() = default;
  absl::StatusOr<std::shared_ptr<const Frame>> LoadResized(FrameRef ref);
  // LoadResized, or a zoomed frame (ZoomFrame, not cached) when `augment` asks for one.
  absl::StatusOr<std::shared_ptr<const Frame>> LoadAugmented(FrameRef ref, const AugmentParams& augment);
  void Work();

  Sources sources_;
  std::vector<BatchSpec> plan_;
  LoaderOptions options_;

  std::mutex mutex_;
  std::condition_variable ready_, space_;
  std::map<int, absl::StatusOr<Batch>> done_;
  int next_to_build_ = 0, next_to_return_ = 0;
  bool stopping_ = false;
  std::vector<std::thread> workers_;

  std::mutex cache_mutex_;
  std::map<std::pair<int, int>, std::pair<std::shared_ptr<const Frame>, uint64_t>> cache_;  // value, last use
  uint64_t cache_clock_ = 0;
};

// 4x4 intrinsics matrix of a camera.
torch::Tensor IntrinsicsTensor(const CameraIntrinsics& k);

}  // namespace depth
