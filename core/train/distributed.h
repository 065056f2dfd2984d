// Data-parallel training across processes on LibTorch's c10d: a TCPStore rendezvous and a Gloo process
// group (CPU tensors; a CUDA LibTorch would use NCCL the same way). Launched like torchrun: RANK,
// WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT. One process per device; every rank runs the same
// schedule on its own slice of each global batch, gradients are averaged after every backward pass in
// buckets, rank 0 writes checkpoints and logs.
#pragma once

#include <ATen/core/Tensor.h>

#include <chrono>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace c10d {
class ProcessGroupGloo;
class Store;
}  // namespace c10d

namespace depth {

struct DistributedOptions {
  int rank = 0;
  int world_size = 1;
  int local_rank = 0;
  std::string master_addr = "127.0.0.1";
  int master_port = 29500;
  // How long a collective (and the rendezvous) waits for the other ranks before failing. It must cover
  // rank 0's validation passes, during which the others wait.
  std::chrono::milliseconds timeout = std::chrono::minutes(10);
  // Gradients are all-reduced in buckets of at most this many bytes (one call per bucket, not per
  // tensor); a tensor larger than a bucket (the ConvLSTM's gates) is reduced on its own, in place.
  int64_t bucket_bytes = 25 << 20;
};

// Reads torchrun's variables; a variable that is unset keeps `defaults`' value. Malformed values and
// inconsistent ones (RANK >= WORLD_SIZE, a port outside 1-65535) are INVALID_ARGUMENT naming the variable.
absl::StatusOr<DistributedOptions> DistributedOptionsFromEnv(DistributedOptions defaults = {});
absl::Status ValidateDistributedOptions(const DistributedOptions& options);

// What the collectives cost, for the progress line and PERFORMANCE.md.
struct CollectiveStats {
  int64_t calls = 0;
  int64_t bytes = 0;   // tensor bytes all-reduced (each rank's contribution)
  double seconds = 0;  // wall time inside collectives, waiting for slower ranks included
};

// A process group of `world_size` ranks. With world_size 1 every operation is a no-op, so the trainer
// has one code path. Not thread-safe: one trainer thread calls it.
class DistributedGroup {
 public:
  // Rendezvous: rank 0 serves the TCPStore on master_port, every rank connects, the Gloo group forms.
  // Fails (DEADLINE_EXCEEDED / UNAVAILABLE with the address) when a rank does not arrive in time.
  static absl::StatusOr<std::unique_ptr<DistributedGroup>> Connect(const DistributedOptions& options);
  static std::unique_ptr<DistributedGroup> Single();
  ~DistributedGroup();

  int rank() const { return options_.rank; }
  int world_size() const { return options_.world_size; }
  bool is_main() const { return options_.rank == 0; }
  const DistributedOptions& options() const { return options_; }

  // Rank 0's values into every rank's tensors, in place (bucketed).
  absl::Status Broadcast(const std::vector<at::Tensor>& tensors);
  // Every tensor replaced by the mean over ranks, in place (bucketed). Tensors must be contiguous and
  // listed in the same order with the same shapes on every rank.
  absl::Status AllReduceMean(const std::vector<at::Tensor>& tensors);
  // The gradients of `parameters` averaged over ranks; parameters without a gradient are skipped (the
  // same ones on every rank: the schedule is the same).
  absl::Status AverageGradients(const std::vector<at::Tensor>& parameters);
  // Concatenation along dim 0 of every rank's `local` (same shape on every rank), in rank order.
  absl::StatusOr<at::Tensor> AllGather(const at::Tensor& local);

  const CollectiveStats& stats() const { return stats_; }

 private:
  explicit DistributedGroup(DistributedOptions options);
  absl::Status Bucketed(const std::vector<at::Tensor>& tensors, bool broadcast);

  DistributedOptions options_;
  c10::intrusive_ptr<c10d::Store> store_;
  c10::intrusive_ptr<c10d::ProcessGroupGloo> group_;
  CollectiveStats stats_;
};

}  // namespace depth
