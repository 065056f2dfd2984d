// core/serving/session.h: a Session's two locks' data (progress, state with its generation,
// save/restore), the network-owned state format, and the SessionManager's clock-driven eviction.
#include "core/serving/session.h"

#include <google/protobuf/unknown_field_set.h>
#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "core/util/crc32.h"
#include "core/util/hmac.h"
#include "depth/v1/session_state.pb.h"
#include "tests/serving_session_util.h"

namespace depth {
namespace {
using testing_util::NewSession;
using testing_util::TinyModel;

// What a server holding `key` writes for `state`: `blob` with the state, its checksum and signature.
std::string SignedSnapshot(v1::SessionSnapshotBlob blob, const v1::SessionState& state, const std::string& key) {
  blob.set_state(state.SerializeAsString());
  blob.set_crc32(Crc32(blob.state().data(), blob.state().size()));
  blob.set_hmac_sha256(HmacSha256(key, blob.state()));
  return blob.SerializeAsString();
}

// A session manager that signs its snapshots with `key`, and a registry with the tiny model.
struct SigningServer {
  SigningServer()
      : sessions(
            {}, [] { return absl::Now(); }, SnapshotKeys{{key}}) {
    registry.Add(TinyModel());
  }
  const std::string key = std::string(40, 'k');  // before `sessions`, which is built with it
  SessionManager sessions;
  ModelRegistry registry{"unused", torch::kCPU};
};

// The export of a new session of owner "a" that has streamed, so that its snapshot holds the
// hidden and cell tensors; the session stays open (its id in `id`).
v1::SessionSnapshotBlob ExportStreamedSession(SessionManager& sessions, std::string* id) {
  auto s = sessions.Create(TinyModel(), "a").value();
  const LstmState initial = TinyModel()->net->InitialState(1);
  s->WriteState(s->ReadState().generation, {initial.h + 1, initial.c + 1});
  v1::SessionSnapshotBlob blob;
  EXPECT_TRUE(blob.ParseFromString(sessions.Export(s->id(), "a").value()));
  *id = s->id();
  return blob;
}

TEST(Session, AResetDuringTheForwardPassWinsOverTheStateItComputes) {
  auto session = NewSession(QueuePolicy::kBlock);
  const LstmState initial = TinyModel()->net->InitialState(1);
  EXPECT_EQ(session->state_bytes(), 0);
  Session::StateRead before = session->ReadState();
  EXPECT_FALSE(before.state.defined()) << "a new session holds the learned initial state (undefined)";
  session->WriteState(before.generation, {initial.h + 1, initial.c + 1});
  EXPECT_EQ(session->state_bytes(), initial.bytes());
  EXPECT_TRUE(session->ReadState().state.defined());

  Session::StateRead during = session->ReadState();                        // the batcher reads, then the pass runs...
  session->ResetState();                                                   // ...a Reset arrives...
  session->WriteState(during.generation, {initial.h + 2, initial.c + 2});  // ...and the pass ends
  EXPECT_FALSE(session->ReadState().state.defined()) << "the reset is not overwritten";
  EXPECT_EQ(session->state_bytes(), 0);
}

TEST(Session, SaveAndRestoreCarryStateProgressAndTheKeptAnswer) {
  auto a = NewSession(QueuePolicy::kBlock);
  const LstmState initial = TinyModel()->net->InitialState(1);
  a->WriteState(a->ReadState().generation, {initial.h * 3, initial.c * 3});
  a->CommitAnswer(4, "answer 4");
  auto b = NewSession(QueuePolicy::kBlock);
  ASSERT_TRUE(b->Restore(a->Save()).ok());
  EXPECT_EQ(b->progress().next_frame_index, 5);
  EXPECT_EQ(b->progress().frames_processed, 1);
  EXPECT_EQ(b->AnswerFor(4), std::optional<std::string>("answer 4"));
  EXPECT_TRUE(torch::equal(b->ReadState().state.h, initial.h * 3));
  EXPECT_EQ(b->state_bytes(), a->state_bytes());
}

TEST(RecurrentState, TheNetworkNamesChecksAndRestoresItsState) {
  const DepthNet& net = TinyModel()->net;
  const LstmState initial = net->InitialState(1);
  const LstmState state{initial.h + 0.25, initial.c - 0.25};
  std::vector<StateTensor> tensors = net->StateTensors(state);
  ASSERT_EQ(tensors.size(), 2u);
  EXPECT_EQ(tensors[0].name, "hidden");
  EXPECT_EQ(tensors[1].name, "cell");
  absl::StatusOr<LstmState> back = net->StateFromTensors(tensors, torch::kCPU);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_TRUE(torch::equal(back->h, state.h));
  EXPECT_TRUE(torch::equal(back->c, state.c));

  std::vector<StateTensor> wrong_shape = tensors;
  wrong_shape[0].value = torch::zeros({1, 3, 2, 3});
  EXPECT_EQ(net->StateFromTensors(wrong_shape, torch::kCPU).status().code(), absl::StatusCode::kFailedPrecondition);
  std::vector<StateTensor> wrong_name = tensors;
  wrong_name[1].name = "memory";
  EXPECT_EQ(net->StateFromTensors(wrong_name, torch::kCPU).status().code(), absl::StatusCode::kFailedPrecondition);

  // Undefined states are the learned initial state, also inside a batch.
  const LstmState batch = net->StackStates({LstmState{}, state});
  EXPECT_TRUE(torch::equal(batch.h[0], initial.h[0]));
  EXPECT_TRUE(torch::equal(batch.h[1], state.h[0]));
  EXPECT_TRUE(torch::equal(batch.Row(1).c, state.c));
}

TEST(SessionManager, EvictsByItsClockIdleAndUnresumedSessionsButNotStreamingOnes) {
  absl::Time now = absl::FromUnixSeconds(5000);
  SessionLimits limits;
  limits.idle_timeout = absl::Seconds(300);
  limits.resume_ttl = absl::Seconds(60);
  SessionManager sessions(limits, [&now] { return now; });
  auto idle = sessions.Create(TinyModel(), "a").value();
  auto dropped = sessions.Create(TinyModel(), "a").value();
  auto streaming = sessions.Create(TinyModel(), "a").value();
  sessions.Attach(dropped->id());
  sessions.Detach(dropped->id());  // its stream broke: resume_ttl starts
  sessions.Attach(streaming->id());

  now += absl::Seconds(59);
  EXPECT_EQ(sessions.EvictExpired(), 0);
  now += absl::Seconds(2);
  EXPECT_EQ(sessions.EvictExpired(), 1) << "61 s after its stream broke";
  EXPECT_NE(sessions.Get(dropped->id(), "a").status().message().find("evicted: resume TTL expired"), std::string::npos);

  for (int i = 0; i < 5; ++i) {  // frames keep the streaming session alive past the idle timeout
    now += absl::Seconds(100);
    sessions.Touch(streaming->id());
  }
  EXPECT_EQ(sessions.EvictExpired(), 1);
  EXPECT_NE(sessions.Get(idle->id(), "a").status().message().find("evicted: idle"), std::string::npos);
  EXPECT_TRUE(sessions.Get(streaming->id(), "a").ok());
  EXPECT_EQ(sessions.EvictionCounts()["idle"], 1);
  EXPECT_EQ(sessions.EvictionCounts()["resume TTL expired"], 1);
}

TEST(SessionManager, ASnapshotWithFieldsThisServerDoesNotKnowIsRefusedNotImportedAsFresh) {
  SigningServer server;
  std::string id;
  const v1::SessionSnapshotBlob blob = ExportStreamedSession(server.sessions, &id);
  v1::SessionState state;
  ASSERT_TRUE(state.ParseFromString(blob.state()));
  EXPECT_EQ(state.state_size(), 2) << "hidden and cell, by name";
  // The reserved unnamed layout: the state in field 12/13 instead of named tensors.
  state.clear_state();
  state.GetReflection()->MutableUnknownFields(&state)->AddLengthDelimited(12, std::string(64, '\0'));
  ASSERT_TRUE(server.sessions.Close(id, "a").value());
  absl::StatusOr<std::shared_ptr<Session>> imported =
      server.sessions.Import(SignedSnapshot(blob, state, server.key), server.registry, "a");
  EXPECT_EQ(imported.status().code(), absl::StatusCode::kFailedPrecondition) << imported.status();
}

// A self-supervised session's metric scale lives with its recurrent state.
TEST(Session, TheMetricScaleIsSavedRestoredAndResetWithTheState) {
  auto a = NewSession();
  EXPECT_EQ(a->UpdateScale(a->ReadState().generation, std::nullopt).weight, 0) << "no scale before any measurement";
  for (int i = 0; i < 5; ++i)
    a->UpdateScale(a->ReadState().generation, ScaleMeasurement{ScaleSource::kSparse, 7.5, 1.0, 100});
  auto b = NewSession();
  ASSERT_TRUE(b->Restore(a->Save()).ok());
  const ScaleTracker::State restored =
      b->UpdateScale(b->ReadState().generation, std::nullopt);  // a frame without evidence
  EXPECT_NEAR(std::exp(restored.log_scale), 7.5, 1e-9);
  EXPECT_EQ(restored.source, ScaleSource::kSparse);
  EXPECT_EQ(restored.measurements, 5);
  const uint64_t before_reset = b->ReadState().generation;
  b->ResetState();
  EXPECT_EQ(b->UpdateScale(b->ReadState().generation, std::nullopt).weight, 0) << "Reset starts the scale afresh too";
  // A frame computed before the reset does not leave its measurement in the fresh scale.
  EXPECT_EQ(b->UpdateScale(before_reset, ScaleMeasurement{ScaleSource::kSparse, 3.0, 1.0, 100}).weight, 0);
}

// The road-plane scale back-projects with these (not a shadowed, all-zero copy).
TEST(Session, IntrinsicsAreTheClientsCameraElseTheModelsTrainingCamera) {
  const CameraIntrinsics trained = SessionIntrinsics(*TinyModel(), SessionCamera{}, 96, 64);
  EXPECT_NEAR(trained.fx, 0.58 * 96, 1e-4);
  EXPECT_NEAR(trained.fy, 1.92 * 64, 1e-4);
  EXPECT_NEAR(trained.cx, 48, 1e-4);
  EXPECT_NEAR(trained.cy, 32, 1e-4);
  EXPECT_EQ(trained.width, 96);
  EXPECT_EQ(trained.height, 64);
  const CameraIntrinsics own = SessionIntrinsics(*TinyModel(), SessionCamera{1.0f, 2.0f, 0.25f, 0.75f}, 100, 50);
  EXPECT_NEAR(own.fx, 100, 1e-4);
  EXPECT_NEAR(own.fy, 100, 1e-4);
  EXPECT_NEAR(own.cx, 25, 1e-4);
  EXPECT_NEAR(own.cy, 37.5, 1e-4);
}

TEST(SessionManager, ExportAndImportCarryTheMetricScaleAndTheCameraHeight) {
  SessionManager sessions({});
  ModelRegistry registry("unused", torch::kCPU);
  registry.Add(TinyModel());
  StreamSettings settings;
  settings.camera_height_m = 1.65;
  settings.camera_pitch_deg = 2.5;
  auto s = sessions.Create(TinyModel(), "a", SessionCamera{}, settings).value();
  s->UpdateScale(s->ReadState().generation, ScaleMeasurement{ScaleSource::kCameraHeight, 0.04, 0.8, 500});
  const std::string snapshot = sessions.Export(s->id(), "a").value();
  ASSERT_TRUE(sessions.Close(s->id(), "a").value());
  auto imported = sessions.Import(snapshot, registry, "a");
  ASSERT_TRUE(imported.ok()) << imported.status();
  EXPECT_EQ((*imported)->settings().camera_height_m, 1.65);
  EXPECT_EQ((*imported)->settings().camera_pitch_deg, 2.5);
  const ScaleTracker::State st = (*imported)->UpdateScale((*imported)->ReadState().generation, std::nullopt);
  EXPECT_NEAR(std::exp(st.log_scale), 0.04, 1e-12);
  EXPECT_EQ(st.source, ScaleSource::kCameraHeight);

  // An odometry-backed scale travels too (the previous odometry frame does not: see Session::OdometryFrame).
  (*imported)->UpdateScale((*imported)->ReadState().generation, ScaleMeasurement{ScaleSource::kOdometry, 30.0, 1.0, 1});
  (*imported)->RememberFrame((*imported)->ReadState().generation, {cv::Mat::zeros(4, 4, CV_32FC1), OdometryReading{}});
  const std::string again = sessions.Export((*imported)->id(), "a").value();
  ASSERT_TRUE(sessions.Close((*imported)->id(), "a").value());
  auto moved = sessions.Import(again, registry, "a");
  ASSERT_TRUE(moved.ok()) << moved.status();
  EXPECT_EQ((*moved)->UpdateScale((*moved)->ReadState().generation, std::nullopt).source, ScaleSource::kOdometry);
  EXPECT_FALSE((*moved)->ReadState().previous.has_value());
}

// A snapshot signed by our own key is still checked as an open message is (the reasoning of
// tests/fuzz/fuzz_snapshot_import.cc: a buggy or older server's snapshot must not become a session
// that fails on its next frame).
TEST(SessionManager, ASignedSnapshotWithOutOfRangeSettingsIsRefused) {
  const std::string key(40, 'k');
  SessionLimits limits;
  limits.max_output_dimension = 1024;
  SessionManager sessions(
      limits, [] { return absl::Now(); }, SnapshotKeys{{key}});
  ModelRegistry registry("unused", torch::kCPU);
  registry.Add(TinyModel());
  auto s = sessions.Create(TinyModel(), "a").value();
  v1::SessionSnapshotBlob good;
  ASSERT_TRUE(good.ParseFromString(sessions.Export(s->id(), "a").value()));
  ASSERT_TRUE(sessions.Close(s->id(), "a").value());
  const std::vector<std::pair<std::function<void(v1::SessionState*)>, std::string>> cases = {
      {[](v1::SessionState* st) { st->set_output_width(1000000000); }, "output size 1000000000x0 outside 0..1024"},
      {[](v1::SessionState* st) { st->set_output_height(-1); }, "output size 0x-1"},
      {[](v1::SessionState* st) { st->set_queue_policy(9); }, "queue policy 9"},
      {[](v1::SessionState* st) {
         st->set_fx_norm(std::nanf(""));
         st->set_fy_norm(1.9f);
       },
       "camera.fx_norm is not finite"},
      {[](v1::SessionState* st) { st->set_next_frame_index(-5); }, "frame counters"},
      {[](v1::SessionState* st) {
         st->set_next_frame_index(3);
         st->set_frames_processed(4);
       },
       "frame counters"},
      {[](v1::SessionState* st) { st->set_camera_height_m(1e9); }, "camera height"},
      {[](v1::SessionState* st) { st->set_camera_pitch_deg(std::nan("")); }, "pitch"},
  };
  for (const auto& [edit, message] : cases) {
    v1::SessionState state;
    ASSERT_TRUE(state.ParseFromString(good.state()));
    edit(&state);
    absl::StatusOr<std::shared_ptr<Session>> imported =
        sessions.Import(SignedSnapshot(good, state, key), registry, "a");
    EXPECT_EQ(imported.status().code(), absl::StatusCode::kDataLoss) << message << ": " << imported.status();
    EXPECT_NE(imported.status().message().find(message), std::string::npos) << imported.status();
  }
  EXPECT_TRUE(sessions.Import(good.SerializeAsString(), registry, "a").ok()) << "the unedited snapshot imports";
}

// A signed state tensor whose dimensions multiply past int64 (a fuzz_snapshot_import case) would
// wrap to 0 elements, pass the size check with no data and abort the server in from_blob: every
// such tensor is DATA_LOSS naming it.
TEST(SessionManager, ASignedStateTensorWithAnImpossibleShapeIsDataLossNotACrash) {
  SigningServer server;
  std::string id;
  const v1::SessionSnapshotBlob good = ExportStreamedSession(server.sessions, &id);
  ASSERT_TRUE(server.sessions.Close(id, "a").value());
  const int64_t big = int64_t{1} << 20;
  const std::vector<std::pair<std::vector<int64_t>, std::string>> shapes = {
      {{big, big, big, big}, "product 2^80 wraps to 0"},
      {{big, big, 64, 0}, "zero after an overflowing product"},
      {{1, 1, 1, 1, 1, 1, 1, 1, 1, 1}, "ten dimensions"},
      {{-1, 4}, "negative dimension"},
      {{big, big}, "2^40 elements"},
  };
  for (const auto& [shape, why] : shapes) {
    v1::SessionState state;
    ASSERT_TRUE(state.ParseFromString(good.state()));
    ASSERT_EQ(state.state_size(), 2);
    state.mutable_state(0)->clear_shape();
    for (int64_t d : shape) state.mutable_state(0)->add_shape(d);
    state.mutable_state(0)->clear_data();
    absl::StatusOr<std::shared_ptr<Session>> imported =
        server.sessions.Import(SignedSnapshot(good, state, server.key), server.registry, "a");
    EXPECT_EQ(imported.status().code(), absl::StatusCode::kDataLoss) << why << ": " << imported.status();
    EXPECT_NE(imported.status().message().find(state.state(0).name()), std::string::npos) << imported.status();
  }
  EXPECT_TRUE(server.sessions.Import(good.SerializeAsString(), server.registry, "a").ok())
      << "the unedited snapshot imports";
}

// Why a session went is remembered for the newest sessions only, so a server
// that opens and closes sessions for months holds a bounded table.
TEST(SessionManager, RemembersWhyOnlyTheNewestGoneSessionsWent) {
  SessionLimits limits;
  limits.max_sessions = 8;
  SessionManager sessions(limits);
  const int kClosed = 4096 + 100;  // kMinGoneRecords (4096) > 4 x max_sessions
  std::string first, last;
  for (int i = 0; i < kClosed; ++i) {
    auto s = sessions.Create(TinyModel(), "a").value();
    (i == 0 ? first : last) = s->id();
    ASSERT_TRUE(sessions.Close(s->id(), "a").value());
  }
  EXPECT_NE(sessions.Get(last, "a").status().message().find("closed"), std::string::npos)
      << sessions.Get(last, "a").status();
  const absl::Status forgotten = sessions.Get(first, "a").status();
  EXPECT_EQ(forgotten.code(), absl::StatusCode::kNotFound);
  EXPECT_EQ(forgotten.message().find("closed"), std::string::npos) << "the oldest record is gone: " << forgotten;
}

}  // namespace
}  // namespace depth
