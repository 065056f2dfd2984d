// Where sessions live while no replica holds them: signed session snapshots (SessionManager::Export
// blobs) keyed by session id. A replica writes a session there when it drains (and, optionally,
// every N answered frames, so a crash loses at most N frames of state); a replica asked to resume a
// session it does not hold loads it from there. Two implementations:
//
//   "dir:/path" or "/path"       a local directory, one file per session (the embedded default:
//                                the server's state_dir; private to one machine)
//   "redis://host:port[/prefix]" a Redis server shared by replicas (hiredis); keys <prefix>:<id>,
//                                default prefix "depth:session", written with a TTL
//
// Thread-safe. No torch, no gRPC.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace depth {

class SessionStore {
 public:
  virtual ~SessionStore() = default;
  // For logs: "directory /var/lib/depth", "redis 10.0.0.5:6379 (depth:session)".
  virtual std::string Describe() const = 0;
  // Whether other replicas read it (Redis): sessions are then loaded when a client resumes them, not
  // all at start-up.
  virtual bool shared() const = 0;
  // Writes (or replaces) the snapshot of session `id` (32 hex digits).
  virtual absl::Status Put(const std::string& id, const std::string& blob) = 0;
  // NOT_FOUND when the store holds no snapshot of `id`.
  virtual absl::StatusOr<std::string> Get(const std::string& id) = 0;
  // Idempotent.
  virtual absl::Status Remove(const std::string& id) = 0;
  // Every id held (start-up restore of a local store; tests).
  virtual absl::StatusOr<std::vector<std::string>> Ids() = 0;
};

struct SessionStoreOptions {
  int ttl_s = 86400;      // Redis: a snapshot no replica claims expires after this long
  std::string password;   // Redis AUTH, empty = none
  int timeout_ms = 2000;  // Redis: connect and per-command timeout
};

// Opens the store a spec names (see above). INVALID_ARGUMENT for a malformed spec; UNAVAILABLE when
// Redis cannot be reached (or refuses the password).
absl::StatusOr<std::unique_ptr<SessionStore>> OpenSessionStore(const std::string& spec,
                                                               const SessionStoreOptions& options = {});

}  // namespace depth
