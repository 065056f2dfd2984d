#include "core/train/batch_loader.h"

#include <algorithm>

#include "absl/strings/str_cat.h"
#include "core/model/tensors.h"
#include "core/model/torch_threads.h"
#include "core/util/status.h"
#include "core/util/threads.h"

namespace depth {

torch::Tensor IntrinsicsTensor(const CameraIntrinsics& k) {
  torch::Tensor K = torch::eye(4);
  K[0][0] = k.fx;
  K[1][1] = k.fy;
  K[0][2] = k.cx;
  K[1][2] = k.cy;
  return K;
}

std::vector<BatchSpec> Stage1Batches(const std::vector<int>& lengths, int batch_size, const LoaderOptions& options,
                                     int epoch) {
  const std::vector<FrameRef> refs = Stage1Epoch(lengths, options.neighbours, options.seed, epoch);
  std::vector<BatchSpec> batches;
  for (size_t i = 0; i + static_cast<size_t>(batch_size) <= refs.size(); i += static_cast<size_t>(batch_size)) {
    BatchSpec spec;
    for (size_t j = i; j < i + static_cast<size_t>(batch_size); ++j) {
      const uint64_t s = MixSeed(options.seed, 10 + static_cast<uint64_t>(epoch),
                                 static_cast<uint64_t>(refs[j].sequence), static_cast<uint64_t>(refs[j].frame));
      int stride = 1;
      if (options.neighbours && options.max_frame_stride > 1) {
        const int room = std::min(refs[j].frame, lengths[static_cast<size_t>(refs[j].sequence)] - 1 - refs[j].frame);
        stride = 1 + static_cast<int>(MixSeed(s, 2) % static_cast<uint64_t>(options.max_frame_stride));
        stride = std::max(1, std::min(stride, room));
      }
      spec.items.push_back({refs[j], DrawAugmentParams(options.augment, s), MixSeed(s, 1), stride});
    }
    batches.push_back(std::move(spec));
  }
  return batches;
}

std::vector<BatchSpec> Stage2Batches(const Stage2Epoch& plan, const LoaderOptions& options, int epoch) {
  std::vector<BatchSpec> batches;
  for (const std::vector<SubSequence>& group : plan.groups) {
    std::vector<AugmentParams> params;
    for (const SubSequence& sub : group) {
      params.push_back(DrawAugmentParams(
          options.augment, MixSeed(options.seed, 20 + static_cast<uint64_t>(epoch), static_cast<uint64_t>(sub.sequence),
                                   static_cast<uint64_t>(sub.start))));
    }
    const int length = group.front().length;
    for (int step = 0; step < length; ++step) {
      BatchSpec spec;
      spec.sequence_start = step == 0;
      spec.step = step;
      for (size_t b = 0; b < group.size(); ++b) {
        const FrameRef ref{group[b].sequence, group[b].start + step};
        spec.items.push_back({ref, params[b],
                              MixSeed(options.seed, 30 + static_cast<uint64_t>(epoch),
                                      static_cast<uint64_t>(ref.sequence), static_cast<uint64_t>(ref.frame))});
      }
      batches.push_back(std::move(spec));
    }
  }
  return batches;
}

std::vector<BatchSpec> ShardBatches(const std::vector<BatchSpec>& global, int rank, int world) {
  std::vector<BatchSpec> local;
  local.reserve(global.size());
  for (const BatchSpec& spec : global) {
    const size_t per_rank = spec.items.size() / static_cast<size_t>(world);
    BatchSpec mine = spec;
    mine.items.assign(spec.items.begin() + static_cast<long>(per_rank * static_cast<size_t>(rank)),
                      spec.items.begin() + static_cast<long>(per_rank * static_cast<size_t>(rank + 1)));
    local.push_back(std::move(mine));
  }
  return local;
}

Batch SliceBatch(const Batch& batch, int64_t start, int64_t count) {
  auto slice = [&](const torch::Tensor& t) { return t.defined() ? t.narrow(0, start, count) : t; };
  Batch out;
  for (auto [to, from] :
       {std::pair{&out.image, &batch.image}, std::pair{&out.target, &batch.target}, std::pair{&out.prev, &batch.prev},
        std::pair{&out.next, &batch.next}, std::pair{&out.prev_target, &batch.prev_target},
        std::pair{&out.next_target, &batch.next_target}, std::pair{&out.depth, &batch.depth},
        std::pair{&out.sparse, &batch.sparse}, std::pair{&out.moving, &batch.moving}, std::pair{&out.K, &batch.K},
        std::pair{&out.target_to_prev, &batch.target_to_prev}, std::pair{&out.target_to_next, &batch.target_to_next}}) {
    *to = slice(*from);
  }
  out.ids.assign(batch.ids.begin() + start, batch.ids.begin() + start + count);
  out.sequence_start = batch.sequence_start;
  out.step = batch.step;
  return out;
}

absl::StatusOr<std::unique_ptr<BatchLoader>> BatchLoader::Start(Sources sources, std::vector<BatchSpec> plan,
                                                                const LoaderOptions& options) {
  if (options.width % 32 != 0 || options.height % 32 != 0 || options.width <= 0 || options.height <= 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("network resolution ", options.width, "x", options.height, " must be positive multiples of 32"));
  }
  for (const BatchSpec& spec : plan) {
    if (spec.items.empty()) return absl::InvalidArgumentError("empty batch in the plan");
    for (const BatchItem& item : spec.items) {
      if (item.ref.sequence < 0 || item.ref.sequence >= static_cast<int>(sources.size())) {
        return absl::InvalidArgumentError(
            absl::StrCat("plan refers to sequence ", item.ref.sequence, " of ", sources.size()));
      }
    }
  }
  std::unique_ptr<BatchLoader> loader(new BatchLoader());
  loader->sources_ = std::move(sources);
  loader->plan_ = std::move(plan);
  loader->options_ = options;
  for (int i = 0; i < std::max(1, options.workers); ++i)
    loader->workers_.emplace_back([l = loader.get()] {
      RunTorchSeriallyOnThisThread();  // batches' tensors; the training step runs in parallel
      l->Work();
    });
  return loader;
}

BatchLoader::~BatchLoader() {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    stopping_ = true;
  }
  space_.notify_all();
  ready_.notify_all();
  for (std::thread& t : workers_) t.join();
}

void BatchLoader::Work() {
  for (;;) {
    int index;
    {
      std::unique_lock<std::mutex> lock(mutex_);
      space_.wait(lock, [&] {
        return stopping_ || next_to_build_ >= size() ||
               next_to_build_ < next_to_return_ + std::max(1, options_.prefetch_batches);
      });
      if (stopping_ || next_to_build_ >= size()) return;
      index = next_to_build_++;
    }
    absl::StatusOr<Batch> batch = Build(plan_[static_cast<size_t>(index)]);
    {
      std::lock_guard<std::mutex> lock(mutex_);
      done_.emplace(index, std::move(batch));
    }
    ready_.notify_all();
  }
}

absl::StatusOr<std::optional<Batch>> BatchLoader::Next() {
  std::unique_lock<std::mutex> lock(mutex_);
  if (next_to_return_ >= size()) return std::optional<Batch>();
  ready_.wait(lock, [&] { return done_.count(next_to_return_) > 0; });
  auto it = done_.find(next_to_return_);
  absl::StatusOr<Batch> batch = std::move(it->second);
  done_.erase(it);
  ++next_to_return_;
  lock.unlock();
  space_.notify_all();
  if (!batch.ok()) return batch.status();
  return std::optional<Batch>(std::move(batch).value());
}

absl::StatusOr<std::shared_ptr<const Frame>> BatchLoader::LoadResized(FrameRef ref) {
  const auto key = std::make_pair(ref.sequence, ref.frame);
  {
    std::lock_guard<std::mutex> lock(cache_mutex_);
    if (auto it = cache_.find(key); it != cache_.end()) {
      it->second.second = ++cache_clock_;
      return it->second.first;
    }
  }
  const SequenceSource& source = *sources_[static_cast<size_t>(ref.sequence)];
  DEPTH_ASSIGN_OR_RETURN(Frame frame, source.LoadFrame(ref.frame));
  auto resized = std::make_shared<const Frame>(ResizeFrame(frame, options_.width, options_.height));
  std::lock_guard<std::mutex> lock(cache_mutex_);
  cache_[key] = {resized, ++cache_clock_};
  while (cache_.size() > static_cast<size_t>(std::max(1, options_.cache_frames))) {
    auto oldest = cache_.begin();
    for (auto it = cache_.begin(); it != cache_.end(); ++it)
      if (it->second.second < oldest->second.second) oldest = it;
    cache_.erase(oldest);
  }
  return resized;
}

absl::StatusOr<std::shared_ptr<const Frame>> BatchLoader::LoadAugmented(FrameRef ref, const AugmentParams& augment) {
  if (augment.zoom == 1) return LoadResized(ref);
  // Zoomed from the native frame, not from the cached small one: a 2x zoom of 96x320 would be blurred.
  const SequenceSource& source = *sources_[static_cast<size_t>(ref.sequence)];
  DEPTH_ASSIGN_OR_RETURN(Frame frame, source.LoadFrame(ref.frame));
  return std::make_shared<const Frame>(ResizeFrame(ZoomFrame(frame, augment.zoom), options_.width, options_.height));
}

absl::StatusOr<Batch> BatchLoader::Build(const BatchSpec& spec) {
  std::vector<torch::Tensor> image, target, prev, next, prev_t, next_t, depth, sparse, moving, seen, K;
  bool any_unseen = false;
  std::vector<torch::Tensor> to_prev, to_next;
  bool all_posed = options_.neighbours;
  Batch batch;
  const int h = options_.height, w = options_.width;
  auto image_pair = [&](const Frame& f, const AugmentParams& a, std::vector<torch::Tensor>* in,
                        std::vector<torch::Tensor>* clean) {
    clean->push_back(ImageToTensor(f.rgb));
    in->push_back(a.jitter ? ImageToTensor(ApplyColorJitter(f.rgb, a)) : clean->back());
  };
  for (const BatchItem& item : spec.items) {
    const SequenceSource& source = *sources_[static_cast<size_t>(item.ref.sequence)];
    const int stride = std::max(1, item.stride);
    if (item.ref.frame < 0 || item.ref.frame >= source.num_frames() ||
        (options_.neighbours && (item.ref.frame < stride || item.ref.frame + stride >= source.num_frames()))) {
      return absl::OutOfRangeError(
          absl::StrCat("frame ", item.ref.frame, " of ", source.name(), " has no room for the requested neighbours"));
    }
    DEPTH_ASSIGN_OR_RETURN(std::shared_ptr<const Frame> centre, LoadAugmented(item.ref, item.augment));
    Frame f = item.augment.flip ? FlipFrame(*centre) : *centre;
    image_pair(f, item.augment, &image, &target);
    depth.push_back(f.depth.empty() ? torch::zeros({1, h, w}) : MapToTensor(f.depth));
    moving.push_back(f.moving_mask.empty() ? torch::zeros({1, h, w}) : MapToTensor(f.moving_mask));
    // One mask for the frame and its neighbours: one source, one camera, one augmentation.
    any_unseen = any_unseen || !f.seen.empty();
    seen.push_back(f.seen.empty() ? torch::ones({1, h, w}) : MapToTensor(f.seen));
    K.push_back(IntrinsicsTensor(f.camera));
    if (options_.sparse) {
      DEPTH_ASSIGN_OR_RETURN(cv::Mat s, MakeSparseDepth(f, *options_.sparse, item.sparse_seed));
      sparse.push_back(MapToTensor(s));
    }
    if (options_.neighbours) {
      for (int offset : {-stride, stride}) {
        DEPTH_ASSIGN_OR_RETURN(std::shared_ptr<const Frame> n,
                               LoadAugmented({item.ref.sequence, item.ref.frame + offset}, item.augment));
        const Frame nf = item.augment.flip ? FlipFrame(*n) : *n;
        image_pair(nf, item.augment, offset < 0 ? &prev : &next, offset < 0 ? &prev_t : &next_t);
        if (centre->camera_to_world && n->camera_to_world) {
          cv::Matx44d motion = n->camera_to_world->inv() * *centre->camera_to_world;
          // A mirrored image pair moved by the mirrored motion S T S, S = diag(-1, 1, 1, 1).
          if (item.augment.flip) {
            const cv::Matx44d mirror(-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1);
            motion = mirror * motion * mirror;
          }
          float values[16];
          for (int k = 0; k < 16; ++k) values[k] = static_cast<float>(motion.val[k]);  // row-major
          (offset < 0 ? to_prev : to_next).push_back(torch::from_blob(values, {4, 4}, torch::kFloat32).clone());
        } else {
          all_posed = false;
        }
      }
    }
    batch.ids.push_back(f.id);
  }
  batch.image = torch::stack(image);
  batch.target = torch::stack(target);
  batch.depth = torch::stack(depth);
  batch.moving = torch::stack(moving);
  if (any_unseen) batch.seen = torch::stack(seen);
  batch.K = torch::stack(K);
  if (!sparse.empty()) batch.sparse = torch::stack(sparse);
  if (options_.neighbours) {
    batch.prev = torch::stack(prev);
    batch.next = torch::stack(next);
    batch.prev_target = torch::stack(prev_t);
    batch.next_target = torch::stack(next_t);
    if (all_posed) {
      batch.target_to_prev = torch::stack(to_prev);
      batch.target_to_next = torch::stack(to_next);
    }
  }
  batch.sequence_start = spec.sequence_start;
  batch.step = spec.step;
  return batch;
}

}  // namespace depth
