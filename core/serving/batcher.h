// Cross-session batching: a worker thread collects at most one pending frame from each of up to
// max_batch sessions of the same model version, waits at most max_queue_delay after the first, stacks
// frames and recurrent states, runs one forward pass and scatters depths and new states back. One
// request per session at a time (SessionStream keeps one frame in flight; Submit refuses a second),
// so per-session order holds. A session's state lock is held only to read and write its state,
// never during the forward pass.
#pragma once

#include <torch/torch.h>

#include <atomic>
#include <cstdint>
#include <deque>
#include <functional>
#include <memory>
#include <optional>
#include <set>
#include <thread>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"
#include "core/serving/session.h"
#include "core/util/thread_count_chooser.h"

namespace depth {

struct BatcherOptions {
  int max_batch = 8;                                       // requests per forward pass
  absl::Duration max_queue_delay = absl::Milliseconds(2);  // the oldest request waits at most this for company
  // Forward passes in parallel, each with its own OpenMP pool of the intra-op threads: more pool
  // threads than CPUs make libgomp stop spinning between kernels (core/util/threads.h).
  int workers = 1;
  // How many requests could be pending at most right now (the server: its open streams). A batch
  // goes as soon as that many are queued, so a lone stream never waits max_queue_delay for company
  // that cannot come. Unset: always wait up to max_queue_delay for a full batch.
  std::function<int()> concurrency;
  // Size each pass's thread team, up to choose_threads_up_to, to the CPUs other processes leave
  // free (core/util/thread_count_chooser.h); 0 or 1: every pass runs on the worker thread's count.
  int choose_threads_up_to = 0;
  // An adapting session's step became due with the frame just answered (the serving core hands it
  // to its adaptation worker). Unset: due steps wait for whoever runs them.
  std::function<void(std::shared_ptr<Session>)> adaptation_due;
  // What queue times are measured on (tests: a fake clock; the forward pass is timed on real time).
  std::function<absl::Time()> clock = [] { return absl::Now(); };
};

struct InferenceResult {
  torch::Tensor depth;  // [H, W] metres at the model resolution, CPU float32
  int batch_size = 0;
  int64_t queue_us = 0, infer_us = 0;
  // Self-supervised sessions: the session's metric scale after this frame (depth is multiplied by it
  // once measured); nullopt for metric models and stateless requests.
  std::optional<ScaleTracker::State> scale;
};

struct InferenceRequest {
  std::shared_ptr<Session> session;          // stateful: reads and advances its state
  std::shared_ptr<const ServedModel> model;  // stateless requests (session == nullptr) name the model
  torch::Tensor image;                       // [3, H, W] float RGB in [0, 1] at the model resolution
  // [1, H, W] metres or undefined: a completion model's input; a self-supervised session's evidence
  // for its metric scale.
  torch::Tensor sparse;
  // What the vehicle knows of its motion at this frame: a self-supervised session measures its metric
  // scale on it (Session::AdmitOdometry has checked it).
  std::optional<OdometryReading> odometry;
  std::function<void(absl::StatusOr<InferenceResult>)> done;  // called on a batcher thread
};

class Batcher {
 public:
  explicit Batcher(BatcherOptions options);
  ~Batcher();  // finishes queued requests, then joins

  // FAILED_PRECONDITION (through done) for a session that already has a request queued or running.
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
  absl::Time Now() const { return options_.clock ? options_.clock() : absl::Now(); }
  // Takes the next batch: the oldest request and whatever queued requests can join it.
  std::vector<Pending> TakeBatchLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_);
  // The batch's sessions may submit again.
  void Release(const std::vector<InferenceRequest>& batch) ABSL_LOCKS_EXCLUDED(mutex_);
  // An adapting session's decoder for its frame (null: the shared one); throws if it cannot be had.
  static OnlineAdapter::Answering AdaptedDecoder(const InferenceRequest& request);
  // The full-resolution disparity [B, 1, H, W] of each row, through its session's decoder.
  static torch::Tensor DecodeRows(DepthNetImpl& net, const EncodedFrame& encoded,
                                  const std::vector<OnlineAdapter::Answering>& adapted);

  const BatcherOptions options_;
  absl::Mutex mutex_;
  absl::CondVar wake_;
  std::deque<Pending> queue_ ABSL_GUARDED_BY(mutex_);
  std::set<const Session*> busy_ ABSL_GUARDED_BY(mutex_);  // sessions with a request queued or running
  bool stopping_ ABSL_GUARDED_BY(mutex_) = false;
  std::vector<std::thread> workers_;
  std::unique_ptr<ThreadCountChooser> threads_;  // null: no choice
  std::atomic<int64_t> batches_{0}, frames_{0};
};

}  // namespace depth
