// Sessions over gRPC: open, stream, close, resume (also mid-forward-pass), export/import, eviction and
// cap, replay, a resume on another replica, DROP_OLDEST.
// In-process depth server on port 0, a real gRPC client and a real (small, freshly initialised)
// network.
#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <condition_variable>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <mutex>
#include <sstream>
#include <thread>

#include "absl/strings/str_format.h"
#include "client/depth_stream.h"
#include "core/data/synthetic.h"
#include "core/model/checkpoint.h"
#include "core/model/model_config.h"
#include "core/model/tensors.h"
#include "core/serving/batcher.h"
#include "core/serving/frame_codec.h"
#include "core/serving/session.h"
#include "core/util/crc32.h"
#include "core/util/hmac.h"
#include "depth/v1/depth_service.grpc.pb.h"
#include "depth/v1/session_state.pb.h"
#include "server/server_runtime.h"
#include "tests/server/server_fixture.h"
#include "tests/serving_test_util.h"
#include "tests/test_data.h"

namespace depth {
namespace {
namespace fs = std::filesystem;

TEST_F(ServerTest, OpenStreamCloseAndStateContinuity) {
  StartServer();
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info);
  EXPECT_EQ(info.session_id().size(), 32u);
  EXPECT_FALSE(info.resume_token().empty());
  EXPECT_EQ(info.model(), "selfsup");
  EXPECT_FALSE(info.metric());
  const auto first = Send(s.get(), 0, 3);
  ASSERT_EQ(first[0].size(), 192u * 64u) << "depth at the image size";
  for (float d : first[0]) ASSERT_TRUE(std::isfinite(d) && d > 0);
  // The same frame 0 again, now with memory of frames 0-2, differs from the fresh answer.
  const auto again = Send(s.get(), 3, 4);
  // (frame 3 is a different image; compare frame 0 through a continued session instead)
  s->Write(FrameRequest(4, (*frames_)[0]));
  v1::StreamResponse r;
  ASSERT_TRUE(s->Read(&r));
  // Inference is deterministic (the reset below matches exactly), so any difference is the state.
  EXPECT_GT(MaxDiff(Floats(r.depth()), first[0]), 1e-6) << "state carried across frames";
  // ResetSession restores the fresh behaviour exactly.
  grpc::ClientContext rc;
  v1::ResetSessionRequest reset;
  reset.set_session_id(info.session_id());
  v1::SessionInfo after;
  ASSERT_TRUE(stub_->ResetSession(&rc, reset, &after).ok());
  EXPECT_EQ(after.frames_processed(), 5);
  s->Write(FrameRequest(5, (*frames_)[0]));
  ASSERT_TRUE(s->Read(&r));
  EXPECT_EQ(MaxDiff(Floats(r.depth()), first[0]), 0.0);
  EXPECT_GT(r.depth().timing().infer_us(), 0);
  s->WritesDone();
  EXPECT_TRUE(s->Finish().ok());
  grpc::ClientContext cc;
  v1::CloseSessionRequest close;
  close.set_session_id(info.session_id());
  v1::CloseSessionResponse closed;
  ASSERT_TRUE(stub_->CloseSession(&cc, close, &closed).ok());
  EXPECT_TRUE(closed.existed());
  grpc::ClientContext cc2;
  ASSERT_TRUE(stub_->CloseSession(&cc2, close, &closed).ok()) << "idempotent";
  EXPECT_FALSE(closed.existed());
  grpc::ClientContext gc;
  v1::GetSessionRequest get;
  get.set_session_id(info.session_id());
  grpc::Status st = stub_->GetSession(&gc, get, &after);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_NE(st.error_message().find("closed"), std::string::npos);
}

TEST_F(ServerTest, ResumeAfterDroppedStreamMatchesAnUnbrokenStream) {
  StartServer();
  std::vector<std::vector<float>> unbroken;
  {
    grpc::ClientContext ctx;
    v1::SessionInfo info;
    auto s = OpenStream(&ctx, &info);
    unbroken = Send(s.get(), 0, 6);
    s->WritesDone();
    s->Finish();
  }
  std::vector<std::vector<float>> pieces;
  v1::SessionInfo info;
  {
    grpc::ClientContext ctx;
    auto s = OpenStream(&ctx, &info);
    pieces = Send(s.get(), 0, 3);
    ctx.TryCancel();  // the connection drops
    s->Finish();
  }
  grpc::ClientContext ctx;
  v1::StreamRequest resume;
  resume.mutable_resume()->set_session_id(info.session_id());
  resume.mutable_resume()->set_resume_token(info.resume_token());
  v1::SessionInfo resumed;
  auto s = OpenStream(&ctx, &resumed, resume);
  EXPECT_EQ(resumed.next_frame_index(), 3);
  EXPECT_EQ(resumed.frames_processed(), 3);
  for (auto& d : Send(s.get(), 3, 6)) pieces.push_back(d);
  for (size_t i = 0; i < 6; ++i) EXPECT_EQ(MaxDiff(pieces[i], unbroken[i]), 0.0) << "frame " << i;
  s->WritesDone();
  EXPECT_TRUE(s->Finish().ok());
  // A wrong token is refused.
  grpc::ClientContext bad_ctx;
  auto bad = stub_->StreamDepth(&bad_ctx);
  resume.mutable_resume()->set_resume_token("nope");
  ExpectStreamError(bad.get(), &bad_ctx, resume, grpc::StatusCode::PERMISSION_DENIED, "resume token");
}

// A client that drops while its frame is in the forward pass and resumes at once (faults.py's
// SIGKILL race) gets that frame's answer replayed: the resume waits for it, instead of reporting the
// frame unanswered and then refusing it as a second frame in flight.
TEST_F(ServerTest, AResumeWhileTheDroppedFrameIsInTheForwardPassGetsItsAnswer) {
  v1::ServerConfig config;
  config.set_max_queue_delay_us(1'500'000);  // with two streams open, a lone frame waits 1.5 s for company
  StartServer(config);
  v1::SessionInfo info;
  const std::vector<std::vector<float>> unbroken = StreamOnce(4, &info);
  grpc::ClientContext idle_ctx;
  std::unique_ptr<Stream> idle;  // the company the batcher waits for
  {
    grpc::ClientContext ctx;
    auto s = OpenStream(&ctx, &info);
    Send(s.get(), 0, 2);
    ASSERT_TRUE(WaitForFramesSettled(info.session_id()));  // frame 1's task has ended too
    v1::SessionInfo idle_info;
    idle = OpenStream(&idle_ctx, &idle_info);
    ASSERT_TRUE(s->Write(FrameRequest(2, (*frames_)[2])));
    // Frame 2 is read at once and then held for company for 1.5 s: drop the stream inside that time.
    ASSERT_TRUE(WaitForFrameInFlight(info.session_id()));
    ctx.TryCancel();
    s->Finish();
  }
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));  // a missing replay fails, not hangs
  v1::StreamRequest resume;
  resume.mutable_resume()->set_session_id(info.session_id());
  resume.mutable_resume()->set_resume_token(info.resume_token());
  resume.mutable_resume()->set_awaiting_frame_index(2);
  v1::SessionInfo resumed;
  auto s = OpenStream(&ctx, &resumed, resume);
  EXPECT_EQ(resumed.next_frame_index(), 3);
  v1::StreamResponse replayed;
  ASSERT_TRUE(s->Read(&replayed));
  ASSERT_TRUE(replayed.has_depth());
  EXPECT_EQ(replayed.depth().frame_index(), 2);
  EXPECT_EQ(MaxDiff(Floats(replayed.depth()), unbroken[2]), 0.0);
  idle->WritesDone();
  idle->Finish();
  const std::vector<std::vector<float>> rest = Send(s.get(), 3, 4);
  ASSERT_EQ(rest.size(), 1u);
  EXPECT_EQ(MaxDiff(rest[0], unbroken[3]), 0.0) << "the state went through frame 2 once";
  s->WritesDone();
  EXPECT_TRUE(s->Finish().ok());
}

// A frame's state is written before its answer advances the counters, so an
// export between the two would pair the state after the frame with the index before it (and the
// imported session would apply the resent frame twice). The export waits for the frame's answer.
TEST_F(ServerTest, AnExportWhileAFrameIsInTheForwardPassWaitsForItsAnswer) {
  v1::ServerConfig config;
  config.set_max_queue_delay_us(1'500'000);  // with two streams open, a lone frame waits 1.5 s for company
  StartServer(config);
  grpc::ClientContext ctx, idle_ctx;
  v1::SessionInfo info, idle_info;
  auto s = OpenStream(&ctx, &info);
  Send(s.get(), 0, 2);
  ASSERT_TRUE(WaitForFramesSettled(info.session_id()));  // frame 1's task has ended too
  auto idle = OpenStream(&idle_ctx, &idle_info);         // the company the batcher waits for
  ASSERT_TRUE(s->Write(FrameRequest(2, (*frames_)[2])));
  ASSERT_TRUE(WaitForFrameInFlight(info.session_id()));  // frame 2 is read, then held
  v1::SessionSnapshot snap;
  ASSERT_TRUE(Export(info.session_id(), &snap).ok());
  v1::SessionSnapshotBlob blob;
  ASSERT_TRUE(blob.ParseFromString(snap.blob()));
  v1::SessionState state;
  ASSERT_TRUE(state.ParseFromString(blob.state()));
  EXPECT_EQ(state.next_frame_index(), 3) << "the export waited for frame 2's answer";
  EXPECT_EQ(state.frames_processed(), 3);
  v1::StreamResponse answer;
  ASSERT_TRUE(s->Read(&answer));
  EXPECT_EQ(answer.depth().frame_index(), 2);
  idle->WritesDone();
  idle->Finish();
  s->WritesDone();
  EXPECT_TRUE(s->Finish().ok());
}

TEST_F(ServerTest, ExportImportMovesASession) {
  StartServer();
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info);
  Send(s.get(), 0, 2);
  s->WritesDone();
  s->Finish();
  v1::SessionSnapshot snap;
  ASSERT_TRUE(Export(info.session_id(), &snap).ok());
  EXPECT_EQ(snap.model_version(), "v1");
  // Corrupted blobs are refused with a clear error.
  grpc::ClientContext ic0;
  v1::ImportSessionRequest im;
  im.set_blob(snap.blob().substr(0, snap.blob().size() / 2));
  v1::SessionInfo imported;
  EXPECT_FALSE(stub_->ImportSession(&ic0, im, &imported).ok());
  // Importing while the session is live here: ALREADY_EXISTS; after closing it: a working session.
  im.set_blob(snap.blob());
  grpc::ClientContext ic1;
  EXPECT_EQ(stub_->ImportSession(&ic1, im, &imported).error_code(), grpc::StatusCode::ALREADY_EXISTS);
  grpc::ClientContext cc;
  v1::CloseSessionRequest close;
  close.set_session_id(info.session_id());
  v1::CloseSessionResponse closed;
  ASSERT_TRUE(stub_->CloseSession(&cc, close, &closed).ok());
  grpc::ClientContext ic2;
  ASSERT_TRUE(stub_->ImportSession(&ic2, im, &imported).ok());
  EXPECT_EQ(imported.session_id(), info.session_id());
  EXPECT_EQ(imported.next_frame_index(), 2);
}

TEST_F(ServerTest, EvictionAndCap) {
  v1::ServerConfig c;
  c.set_idle_timeout_s(1);
  c.set_max_sessions(2);
  c.set_max_sessions_per_identity(2);
  absl::Mutex clock_mu;
  absl::Time now = absl::FromUnixSeconds(1000);
  StartServer(c, [&] {
    absl::MutexLock l(&clock_mu);
    return now;
  });
  v1::CreateSessionRequest create;
  v1::SessionInfo a, b, x;
  grpc::ClientContext c1, c2, c3;
  ASSERT_TRUE(stub_->CreateSession(&c1, create, &a).ok());
  ASSERT_TRUE(stub_->CreateSession(&c2, create, &b).ok());
  grpc::Status st = stub_->CreateSession(&c3, create, &x);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << st.error_message();
  {
    absl::MutexLock l(&clock_mu);
    now += absl::Milliseconds(1600);  // past the idle timeout
  }
  grpc::ClientContext g;
  v1::GetSessionRequest get;
  get.set_session_id(a.session_id());
  st = stub_->GetSession(&g, get, &x);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_NE(st.error_message().find("evicted: idle"), std::string::npos) << st.error_message();
  EXPECT_EQ(server_->sessions().EvictionCounts()["idle"], 2);
}

// The answer a session keeps for a client whose stream breaks is compact (the model-resolution depth,
// re-encoded on replay), and the replay is byte for byte the answer that was sent, in every format
// and at an output size other than the model's.
TEST_F(ServerTest, AReplayedAnswerIsTheSentOneByteForByteAndIsKeptCompact) {
  StartServer(v1::ServerConfig());
  for (const v1::DepthFormat format : {v1::DEPTH_FLOAT32, v1::DEPTH_FLOAT16, v1::DEPTH_KITTI_PNG}) {
    SCOPED_TRACE(v1::DepthFormat_Name(format));
    v1::StreamRequest open = Open();
    open.mutable_open()->mutable_options()->set_format(format);
    open.mutable_open()->mutable_options()->set_output_width(1242);
    open.mutable_open()->mutable_options()->set_output_height(375);
    v1::SessionInfo info;
    v1::StreamResponse sent, replay;
    StreamThenReplay(open, 3, &info, &sent, &replay);
    ASSERT_EQ(sent.depth().frame_index(), 2);
    EXPECT_EQ(replay.depth().format(), format);
    EXPECT_EQ(replay.depth().width(), 1242);
    EXPECT_EQ(replay.depth().height(), 375);
    EXPECT_EQ(replay.SerializeAsString(), sent.SerializeAsString()) << "the same bytes as the lost answer";
    // Kept compact: the snapshot (which carries the kept answer) is far smaller than a float32 answer.
    v1::SessionSnapshot snap;
    ASSERT_TRUE(Export(info.session_id(), &snap).ok());
    EXPECT_LT(snap.blob().size(), size_t{1242} * 375 * 4 / 4) << "the kept answer is not the full-size map";
  }
}

// A session with a camera: its answers go through the camera's view (NaN where the model saw
// nothing), and its replay is the sent answer byte for byte too.
TEST_F(ServerTest, ACameraSessionsReplayIsTheSentAnswer) {
  StartServer(v1::ServerConfig());
  v1::StreamRequest open = Open();
  v1::CameraIntrinsics* camera = open.mutable_open()->mutable_options()->mutable_camera();
  camera->set_fx_norm(0.9f);
  camera->set_fy_norm(1.6f);
  camera->set_cx_norm(0.5f);
  camera->set_cy_norm(0.5f);
  camera->set_ignore_bottom_norm(0.1f);
  v1::SessionInfo info;
  v1::StreamResponse sent, replay;
  StreamThenReplay(open, 2, &info, &sent, &replay);
  const std::vector<float> depth = Floats(sent.depth());
  ASSERT_TRUE(std::any_of(depth.begin(), depth.end(), [](float d) { return std::isnan(d); }))
      << "the hood is not seen: the answer went through the camera's view";
  EXPECT_EQ(replay.SerializeAsString(), sent.SerializeAsString()) << "the same bytes as the lost answer";
}

// Two replicas sharing a session store (a directory here; Redis behind nginx in
// tests/deploy/failover_test.sh). The second replica never held the session: a resume there loads it
// from the store, continues with the same depth as an uninterrupted stream and says where the state
// came from and how many answered frames it lacks.
TEST_F(ServerTest, AResumeOnAnotherReplicaLoadsTheSessionFromTheStoreAndSaysSo) {
  const fs::path key = *dir_ / "shared.key";
  std::ofstream(key) << std::string(40, 'k');
  fs::permissions(key, fs::perms::owner_read | fs::perms::owner_write, fs::perm_options::replace);
  v1::ServerConfig c;
  c.set_session_store("dir:" + (*dir_ / "shared_store").string());
  c.add_snapshot_key_files(key.string());
  // Only replica B writes periodic snapshots: a directory store is restored whole at start, so B
  // must find it empty when it starts beside a live A.
  v1::ServerConfig with_snapshots = c;
  with_snapshots.set_snapshot_every_frames(2);

  // The uninterrupted reference, on a session of its own.
  StartServer(c);
  v1::SessionInfo reference_info;
  const std::vector<std::vector<float>> reference = StreamOnce(6, &reference_info);
  // Replica A answers frames 0-2, then drains with the stream open.
  grpc::ClientContext a_ctx;
  v1::SessionInfo info;
  auto a_stream = OpenStream(&a_ctx, &info);
  Send(a_stream.get(), 0, 3);
  std::unique_ptr<server::DepthServer> a = std::move(server_);
  StartServer(with_snapshots);  // replica B
  absl::StatusOr<int> handed;
  EXPECT_EQ(DrainWithOpenStream(*a, a_stream.get(), &handed).error_code(), grpc::StatusCode::UNAVAILABLE);
  ASSERT_TRUE(handed.ok());
  EXPECT_GE(*handed, 1);
  a.reset();

  v1::StreamRequest resume;
  resume.mutable_resume()->set_session_id(info.session_id());
  resume.mutable_resume()->set_resume_token(info.resume_token());
  resume.mutable_resume()->set_awaiting_frame_index(3);
  grpc::ClientContext b_ctx;
  v1::SessionInfo resumed;
  auto b_stream = OpenStream(&b_ctx, &resumed, resume);
  EXPECT_TRUE(resumed.restored_from_store());
  EXPECT_EQ(resumed.frames_not_in_state(), 0) << "a drain hands off the state after the last answer";
  EXPECT_EQ(resumed.next_frame_index(), 3);
  const std::vector<std::vector<float>> continued = Send(b_stream.get(), 3, 5);
  EXPECT_EQ(continued[0], reference[3]) << "the state moved exactly";
  EXPECT_EQ(continued[1], reference[4]);

  // B is "killed" (no drain) after frame 4: only the snapshot after 4 answered frames is stored.
  b_stream->WritesDone();
  b_stream->Finish();
  std::unique_ptr<server::DepthServer> b = std::move(server_);
  b.reset();
  StartServer(with_snapshots);  // restores the directory store at start: the session is held again
  grpc::ClientContext c_ctx;
  v1::SessionInfo again;
  resume.mutable_resume()->set_awaiting_frame_index(5);
  auto c_stream = OpenStream(&c_ctx, &again, resume);
  EXPECT_EQ(again.next_frame_index(), 4) << "the periodic snapshot after 4 answered frames";
  EXPECT_TRUE(again.restored_from_store()) << "restored at start from the store, and said on the first resume";
  EXPECT_EQ(again.frames_not_in_state(), 1) << "frame 4 was answered but is not in the state";
  // Frame 4 is accepted again (from the restored state).
  const std::vector<std::vector<float>> redo = Send(c_stream.get(), 4, 5);
  EXPECT_EQ(redo[0], reference[4]) << "the state after frame 3 was kept exactly";
  c_stream->WritesDone();
  c_stream->Finish();
}

TEST_F(ServerTest, DropOldestKeepsTheNewestFramesAndReportsDrops) {
  StartServer();
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  v1::StreamRequest open = Open();
  open.mutable_open()->mutable_options()->set_queue_policy(v1::DROP_OLDEST);
  auto s = OpenStream(&ctx, &info, open);
  for (int i = 0; i < 8; ++i) ASSERT_TRUE(s->Write(FrameRequest(i, (*frames_)[static_cast<size_t>(i % 6)])));
  s->WritesDone();
  std::vector<int64_t> answered, dropped;
  v1::StreamResponse r;
  while (s->Read(&r)) {
    ASSERT_TRUE(r.has_depth());
    answered.push_back(r.depth().frame_index());
    for (int64_t d : r.depth().dropped_frame_indices()) dropped.push_back(d);
  }
  EXPECT_TRUE(s->Finish().ok());
  EXPECT_EQ(answered.size() + dropped.size(), 8u);
  EXPECT_TRUE(std::is_sorted(answered.begin(), answered.end()));
  EXPECT_EQ(answered.back(), 7) << "the newest frame is always answered";
  EXPECT_GE(dropped.size(), 1u);
}

}  // namespace
}  // namespace depth
