// Cross-session batching: a worker thread collects at most one pending frame from each of up to
// max_batch sessions of the same model version, waits at most max_queue_delay after the first, stacks
// frames and recurrent states, runs one forward pass and scatters depths and new states back. Callers
// (the server's stream handlers) keep one frame in flight per session, so per-session order holds.
#pragma once

#include <torch/torch.h>

#include <condition_variable>
#include <cstdint>
#include <deque>
#include <functional>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "core/serving/session.h"

namespace depth {

struct BatcherOptions {
  int max_batch = 8;
  absl::Duration max_queue_delay = absl::Milliseconds(2);
  int workers = 1;  // forward passes in parallel (each uses the intra-op thread pool)
  // How many requests could be pending at most right now (the server: its open streams). A batch
  // goes as soon as that many are queued, so a lone stream never waits max_queue_delay for company
  // that cannot come. Unset: always wait up to max_queue_delay for a full batch.
  std::function<int()> concurrency;
};

struct InferenceResult {
  torch::Tensor depth;  // [H, W] metres at the model resolution, CPU float32
  int batch_size = 0;
  int64_t queue_us = 0, infer_us = 0;
};

struct InferenceRequest {
  std::shared_ptr<Session> session;           // stateful: reads and advances its state
  std::shared_ptr<const ServedModel> model;   // stateless requests (session == nullptr) name the model
  torch::Tensor image;                        // [3, H, W] float RGB in [0, 1] at the model resolution
  torch::Tensor sparse;                       // [1, H, W] metres (completion) or undefined
  std::function<void(absl::StatusOr<InferenceResult>)> done;  // called on a batcher thread
};

class Batcher {
 public:
  explicit Batcher(BatcherOptions options);
  ~Batcher();  // finishes queued requests, then joins

  void Submit(InferenceRequest request);
  // Runs a batch synchronously on the calling thread (tests: batched vs unbatched).
  void RunBatch(std::vector<InferenceRequest> batch);
  int64_t batches() const { return batches_; }
  int64_t frames() const { return frames_; }

 private:
  struct Pending {
    InferenceRequest request;
    absl::Time enqueued;
  };
  void Work();

  BatcherOptions options_;
  std::mutex mutex_;
  std::condition_variable wake_;
  std::deque<Pending> queue_;
  bool stopping_ = false;
  std::vector<std::thread> workers_;
  std::atomic<int64_t> batches_{0}, frames_{0};
};

}  // namespace depth
