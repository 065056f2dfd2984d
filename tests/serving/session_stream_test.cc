// core/serving/session_stream.h: the rules of a session stream, with a fake clock and no gRPC.
#include "core/serving/session_stream.h"

#include <gtest/gtest.h>

#include <limits>
#include <string>

#include "core/serving/session.h"
#include "tests/serving_session_util.h"

namespace depth {
namespace {
using testing_util::NewSession;

struct FakeClock {
  absl::Time now = absl::FromUnixSeconds(1000);
  SessionStream<std::string>::Clock clock() {
    return [this] { return now; };
  }
};

TEST(SessionStream, OneFrameInFlightAndBlockQueuesBehindIt) {
  FakeClock t;
  auto session = NewSession(QueuePolicy::kBlock);
  SessionStream<std::string> stream(session, 2, t.clock());
  EXPECT_FALSE(stream.ReadsAhead()) << "BLOCK reads on only after the answer";
  auto first = stream.Admit(0, "frame 0");
  ASSERT_TRUE(first.ok());
  ASSERT_TRUE(first->start.has_value());
  EXPECT_EQ(*first->start, "frame 0");
  auto second = stream.Admit(1, "frame 1");
  ASSERT_TRUE(second.ok());
  EXPECT_FALSE(second->start.has_value()) << "a frame is in flight: the next one waits";
  EXPECT_FALSE(stream.idle());

  t.now += absl::Milliseconds(30);
  EXPECT_EQ(stream.Commit("answer 0"), absl::Milliseconds(30)) << "receive -> answer ready";
  EXPECT_EQ(session->progress().next_frame_index, 1);
  EXPECT_EQ(session->progress().frames_processed, 1);
  EXPECT_EQ(session->AnswerFor(0), std::optional<std::string>("answer 0"));
  std::optional<std::string> next = stream.AnswerWritten();
  ASSERT_TRUE(next.has_value());
  EXPECT_EQ(*next, "frame 1");
  t.now += absl::Milliseconds(5);
  EXPECT_EQ(stream.Commit("answer 1"), absl::Milliseconds(35)) << "frame 1 counts from when it arrived";
  EXPECT_FALSE(stream.AnswerWritten().has_value());
  EXPECT_TRUE(stream.idle());
}

TEST(SessionStream, IndicesMustNotGoBackwardsAgainstTheStreamOrTheSession) {
  auto session = NewSession(QueuePolicy::kBlock);
  {
    SessionStream<std::string> stream(session, 2);
    ASSERT_TRUE(stream.Admit(5, "a").ok());
    EXPECT_EQ(stream.Admit(5, "again").status().code(), absl::StatusCode::kInvalidArgument)
        << "the same index twice, before its answer";
    stream.Commit("");
    stream.AnswerWritten();
  }
  // A new stream on the same session (a resume) continues from the session's progress.
  SessionStream<std::string> resumed(session, 2);
  absl::Status back = resumed.Admit(3, "old").status();
  EXPECT_EQ(back.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(back.message().find("expected >= 6"), std::string::npos) << back;
  EXPECT_TRUE(resumed.Admit(9, "gap").ok()) << "gaps are allowed";
  EXPECT_EQ(resumed.Admit(-1, "x").status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(resumed.Admit(std::numeric_limits<int64_t>::max(), "x").status().code(), absl::StatusCode::kInvalidArgument)
      << "index + 1 must exist";
}

TEST(SessionStream, DropOldestKeepsTheNewestAndReportsTheDroppedOnce) {
  auto session = NewSession(QueuePolicy::kDropOldest);
  SessionStream<std::string> stream(session, 2);
  EXPECT_TRUE(stream.ReadsAhead());
  ASSERT_TRUE(stream.Admit(0, "0")->start.has_value());
  int dropped = 0;
  for (int64_t i = 1; i <= 5; ++i) dropped += stream.Admit(i, std::to_string(i))->dropped;
  EXPECT_EQ(dropped, 3) << "frames 1-5 behind one in flight, 2 kept";
  EXPECT_EQ(stream.TakeDropped(), (std::vector<int64_t>{1, 2, 3}));
  EXPECT_TRUE(stream.TakeDropped().empty()) << "reported once";
  stream.Commit("");
  EXPECT_EQ(stream.AnswerWritten(), std::optional<std::string>("4"));
  stream.Commit("");
  EXPECT_EQ(stream.AnswerWritten(), std::optional<std::string>("5"));
}

TEST(SessionStream, ImageSizeIsPinnedByTheFirstFrameAndReplayNeedsTheAwaitedIndex) {
  auto session = NewSession(QueuePolicy::kBlock);
  SessionStream<std::string> stream(session, 2);
  EXPECT_TRUE(stream.CheckImageSize(0, 640, 192).ok());
  EXPECT_TRUE(stream.CheckImageSize(1, 640, 192).ok());
  absl::Status other = stream.CheckImageSize(2, 320, 96);
  EXPECT_EQ(other.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(other.message().find("640x192"), std::string::npos) << other;

  // An answer kept whole (its format set) replays as it was kept.
  v1::DepthFrame sent;
  sent.set_frame_index(7);
  sent.set_format(v1::DEPTH_KITTI_PNG);
  sent.set_data("encoded 7");
  ASSERT_TRUE(stream.Admit(7, "f").ok());
  stream.Commit(sent.SerializeAsString());
  absl::StatusOr<std::optional<v1::DepthFrame>> replay = stream.ReplayFor(7);
  ASSERT_TRUE(replay.ok()) << replay.status();
  ASSERT_TRUE(replay->has_value());
  EXPECT_EQ((*replay)->data(), "encoded 7");
  EXPECT_FALSE(stream.ReplayFor(6)->has_value()) << "not the frame the client waits for";
  EXPECT_FALSE(stream.ReplayFor(std::nullopt)->has_value());
  stream.AnswerWritten();
  ASSERT_TRUE(stream.Admit(8, "f").ok());
  stream.Commit("\xff not a DepthFrame");
  EXPECT_EQ(stream.ReplayFor(8).status().code(), absl::StatusCode::kDataLoss);
}

}  // namespace
}  // namespace depth
