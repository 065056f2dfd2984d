// The models a server serves: every checkpoint in a model directory, by name (the file stem up to an
// optional "@version" suffix) and version (from the checkpoint's metadata). Rescan() loads new files;
// the newest version of a name serves new sessions while sessions pinned to older versions keep theirs
// (they hold a shared_ptr to the version they opened on).
#pragma once

#include <torch/torch.h>

#include <map>
#include <memory>
#include <string>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "core/adapt/online_adapter.h"
#include "core/model/depth_net.h"
#include "core/model/inference_precision.h"
#include "depth/v1/checkpoint.pb.h"

namespace depth {

struct ServedModel {
  std::string name, version, path;
  v1::CheckpointHeader header;
  // Eval mode, on the serving device. Mutable: forward() is non-const in LibTorch, but in eval mode
  // under NoGradGuard it changes nothing, so concurrent batches may share it.
  mutable DepthNet net{nullptr};
  torch::Device device{torch::kCPU};
  InferencePrecision precision = InferencePrecision::kFloat32;  // how the batcher runs it
  bool metric() const { return header.model().setting() != v1::SELF_SUPERVISED; }
  // Self-supervised sessions that send odometry get their metric scale from it: the motion between
  // frames is found by aligning them through the predicted depth (core/geometry/motion_alignment.h).
  bool odometry() const { return !metric(); }
  int width() const { return header.model().input_width(); }
  int height() const { return header.model().input_height(); }
  // Online adaptation (core/adapt/online_adapter.h): the decoder's float32 weights every adapting
  // session starts from, and the pose network its view synthesis needs (prepared as net; null for a
  // completion model without one: it adapts on its sparse input alone). Null weights: the model
  // does not support adaptation (a self-supervised file without a pose network, a supervised model).
  std::shared_ptr<const DecoderWeights> adaptation_weights;
  mutable PoseNet pose{nullptr};
  bool adapts() const { return adaptation_weights != nullptr; }
};

class ModelRegistry {
 public:
  // warm_up_batch: each model loaded runs one forward pass at every batch size up to this (0: none),
  // so that no client's frame pays for the first pass at a size (allocations, kernel set-up).
  ModelRegistry(std::string directory, torch::Device device,
                InferencePrecision precision = InferencePrecision::kFloat32, int warm_up_batch = 0)
      : directory_(std::move(directory)), device_(device), precision_(precision), warm_up_batch_(warm_up_batch) {}

  // Loads checkpoints not seen before (by path and modification time). Returns how many were added.
  // A file that fails to load is reported and skipped, unless nothing at all is loadable.
  absl::StatusOr<int> Rescan();
  // Files the last scans could not load, path -> why (a corrupted or truncated checkpoint offered for
  // hot reload is skipped; the versions already loaded keep serving).
  std::map<std::string, std::string> LoadErrors() const;
  // Adds a model directly (tests, tools).
  void Add(std::shared_ptr<const ServedModel> model);

  // The newest version of `name` ("" = the default model: the first name in sorted order, or the one
  // set with SetDefault).
  absl::StatusOr<std::shared_ptr<const ServedModel>> Latest(const std::string& name) const;
  // A specific version (for imported sessions).
  absl::StatusOr<std::shared_ptr<const ServedModel>> Find(const std::string& name, const std::string& version) const;
  std::vector<std::shared_ptr<const ServedModel>> LatestOfEach() const;
  std::vector<std::string> Versions(const std::string& name) const;
  void SetDefault(const std::string& name);
  std::string DefaultName() const;

 private:
  std::string directory_;
  torch::Device device_;
  InferencePrecision precision_;
  int warm_up_batch_ = 0;
  mutable absl::Mutex mutex_;  // never held while a model loads
  // name -> versions, oldest first
  std::map<std::string, std::vector<std::shared_ptr<const ServedModel>>> models_ ABSL_GUARDED_BY(mutex_);
  std::map<std::string, int64_t> seen_ ABSL_GUARDED_BY(mutex_);             // path -> mtime
  std::map<std::string, std::string> load_errors_ ABSL_GUARDED_BY(mutex_);  // path -> why it was skipped
  std::string default_ ABSL_GUARDED_BY(mutex_);
};

// Loads one checkpoint as a served model.
absl::StatusOr<std::shared_ptr<const ServedModel>> LoadServedModel(
    const std::string& path, const std::string& name, torch::Device device,
    InferencePrecision precision = InferencePrecision::kFloat32);

}  // namespace depth
