// The one thread that writes session snapshots to the session store, so that no stream, reactor or
// lock ever waits for the store (Redis may answer in milliseconds, or after a 5 s stall, or not).
// Callers hand it a snapshot already taken in memory and go on:
//
//   Checkpoint(id, blob)       a periodic copy: replaces a copy of that session still queued; at the
//                              bound, a new session's copy is dropped (counted) instead of queued:
//                              the store then holds an older copy, nothing waits
//   HandOff(id, blob, done)    a drain's hand-off: never dropped; `done` says whether the store (or
//                              the fallback) took it, and runs on the writer's thread
//
// Snapshots of one session are written in the order they were taken. Thread-safe.
#pragma once

#include <cstdint>
#include <deque>
#include <functional>
#include <map>
#include <string>
#include <thread>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/status/status.h"
#include "absl/synchronization/mutex.h"

namespace depth {

class SnapshotWriter {
 public:
  // Does the store I/O on the writer's thread (hand_off: the shared store, else the fallback).
  using Write = std::function<absl::Status(const std::string& id, const std::string& blob, bool hand_off)>;
  using Done = std::function<void(absl::Status)>;
  // `on_checkpoint_error` reports a periodic snapshot the store refused (on the writer's thread) or
  // that the full queue turned away (RESOURCE_EXHAUSTED, on the caller's).
  SnapshotWriter(Write write, int max_queued,
                 std::function<void(const std::string&, const absl::Status&)> on_checkpoint_error);
  ~SnapshotWriter();  // writes what is queued, then joins

  void Checkpoint(const std::string& id, std::string blob) ABSL_LOCKS_EXCLUDED(mutex_);
  void HandOff(const std::string& id, std::string blob, Done done) ABSL_LOCKS_EXCLUDED(mutex_);
  // Returns once nothing is queued or being written (the drain's end; tests).
  void Flush() ABSL_LOCKS_EXCLUDED(mutex_);

  int64_t written() const ABSL_LOCKS_EXCLUDED(mutex_);
  int64_t failed() const ABSL_LOCKS_EXCLUDED(mutex_);
  int64_t dropped() const ABSL_LOCKS_EXCLUDED(mutex_);  // periodic copies not queued at the bound
  int queued() const ABSL_LOCKS_EXCLUDED(mutex_);

 private:
  struct Pending {
    std::string blob;
    bool hand_off = false;
    std::vector<Done> done;
  };
  void Work() ABSL_LOCKS_EXCLUDED(mutex_);
  bool Idle() const ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) { return order_.empty() && !writing_; }

  const Write write_;
  const int max_queued_;
  const std::function<void(const std::string&, const absl::Status&)> on_checkpoint_error_;
  mutable absl::Mutex mutex_;
  absl::CondVar wake_;  // something to write, or stopping (CondVars: see core/serving/work_pool.h)
  absl::CondVar idle_;  // Idle() may have become true
  std::map<std::string, Pending> pending_ ABSL_GUARDED_BY(mutex_);  // by session id
  std::deque<std::string> order_ ABSL_GUARDED_BY(mutex_);           // pending_'s ids, oldest first
  bool writing_ ABSL_GUARDED_BY(mutex_) = false;
  int64_t written_ ABSL_GUARDED_BY(mutex_) = 0, failed_ ABSL_GUARDED_BY(mutex_) = 0;
  int64_t dropped_ ABSL_GUARDED_BY(mutex_) = 0;
  bool stopping_ ABSL_GUARDED_BY(mutex_) = false;
  std::thread thread_;
};

}  // namespace depth
