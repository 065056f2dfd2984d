#include "core/serving/snapshot_writer.h"

#include <utility>

#include "absl/strings/str_cat.h"

namespace depth {

SnapshotWriter::SnapshotWriter(Write write, int max_queued,
                               std::function<void(const std::string&, const absl::Status&)> on_checkpoint_error)
    : write_(std::move(write)),
      max_queued_(std::max(1, max_queued)),
      on_checkpoint_error_(std::move(on_checkpoint_error)),
      thread_([this] { Work(); }) {}

SnapshotWriter::~SnapshotWriter() {
  {
    absl::MutexLock lock(&mutex_);
    stopping_ = true;
    wake_.SignalAll();
  }
  thread_.join();
}

void SnapshotWriter::Checkpoint(const std::string& id, std::string blob) {
  int turned_away_at = 0;  // the queue's length when this copy did not fit
  {
    absl::MutexLock lock(&mutex_);
    auto it = pending_.find(id);
    if (it != pending_.end()) {
      // A queued hand-off is the newest state there is; a queued copy is replaced by this newer one.
      if (!it->second.hand_off) it->second.blob = std::move(blob);
      return;
    }
    if (static_cast<int>(order_.size()) < max_queued_) {
      pending_[id].blob = std::move(blob);
      order_.push_back(id);
      wake_.Signal();
      return;
    }
    ++dropped_;
    turned_away_at = static_cast<int>(order_.size());
  }
  if (on_checkpoint_error_) {
    on_checkpoint_error_(id, absl::ResourceExhaustedError(absl::StrCat("the snapshot writer has ", turned_away_at,
                                                                       " snapshots queued (its bound): copy skipped")));
  }
}

void SnapshotWriter::HandOff(const std::string& id, std::string blob, Done done) {
  absl::MutexLock lock(&mutex_);
  auto [it, added] = pending_.try_emplace(id);
  it->second.blob = std::move(blob);
  it->second.hand_off = true;
  it->second.done.push_back(std::move(done));
  if (added) order_.push_back(id);
  wake_.Signal();
}

void SnapshotWriter::Flush() {
  absl::MutexLock lock(&mutex_);
  while (!Idle()) idle_.Wait(&mutex_);
}

void SnapshotWriter::Work() {
  for (;;) {
    std::string id;
    Pending next;
    {
      absl::MutexLock lock(&mutex_);
      while (!stopping_ && order_.empty()) wake_.Wait(&mutex_);
      if (order_.empty()) return;  // stopping, and everything is written
      id = std::move(order_.front());
      order_.pop_front();
      auto it = pending_.find(id);
      next = std::move(it->second);
      pending_.erase(it);
      writing_ = true;
    }
    const absl::Status status = write_(id, next.blob, next.hand_off);  // the store I/O, no lock held
    if (!status.ok() && !next.hand_off && on_checkpoint_error_) on_checkpoint_error_(id, status);
    for (Done& done : next.done) done(status);
    absl::MutexLock lock(&mutex_);
    ++(status.ok() ? written_ : failed_);
    writing_ = false;
    idle_.SignalAll();
  }
}

int64_t SnapshotWriter::written() const {
  absl::MutexLock lock(&mutex_);
  return written_;
}

int64_t SnapshotWriter::failed() const {
  absl::MutexLock lock(&mutex_);
  return failed_;
}

int64_t SnapshotWriter::dropped() const {
  absl::MutexLock lock(&mutex_);
  return dropped_;
}

int SnapshotWriter::queued() const {
  absl::MutexLock lock(&mutex_);
  return static_cast<int>(order_.size());
}

}  // namespace depth
