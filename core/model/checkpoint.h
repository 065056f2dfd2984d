// The checkpoint file: model configuration, weights (including the learned initial state), an
// optional pose network, optional extra tensors (optimizer state), and training metadata, with a
// CRC-32 over the whole file. Layout in proto/depth/v1/checkpoint.proto. Loading checks magic,
// version, lengths, checksum, configuration and every tensor's name, type and shape, and answers
// a clear absl::Status on any mismatch: a bad file never crashes the process.
#pragma once

#include <torch/torch.h>

#include <map>
#include <string>

#include "absl/status/statusor.h"
#include "core/model/depth_net.h"
#include "core/model/pose_net.h"
#include "depth/v1/checkpoint.pb.h"

namespace depth {

// How floating-point weights are stored. FLOAT16 halves the file; INT8 quarters it (weights with
// at least 4096 elements quantised symmetrically with one step per output channel, the rest in
// float16) for shipped models that must fit a size budget. Both are widened back to float32 on load.
enum class StoragePrecision { kFloat32, kFloat16, kInt8 };

struct CheckpointWriteOptions {
  StoragePrecision precision = StoragePrecision::kFloat32;
  // Pose network to store with the depth network (training resumes need it; serving does not).
  PoseNet* pose = nullptr;
  // Extra named tensors (optimizer state, RNG state) stored as given, always full precision.
  std::map<std::string, torch::Tensor> extra;
};

struct LoadedCheckpoint {
  v1::CheckpointHeader header;  // configuration, metadata and the tensor table
  DepthNet net{nullptr};        // built from header.model(), weights loaded
  PoseNet pose{nullptr};        // null unless the file holds one
  std::map<std::string, torch::Tensor> extra;
};

// Writes atomically (temporary file, then rename), so a crash never leaves a half-written file
// under `path`.
absl::Status SaveCheckpoint(const std::string& path, DepthNet& net, const v1::TrainingMetadata& training,
                            const CheckpointWriteOptions& options = {});

// A checkpoint's contents after every check that needs no network: framing, checksum, header,
// model configuration, and each stored tensor's type, byte range and INT8 scales (INT8 tensors come
// back widened to float32). `path` only names the file in messages. LoadCheckpoint builds on it;
// the fuzz target tests/fuzz/fuzz_checkpoint_parse.cc drives it with hostile bytes.
struct CheckpointContents {
  v1::CheckpointHeader header;
  std::map<std::string, torch::Tensor> tensors;  // by stored name ("depth.…", "pose.…", "extra.…")
};
absl::StatusOr<CheckpointContents> ParseCheckpoint(const std::string& bytes, const std::string& path);

// Reads, verifies and builds the networks on `device`.
absl::StatusOr<LoadedCheckpoint> LoadCheckpoint(const std::string& path, const torch::Device& device = torch::kCPU);

// Reads and verifies only the header (checksum included): for tools that describe a model.
absl::StatusOr<v1::CheckpointHeader> ReadCheckpointHeader(const std::string& path);

}  // namespace depth
