// In-process depth server on port 0, a real gRPC client and a real (small, freshly initialised) network.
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
#include "core/data/tensors.h"
#include "core/model/checkpoint.h"
#include "core/model/model_config.h"
#include "core/serving/batcher.h"
#include "core/serving/session.h"
#include "core/util/crc32.h"
#include "core/util/hmac.h"
#include "depth/v1/depth_service.grpc.pb.h"
#include "depth/v1/session_state.pb.h"
#include "server/frame_codec.h"
#include "server/server_runtime.h"
#include "tests/server/server_fixture.h"
#include "tests/serving_test_util.h"
#include "tests/test_data.h"

namespace depth {
namespace {
namespace fs = std::filesystem;

// The PNG with its IHDR width and height replaced (the CRC no longer matches: a decoder that ran
// would fail differently; the server must refuse from the header alone).
std::string WithDeclaredSize(std::string png, uint32_t width, uint32_t height) {
  for (int i = 0; i < 4; ++i) {
    png[static_cast<size_t>(16 + i)] = static_cast<char>((width >> (24 - 8 * i)) & 0xFF);
    png[static_cast<size_t>(20 + i)] = static_cast<char>((height >> (24 - 8 * i)) & 0xFF);
  }
  return png;
}

// A real small JPEG whose SOF segment is patched to declare width x height.
std::string JpegDeclaring(uint16_t width, uint16_t height) {
  cv::Mat img(16, 16, CV_8UC3, cv::Scalar(40, 80, 120));
  std::vector<uchar> out;
  cv::imencode(".jpg", img, out);
  for (size_t i = 2; i + 9 < out.size(); ++i) {
    if (out[i] == 0xFF && out[i + 1] == 0xC0) {
      out[i + 5] = static_cast<uchar>(height >> 8);
      out[i + 6] = static_cast<uchar>(height & 0xFF);
      out[i + 7] = static_cast<uchar>(width >> 8);
      out[i + 8] = static_cast<uchar>(width & 0xFF);
      break;
    }
  }
  return std::string(out.begin(), out.end());
}

double MaxDiff(const std::vector<float>& a, const std::vector<float>& b) {
  double m = 0;
  for (size_t i = 0; i < a.size(); ++i) m = std::max(m, static_cast<double>(std::abs(a[i] - b[i])));
  return m;
}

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
    v1::SessionInfo idle_info;
    idle = OpenStream(&idle_ctx, &idle_info);
    ASSERT_TRUE(s->Write(FrameRequest(2, (*frames_)[2])));
    // Frame 2 is read at once and then held for company for 1.5 s: drop the stream inside that time.
    std::this_thread::sleep_for(std::chrono::milliseconds(300));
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
  auto idle = OpenStream(&idle_ctx, &idle_info);  // the company the batcher waits for
  ASSERT_TRUE(s->Write(FrameRequest(2, (*frames_)[2])));
  std::this_thread::sleep_for(std::chrono::milliseconds(300));  // frame 2 is read, then held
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
  StartServer(c);
  v1::CreateSessionRequest create;
  v1::SessionInfo a, b, x;
  grpc::ClientContext c1, c2, c3;
  ASSERT_TRUE(stub_->CreateSession(&c1, create, &a).ok());
  ASSERT_TRUE(stub_->CreateSession(&c2, create, &b).ok());
  grpc::Status st = stub_->CreateSession(&c3, create, &x);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << st.error_message();
  std::this_thread::sleep_for(std::chrono::milliseconds(1600));
  grpc::ClientContext g;
  v1::GetSessionRequest get;
  get.set_session_id(a.session_id());
  st = stub_->GetSession(&g, get, &x);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::NOT_FOUND);
  EXPECT_NE(st.error_message().find("evicted: idle"), std::string::npos) << st.error_message();
  EXPECT_EQ(server_->sessions().EvictionCounts()["idle"], 2);
}

TEST_F(ServerTest, BadInputsGiveClearErrorsAndTheSessionStaysUsable) {
  StartServer();
  struct Case {
    std::function<v1::StreamRequest()> make;
    grpc::StatusCode code;
    std::string text;
  };
  cv::Mat small(32, 48, CV_8UC3, cv::Scalar(10, 20, 30));
  const std::vector<Case> cases = {
      {[] {
         auto r = FrameRequest(1, "");
         r.mutable_frame()->mutable_image()->set_jpeg("not a jpeg");
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "cannot decode"},
      {[&] { return FrameRequest(1, Png(small)); }, grpc::StatusCode::INVALID_ARGUMENT,
       "this session's frames are 192x64"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         auto* p = r.mutable_frame()->mutable_sparse()->mutable_points()->add_points();
         p->set_u(3);
         p->set_v(3);
         p->set_depth_m(std::nanf(""));
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "must be finite"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         auto* p = r.mutable_frame()->mutable_sparse()->mutable_points()->add_points();
         p->set_u(500);
         p->set_v(3);
         p->set_depth_m(5);
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "outside"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         cv::Mat u16(10, 10, CV_16UC1, cv::Scalar(256));
         std::vector<uchar> png;
         cv::imencode(".png", u16, png);
         r.mutable_frame()->mutable_sparse()->set_kitti_png(std::string(png.begin(), png.end()));
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "sparse depth map is 10x10"},
      {[] { return FrameRequest(0, (*frames_)[0]); }, grpc::StatusCode::INVALID_ARGUMENT, "goes backwards"},
      // Overflow: INT64_MAX has no next index (it used to be accepted and wrap the expected index).
      {[] { return FrameRequest(std::numeric_limits<int64_t>::max(), (*frames_)[1]); },
       grpc::StatusCode::INVALID_ARGUMENT, "frame_index 9223372036854775807 outside"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         auto* p = r.mutable_frame()->mutable_sparse()->mutable_points()->add_points();
         p->set_u(1e30f);
         p->set_v(1e30f);
         p->set_depth_m(5);
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "lies outside"},
      // Decompression bombs: the header declares 20000x20000, refused before any pixel is decoded.
      {[] { return FrameRequest(1, WithDeclaredSize((*frames_)[1], 20000, 20000)); },
       grpc::StatusCode::INVALID_ARGUMENT, "declares 20000x20000"},
      {[] {
         auto r = FrameRequest(1, "");
         r.mutable_frame()->mutable_image()->set_jpeg(JpegDeclaring(20000, 20000));
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "declares 20000x20000"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         cv::Mat u16(10, 10, CV_16UC1, cv::Scalar(256));
         std::vector<uchar> png;
         cv::imencode(".png", u16, png);
         r.mutable_frame()->mutable_sparse()->set_kitti_png(
             WithDeclaredSize(std::string(png.begin(), png.end()), 20000, 20000));
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "sparse depth map is 20000x20000"},
      {[] { return Open(); }, grpc::StatusCode::FAILED_PRECONDITION, "second open"},
      // Odometry: every model checks the values, whether or not it uses them.
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         r.mutable_frame()->set_speed_mps(std::nan(""));
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "frame.speed_mps nan"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         r.mutable_frame()->set_speed_mps(200);
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "frame.speed_mps 200 must be in [0, 150]"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         r.mutable_frame()->set_odometer_m(-3);
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "frame.odometer_m -3"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         r.mutable_frame()->set_speed_mps(10);
         r.mutable_frame()->set_timestamp_s(std::numeric_limits<double>::infinity());
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "frame.timestamp_s inf"},
  };
  for (const Case& c : cases) {
    grpc::ClientContext ctx;
    v1::SessionInfo info;
    auto s = OpenStream(&ctx, &info);
    Send(s.get(), 0, 1);
    ExpectStreamError(s.get(), &ctx, c.make(), c.code, c.text);
    // The session survives: resume it and continue.
    grpc::ClientContext ctx2;
    v1::StreamRequest resume;
    resume.mutable_resume()->set_session_id(info.session_id());
    resume.mutable_resume()->set_resume_token(info.resume_token());
    v1::SessionInfo resumed;
    auto s2 = OpenStream(&ctx2, &resumed, resume);
    Send(s2.get(), 1, 2);
    s2->WritesDone();
    EXPECT_TRUE(s2->Finish().ok()) << c.text;
  }
  {  // a frame before the session is opened
    grpc::ClientContext ctx;
    auto s = stub_->StreamDepth(&ctx);
    ExpectStreamError(s.get(), &ctx, FrameRequest(0, (*frames_)[0]), grpc::StatusCode::FAILED_PRECONDITION,
                      "before the session");
  }
  {  // unknown session
    grpc::ClientContext ctx;
    auto s = stub_->StreamDepth(&ctx);
    v1::StreamRequest resume;
    resume.mutable_resume()->set_session_id("0123456789abcdef0123456789abcdef");
    ExpectStreamError(s.get(), &ctx, resume, grpc::StatusCode::NOT_FOUND, "unknown session");
  }
  {  // unknown model
    grpc::ClientContext ctx;
    auto s = stub_->StreamDepth(&ctx);
    ExpectStreamError(s.get(), &ctx, Open("nope"), grpc::StatusCode::NOT_FOUND, "unknown model");
  }
  {  // a completion model without sparse input
    grpc::ClientContext ctx;
    v1::SessionInfo info;
    auto s = OpenStream(&ctx, &info, Open("completion"));
    EXPECT_TRUE(info.metric());
    ExpectStreamError(s.get(), &ctx, FrameRequest(0, (*frames_)[0]), grpc::StatusCode::INVALID_ARGUMENT,
                      "needs sparse depth");
  }
}

// Every field of the open message is checked before a session exists, for streams and for
// CreateSession; an output size that used to make the encoder throw on a worker thread (and abort
// the process) is refused, and the server keeps serving.
TEST_F(ServerTest, InvalidSessionOptionsAreRefusedBeforeTheSessionExists) {
  StartServer();
  struct Case {
    std::function<void(v1::SessionOptions*)> edit;
    std::string text;
  };
  // Intrinsics with the given fx, fy, cx (cy centred).
  auto camera = [](float fx, float fy, float cx) {
    return [=](v1::SessionOptions* o) {
      o->mutable_camera()->set_fx_norm(fx);
      o->mutable_camera()->set_fy_norm(fy);
      o->mutable_camera()->set_cx_norm(cx);
      o->mutable_camera()->set_cy_norm(0.5f);
    };
  };
  const std::vector<Case> cases = {
      {[](v1::SessionOptions* o) { o->set_output_width(1000000000); }, "options.output_width 1000000000"},
      {[](v1::SessionOptions* o) { o->set_output_height(-3); }, "options.output_height -3"},
      {[](v1::SessionOptions* o) { o->set_queue_policy(static_cast<v1::QueuePolicy>(9)); }, "options.queue_policy 9"},
      {[](v1::SessionOptions* o) { o->set_format(static_cast<v1::DepthFormat>(99)); }, "options.format 99"},
      {camera(std::nanf(""), 1.9f, 0.5f), "options.camera.fx_norm is not finite"},
      {camera(0.58f, 0.0f, 0.5f), "options.camera.fy_norm 0"},
      {camera(-0.58f, 1.9f, 0.5f), "options.camera.fx_norm -0.58"},
      {camera(0.58f, 1.9f, 1.5f), "options.camera.cx_norm 1.5 puts the principal point outside"},
      {[](v1::SessionOptions* o) { o->set_camera_height_m(-1.65); }, "options.camera_height_m -1.65"},
      {[](v1::SessionOptions* o) { o->set_camera_height_m(std::nan("")); }, "options.camera_height_m nan"},
      {[](v1::SessionOptions* o) { o->set_camera_pitch_deg(45); }, "options.camera_pitch_deg 45 must be in [-30, 30]"},
      {[](v1::SessionOptions* o) { o->set_camera_pitch_deg(std::nan("")); }, "options.camera_pitch_deg nan"},
  };
  for (const Case& c : cases) {
    v1::StreamRequest open = Open();
    c.edit(open.mutable_open()->mutable_options());
    grpc::ClientContext ctx;
    auto s = stub_->StreamDepth(&ctx);
    ExpectStreamError(s.get(), &ctx, open, grpc::StatusCode::INVALID_ARGUMENT, c.text);
    grpc::ClientContext unary;
    v1::CreateSessionRequest create;
    *create.mutable_options() = open.open().options();
    v1::SessionInfo info;
    grpc::Status st = stub_->CreateSession(&unary, create, &info);
    EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << c.text;
    EXPECT_NE(st.error_message().find(c.text), std::string::npos) << st.error_message();
  }
  {  // Predict with an unknown format is refused before inference.
    grpc::ClientContext ctx;
    v1::PredictRequest req;
    *req.mutable_frame() = FrameRequest(0, (*frames_)[0]).frame();
    req.set_format(static_cast<v1::DepthFormat>(42));
    v1::DepthFrame out;
    grpc::Status st = stub_->Predict(&ctx, req, &out);
    EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
    EXPECT_NE(st.error_message().find("format 42"), std::string::npos) << st.error_message();
  }
  // The largest allowed output size works, and the server still serves a plain stream.
  v1::StreamRequest open = Open();
  open.mutable_open()->mutable_options()->set_output_width(4096);
  open.mutable_open()->mutable_options()->set_output_height(8);
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info, open);
  ASSERT_TRUE(s->Write(FrameRequest(0, (*frames_)[0])));
  v1::StreamResponse r;
  ASSERT_TRUE(s->Read(&r));
  EXPECT_EQ(r.depth().width(), 4096);
  EXPECT_EQ(r.depth().height(), 8);
  s->WritesDone();
  EXPECT_TRUE(s->Finish().ok());
}

// SessionOptions.camera is used: a supervised (metric, monocular) model answering for a camera with
// twice the training focal length in x and 1.5 times in y scales its depth by sqrt(2 * 1.5); the
// completion model (scale from its sparse input) and the model's own camera leave depth unchanged.
TEST_F(ServerTest, ClientCameraRescalesMonocularMetricDepth) {
  const fs::path models = *dir_ / "models_camera";
  fs::create_directories(models);
  WriteModel(models, "selfsup", v1::SELF_SUPERVISED, "v1");
  WriteModel(models, "completion", v1::COMPLETION, "c1");
  WriteModel(models, "supervised", v1::SUPERVISED, "s1");
  v1::ServerConfig config;
  config.set_model_dir(models.string());
  StartServer(config);
  auto depth_for = [&](const std::string& model, float fx, float fy, bool sparse) {
    v1::StreamRequest open = Open(model);
    if (fx > 0) {
      auto* cam = open.mutable_open()->mutable_options()->mutable_camera();
      cam->set_fx_norm(fx);
      cam->set_fy_norm(fy);
      cam->set_cx_norm(0.5f);
      cam->set_cy_norm(0.5f);
    }
    grpc::ClientContext ctx;
    v1::SessionInfo info;
    auto s = OpenStream(&ctx, &info, open);
    // A frame of the model's aspect (96x64): the session's camera view then crops nothing, and only
    // the focal length differs between the sessions compared.
    cv::Mat rgb = cv::imdecode(std::vector<uchar>((*frames_)[0].begin(), (*frames_)[0].end()), cv::IMREAD_COLOR);
    cv::resize(rgb, rgb, cv::Size(96, 64), 0, 0, cv::INTER_AREA);
    std::vector<uchar> png;
    cv::imencode(".png", rgb, png);
    v1::StreamRequest frame = FrameRequest(0, std::string(png.begin(), png.end()));
    if (sparse) {
      auto* p = frame.mutable_frame()->mutable_sparse()->mutable_points()->add_points();
      p->set_u(20);
      p->set_v(30);
      p->set_depth_m(7);
    }
    EXPECT_TRUE(s->Write(frame));
    v1::StreamResponse r;
    EXPECT_TRUE(s->Read(&r));
    s->WritesDone();
    EXPECT_TRUE(s->Finish().ok());
    return Floats(r.depth());
  };
  const std::vector<float> own = depth_for("supervised", 0, 0, false);
  const std::vector<float> same = depth_for("supervised", 0.58f, 1.92f, false);
  const std::vector<float> longer = depth_for("supervised", 1.16f, 2.88f, false);
  ASSERT_EQ(own.size(), longer.size());
  EXPECT_LT(MaxDiff(own, same), 1e-5);
  const double k = std::sqrt(2.0 * 1.5);
  double worst = 0;
  for (size_t i = 0; i < own.size(); ++i) worst = std::max(worst, std::abs(longer[i] / (k * own[i]) - 1.0));
  EXPECT_LT(worst, 1e-5);
  const std::vector<float> completion_own = depth_for("completion", 0, 0, true);
  const std::vector<float> completion_longer = depth_for("completion", 1.16f, 2.88f, true);
  EXPECT_LT(MaxDiff(completion_own, completion_longer), 1e-5);
}

// A self-supervised session that sends sparse depth answers metric depth and says how;
// without evidence the answer says NONE and metric false.
TEST_F(ServerTest, SelfSupervisedSessionsGetAMetricScaleFromSparseDepth) {
  StartServer(v1::ServerConfig());
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info, Open(""));
  ASSERT_FALSE(info.metric()) << "a self-supervised model";
  v1::StreamResponse r;
  ASSERT_TRUE(s->Write(FrameRequest(0, (*frames_)[0])));
  ASSERT_TRUE(s->Read(&r));
  EXPECT_EQ(r.depth().scale().source(), v1::SCALE_SOURCE_NONE) << "no sparse depth, no camera height";
  EXPECT_FALSE(r.depth().metric());
  v1::StreamRequest frame = FrameRequest(1, (*frames_)[1]);
  for (int i = 0; i < 60; ++i) {
    auto* p = frame.mutable_frame()->mutable_sparse()->mutable_points()->add_points();
    p->set_u(static_cast<float>(5 + (i * 17) % 80));
    p->set_v(static_cast<float>(30 + (i * 7) % 30));
    p->set_depth_m(9.0f);
  }
  ASSERT_TRUE(s->Write(frame));
  ASSERT_TRUE(s->Read(&r));
  EXPECT_EQ(r.depth().scale().source(), v1::SCALE_SPARSE);
  EXPECT_TRUE(r.depth().metric());
  // One frame of agreeing points: confidence grows by about a tenth per such frame (tracker memory 10).
  EXPECT_GT(r.depth().scale().confidence(), 0.05);
  EXPECT_LE(r.depth().scale().confidence(), 0.1);
  EXPECT_GT(r.depth().scale().value(), 0);
  s->WritesDone();
  EXPECT_TRUE(s->Finish().ok());
}

// Odometry: self-supervised models say they take it (ModelInfo.odometry), metric ones do not;
// a session sending its odometer with consecutive frames of a synthetic drive gets SCALE_ODOMETRY from
// the second frame on (the motion found by aligning the frames), and an odometer that goes backwards is
// INVALID_ARGUMENT naming the field.
TEST_F(ServerTest, SelfSupervisedSessionsGetAMetricScaleFromOdometry) {
  const fs::path models = *dir_ / "models_odometry";
  fs::create_directories(models);
  WriteModel(models, "selfsup", v1::SELF_SUPERVISED, "o1");
  WriteModel(models, "sup", v1::SUPERVISED, "s1");
  v1::ServerConfig config;
  config.set_model_dir(models.string());
  StartServer(config);
  for (const char* name : {"selfsup", "sup"}) {
    grpc::ClientContext ctx;
    v1::GetModelInfoRequest req;
    req.set_model(name);
    v1::ModelInfo info;
    ASSERT_TRUE(stub_->GetModelInfo(&ctx, req, &info).ok());
    EXPECT_EQ(info.odometry(), std::string(name) == "selfsup") << name;
  }
  const auto with_odometer = [](int64_t index, double odometer) {
    v1::StreamRequest r = FrameRequest(index, (*frames_)[static_cast<size_t>(index)]);
    r.mutable_frame()->set_odometer_m(odometer);
    r.mutable_frame()->set_timestamp_s(0.1 * static_cast<double>(index));
    return r;
  };
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info, Open(""));
  v1::StreamResponse r;
  ASSERT_TRUE(s->Write(with_odometer(0, 50.0)));
  ASSERT_TRUE(s->Read(&r));
  EXPECT_EQ(r.depth().scale().source(), v1::SCALE_SOURCE_NONE) << "one frame: no motion yet";
  EXPECT_FALSE(r.depth().metric());
  ASSERT_TRUE(s->Write(with_odometer(1, 51.2)));
  ASSERT_TRUE(s->Read(&r));
  EXPECT_EQ(r.depth().scale().source(), v1::SCALE_ODOMETRY);
  EXPECT_TRUE(r.depth().metric());
  EXPECT_GT(r.depth().scale().value(), 0);
  EXPECT_GT(r.depth().scale().confidence(), 0.05);
  ExpectStreamError(s.get(), &ctx, with_odometer(2, 51.0), grpc::StatusCode::INVALID_ARGUMENT,
                    "frame.odometer_m 51 goes backwards");
  server_.reset();
}

// The camera-height scale end to end: the shipped self-supervised model on real frames of
// the KITTI camera, 1.65 m above the road. The level road is found in most frames (depth_eval: all
// 78 of this drive's); from the first of them on, answers are metric from SCALE_CAMERA_HEIGHT with a
// plausible scale, before it they say no source and not metric.
TEST_F(ServerTest, ACameraHeightSessionOnRealFramesGetsAScaleFromTheRoad) {
  const fs::path models = *dir_ / "models_shipped";
  fs::create_directories(models);
  fs::copy_file(fs::path(DEPTH_SOURCE_DIR) / "deploy" / "models" / "selfsup-recurrent.ckpt", models / "selfsup.ckpt");
  v1::ServerConfig config;
  config.set_model_dir(models.string());
  StartServer(config);
  v1::StreamRequest open = Open("");
  open.mutable_open()->mutable_options()->set_camera_height_m(1.65);
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info, open);
  int from_road = 0;
  for (int i = 0; i < 8; ++i) {
    const std::string path = testing_data::SharedDriveDir() + "/image_02/data/" + absl::StrFormat("%010d.png", i);
    std::ifstream in(path, std::ios::binary);
    const std::string png((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
    ASSERT_FALSE(png.empty()) << "cannot read " << path;
    ASSERT_TRUE(s->Write(FrameRequest(i, png)));
    v1::StreamResponse r;
    ASSERT_TRUE(s->Read(&r));
    const v1::MetricScale& scale = r.depth().scale();
    if (scale.source() == v1::SCALE_CAMERA_HEIGHT) {
      ++from_road;
      EXPECT_TRUE(r.depth().metric()) << "frame " << i;
      EXPECT_GT(scale.value(), 0.1) << "frame " << i;
      EXPECT_LT(scale.value(), 100.0) << "frame " << i;
      EXPECT_GT(scale.confidence(), 0.0) << "frame " << i;
    } else {
      EXPECT_EQ(scale.source(), v1::SCALE_SOURCE_NONE) << "frame " << i;
      EXPECT_EQ(from_road, 0) << "frame " << i << ": the road's scale, once found, stays";
      EXPECT_FALSE(r.depth().metric()) << "frame " << i;
    }
  }
  EXPECT_GE(from_road, 4) << "the road in fewer than half of 8 real frames";
  s->WritesDone();
  EXPECT_TRUE(s->Finish().ok());
}

// A JPEG four times the model's 96x64 input decodes at 1/4 (server/frame_codec.h) unless the
// config asks for whole decoding; either way the answer has the frame's own size and nearly the
// same depth.
TEST_F(ServerTest, AJpegFourTimesTheModelInputDecodesReducedAndIsAnsweredAtItsOwnSize) {
  SyntheticOptions o;
  o.width = 384;
  o.height = 256;
  o.num_frames = 1;
  o.seed = 4;
  cv::Mat bgr;
  cv::cvtColor(SyntheticSequence::Create(o).value()->LoadFrame(0)->rgb, bgr, cv::COLOR_RGB2BGR);
  std::vector<uchar> jpeg;
  ASSERT_TRUE(cv::imencode(".jpg", bgr, jpeg, {cv::IMWRITE_JPEG_QUALITY, 95}));
  const auto answer = [&](bool full_size) {
    v1::ServerConfig c;
    c.set_full_size_jpeg_decode(full_size);
    StartServer(c);
    grpc::ClientContext ctx;
    v1::SessionInfo info;
    auto s = OpenStream(&ctx, &info);
    v1::StreamRequest r;
    r.mutable_frame()->set_frame_index(0);
    r.mutable_frame()->mutable_image()->set_jpeg(std::string(jpeg.begin(), jpeg.end()));
    EXPECT_TRUE(s->Write(r));
    v1::StreamResponse response;
    EXPECT_TRUE(s->Read(&response));
    EXPECT_EQ(response.depth().width(), 384);
    EXPECT_EQ(response.depth().height(), 256);
    s->WritesDone();
    EXPECT_TRUE(s->Finish().ok());
    server_.reset();
    return Floats(response.depth());
  };
  const std::vector<float> reduced = answer(false), whole = answer(true);
  ASSERT_EQ(reduced.size(), 384u * 256u);
  ASSERT_EQ(whole.size(), reduced.size());
  std::vector<double> relative;
  for (size_t i = 0; i < whole.size(); ++i) relative.push_back(std::abs(reduced[i] - whole[i]) / whole[i]);
  std::sort(relative.begin(), relative.end());
  EXPECT_GT(relative.back(), 0.0) << "the option decides how the frame is decoded";
  EXPECT_LT(relative[relative.size() / 2], 0.02) << "median relative difference";
}

TEST(FrameCodec, JpegReductionIsTheSmallestScaleThatStillCoversTheNetworkInput) {
  EXPECT_EQ(server::JpegReduction(1242, 375, cv::Size(320, 96)), 2);  // 311 columns at 1/4 would not do
  EXPECT_EQ(server::JpegReduction(1242, 375, cv::Size(640, 192)), 1);
  EXPECT_EQ(server::JpegReduction(639, 192, cv::Size(320, 96)), 2) << "libjpeg rounds up: 320 columns";
  EXPECT_EQ(server::JpegReduction(637, 192, cv::Size(320, 96)), 1);
  EXPECT_EQ(server::JpegReduction(2560, 768, cv::Size(320, 96)), 8);
  EXPECT_EQ(server::JpegReduction(2560, 768, cv::Size()), 1) << "no network size: the whole image";
}

// A real KITTI JPEG frame (1242x375) for the shipped 320x96 input decodes at half size: the model
// sees nearly the same input, and the answer keeps the frame's own size.
TEST(FrameCodec, AJpegTwiceTheNetworkInputDecodesAtHalfSizeAndKeepsItsOwnSize) {
  std::ifstream file(testing_data::TrainingDriveDir() + "/image_02/data/0000000000.jpg", std::ios::binary);
  ASSERT_TRUE(file) << "needs the shared KITTI drive 0005";
  v1::Image jpeg;
  jpeg.set_jpeg(std::string(std::istreambuf_iterator<char>(file), {}));
  const server::CodecLimits limits;
  auto whole = server::DecodeImage(jpeg, limits);
  auto reduced = server::DecodeImage(jpeg, limits, cv::Size(320, 96));
  ASSERT_TRUE(whole.ok() && reduced.ok()) << whole.status() << reduced.status();
  EXPECT_EQ(whole->rgb.size(), cv::Size(1242, 375));
  EXPECT_EQ(reduced->rgb.size(), cv::Size(621, 188));
  EXPECT_EQ(cv::Size(reduced->width, reduced->height), cv::Size(1242, 375));
  const torch::Tensor a = PrepareModelInput(whole->rgb, cv::Mat(), 320, 96).image;
  const torch::Tensor b = PrepareModelInput(reduced->rgb, cv::Mat(), 320, 96).image;
  const double mean_diff = (a - b).abs().mean().item<double>() * 255;
  EXPECT_LT(mean_diff, 3.0) << "grey levels (measured 2.2)";
  EXPECT_GT(mean_diff, 0.0) << "the reduced decode is a different (DCT-domain) filter";
  std::vector<uchar> png;
  ASSERT_TRUE(cv::imencode(".png", whole->rgb, png));
  v1::Image as_png;
  as_png.set_png(std::string(png.begin(), png.end()));
  auto png_decoded = server::DecodeImage(as_png, limits, cv::Size(320, 96));
  ASSERT_TRUE(png_decoded.ok()) << png_decoded.status();
  EXPECT_EQ(png_decoded->rgb.size(), cv::Size(1242, 375)) << "a PNG does not scale while decoding";
}

// Secure by default: loopback unless configured; another address needs tokens, TLS or an explicit
// insecure: true.
TEST(ServerConfig, NonLoopbackListenNeedsTokensTlsOrInsecure) {
  EXPECT_TRUE(server::IsLoopbackAddress("127.0.0.1:0"));
  EXPECT_TRUE(server::IsLoopbackAddress("[::1]:50051"));
  EXPECT_TRUE(server::IsLoopbackAddress("localhost:1"));
  EXPECT_FALSE(server::IsLoopbackAddress("0.0.0.0:50051"));
  EXPECT_FALSE(server::IsLoopbackAddress("[::]:50051"));
  v1::ServerConfig c;
  c.set_model_dir("models");
  EXPECT_EQ(server::WithDefaults(c).listen(), "127.0.0.1:50051");
  EXPECT_TRUE(server::ValidateServerConfig(server::WithDefaults(c)).ok());
  c.set_listen("0.0.0.0:50051");
  absl::Status st = server::ValidateServerConfig(server::WithDefaults(c));
  EXPECT_EQ(st.code(), absl::StatusCode::kPermissionDenied);
  EXPECT_NE(st.message().find("insecure: true"), std::string::npos) << st;
  v1::ServerConfig with_token = c;
  auto* t = with_token.add_tokens();
  t->set_token("t");
  t->set_identity("vehicle");
  EXPECT_TRUE(server::ValidateServerConfig(server::WithDefaults(with_token)).ok());
  c.set_insecure(true);
  EXPECT_TRUE(server::ValidateServerConfig(server::WithDefaults(c)).ok());
  c.set_listen("50051");
  EXPECT_FALSE(server::ValidateServerConfig(server::WithDefaults(c)).ok());
}

TEST(ServerConfig, TokensComeFromAMountedFileLineByLine) {
  const fs::path file = fs::temp_directory_path() / ("tokens_" + std::to_string(::getpid()));
  std::ofstream(file) << "# vehicles\n0123456789abcdef-car1 vehicle-1\n\n  fedcba9876543210-car2\tvehicle-2  \n";
  v1::ServerConfig c;
  ASSERT_TRUE(server::AddTokensFromFile(file.string(), &c).ok());
  ASSERT_EQ(c.tokens_size(), 2);
  EXPECT_EQ(c.tokens(1).token(), "fedcba9876543210-car2");
  EXPECT_EQ(c.tokens(1).identity(), "vehicle-2");
  std::ofstream(file) << "short vehicle-1\n";
  absl::Status st = server::AddTokensFromFile(file.string(), &c);
  EXPECT_TRUE(absl::IsInvalidArgument(st));
  EXPECT_NE(st.message().find(":1:"), std::string::npos) << "names the line: " << st;
  std::ofstream(file) << "# nothing\n";
  EXPECT_TRUE(absl::IsInvalidArgument(server::AddTokensFromFile(file.string(), &c)));
  fs::remove(file);
  EXPECT_TRUE(absl::IsNotFound(server::AddTokensFromFile(file.string(), &c)));
}

// Snapshots are signed: an edited one (even with a recomputed CRC) or one signed by a key the
// server does not hold is refused; rotation keeps old keys verifying; ids are checked; sessions per
// identity and their creation rate are bounded (fake clock, no sleeping).
TEST(SessionManager, SignedSnapshotsQuotasAndCreationRate) {
  const fs::path dir = fs::temp_directory_path() / ("session_manager_test_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  testing_util::WriteTinyModel(dir, "m", v1::SELF_SUPERVISED, "v1", 3);
  ModelRegistry registry(dir.string(), torch::kCPU);
  ASSERT_TRUE(registry.Rescan().ok());
  auto model = registry.Latest("m").value();
  const std::string k1(40, 'a'), k2(40, 'b');
  absl::Time now = absl::FromUnixSeconds(1000);
  auto clock = [&now] { return now; };
  SessionLimits limits;
  SessionManager a(limits, clock, SnapshotKeys{{k1}});
  auto s = a.Create(model, "alice");
  ASSERT_TRUE(s.ok()) << s.status();
  const std::string blob = a.Export((*s)->id(), "alice").value();

  SessionManager rotated(limits, clock, SnapshotKeys{{k2, k1}});  // new key first, old one still verifies
  EXPECT_TRUE(rotated.Import(blob, registry, "alice").ok());
  SessionManager other(limits, clock, SnapshotKeys{{k2}});
  absl::Status st = other.Import(blob, registry, "alice").status();
  EXPECT_EQ(st.code(), absl::StatusCode::kPermissionDenied) << st;
  EXPECT_NE(st.message().find("not signed by a key"), std::string::npos) << st;

  // Edited state with a fresh CRC: the signature no longer verifies.
  v1::SessionSnapshotBlob edited;
  ASSERT_TRUE(edited.ParseFromString(blob));
  v1::SessionState state;
  ASSERT_TRUE(state.ParseFromString(edited.state()));
  state.set_next_frame_index(0);
  state.set_owner("mallory");
  edited.set_state(state.SerializeAsString());
  edited.set_crc32(Crc32(edited.state().data(), edited.state().size()));
  SessionManager b(limits, clock, SnapshotKeys{{k1}});
  st = b.Import(edited.SerializeAsString(), registry, "mallory").status();
  EXPECT_EQ(st.code(), absl::StatusCode::kPermissionDenied) << st;
  EXPECT_NE(st.message().find("does not verify"), std::string::npos) << st;
  // Corruption in transit is told apart from forgery.
  std::string corrupted = blob;
  corrupted[corrupted.size() / 2] ^= 0x5a;
  EXPECT_FALSE(b.Import(corrupted, registry, "alice").ok());

  // A validly signed snapshot with an id that is not a session id (as if the key had leaked).
  state.set_session_id("../../x");
  v1::SessionSnapshotBlob bad_id;
  bad_id.set_state(state.SerializeAsString());
  bad_id.set_crc32(Crc32(bad_id.state().data(), bad_id.state().size()));
  bad_id.set_key_id(edited.key_id());
  bad_id.set_hmac_sha256(HmacSha256(k1, bad_id.state()));
  st = b.Import(bad_id.SerializeAsString(), registry, std::nullopt).status();
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument) << st;
  EXPECT_FALSE(IsSessionId("../../x"));
  EXPECT_TRUE(IsSessionId((*s)->id()));

  // Quota: two sessions per identity; another identity is not affected.
  SessionLimits quota;
  quota.max_sessions_per_identity = 2;
  SessionManager q(quota, clock);
  EXPECT_TRUE(q.Create(model, "alice").ok());
  EXPECT_TRUE(q.Create(model, "alice").ok());
  st = q.Create(model, "alice").status();
  EXPECT_EQ(st.code(), absl::StatusCode::kResourceExhausted) << st;
  EXPECT_NE(st.message().find("its limit"), std::string::npos) << st;
  EXPECT_TRUE(q.Create(model, "bob").ok());

  // Rate: 1 per second with a burst of 2.
  SessionLimits rate;
  rate.creations_per_second = 1;
  rate.creation_burst = 2;
  SessionManager r(rate, clock);
  EXPECT_TRUE(r.Create(model, "alice").ok());
  EXPECT_TRUE(r.Create(model, "alice").ok());
  st = r.Create(model, "alice").status();
  EXPECT_EQ(st.code(), absl::StatusCode::kResourceExhausted) << st;
  EXPECT_NE(st.message().find("rate limit"), std::string::npos) << st;
  EXPECT_TRUE(r.Create(model, "bob").ok());
  now += absl::Seconds(1);
  EXPECT_TRUE(r.Create(model, "alice").ok());
  fs::remove_all(dir);
}

TEST_F(ServerTest, OversizedMessageIsRefused) {
  v1::ServerConfig c;
  c.set_max_message_bytes(20000);
  StartServer(c);
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info);
  v1::StreamRequest big = FrameRequest(0, std::string(50000, 'x'));
  s->Write(big);
  v1::StreamResponse r;
  while (s->Read(&r)) {
  }
  EXPECT_EQ(s->Finish().error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
}

TEST_F(ServerTest, AuthRejectsMissingAndUnknownTokensAndSessionsBelongToTheirCreator) {
  v1::ServerConfig c;
  auto* t = c.add_tokens();
  t->set_token("secret-a");
  t->set_identity("alice");
  t = c.add_tokens();
  t->set_token("secret-b");
  t->set_identity("bob");
  StartServer(c);
  v1::CreateSessionRequest create;
  v1::SessionInfo info;
  grpc::ClientContext none;
  EXPECT_EQ(stub_->CreateSession(&none, create, &info).error_code(), grpc::StatusCode::UNAUTHENTICATED);
  grpc::ClientContext wrong;
  wrong.AddMetadata("authorization", "Bearer guess");
  EXPECT_EQ(stub_->CreateSession(&wrong, create, &info).error_code(), grpc::StatusCode::UNAUTHENTICATED);
  grpc::ClientContext alice;
  alice.AddMetadata("authorization", "Bearer secret-a");
  ASSERT_TRUE(stub_->CreateSession(&alice, create, &info).ok());
  grpc::ClientContext bob;
  bob.AddMetadata("authorization", "Bearer secret-b");
  v1::GetSessionRequest get;
  get.set_session_id(info.session_id());
  v1::SessionInfo seen;
  EXPECT_EQ(stub_->GetSession(&bob, get, &seen).error_code(), grpc::StatusCode::PERMISSION_DENIED);
}

TEST_F(ServerTest, HealthModelsAndDrainWithSnapshotAndRestore) {
  v1::ServerConfig c;
  c.set_state_dir((*dir_ / "state").string());
  c.set_enable_reflection(true);
  StartServer(c);
  // grpc.health.v1.Health/Check with an empty service name: SERVING is field 1 = 1.
  auto health = [&]() -> int {
    client::ConnectionOptions co;
    return client::CheckHealth(channel_, co).value_or(-1);
  };
  EXPECT_EQ(health(), 1) << "SERVING";
  {  // Server reflection lists the service.
    absl::StatusOr<std::string> services = ListServicesByReflection(channel_);
    ASSERT_TRUE(services.ok()) << services.status();
    EXPECT_NE(services->find("depth.v1.DepthService"), std::string::npos);
  }
  grpc::ClientContext lc;
  v1::ListModelsResponse models;
  ASSERT_TRUE(stub_->ListModels(&lc, v1::ListModelsRequest(), &models).ok());
  EXPECT_EQ(models.models_size(), 2);
  EXPECT_EQ(models.default_model(), "selfsup");

  v1::SessionInfo info;
  const std::vector<std::vector<float>> before = StreamOnce(6, &info);
  // Drain while a second stream is still open: with a session store (the state_dir), the stream
  // hands its session off at once (nothing in flight) and ends with UNAVAILABLE, so that its client
  // resumes it; the detached first session follows.
  grpc::ClientContext open_ctx;
  v1::SessionInfo second;
  auto open_stream = OpenStream(&open_ctx, &second);
  absl::StatusOr<int> saved;
  const grpc::Status ended = DrainWithOpenStream(*server_, open_stream.get(), &saved);
  EXPECT_EQ(ended.error_code(), grpc::StatusCode::UNAVAILABLE) << ended.error_message();
  EXPECT_NE(ended.error_message().find("session store"), std::string::npos) << ended.error_message();
  ASSERT_TRUE(saved.ok());
  EXPECT_EQ(*saved, 2);
  // Snapshots hold resume tokens: the folder and files are the server user's only.
  EXPECT_EQ(fs::status(*dir_ / "state").permissions() & fs::perms::all, fs::perms::owner_all);
  for (const auto& e : fs::directory_iterator(*dir_ / "state")) {
    EXPECT_EQ(e.status().permissions() & fs::perms::all, fs::perms::owner_read | fs::perms::owner_write) << e.path();
  }
  server_.reset();
  StartServer(c);  // restores the snapshot
  grpc::ClientContext gc;
  v1::GetSessionRequest get;
  get.set_session_id(info.session_id());
  v1::SessionInfo restored;
  ASSERT_TRUE(stub_->GetSession(&gc, get, &restored).ok());
  EXPECT_EQ(restored.next_frame_index(), 6);
  EXPECT_EQ(restored.frames_processed(), 6);
  // The last answer survived the restart: a client still waiting for frame 5 gets it replayed,
  // identical to what the first server computed.
  grpc::ClientContext rc;
  rc.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(10));  // no replay: fail, not hang
  v1::StreamRequest resume;
  resume.mutable_resume()->set_session_id(info.session_id());
  resume.mutable_resume()->set_resume_token(info.resume_token());
  resume.mutable_resume()->set_awaiting_frame_index(5);
  v1::SessionInfo resumed;
  auto rs = OpenStream(&rc, &resumed, resume);
  v1::StreamResponse replay;
  ASSERT_TRUE(rs->Read(&replay));
  ASSERT_TRUE(replay.has_depth());
  EXPECT_EQ(replay.depth().frame_index(), 5);
  EXPECT_EQ(Floats(replay.depth()), before[5]);
  rs->WritesDone();
  EXPECT_TRUE(rs->Finish().ok());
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
    grpc::ClientContext ctx;
    v1::SessionInfo info;
    auto s = OpenStream(&ctx, &info, open);
    v1::StreamResponse sent;
    for (int i = 0; i < 3; ++i) {
      ASSERT_TRUE(s->Write(FrameRequest(i, (*frames_)[static_cast<size_t>(i)])));
      ASSERT_TRUE(s->Read(&sent));
    }
    s->WritesDone();
    s->Finish();
    ASSERT_EQ(sent.depth().frame_index(), 2);
    // Kept compact: the snapshot (which carries the kept answer) is far smaller than a float32 answer.
    v1::SessionSnapshot snap;
    ASSERT_TRUE(Export(info.session_id(), &snap).ok());
    EXPECT_LT(snap.blob().size(), size_t{1242} * 375 * 4 / 4) << "the kept answer is not the full-size map";
    grpc::ClientContext rc;
    rc.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(10));
    v1::StreamRequest resume;
    resume.mutable_resume()->set_session_id(info.session_id());
    resume.mutable_resume()->set_resume_token(info.resume_token());
    resume.mutable_resume()->set_awaiting_frame_index(2);
    v1::SessionInfo resumed;
    auto rs = OpenStream(&rc, &resumed, resume);
    v1::StreamResponse replay;
    ASSERT_TRUE(rs->Read(&replay));
    EXPECT_EQ(replay.depth().format(), format);
    EXPECT_EQ(replay.depth().width(), 1242);
    EXPECT_EQ(replay.depth().height(), 375);
    EXPECT_EQ(replay.SerializeAsString(), sent.SerializeAsString()) << "the same bytes as the lost answer";
    rs->WritesDone();
    EXPECT_TRUE(rs->Finish().ok());
  }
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

TEST_F(ServerTest, DrainWithoutAStoreRefusesNewSessionsAndLetsOpenStreamsFinish) {
  StartServer(v1::ServerConfig());
  grpc::ClientContext open_ctx;
  v1::SessionInfo info;
  auto open_stream = OpenStream(&open_ctx, &info);
  absl::StatusOr<int> saved;
  std::thread drain([&] { saved = server_->Drain(absl::Seconds(10)); });
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  client::ConnectionOptions co;
  EXPECT_EQ(client::CheckHealth(channel_, co).value_or(-1), 2) << "NOT_SERVING while draining";
  grpc::ClientContext refused;
  v1::SessionInfo none;
  grpc::Status st = stub_->CreateSession(&refused, v1::CreateSessionRequest(), &none);
  EXPECT_EQ(st.error_code(), grpc::StatusCode::UNAVAILABLE) << st.error_message();
  Send(open_stream.get(), 0, 1);
  open_stream->WritesDone();
  EXPECT_TRUE(open_stream->Finish().ok());
  drain.join();
  ASSERT_TRUE(saved.ok());
  EXPECT_EQ(*saved, 0) << "nowhere to keep sessions";
}

std::string HttpGet(int port, const std::string& path) {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  ::inet_pton(AF_INET, "127.0.0.1", &addr.sin_addr);
  if (::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0) return "";
  const std::string req = "GET " + path + " HTTP/1.0\r\n\r\n";
  ::send(fd, req.data(), req.size(), 0);
  std::string out;
  char buf[4096];
  for (ssize_t n; (n = ::recv(fd, buf, sizeof(buf), 0)) > 0;) out.append(buf, static_cast<size_t>(n));
  ::close(fd);
  return out;
}

TEST_F(ServerTest, PrometheusMetricsCountFramesAndSessions) {
  v1::ServerConfig c;
  c.set_metrics_listen("127.0.0.1:0");
  StartServer(c);
  ASSERT_GT(server_->metrics_port(), 0);
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info);
  Send(s.get(), 0, 3);
  const std::string text = HttpGet(server_->metrics_port(), "/metrics");
  EXPECT_NE(text.find("200 OK"), std::string::npos);
  EXPECT_NE(text.find("depth_frames_total 3"), std::string::npos) << text;
  EXPECT_NE(text.find("depth_active_sessions 1"), std::string::npos) << text;
  EXPECT_NE(text.find("depth_batch_size_count 3"), std::string::npos) << text;
  EXPECT_NE(text.find("depth_frame_latency_ms_bucket{le=\"+Inf\"} 3"), std::string::npos) << text;
  EXPECT_NE(HttpGet(server_->metrics_port(), "/other").find("404"), std::string::npos);
  s->WritesDone();
  s->Finish();
}

TEST_F(ServerTest, HotReloadServesNewSessionsWhileOldOnesKeepTheirVersion) {
  const fs::path models = *dir_ / "reload_models";
  fs::create_directories(models);
  fs::copy_file(*dir_ / "models" / "selfsup.ckpt", models / "selfsup.ckpt", fs::copy_options::overwrite_existing);
  v1::ServerConfig c;
  c.set_model_dir(models.string());
  StartServer(c);
  grpc::ClientContext ctx;
  v1::SessionInfo old_session;
  auto s = OpenStream(&ctx, &old_session);
  const auto before = Send(s.get(), 0, 1);
  EXPECT_EQ(old_session.model_version(), "v1");
  WriteModel(models, "selfsup@v2", v1::SELF_SUPERVISED, "v2");
  ASSERT_EQ(server_->registry().Rescan().value(), 1);
  grpc::ClientContext nc;
  v1::SessionInfo fresh;
  ASSERT_TRUE(stub_->CreateSession(&nc, v1::CreateSessionRequest(), &fresh).ok());
  EXPECT_EQ(fresh.model_version(), "v2");
  // The old session still answers, on v1.
  Send(s.get(), 1, 2);
  grpc::ClientContext gc;
  v1::GetSessionRequest get;
  get.set_session_id(old_session.session_id());
  v1::SessionInfo now;
  ASSERT_TRUE(stub_->GetSession(&gc, get, &now).ok());
  EXPECT_EQ(now.model_version(), "v1");
  grpc::ClientContext mc;
  v1::GetModelInfoRequest mi;
  mi.set_model("selfsup");
  v1::ModelInfo info;
  ASSERT_TRUE(stub_->GetModelInfo(&mc, mi, &info).ok());
  EXPECT_EQ(info.version(), "v2");
  EXPECT_EQ(info.loaded_versions_size(), 2);
  // A truncated and a garbage checkpoint offered for reload are skipped, named, and v2 keeps serving.
  {
    std::ifstream in(models / "selfsup@v2.ckpt", std::ios::binary);
    std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
    std::ofstream(models / "selfsup@v3.ckpt", std::ios::binary) << bytes.substr(0, bytes.size() / 2);
    std::ofstream(models / "selfsup@v4.ckpt", std::ios::binary) << std::string(4096, '\x5a');
  }
  ASSERT_EQ(server_->registry().Rescan().value(), 0);
  const auto errors = server_->registry().LoadErrors();
  EXPECT_EQ(errors.count((models / "selfsup@v3.ckpt").string()), 1u);
  EXPECT_EQ(errors.count((models / "selfsup@v4.ckpt").string()), 1u);
  grpc::ClientContext after;
  v1::SessionInfo still;
  ASSERT_TRUE(stub_->CreateSession(&after, v1::CreateSessionRequest(), &still).ok());
  EXPECT_EQ(still.model_version(), "v2");
  Send(s.get(), 2, 3);
  s->WritesDone();
  s->Finish();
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

// TLS with a throw-away self-signed certificate for localhost (openssl CLI, Debian's openssl package).
TEST_F(ServerTest, TlsServesEncryptedClientsAndRefusesPlaintext) {
  const fs::path tls = *dir_ / "tls";
  fs::create_directories(tls);
  const std::string cmd =
      "openssl req -x509 -newkey rsa:2048 -nodes -days 1 -subj /CN=localhost -addext "
      "subjectAltName=DNS:localhost -keyout " +
      (tls / "key.pem").string() + " -out " + (tls / "cert.pem").string() + " > /dev/null 2>&1";
  ASSERT_EQ(std::system(cmd.c_str()), 0) << "openssl is needed for this test: " << cmd;
  v1::ServerConfig c;
  c.set_tls_cert((tls / "cert.pem").string());
  c.set_tls_key((tls / "key.pem").string());
  StartServer(c);
  std::ifstream in(tls / "cert.pem");
  std::stringstream pem;
  pem << in.rdbuf();
  grpc::SslCredentialsOptions ssl;
  ssl.pem_root_certs = pem.str();
  grpc::ChannelArguments args;
  args.SetSslTargetNameOverride("localhost");
  auto secure =
      grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(server_->port()), grpc::SslCredentials(ssl), args);
  auto secure_stub = v1::DepthService::NewStub(secure);
  grpc::ClientContext ok_ctx;
  v1::ListModelsResponse models;
  EXPECT_TRUE(secure_stub->ListModels(&ok_ctx, v1::ListModelsRequest(), &models).ok());
  grpc::ClientContext plain_ctx;
  plain_ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(3));
  EXPECT_FALSE(stub_->ListModels(&plain_ctx, v1::ListModelsRequest(), &models).ok()) << "plaintext refused";
}

TEST_F(ServerTest, MutualTlsRequiresAClientCertificateSignedByTheCa) {
  const fs::path d = *dir_ / "mtls";
  fs::create_directories(d);
  auto p = [&](const char* f) { return (d / f).string(); };
  const std::string q = " > /dev/null 2>&1";
  const std::vector<std::string> cmds = {
      "openssl req -x509 -newkey rsa:2048 -nodes -days 1 -subj /CN=test-ca -keyout " + p("ca.key") + " -out " +
          p("ca.pem") + q,
      "openssl req -newkey rsa:2048 -nodes -subj /CN=localhost -addext subjectAltName=DNS:localhost -keyout " +
          p("server.key") + " -out " + p("server.csr") + q,
      "openssl x509 -req -in " + p("server.csr") + " -CA " + p("ca.pem") + " -CAkey " + p("ca.key") +
          " -CAcreateserial -days 1 -copy_extensions copy -out " + p("server.pem") + q,
      "openssl req -newkey rsa:2048 -nodes -subj /CN=vehicle -keyout " + p("client.key") + " -out " + p("client.csr") +
          q,
      "openssl x509 -req -in " + p("client.csr") + " -CA " + p("ca.pem") + " -CAkey " + p("ca.key") +
          " -CAcreateserial -days 1 -out " + p("client.pem") + q,
  };
  for (const std::string& c : cmds) ASSERT_EQ(std::system(c.c_str()), 0) << c;
  auto read = [](const std::string& f) {
    std::ifstream in(f);
    std::stringstream s;
    s << in.rdbuf();
    return s.str();
  };
  v1::ServerConfig c;
  c.set_tls_cert(p("server.pem"));
  c.set_tls_key(p("server.key"));
  c.set_tls_client_ca(p("ca.pem"));
  StartServer(c);
  grpc::ChannelArguments args;
  args.SetSslTargetNameOverride("localhost");
  const std::string target = "127.0.0.1:" + std::to_string(server_->port());
  grpc::SslCredentialsOptions with_cert;
  with_cert.pem_root_certs = read(p("ca.pem"));
  with_cert.pem_private_key = read(p("client.key"));
  with_cert.pem_cert_chain = read(p("client.pem"));
  auto good = v1::DepthService::NewStub(grpc::CreateCustomChannel(target, grpc::SslCredentials(with_cert), args));
  grpc::ClientContext ok_ctx;
  v1::ListModelsResponse models;
  grpc::Status st = good->ListModels(&ok_ctx, v1::ListModelsRequest(), &models);
  EXPECT_TRUE(st.ok()) << st.error_message();
  grpc::SslCredentialsOptions no_cert;
  no_cert.pem_root_certs = with_cert.pem_root_certs;
  auto bad = v1::DepthService::NewStub(grpc::CreateCustomChannel(target, grpc::SslCredentials(no_cert), args));
  grpc::ClientContext bad_ctx;
  bad_ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(3));
  EXPECT_FALSE(bad->ListModels(&bad_ctx, v1::ListModelsRequest(), &models).ok()) << "no client certificate";
}

}  // namespace
}  // namespace depth
