// The engine of one stream of one session: the rules every frame of a session stream follows,
// with no gRPC. The server's stream handler only decodes, hands frames to this engine, submits
// what it says to start, encodes and writes.
//
//   Admit(frame)      index order (against this stream and the session), one frame in flight,
//                     the queue policy (BLOCK: read on only after the answer; DROP_OLDEST: keep
//                     at most `max_queued` waiting, drop the oldest and report them)
//   CheckImageSize    the session's first frame fixes its size
//   TakeDropped       the frames dropped since the last answer, reported in the next one
//   Commit(answer)    the session's counters advance and the answer is kept for replay (compact:
//                     CommitAnswer keeps the model-resolution depth; ReplayFor re-encodes it)
//   AnswerWritten()   the in-flight frame is done; the next queued one starts
//   Abandon()         the in-flight frame failed (the stream ends)
//
// Not thread-safe: one stream calls it under its own lock. Frame is the stream's message type
// (opaque here: only its index, given with it, matters).
#pragma once

#include <cstdint>
#include <deque>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "absl/time/time.h"
#include "core/serving/session.h"
#include "depth/v1/depth_service.pb.h"

namespace depth {

// Frame indices are int64 in 0..2^53 - 1: every index and the next one are exact in a double (JSON,
// Python clients) and a session can always take one more frame (5e8 years at 10 Hz).
inline constexpr int64_t kMaxFrameIndex = (int64_t{1} << 53) - 1;
absl::Status ValidateFrameIndex(int64_t index);

// The answer a session keeps for replay, compact: the DepthFrame as sent, except that `data` holds
// the model-resolution float32 depth it was encoded from and `format` is left unset (a sent answer
// always has one). 123 KB instead of 1.9 MB for a 1242x375 float32 answer from a 320x96 model, in
// memory and in snapshots; ExpandAnswer re-encodes it to the same bytes (the encoding is
// deterministic). An answer kept whole (its format set, as a snapshot may hold it) passes through.
std::string CompactAnswer(v1::DepthFrame& sent, const cv::Mat& depth_at_model);
absl::Status ExpandAnswer(const Session& session, v1::DepthFrame* kept);

template <typename Frame>
class SessionStream {
 public:
  using Clock = std::function<absl::Time()>;

  struct Admission {
    std::optional<Frame> start;  // the frame to start now (nothing in flight before it)
    int dropped = 0;             // frames dropped from the queue by this admission (DROP_OLDEST)
  };

  // max_queued: DROP_OLDEST keeps at most this many frames waiting behind the one in flight.
  SessionStream(
      std::shared_ptr<Session> session, int max_queued, Clock clock = [] { return absl::Now(); })
      : session_(std::move(session)), max_queued_(std::max(1, max_queued)), clock_(std::move(clock)) {}

  const std::shared_ptr<Session>& session() const { return session_; }
  QueuePolicy policy() const { return session_->settings().queue_policy; }
  // Whether the stream reads its next message right after admitting a frame (DROP_OLDEST) or only
  // once that frame is answered (BLOCK: gRPC flow control holds the client back).
  bool ReadsAhead() const { return policy() == QueuePolicy::kDropOldest; }

  absl::StatusOr<Admission> Admit(int64_t index, Frame frame) {
    if (absl::Status valid = ValidateFrameIndex(index); !valid.ok()) return valid;
    const int64_t expected = std::max(next_index_, session_->progress().next_frame_index);
    if (index < expected) {
      return absl::InvalidArgumentError(
          absl::StrCat("frame index ", index, " goes backwards (expected >= ", expected, ")"));
    }
    next_index_ = index + 1;
    Admission admission;
    if (!in_flight_) {
      StartLocked(index);
      admission.start = std::move(frame);
      return admission;
    }
    queued_.push_back({index, std::move(frame), clock_()});
    // BLOCK reads no further while a frame is in flight, so its queue never grows past one.
    while (static_cast<int>(queued_.size()) > max_queued_) {
      dropped_.push_back(queued_.front().index);
      queued_.pop_front();
      ++admission.dropped;
    }
    return admission;
  }

  absl::Status CheckImageSize(int64_t index, int width, int height) {
    return session_->PinImageSize(index, width, height);
  }

  std::vector<int64_t> TakeDropped() { return std::exchange(dropped_, {}); }

  // The in-flight frame's answer is ready (`answer`: the bytes to replay; may be empty). Returns the
  // time since that frame arrived.
  absl::Duration Commit(std::string answer) {
    session_->CommitAnswer(in_flight_index_, std::move(answer));
    return clock_() - in_flight_received_;
  }

  // Commit with the replay copy in its compact form (`sent` is left as it was). A session with a
  // camera keeps the answer whole: its depth went through the camera's view, which a replica that
  // imports the session rebuilds only from the next frame's size.
  absl::Duration CommitAnswer(v1::DepthFrame& sent, const cv::Mat& depth_at_model) {
    if (session_->camera().given()) return Commit(sent.SerializeAsString());
    return Commit(CompactAnswer(sent, depth_at_model));
  }

  // The in-flight frame's answer has been written: the next queued frame, if any, starts now.
  std::optional<Frame> AnswerWritten() {
    in_flight_ = false;
    if (queued_.empty()) return std::nullopt;
    Queued next = std::move(queued_.front());
    queued_.pop_front();
    StartLocked(next.index, next.received);
    return std::move(next.frame);
  }

  void Abandon() { in_flight_ = false; }

  // Nothing in flight and nothing queued: the stream may finish.
  bool idle() const { return !in_flight_ && queued_.empty(); }
  bool in_flight() const { return in_flight_; }

  // The answer to replay, as it was sent, for a client resuming while it waited for `awaiting_index`.
  absl::StatusOr<std::optional<v1::DepthFrame>> ReplayFor(std::optional<int64_t> awaiting_index) const {
    if (!awaiting_index) return std::optional<v1::DepthFrame>();
    std::optional<std::string> kept = session_->AnswerFor(*awaiting_index);
    if (!kept) return std::optional<v1::DepthFrame>();
    v1::DepthFrame answer;
    if (!answer.ParseFromString(*kept)) return absl::DataLossError("the kept answer does not parse");
    if (absl::Status expanded = ExpandAnswer(*session_, &answer); !expanded.ok()) return expanded;
    return std::optional<v1::DepthFrame>(std::move(answer));
  }

 private:
  struct Queued {
    int64_t index;
    Frame frame;
    absl::Time received;
  };
  void StartLocked(int64_t index, std::optional<absl::Time> received = std::nullopt) {
    in_flight_ = true;
    in_flight_index_ = index;
    in_flight_received_ = received ? *received : clock_();
  }

  std::shared_ptr<Session> session_;
  int max_queued_;
  Clock clock_;
  int64_t next_index_ = 0;  // this stream's own order (admitted but not yet answered frames count)
  bool in_flight_ = false;
  int64_t in_flight_index_ = -1;
  absl::Time in_flight_received_;
  std::deque<Queued> queued_;
  std::vector<int64_t> dropped_;
};

}  // namespace depth
