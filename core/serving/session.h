// Depth sessions: one client's ConvLSTM state, pinned to the model version it opened on, with the
// lifecycle the server exposes (create, resume after a dropped stream, reset, close, export/import,
// eviction when idle, a hard cap). No gRPC here: server/ maps these to RPCs and statuses.
#pragma once

#include <torch/torch.h>
#include <opencv2/core.hpp>

#include <atomic>
#include <cstdint>
#include <deque>
#include <functional>
#include <limits>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"
#include "core/adapt/online_adapter.h"
#include "core/data/client_camera.h"
#include "core/data/lens_camera.h"
#include "core/geometry/metric_scale.h"
#include "core/model/conv_lstm.h"
#include "core/serving/model_registry.h"
#include "core/serving/session_store.h"

namespace depth {

using SessionCamera = ClientCamera;  // all 0 = the model's

// The session camera's depth factor for a model (core/model/model_config.h CameraDepthScale).
double CameraDepthScale(const ServedModel& model, const SessionCamera& camera);

// The intrinsics of a session's frames at width x height: the client's camera when it gave one, else
// the model's training camera (what the road-plane scale back-projects with).
CameraIntrinsics SessionIntrinsics(const ServedModel& model, const SessionCamera& camera, int width, int height);

// How a session's frames are queued and answered: fixed when the session opens, kept by every
// stream that resumes it (and by its snapshots).
enum class QueuePolicy { kBlock, kDropOldest };
struct StreamSettings {
  QueuePolicy queue_policy = QueuePolicy::kBlock;
  int output_width = 0, output_height = 0;      // 0: the input image's size
  int depth_format = 0;                         // the wire's DepthFormat number (server/ encodes answers)
  double camera_height_m = 0;                   // self-supervised: the camera above the road (0: not given)
  double camera_pitch_deg = 0;                  // and its optical axis below the horizon (degrees)
  std::optional<AdaptationOptions> adaptation;  // set: the session adapts online (core/adapt/online_adapter.h)
};

// One client's session. Two locks, for two jobs that must not wait for each other:
//  - progress_mutex_ (short): frame counters, the image size, the replay copy of the last answer.
//    gRPC threads take it (GetSession, frame admission); it is never held across a forward pass.
//  - state_mutex_: the recurrent state, read before and written after a forward pass by the
//    batcher; held only to copy tensor handles, never during the pass itself.
class Session {
 public:
  // `adapter`: the session's online adaptation, required when settings.adaptation is set.
  Session(std::string id, std::string resume_token, std::string owner, std::shared_ptr<const ServedModel> model,
          SessionCamera camera, StreamSettings settings = {}, std::unique_ptr<OnlineAdapter> adapter = nullptr);

  const std::string& id() const { return id_; }
  const std::string& resume_token() const { return resume_token_; }
  const std::string& owner() const { return owner_; }
  const std::shared_ptr<const ServedModel>& model() const { return model_; }
  const SessionCamera& camera() const { return camera_; }
  const StreamSettings& settings() const { return settings_; }
  // Adapting sessions: the decoder copy that learns from the stream (thread-safe itself); null when
  // the session is frozen. ResetState resets it; Save and Restore carry it.
  OnlineAdapter* adapter() const { return adapter_.get(); }

  // Where a client gave its camera, frames reach the network through the model's own camera
  // (FrameRectifier::ToCamera): the lens undistorted, the frame resampled to the focal length the
  // model trained with, cropped or padded to its field of view, the hood never shown; answers go
  // back onto the frame's pixels through answer_map (for the answer's size), NaN where the view
  // does not see them. Built for the first frame's size (then pinned), or null without a camera.
  struct CanonicalView {
    FrameRectifier rectifier;
    FrameRectifier::AnswerMap answer_map;  // the network's depth map -> the answer's pixels
    SessionCamera model_camera;            // the network input's camera (the trained one), normalised
  };
  absl::StatusOr<std::shared_ptr<const CanonicalView>> CanonicalViewFor(int width, int height, cv::Size model_input,
                                                                        cv::Size answer)
      ABSL_LOCKS_EXCLUDED(view_mutex_);
  // The camera the network's input shows: the canonical view's once built, else the client's.
  SessionCamera model_camera() const ABSL_LOCKS_EXCLUDED(view_mutex_);

  struct Progress {
    int64_t next_frame_index = 0;  // frames must arrive with index >= this
    int64_t frames_processed = 0;
  };
  Progress progress() const ABSL_LOCKS_EXCLUDED(progress_mutex_);
  // The first frame fixes the session's image size; later frames must have it (INVALID_ARGUMENT).
  absl::Status PinImageSize(int64_t frame_index, int width, int height) ABSL_LOCKS_EXCLUDED(progress_mutex_);
  // Frame `frame_index` was answered: counters advance and `answer` (opaque bytes, may be empty; the
  // server keeps a compact form it can re-encode, see CompactAnswer in server/depth_service.cc) is
  // kept for a client whose stream breaks before it arrives.
  void CommitAnswer(int64_t frame_index, std::string answer) ABSL_LOCKS_EXCLUDED(progress_mutex_);
  // The kept answer if it is the one for `frame_index`.
  std::optional<std::string> AnswerFor(int64_t frame_index) const ABSL_LOCKS_EXCLUDED(progress_mutex_);
  // Frames between the start of their work (decode, forward pass, encode) and their committed or
  // failed answer. A stream that resumes the session continues once none is left (WhenSettled), so
  // that the next_frame_index it reports and the answer it replays match the recurrent state: a
  // client that dropped while its frame was in the forward pass gets that answer, not a refusal.
  void FrameStarted() ABSL_LOCKS_EXCLUDED(progress_mutex_);
  void FrameEnded() ABSL_LOCKS_EXCLUDED(progress_mutex_);
  // Runs `then` once no frame is in progress: at once on this thread when none is, else on the
  // thread whose FrameEnded settles the session (after its locks are released). Never blocks.
  void WhenSettled(std::function<void()> then) ABSL_LOCKS_EXCLUDED(progress_mutex_);
  int frames_in_progress() const ABSL_LOCKS_EXCLUDED(progress_mutex_);

  // A frame's odometry reading must be able to follow the last admitted one (CheckOdometryFollows):
  // INVALID_ARGUMENT naming the field otherwise. Checked when the frame starts, before inference.
  absl::Status AdmitOdometry(const OdometryReading& reading) ABSL_LOCKS_EXCLUDED(progress_mutex_);

  // Self-supervised sessions that send odometry: the last frame that carried a reading, for the motion
  // from it to the next one (found by aligning the two). Not in snapshots (the first frame after an
  // import or a restart measures no motion).
  struct OdometryFrame {
    cv::Mat image;  // as the alignment compares it (AlignmentImage: grey, 160x48 at the shipped size)
    OdometryReading reading;
  };

  // The recurrent state (undefined: the learned initial state) and the generation it belongs to;
  // WriteState stores a state computed from that generation unless ResetState came in between.
  struct StateRead {
    LstmState state;
    uint64_t generation = 0;
    std::optional<OdometryFrame> previous;
  };
  StateRead ReadState() const ABSL_LOCKS_EXCLUDED(state_mutex_);
  void WriteState(uint64_t generation, LstmState state) ABSL_LOCKS_EXCLUDED(state_mutex_);
  void ResetState() ABSL_LOCKS_EXCLUDED(state_mutex_);
  // Self-supervised models: the online metric scale, advanced by the measurement of a frame computed
  // from state `generation` (nullopt: none found) unless ResetState came in between; reset, saved and
  // restored with the recurrent state. Returns the scale state after it. Call before WriteState.
  ScaleTracker::State UpdateScale(uint64_t generation, const std::optional<ScaleMeasurement>& measurement)
      ABSL_LOCKS_EXCLUDED(state_mutex_);
  // Keeps `frame` as the previous odometry frame unless ResetState came in between. Call before WriteState.
  void RememberFrame(uint64_t generation, OdometryFrame frame) ABSL_LOCKS_EXCLUDED(state_mutex_);
  // Bytes of recurrent state (and the previous odometry frame) held, without taking a lock (/metrics).
  int64_t state_bytes() const { return state_bytes_.load(std::memory_order_relaxed); }

  // Everything a snapshot carries besides the identity fields, read and restored as one.
  struct Saved {
    LstmState state;
    Progress progress;
    std::string last_answer;
    int64_t last_answered_index = -1;
    ScaleTracker::State scale;
    std::optional<AdaptationSnapshot> adaptation;  // adapting sessions
  };
  Saved Save() const ABSL_LOCKS_EXCLUDED(progress_mutex_, state_mutex_);
  // INVALID_ARGUMENT when saved.adaptation does not fit the session's adapter (nothing restored).
  absl::Status Restore(Saved saved) ABSL_LOCKS_EXCLUDED(progress_mutex_, state_mutex_);

 private:
  const std::string id_, resume_token_, owner_;
  const std::shared_ptr<const ServedModel> model_;
  const SessionCamera camera_;
  const StreamSettings settings_;
  const std::unique_ptr<OnlineAdapter> adapter_;

  mutable absl::Mutex view_mutex_;
  std::shared_ptr<const CanonicalView> view_ ABSL_GUARDED_BY(view_mutex_);

  mutable absl::Mutex progress_mutex_;
  Progress progress_ ABSL_GUARDED_BY(progress_mutex_);
  int image_width_ ABSL_GUARDED_BY(progress_mutex_) = 0;
  int image_height_ ABSL_GUARDED_BY(progress_mutex_) = 0;
  std::string last_answer_ ABSL_GUARDED_BY(progress_mutex_);
  int64_t last_answered_index_ ABSL_GUARDED_BY(progress_mutex_) = -1;
  std::optional<OdometryReading> last_reading_ ABSL_GUARDED_BY(progress_mutex_);
  int frames_in_progress_ ABSL_GUARDED_BY(progress_mutex_) = 0;
  std::vector<std::function<void()>> settle_waiters_ ABSL_GUARDED_BY(progress_mutex_);

  mutable absl::Mutex state_mutex_ ABSL_ACQUIRED_AFTER(progress_mutex_);
  LstmState state_ ABSL_GUARDED_BY(state_mutex_);
  uint64_t generation_ ABSL_GUARDED_BY(state_mutex_) = 0;
  ScaleTracker scale_ ABSL_GUARDED_BY(state_mutex_);
  std::optional<OdometryFrame> previous_ ABSL_GUARDED_BY(state_mutex_);
  std::atomic<int64_t> state_bytes_{0};
  void CountBytesLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(state_mutex_);
};

struct SessionLimits {
  int max_sessions = 256;
  absl::Duration idle_timeout = absl::Minutes(5);  // no frames for this long: evicted ("idle")
  absl::Duration resume_ttl = absl::Minutes(1);    // stream dropped and not resumed within: evicted
  // One identity (a token's, or an anonymous client's host) may hold at most this many sessions
  // (0: max_sessions) and create them at most this fast: a token bucket refilled at
  // creations_per_second (0: unlimited) holding up to creation_burst.
  int max_sessions_per_identity = 0;
  // The last this-many free slots go only to identities that hold no session (0: none kept).
  int reserved_for_new_identities = 0;
  double creations_per_second = 0;
  int creation_burst = 16;
  // Largest answer side an imported snapshot may ask for (the server's max_image_dimension).
  int max_output_dimension = 4096;
  // Largest answer format number an imported snapshot may ask for (the server: the wire's DepthFormat_MAX).
  int max_depth_format = std::numeric_limits<int>::max();
  // Sessions that adapt online at once (their steps share one background worker).
  int max_adapting_sessions = 2;
};

// Secrets that sign session snapshots (HMAC-SHA256). The first signs; every one verifies, so a key
// is rotated by putting the new one first and keeping the old until its snapshots are gone.
struct SnapshotKeys {
  std::vector<std::string> keys;  // each at least 32 bytes
};

class SessionManager {
 public:
  using Clock = std::function<absl::Time()>;
  // Without keys, snapshots are signed with a random key of this process only.
  explicit SessionManager(
      SessionLimits limits, Clock clock = [] { return absl::Now(); }, SnapshotKeys keys = {});

  // RESOURCE_EXHAUSTED at the cap (after evicting what has expired).
  absl::StatusOr<std::shared_ptr<Session>> Create(std::shared_ptr<const ServedModel> model, const std::string& owner,
                                                  SessionCamera camera = {}, StreamSettings settings = {})
      ABSL_LOCKS_EXCLUDED(mutex_);
  // NOT_FOUND naming the reason for evicted or closed sessions ("evicted: idle", "evicted: resume
  // TTL expired", "closed"), PERMISSION_DENIED for another identity's session.
  absl::StatusOr<std::shared_ptr<Session>> Get(const std::string& id, const std::string& owner);
  // As Get, and the resume token must match. A session this replica does not know (or handed off)
  // is loaded from the session store when one is in use (same owner, token, signature and model
  // version); `origin` then says so, as it does on the first resume of a session RestoreAll loaded.
  struct ResumeOrigin {
    bool from_store = false;
    int64_t snapshot_next_frame_index = 0;  // the loaded state holds the frames before this index
  };
  absl::StatusOr<std::shared_ptr<Session>> Resume(const std::string& id, const std::string& token,
                                                  const std::string& owner, ResumeOrigin* origin = nullptr);
  // Back to the learned initial state, frame counter kept.
  absl::Status Reset(const std::string& id, const std::string& owner);
  // Idempotent; returns whether the session existed (another identity's session is not closed).
  absl::StatusOr<bool> Close(const std::string& id, const std::string& owner);

  // Stream attachment: an attached session is alive while it receives frames; a detached one waits
  // resume_ttl for its client.
  void Attach(const std::string& id);
  void Detach(const std::string& id);
  void Touch(const std::string& id);  // a frame arrived

  // The session's state as a checksummed, signed blob (session_state.proto), and back. Import
  // checks the signature (PERMISSION_DENIED for a forged or edited snapshot, DATA_LOSS for a
  // corrupted one) and the id (32 hex digits), keeps the id, issues a new resume token, and needs the
  // exact model version loaded.
  absl::StatusOr<std::string> Export(const std::string& id, const std::string& owner, bool with_resume_token = false);
  // owner nullopt: trust the snapshot's owner (server restart from its own state directory).
  absl::StatusOr<std::shared_ptr<Session>> Import(const std::string& blob, const ModelRegistry& registry,
                                                  const std::optional<std::string>& owner);
  // The session store (not owned; outlives this manager) that sessions go to when this replica lets
  // them go and, every `checkpoint_every_frames` answered frames (0: never), a copy of each
  // session that is streaming. Set once, before serving.
  void UseStore(SessionStore* store, const ModelRegistry* registry, int checkpoint_every_frames);
  bool has_store() const { return store_ != nullptr; }
  // A local store (the state_dir) that takes a hand-off when the shared store refuses it, so that
  // a drain while Redis is down loses nothing; RestoreAll reads it back at the next start. Set
  // once, before serving, after UseStore.
  void UseFallbackStore(SessionStore* fallback) { fallback_ = fallback; }
  // Hand-offs the fallback store took (the shared store had refused them).
  int64_t fallback_handoffs() const;
  // Writes the session (state, resume token, last answer) to the store and lets it go here: the
  // next Resume, on any replica sharing the store, continues it. Blocks on the store.
  absl::Status HandOff(const std::string& id);
  // The same in three steps, for callers that must not block (ServingCore's snapshot writer): the
  // snapshot in memory, its write (the store, else the fallback; blocks), and the release here.
  absl::StatusOr<std::string> HandOffSnapshot(const std::string& id);
  absl::Status StoreHandOff(const std::string& id, const std::string& blob);
  void ReleaseHandedOff(const std::string& id, const Session* session);
  // Every live session handed off (drain); returns how many were written.
  int HandOffAll();
  // The snapshot to copy to the store when the session's answered-frame count is a multiple of the
  // interval (nullopt when none is due). In memory: the caller writes it where it may block.
  absl::StatusOr<std::optional<std::string>> SnapshotIfDue(const Session& session);
  // The store: periodic copies go straight to it (no fallback).
  absl::Status StoreCheckpoint(const std::string& id, const std::string& blob);
  // Loads every snapshot of a store private to this server (start-up after a drain or crash; the
  // fallback store, if any, too) and removes it from there; returns how many, and what could not be
  // restored in `problems`.
  absl::StatusOr<int> RestoreAll(std::vector<std::string>* problems);

  // Evicts expired sessions; returns how many.
  int EvictExpired();
  int size() const;
  std::vector<std::string> Ids() const;
  // The session held under `id`, whoever owns it, or null (operations and tests; RPCs use Get).
  std::shared_ptr<Session> Find(const std::string& id) const;
  std::map<std::string, int64_t> EvictionCounts() const;  // by reason
  int64_t StateBytes() const;                             // recurrent state held, all sessions
  int AdaptingSessions() const;                           // sessions with an adapter
  int64_t AdaptationBytes() const;                        // what their adaptation holds, all sessions

 private:
  struct Entry {
    std::shared_ptr<Session> session;
    absl::Time last_active;
    int attached = 0;
    bool was_attached = false;
    absl::Time detached_at;
  };
  std::string NewId() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_);
  int EvictExpiredLocked(absl::Time now) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_);
  bool store_shared() const;
  absl::StatusOr<int> RestoreAllFrom(SessionStore& store, std::vector<std::string>* problems);
  // Removes `owner`'s session that has waited longest for a resume; false when it has none.
  bool ReapOwnDetachedLocked(const std::string& owner) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_);
  // Records why a session is no longer here, keeping the newest max(kMinGoneRecords, 4 x max_sessions).
  void MarkGoneLocked(const std::string& id, std::string why) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_);
  static constexpr size_t kMinGoneRecords = 4096;
  // RESOURCE_EXHAUSTED when `owner` may not add a session now (cap, per-identity quota, reserve,
  // rate). An owner at its quota or at the cap first gives up its own oldest session waiting for a
  // resume (ReapOwnDetachedLocked).
  absl::Status AdmitLocked(const std::string& owner, absl::Time now) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_);
  // RESOURCE_EXHAUSTED when max_adapting_sessions already adapt.
  absl::Status AdmitAdaptingLocked() const ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_);
  absl::StatusOr<std::shared_ptr<Session>> GetLocked(const std::string& id, const std::string& owner)
      ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_);
  absl::StatusOr<std::shared_ptr<Session>> ResumeHeld(const std::string& id, const std::string& token,
                                                      const std::string& owner) ABSL_LOCKS_EXCLUDED(mutex_);
  // Store I/O, never under mutex_.
  absl::StatusOr<std::shared_ptr<Session>> ResumeFromStore(const std::string& id, const std::string& token,
                                                           const std::string& owner, ResumeOrigin* origin)
      ABSL_LOCKS_EXCLUDED(mutex_);
  absl::StatusOr<bool> CloseInStore(const std::string& id, const std::string& owner, bool held)
      ABSL_LOCKS_EXCLUDED(mutex_);

  const SessionLimits limits_;
  const Clock clock_;
  // Guards the table only; no session lock is ever taken while holding it.
  mutable absl::Mutex mutex_;
  std::map<std::string, Entry> sessions_ ABSL_GUARDED_BY(mutex_);
  std::map<std::string, std::string> gone_ ABSL_GUARDED_BY(mutex_);  // id -> why it is no longer here
  std::deque<std::string> gone_order_ ABSL_GUARDED_BY(mutex_);       // gone_'s ids, oldest first
  // Sessions RestoreAll brought back and not resumed yet -> their snapshot's next frame index (the
  // first resume reports it, as a resume from a shared store does).
  std::map<std::string, int64_t> restored_ ABSL_GUARDED_BY(mutex_);
  std::map<std::string, int64_t> evictions_ ABSL_GUARDED_BY(mutex_);
  struct Bucket {
    double tokens = 0;
    absl::Time refilled;
  };
  std::map<std::string, Bucket> creation_buckets_ ABSL_GUARDED_BY(mutex_);  // by identity
  SnapshotKeys keys_;                                                       // set in the constructor, read-only after
  // Set by UseStore before serving, read-only after.
  SessionStore* store_ = nullptr;
  SessionStore* fallback_ = nullptr;
  const ModelRegistry* store_registry_ = nullptr;
  std::atomic<int64_t> fallback_handoffs_{0};
  int checkpoint_every_frames_ = 0;
};

// Whether `id` has the form session ids take: 32 lower-case hex digits.
bool IsSessionId(const std::string& id);

// The first 8 characters of a session id, for logs and error messages (never the whole id).
std::string ShortId(const std::string& id);

// A 128-bit random identifier as 32 hex digits.
std::string RandomHex128();

}  // namespace depth
