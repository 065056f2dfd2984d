#include "server/stream_reactor.h"

#include <grpcpp/support/proto_buffer_reader.h>
#include <grpcpp/support/proto_buffer_writer.h>

#include <iostream>
#include <optional>
#include <utility>

#include "absl/base/thread_annotations.h"
#include "absl/synchronization/mutex.h"
#include "core/serving/session_stream.h"
#include "server/depth_service.h"

namespace depth::server {
namespace {

// StreamDepth: open or resume, then frames; one response per frame, in order. The engine's rules
// for the frames are SessionStream's; this reactor only sequences reads, writes and the core's
// callbacks, each under its lock, and never waits inside one.
class StreamReactor final : public grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>,
                            public ServingCore::Drainable {
 public:
  StreamReactor(ServingCore& core, absl::StatusOr<std::string> identity) : core_(core) {
    core_.StreamOpened();
    if (!identity.ok()) {
      {
        absl::MutexLock lock(&mutex_);
        finished_ = true;
      }
      Finish(ToGrpc(identity.status()));
      return;
    }
    registration_ = core_.Register(this);
    {
      absl::MutexLock lock(&mutex_);
      identity_ = *identity;
      StartReadLocked();
    }
    if (core_.drains_into_store()) HandOffWhenIdle();  // a drain began meanwhile
  }

  void OnReadDone(bool ok) override {
    absl::MutexLock lock(&mutex_);
    reading_ = false;
    if (finished_) return;
    if (!ok) {  // the client closed its side or went away
      read_closed_ = true;
      return MaybeFinishLocked();
    }
    grpc::ProtoBufferReader reader(&raw_request_);
    const bool parsed = request_.ParseFromZeroCopyStream(&reader);
    raw_request_.Clear();
    if (!parsed) {
      return FailLocked(absl::InvalidArgumentError(
          "the stream's message does not parse as a depth.v1.StreamRequest (truncated or not protobuf)"));
    }
    switch (request_.kind_case()) {
      case v1::StreamRequest::kOpen: {
        if (stream_ || opening_)
          return FailLocked(absl::FailedPreconditionError("a second open/resume on this stream"));
        absl::StatusOr<std::shared_ptr<Session>> s = core_.Open(request_.open().options(), identity_);
        if (!s.ok()) return FailLocked(s.status());
        return StartStreamLocked(*s, {}, std::nullopt);
      }
      case v1::StreamRequest::kResume: {
        if (stream_ || opening_)
          return FailLocked(absl::FailedPreconditionError("a second open/resume on this stream"));
        opening_ = true;
        ++pending_tasks_;
        const v1::ResumeSession resume = request_.resume();
        core_.Resume(resume.session_id(), resume.resume_token(), identity_,
                     [this, resume](absl::StatusOr<ServingCore::Resumed> r) {
                       mutex_.Lock();
                       opening_ = false;
                       if (!r.ok()) {
                         FailLocked(r.status());
                       } else if (!finished_) {
                         std::optional<int64_t> awaiting;
                         if (resume.has_awaiting_frame_index()) awaiting = resume.awaiting_frame_index();
                         StartStreamLocked(r->session, r->origin, awaiting);
                       }
                       EndTaskAndUnlock();
                     });
        return;
      }
      case v1::StreamRequest::kFrame: {
        if (!stream_) {
          return FailLocked(
              absl::FailedPreconditionError("frame before the session is opened (send open or resume first)"));
        }
        return AdmitFrameLocked(std::move(*request_.mutable_frame()));
      }
      default:
        return FailLocked(absl::InvalidArgumentError("empty StreamRequest"));
    }
  }

  void OnWriteDone(bool ok) override {
    absl::MutexLock lock(&mutex_);
    writing_ = false;
    if (finished_) return;
    if (!ok) return FailLocked(absl::CancelledError("client stopped reading"));
    const bool was_depth = std::exchange(wrote_depth_, false);
    if (!was_depth && replay_) {  // the answer a broken stream lost, after the SessionInfo
      response_.Clear();
      *response_.mutable_depth() = std::move(*replay_);
      replay_.reset();
      return StartWriteLocked();
    }
    if (was_depth) {
      if (std::optional<v1::Frame> next = stream_->AnswerWritten()) StartFrameLocked(std::move(*next));
    }
    if (handoff_requested_ && stream_ && stream_->idle()) return StartHandOffLocked();
    if (read_closed_) return MaybeFinishLocked();
    if (!was_depth || !stream_->ReadsAhead()) StartReadLocked();
  }

  // ServingCore::Drainable: a drain into the store asks; the hand-off starts once nothing is in flight.
  void HandOffWhenIdle() override {
    absl::MutexLock lock(&mutex_);
    if (finished_) return;
    handoff_requested_ = true;
    if (!writing_ && !opening_ && (!stream_ || stream_->idle())) StartHandOffLocked();
  }

  void OnDone() override {
    if (registration_) core_.Unregister(registration_);
    mutex_.Lock();
    if (stream_) core_.sessions().Detach(stream_->session()->id());
    done_ = true;
    core_.StreamClosed();
    ++pending_tasks_;  // so that the unlock below deletes the reactor when no task is left
    EndTaskAndUnlock();
  }

 private:
  // Every task of the core's that points to this reactor ends here, on all paths (the reactor
  // outlives them): the last one after OnDone deletes it.
  void EndTaskAndUnlock() ABSL_UNLOCK_FUNCTION(mutex_) {
    const bool last = --pending_tasks_ == 0 && done_;
    mutex_.Unlock();
    if (last) delete this;
  }

  void StartReadLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) {
    if (reading_ || finished_ || read_closed_) return;
    reading_ = true;
    StartRead(&raw_request_);
  }

  void StartWriteLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) {
    writing_ = true;
    bool own_buffer = false;
    raw_response_.Clear();
    if (!grpc::GenericSerialize<grpc::ProtoBufferWriter, v1::StreamResponse>(response_, &raw_response_, &own_buffer)
             .ok()) {
      writing_ = false;
      return FailLocked(absl::InternalError("cannot serialize the answer"));
    }
    StartWrite(&raw_response_);
  }

  void FailLocked(const absl::Status& status) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) {
    if (stream_) stream_->Abandon();
    if (finished_) return;
    finished_ = true;
    core_.metrics().CountStreamError();
    std::cerr << "stream" << (stream_ ? " session " + ShortId(stream_->session()->id()) : "") << ": " << status << "\n";
    Finish(ToGrpc(status));
  }

  void MaybeFinishLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) {
    if (finished_ || writing_ || opening_ || handing_off_ || (stream_ && !stream_->idle())) return;
    finished_ = true;
    Finish(grpc::Status::OK);
  }

  // The session is open (or resumed): its SessionInfo goes first, then the replayed answer, if any.
  void StartStreamLocked(std::shared_ptr<Session> session, SessionManager::ResumeOrigin origin,
                         std::optional<int64_t> awaiting) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) {
    stream_.emplace(session, core_.options().drop_queue_frames);
    absl::StatusOr<std::optional<v1::DepthFrame>> replay = stream_->ReplayFor(awaiting);
    if (!replay.ok()) return FailLocked(replay.status());
    replay_ = std::move(*replay);
    core_.sessions().Attach(session->id());
    response_.Clear();
    v1::SessionInfo* info = response_.mutable_session();
    core_.Describe(*session, true, info);
    if (origin.from_store) {
      info->set_restored_from_store(true);
      if (awaiting) info->set_frames_not_in_state(std::max<int64_t>(0, *awaiting - origin.snapshot_next_frame_index));
      core_.metrics().CountStoreRestore(info->frames_not_in_state());
      std::cerr << "stream session " << ShortId(session->id()) << ": loaded from the session store at frame "
                << origin.snapshot_next_frame_index << " (" << info->frames_not_in_state()
                << " answered frames not in its state)\n";
    }
    StartWriteLocked();  // OnWriteDone hands off if a drain asked while the session opened
  }

  void AdmitFrameLocked(v1::Frame frame) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) {
    // Not admitted while the session goes to the store: the client resends it where it resumes.
    if (handing_off_ || (handoff_requested_ && stream_->idle() && !writing_)) {
      held_frame_ = std::move(frame);
      return StartHandOffLocked();
    }
    const int64_t index = frame.frame_index();
    absl::StatusOr<SessionStream<v1::Frame>::Admission> admitted = stream_->Admit(index, std::move(frame));
    if (!admitted.ok()) return FailLocked(admitted.status());
    core_.sessions().Touch(stream_->session()->id());
    core_.metrics().CountDropped(admitted->dropped);
    if (admitted->start) StartFrameLocked(std::move(*admitted->start));
    if (stream_->ReadsAhead()) StartReadLocked();
  }

  // The drain's hand-off, written by the core's snapshot writer. If the store refuses it, the stream
  // is served on (until the drain's deadline), as without a store.
  void StartHandOffLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) {
    if (finished_ || handing_off_ || writing_) return;
    if (!stream_) {
      finished_ = true;
      Finish(ToGrpc(absl::UnavailableError("server is draining: open the session on another replica")));
      return;
    }
    handing_off_ = true;
    ++pending_tasks_;
    core_.HandOff(stream_->session(), [this](absl::Status stored) {
      mutex_.Lock();
      handing_off_ = false;
      if (!finished_ && stored.ok()) {
        finished_ = true;
        Finish(ToGrpc(absl::UnavailableError("server is draining: the session is in the session store; resume it")));
      } else if (!finished_) {
        std::cerr << "stream session " << ShortId(stream_->session()->id()) << ": cannot hand off: " << stored << "\n";
        handoff_requested_ = false;
        if (held_frame_) {
          v1::Frame frame = std::move(*held_frame_);
          held_frame_.reset();
          AdmitFrameLocked(std::move(frame));
        } else if (read_closed_) {
          MaybeFinishLocked();
        } else {
          StartReadLocked();
        }
      }
      EndTaskAndUnlock();
    });
  }

  // Decode, forward pass and encode run on the core's threads; the answer comes back here.
  void StartFrameLocked(v1::Frame frame) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) {
    ++pending_tasks_;
    const int64_t index = frame.frame_index();
    core_.RunStreamFrame(
        stream_->session(), std::make_shared<const v1::Frame>(std::move(frame)),
        [this, index](int width, int height) {
          absl::MutexLock lock(&mutex_);
          return stream_->CheckImageSize(index, width, height);
        },
        [this](FrameResult result) {
          mutex_.Lock();
          if (RespondLocked(std::move(result))) {
            StartWriteLocked();
            // The periodic snapshot (bounded loss if this replica dies): taken now, written by the core.
            core_.SnapshotIfDue(*stream_->session());
          }
          EndTaskAndUnlock();
        });
  }

  // Commits the answer and puts it in response_; true when the caller should write it. A stream that
  // ended while its frame was in the forward pass still commits it: the state has advanced, and a
  // resume replays it.
  bool RespondLocked(FrameResult r) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) {
    if (!r.status.ok()) {
      if (r.state_advanced) stream_->Commit("");  // so must the session's frame counter
      FailLocked(r.status);
      return false;
    }
    for (int64_t d : stream_->TakeDropped()) r.answer.add_dropped_frame_indices(d);
    const absl::Duration latency = stream_->CommitAnswer(r.answer, r.depth_at_model);
    if (finished_) return false;
    // Counted before the answer is written: a client that has its answer sees it in /metrics.
    const v1::Timing& t = r.answer.timing();
    core_.metrics().ObserveFrame(absl::ToDoubleMilliseconds(latency), t.infer_us() / 1000.0, t.queue_us() / 1000.0,
                                 t.batch_size());
    response_.Clear();
    *response_.mutable_depth() = std::move(r.answer);
    wrote_depth_ = true;
    return true;
  }

  ServingCore& core_;
  std::shared_ptr<ServingCore::Registration> registration_;  // set in the constructor, read in OnDone
  absl::Mutex mutex_;
  std::string identity_ ABSL_GUARDED_BY(mutex_);
  std::optional<SessionStream<v1::Frame>> stream_ ABSL_GUARDED_BY(mutex_);  // once opened or resumed
  v1::StreamRequest request_ ABSL_GUARDED_BY(mutex_);
  v1::StreamResponse response_ ABSL_GUARDED_BY(mutex_);
  grpc::ByteBuffer raw_request_, raw_response_;  // the wire's bytes (StreamDepth is a raw method)
  std::optional<v1::DepthFrame> replay_ ABSL_GUARDED_BY(mutex_);
  std::optional<v1::Frame> held_frame_ ABSL_GUARDED_BY(mutex_);  // arrived during a hand-off
  bool reading_ ABSL_GUARDED_BY(mutex_) = false, writing_ ABSL_GUARDED_BY(mutex_) = false;
  bool wrote_depth_ ABSL_GUARDED_BY(mutex_) = false, read_closed_ ABSL_GUARDED_BY(mutex_) = false;
  bool finished_ ABSL_GUARDED_BY(mutex_) = false, done_ ABSL_GUARDED_BY(mutex_) = false;
  bool opening_ ABSL_GUARDED_BY(mutex_) = false;            // a resume is loading the session
  bool handoff_requested_ ABSL_GUARDED_BY(mutex_) = false;  // a drain into the store: hand off once idle
  bool handing_off_ ABSL_GUARDED_BY(mutex_) = false;        // the hand-off is being written
  int pending_tasks_ ABSL_GUARDED_BY(mutex_) = 0;
};

}  // namespace

grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>* NewStreamReactor(ServingCore& core,
                                                                              absl::StatusOr<std::string> identity) {
  return new StreamReactor(core, std::move(identity));
}

}  // namespace depth::server
