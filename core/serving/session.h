// Depth sessions: one client's ConvLSTM state, pinned to the model version it opened on, with the
// lifecycle the server exposes (create, resume after a dropped stream, reset, close, export/import,
// eviction when idle, a hard cap). No gRPC here: server/ maps these to RPCs and statuses.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <vector>
#include <string>

#include "absl/status/statusor.h"
#include "absl/time/time.h"
#include "core/model/conv_lstm.h"
#include "core/serving/model_registry.h"

namespace depth {

struct SessionCamera {
  float fx_norm = 0, fy_norm = 0, cx_norm = 0, cy_norm = 0;  // 0 = the model's
};

// The session camera's depth factor for a model (core/model/model_config.h CameraDepthScale).
double CameraDepthScale(const ServedModel& model, const SessionCamera& camera);

class Session {
 public:
  Session(std::string id, std::string resume_token, std::string owner, std::shared_ptr<const ServedModel> model,
          SessionCamera camera);

  const std::string& id() const { return id_; }
  const std::string& resume_token() const { return resume_token_; }
  const std::string& owner() const { return owner_; }
  const std::shared_ptr<const ServedModel>& model() const { return model_; }
  const SessionCamera& camera() const { return camera_; }

  // Guards the recurrent state and counters; the batcher holds it while it reads and writes them.
  std::mutex& mutex() const { return mutex_; }
  // Undefined tensors mean "the learned initial state" (what a new or reset session has).
  LstmState state;
  int64_t next_frame_index = 0;
  int64_t frames_processed = 0;
  int image_width = 0, image_height = 0;  // fixed by the first frame
  std::string client_options;             // opaque to core: the server layer's serialised stream options
  std::string last_response;              // opaque to core: the last answer, for replay after a broken stream
  int64_t last_answered_index = -1;

 private:
  std::string id_, resume_token_, owner_;
  std::shared_ptr<const ServedModel> model_;
  SessionCamera camera_;
  mutable std::mutex mutex_;
};

struct SessionLimits {
  int max_sessions = 256;
  absl::Duration idle_timeout = absl::Minutes(5);  // no frames for this long: evicted ("idle")
  absl::Duration resume_ttl = absl::Minutes(1);    // stream dropped and not resumed within: evicted
  // One identity (a token's, or an anonymous client's host) may hold at most this many sessions
  // (0: max_sessions) and create them at most this fast: a token bucket refilled at
  // creations_per_second (0: unlimited) holding up to creation_burst.
  int max_sessions_per_identity = 0;
  double creations_per_second = 0;
  int creation_burst = 16;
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
  explicit SessionManager(SessionLimits limits, Clock clock = [] { return absl::Now(); }, SnapshotKeys keys = {});

  // RESOURCE_EXHAUSTED at the cap (after evicting what has expired).
  absl::StatusOr<std::shared_ptr<Session>> Create(std::shared_ptr<const ServedModel> model, const std::string& owner,
                                                  SessionCamera camera = {});
  // NOT_FOUND naming the reason for evicted or closed sessions ("evicted: idle", "evicted: resume
  // TTL expired", "closed"), PERMISSION_DENIED for another identity's session.
  absl::StatusOr<std::shared_ptr<Session>> Get(const std::string& id, const std::string& owner);
  // As Get, and the resume token must match.
  absl::StatusOr<std::shared_ptr<Session>> Resume(const std::string& id, const std::string& token,
                                                  const std::string& owner);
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
  // Every live session's snapshot (drain).
  std::vector<std::string> ExportAll();

  // Evicts expired sessions; returns how many.
  int EvictExpired();
  int size() const;
  std::vector<std::string> Ids() const;
  std::map<std::string, int64_t> EvictionCounts() const;  // by reason
  int64_t StateBytes() const;                              // recurrent state held, all sessions

 private:
  struct Entry {
    std::shared_ptr<Session> session;
    absl::Time last_active;
    int attached = 0;
    bool was_attached = false;
    absl::Time detached_at;
  };
  std::string NewId();
  int EvictExpiredLocked(absl::Time now);
  // RESOURCE_EXHAUSTED when `owner` may not add a session now (cap, per-identity quota, rate).
  absl::Status AdmitLocked(const std::string& owner, absl::Time now);
  absl::StatusOr<std::shared_ptr<Session>> GetLocked(const std::string& id, const std::string& owner);

  SessionLimits limits_;
  Clock clock_;
  mutable std::mutex mutex_;
  std::map<std::string, Entry> sessions_;
  std::map<std::string, std::string> gone_;  // id -> why it is no longer here
  std::map<std::string, int64_t> evictions_;
  struct Bucket {
    double tokens = 0;
    absl::Time refilled;
  };
  std::map<std::string, Bucket> creation_buckets_;  // by identity
  SnapshotKeys keys_;
};

// Whether `id` has the form session ids take: 32 lower-case hex digits.
bool IsSessionId(const std::string& id);

// The first 8 characters of a session id, for logs and error messages (never the whole id).
std::string ShortId(const std::string& id);

// A 128-bit random identifier as 32 hex digits.
std::string RandomHex128();

}  // namespace depth
