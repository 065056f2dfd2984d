// The serving engine, without gRPC: it owns the model registry, the session manager, the session
// store and its writer, the batcher, the frame pipeline and the drain, and server/ only maps RPCs
// onto it. Every call returns at once; work that waits (a forward pass, the store, a frame still in
// flight) continues on the engine's threads and ends in a callback:
//
//   frame pool      decode -> (stream's admit hook) -> batcher -> encode -> answer callback
//   store pool      resumes and closes that read or remove a snapshot in the store
//   snapshot writer periodic copies and drain hand-offs (core/serving/snapshot_writer.h)
//   housekeeping    eviction of expired sessions, model rescans
//
// So a slow or stopped store delays only what needs the store (a resume from it, a close, the
// snapshots themselves), never a stream's frames or a Predict.
#pragma once

#include <opencv2/core.hpp>

#include <atomic>
#include <functional>
#include <memory>
#include <set>
#include <string>
#include <thread>

#include "absl/base/thread_annotations.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "absl/synchronization/notification.h"
#include "absl/time/time.h"
#include "core/serving/adaptation_worker.h"
#include "core/serving/batcher.h"
#include "core/serving/frame_codec.h"
#include "core/serving/metrics.h"
#include "core/serving/model_registry.h"
#include "core/serving/session.h"
#include "core/serving/session_store.h"
#include "core/serving/snapshot_writer.h"
#include "core/serving/work_pool.h"
#include "core/util/log_limiter.h"
#include "depth/v1/depth_service.pb.h"

namespace depth {

struct ServingCoreOptions {
  SessionLimits sessions;
  BatcherOptions batcher;                                       // concurrency: the core's open streams
  CodecLimits limits;                                           // image size and sparse point bounds per frame
  QueuePolicy default_policy = QueuePolicy::kBlock;             // for sessions that do not choose one
  int drop_queue_frames = 2;                                    // DROP_OLDEST: frames kept waiting per session
  int decode_threads = 2;                                       // the frame pool
  bool reduced_jpeg_decode = true;                              // large JPEGs decode at the scale the model needs
  int snapshot_every_frames = 0;                                // periodic copies to the store (0: on drain only)
  int max_queued_snapshots = 256;                               // the snapshot writer's bound
  absl::Duration housekeeping_every = absl::Milliseconds(200);  // 0: no housekeeping thread (tests)
  absl::Duration reload_every = absl::ZeroDuration();           // model rescans (0: never)
  AdaptationWorkerOptions adaptation;  // the worker adapting sessions' steps run on (sessions.max_adapting_sessions)
};

// What a stream's frame came to. The forward pass may have run (state_advanced) even where the
// frame failed afterwards (its answer could not be encoded): the session's counters must then
// advance too.
struct FrameResult {
  absl::Status status;
  bool state_advanced = false;
  v1::DepthFrame answer;   // encoded, with timing and scale; frame_index set
  cv::Mat depth_at_model;  // CV_32FC1, for the replay copy (SessionStream::CommitAnswer)
};

class ServingCore {
 public:
  using Clock = std::function<absl::Time()>;
  // `registry` scanned; `store` (and `fallback`, beside a shared store) may be null. Restores what
  // a private store holds (`problems` lists what it could not). `clock`: sessions' idle and resume
  // times, the batcher's queue times, model rescans (tests: a fake clock).
  static absl::StatusOr<std::unique_ptr<ServingCore>> Create(
      ServingCoreOptions options, std::unique_ptr<ModelRegistry> registry, SnapshotKeys keys,
      std::unique_ptr<SessionStore> store = nullptr, std::unique_ptr<SessionStore> fallback = nullptr,
      Clock clock = [] { return absl::Now(); }, std::vector<std::string>* problems = nullptr);
  ~ServingCore();  // finishes queued frames and snapshots, then joins its threads

  ModelRegistry& registry() { return *registry_; }
  SessionManager& sessions() { return *sessions_; }
  ServingMetrics& metrics() { return *metrics_; }
  const ServingMetrics& metrics() const { return *metrics_; }
  const ServingCoreOptions& options() const { return options_; }
  const SessionStore* store() const { return store_.get(); }
  SnapshotWriter* snapshot_writer() { return writer_.get(); }

  // Open streams: the batcher's company and what a drain waits for.
  void StreamOpened() ABSL_LOCKS_EXCLUDED(count_mutex_);
  void StreamClosed() ABSL_LOCKS_EXCLUDED(count_mutex_);
  int active_streams() const ABSL_LOCKS_EXCLUDED(count_mutex_);
  // Whether every stream ended before `deadline` (an event wait: StreamClosed wakes it).
  bool WaitForStreamsToEnd(absl::Time deadline) ABSL_LOCKS_EXCLUDED(count_mutex_);

  // --- Sessions ----------------------------------------------------------------------------------
  absl::StatusOr<std::shared_ptr<Session>> Open(const v1::SessionOptions& options, const std::string& owner);
  struct Resumed {
    std::shared_ptr<Session> session;
    SessionManager::ResumeOrigin origin;
  };
  // Loads from the store if needed (store pool), then waits, without blocking a thread, until a
  // frame a broken stream left in the forward pass has its answer committed (its answer is then in
  // the progress and replay). UNAVAILABLE while draining into a store. `done` runs on an engine
  // thread, never inline (a stream may call this under its own lock).
  void Resume(const std::string& id, const std::string& token, const std::string& owner,
              std::function<void(absl::StatusOr<Resumed>)> done);
  // The snapshot after the frame in flight, if any (a snapshot taken between a frame's state write
  // and its answer would carry the state after that frame with the index before it).
  void Export(const std::string& id, const std::string& owner,
              std::function<void(absl::StatusOr<v1::SessionSnapshot>)> done);
  // On the store pool (the stored copy is removed too).
  void Close(const std::string& id, const std::string& owner, std::function<void(absl::StatusOr<bool>)> done);
  absl::StatusOr<std::shared_ptr<Session>> Import(const std::string& blob, const std::string& owner);
  void Describe(const Session& session, bool with_token, v1::SessionInfo* info) const;
  void Describe(const ServedModel& model, v1::ModelInfo* info) const;

  // --- Frames ------------------------------------------------------------------------------------
  // One frame of a stream: `admit` runs on the frame pool after decoding (the stream checks what
  // needs its own lock: the image size; a non-OK status ends the frame), `done` on the frame pool
  // with the result; the session counts the frame in progress until `done` has returned.
  void RunStreamFrame(std::shared_ptr<Session> session, std::shared_ptr<const v1::Frame> frame,
                      std::function<absl::Status(int width, int height)> admit, std::function<void(FrameResult)> done);
  // Stateless: one frame through the model's learned initial state.
  void Predict(std::shared_ptr<const v1::PredictRequest> request, std::function<void(FrameResult)> done);
  // After a stream committed an answer: the periodic copy, taken now and queued for the writer.
  void SnapshotIfDue(const Session& session);

  // --- Drain -------------------------------------------------------------------------------------
  // A stream that hands its session off when a drain asks (HandOffWhenIdle must not block).
  class Drainable {
   public:
    virtual ~Drainable() = default;
    virtual void HandOffWhenIdle() = 0;
  };
  // Registered while the stream is open; Unregister returns once no drain is calling it.
  class Registration;
  std::shared_ptr<Registration> Register(Drainable* stream);
  void Unregister(const std::shared_ptr<Registration>& registration);
  // Refuse new sessions; with a store, ask every stream to hand its session off once idle.
  void StartDraining();
  bool draining() const { return draining_; }
  bool drains_into_store() const { return draining_ && sessions_->has_store(); }
  // Snapshot now, write on the snapshot writer; `done` (an engine thread, never inline): the store
  // (or the fallback) holds it and the session has left this replica, or why not (it is served on).
  void HandOff(std::shared_ptr<Session> session, std::function<void(absl::Status)> done);
  // The drain's end: waits for queued writes, hands off every session still held. Returns the
  // sessions stored during the drain, the streams' hand-offs included.
  int FinishDrain();
  int handed_off() const { return handed_off_; }

  // Evicts expired sessions and rescans models when due (the housekeeping thread's round).
  void Housekeep();

 private:
  ServingCore(ServingCoreOptions options, Clock clock);
  struct Prepared;
  struct Job;
  absl::StatusOr<Prepared> Prepare(const v1::Frame& frame, const ServedModel& model, Session* session) const;
  void RunFrame(Job job);
  void Answer(const Job& job, const Prepared& prepared, absl::StatusOr<InferenceResult> result);
  void LogStoreError(const std::string& id, const absl::Status& status);
  // One blank frame of each model's newest version through the batcher, on its threads: kernels that
  // fix their thread count when first built (oneDNN's int8 convolutions) are built for the count that
  // serves, before any client's frame (the registry's own warm-up runs on a serial loading thread).
  void WarmUpOnBatcher();

  const ServingCoreOptions options_;
  const Clock clock_;
  // Declared in the order they are built; destroyed in reverse: the batcher first (its callbacks
  // post to the frame pool), then the pools (their tasks use the writer, metrics and sessions).
  std::unique_ptr<ModelRegistry> registry_;
  std::unique_ptr<SessionStore> store_;
  std::unique_ptr<SessionStore> fallback_;
  std::unique_ptr<SessionManager> sessions_;
  std::unique_ptr<ServingMetrics> metrics_;
  LogLimiter store_error_log_{absl::Seconds(10)};  // snapshot failures: one line per 10 s
  std::unique_ptr<SnapshotWriter> writer_;         // null without a store
  std::unique_ptr<WorkPool> store_pool_;
  std::unique_ptr<WorkPool> frame_pool_;
  std::unique_ptr<AdaptationWorker> adaptation_;  // null when no session may adapt
  std::unique_ptr<Batcher> batcher_;
  std::atomic<bool> draining_{false};
  mutable absl::Mutex count_mutex_;
  int active_streams_ ABSL_GUARDED_BY(count_mutex_) = 0;
  absl::CondVar streams_ended_;  // signalled when the last stream closes
  std::atomic<int> handed_off_{0};
  absl::Mutex streams_mutex_;  // the registrations; never held while calling into a stream
  std::set<std::shared_ptr<Registration>> streams_ ABSL_GUARDED_BY(streams_mutex_);
  absl::Time last_reload_;  // the housekeeping thread's only
  absl::Notification stop_housekeeping_;
  std::thread housekeeping_;
};

}  // namespace depth
