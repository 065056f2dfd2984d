// The in-process server fixture of the server tests: a depth server on port 0 over two tiny
// freshly initialised models, a real gRPC client, and helpers to open streams and send frames.
#pragma once

#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "absl/status/statusor.h"
#include "core/data/synthetic.h"
#include "depth/v1/depth_service.grpc.pb.h"
#include "server/server_runtime.h"
#include "tests/serving_test_util.h"

namespace depth {
namespace fs = std::filesystem;

inline void WriteModel(const fs::path& dir, const std::string& name, v1::Setting setting, const std::string& version) {
  testing_util::WriteTinyModel(dir, name, setting, version, 3);
}

// Largest absolute difference between two depth maps of the same size.
inline double MaxDiff(const std::vector<float>& a, const std::vector<float>& b) {
  double m = 0;
  for (size_t i = 0; i < a.size(); ++i) m = std::max(m, static_cast<double>(std::abs(a[i] - b[i])));
  return m;
}

inline std::string Png(const cv::Mat& rgb) {
  cv::Mat bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  std::vector<uchar> out;
  cv::imencode(".png", bgr, out);
  return std::string(out.begin(), out.end());
}

// One message of raw bytes on a bidirectional streaming `method`: the first response's bytes, or
// the call's status when the server ends the call instead.
inline absl::StatusOr<std::string> RawStreamingCall(const std::shared_ptr<grpc::Channel>& channel,
                                                    const std::string& method, const std::string& message) {
  grpc::GenericStub generic(channel);
  grpc::CompletionQueue cq;
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(10));
  auto call = generic.PrepareCall(&ctx, method, &cq);
  void* tag;
  bool ok = false;
  auto step = [&](intptr_t want) { return cq.Next(&tag, &ok) && tag == reinterpret_cast<void*>(want) && ok; };
  std::string bytes;
  call->StartCall(reinterpret_cast<void*>(1));
  bool answered = step(1);
  if (answered) {
    grpc::Slice slice(message.data(), message.size());
    grpc::ByteBuffer request(&slice, 1);
    call->Write(request, reinterpret_cast<void*>(2));
    answered = step(2);
  }
  if (answered) {
    grpc::ByteBuffer response;
    call->Read(&response, reinterpret_cast<void*>(3));
    answered = step(3);
    std::vector<grpc::Slice> slices;
    if (answered) response.Dump(&slices);
    for (auto& sl : slices) bytes += std::string(reinterpret_cast<const char*>(sl.begin()), sl.size());
  }
  if (answered) ctx.TryCancel();
  grpc::Status status;
  call->Finish(&status, reinterpret_cast<void*>(4));
  while (cq.Next(&tag, &ok) && tag != reinterpret_cast<void*>(4)) {
  }
  cq.Shutdown();
  while (cq.Next(&tag, &ok)) {
  }
  if (answered) return bytes;
  return absl::Status(static_cast<absl::StatusCode>(status.error_code()), status.error_message());
}

// grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo with {list_services: ""}.
inline absl::StatusOr<std::string> ListServicesByReflection(const std::shared_ptr<grpc::Channel>& channel) {
  return RawStreamingCall(channel, "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
                          std::string("\x3a\x00", 2));
}

class ServerTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new fs::path(fs::temp_directory_path() / ("server_test_" + std::to_string(::getpid())));
    fs::remove_all(*dir_);
    fs::create_directories(*dir_ / "models");
    WriteModel(*dir_ / "models", "selfsup", v1::SELF_SUPERVISED, "v1");
    WriteModel(*dir_ / "models", "completion", v1::COMPLETION, "c1");
    SyntheticOptions o;
    o.width = 192;
    o.height = 64;
    o.num_frames = 6;
    o.seed = 4;
    auto seq = SyntheticSequence::Create(o).value();
    frames_ = new std::vector<std::string>;
    for (int i = 0; i < 6; ++i) frames_->push_back(Png(seq->LoadFrame(i)->rgb));
  }
  static void TearDownTestSuite() {
    fs::remove_all(*dir_);
    delete dir_;
    delete frames_;
  }

  // `clock`: the server's (a fake one for tests of idle times).
  void StartServer(
      v1::ServerConfig extra = {}, ServingCore::Clock clock = [] { return absl::Now(); }) {
    v1::ServerConfig c = extra;
    c.set_listen("127.0.0.1:0");
    if (c.model_dir().empty()) c.set_model_dir((*dir_ / "models").string());
    c.set_default_model("selfsup");
    auto s = server::DepthServer::Start(c, std::move(clock));
    ASSERT_TRUE(s.ok()) << s.status();
    server_ = std::move(s).value();
    channel_ = grpc::CreateChannel("127.0.0.1:" + std::to_string(server_->port()), grpc::InsecureChannelCredentials());
    stub_ = v1::DepthService::NewStub(channel_);
  }
  void TearDown() override { server_.reset(); }

  // Waits until session `id` has a frame between decode and answer (at most 20 s): a state of the
  // server's, read, instead of a sleep that hopes it has come.
  bool WaitForFrameInFlight(const std::string& id) { return WaitForFramesInProgress(id, true); }
  // Waits until the session has no frame in progress: a client has an answer before the server's
  // frame task has ended, so a test that sends the next frame waits for this first.
  bool WaitForFramesSettled(const std::string& id) { return WaitForFramesInProgress(id, false); }
  bool WaitForFramesInProgress(const std::string& id, bool some) {
    return WaitUntil([&] {
      std::shared_ptr<Session> s = server_->sessions().Find(id);
      return s && (s->frames_in_progress() > 0) == some;
    });
  }
  // Waits until `state` holds (at most 20 s), reading it every 2 ms.
  static bool WaitUntil(const std::function<bool()>& state) {
    for (const absl::Time until = absl::Now() + absl::Seconds(20); absl::Now() < until;) {
      if (state()) return true;
      absl::SleepFor(absl::Milliseconds(2));
    }
    return state();
  }

  using Stream = grpc::ClientReaderWriter<v1::StreamRequest, v1::StreamResponse>;

  static v1::StreamRequest Open(const std::string& model = "") {
    v1::StreamRequest r;
    r.mutable_open()->mutable_options()->set_model(model);
    return r;
  }
  static v1::StreamRequest FrameRequest(int64_t index, const std::string& png) {
    v1::StreamRequest r;
    r.mutable_frame()->set_frame_index(index);
    r.mutable_frame()->mutable_image()->set_png(png);
    return r;
  }
  static std::vector<float> Floats(const v1::DepthFrame& d) {
    std::vector<float> v(d.data().size() / 4);
    std::memcpy(v.data(), d.data().data(), v.size() * 4);
    return v;
  }

  // Streams frames [first, last) on a stream already opened; returns their depth maps.
  grpc::Status Export(const std::string& session_id, v1::SessionSnapshot* snap) {
    grpc::ClientContext ctx;
    v1::ExportSessionRequest req;
    req.set_session_id(session_id);
    return stub_->ExportSession(&ctx, req, snap);
  }
  std::vector<std::vector<float>> Send(Stream* s, int first, int last) {
    std::vector<std::vector<float>> out;
    for (int i = first; i < last; ++i) {
      EXPECT_TRUE(s->Write(FrameRequest(i, (*frames_)[static_cast<size_t>(i)])));
      v1::StreamResponse r;
      EXPECT_TRUE(s->Read(&r));
      EXPECT_TRUE(r.has_depth());
      EXPECT_EQ(r.depth().frame_index(), i);
      out.push_back(Floats(r.depth()));
    }
    return out;
  }

  // A whole stream on a session of its own: frames [0, frames), then the stream ends.
  std::vector<std::vector<float>> StreamOnce(int frames, v1::SessionInfo* info) {
    grpc::ClientContext ctx;
    auto s = OpenStream(&ctx, info);
    std::vector<std::vector<float>> out = Send(s.get(), 0, frames);
    s->WritesDone();
    s->Finish();
    return out;
  }

  // Drains `server` while `open` (a stream on it) is idle: the stream must end without another
  // answer; returns how it ended, and the drain's result in `stored`.
  static grpc::Status DrainWithOpenStream(server::DepthServer& server, Stream* open, absl::StatusOr<int>* stored) {
    std::thread drain([&] { *stored = server.Drain(absl::Seconds(10)); });
    v1::StreamResponse none;
    EXPECT_FALSE(open->Read(&none));
    const grpc::Status ended = open->Finish();
    drain.join();
    return ended;
  }

  std::unique_ptr<Stream> OpenStream(grpc::ClientContext* ctx, v1::SessionInfo* info,
                                     const v1::StreamRequest& first = Open()) {
    auto s = stub_->StreamDepth(ctx);
    EXPECT_TRUE(s->Write(first));
    v1::StreamResponse r;
    EXPECT_TRUE(s->Read(&r));
    EXPECT_TRUE(r.has_session());
    *info = r.session();
    return s;
  }

  // Streams the first `frames` frames on a session opened by `open`, drops the stream, resumes it
  // awaiting the last frame's answer and reads the replay: `sent` is the last answer as it came,
  // `replay` the resumed stream's first message. The session's info in `info`.
  void StreamThenReplay(const v1::StreamRequest& open, int frames, v1::SessionInfo* info, v1::StreamResponse* sent,
                        v1::StreamResponse* replay) {
    grpc::ClientContext ctx;
    auto s = OpenStream(&ctx, info, open);
    for (int i = 0; i < frames; ++i) {
      ASSERT_TRUE(s->Write(FrameRequest(i, (*frames_)[static_cast<size_t>(i)])));
      ASSERT_TRUE(s->Read(sent));
    }
    s->WritesDone();
    s->Finish();
    grpc::ClientContext rc;
    rc.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(10));
    v1::StreamRequest resume;
    resume.mutable_resume()->set_session_id(info->session_id());
    resume.mutable_resume()->set_resume_token(info->resume_token());
    resume.mutable_resume()->set_awaiting_frame_index(frames - 1);
    v1::SessionInfo resumed;
    auto rs = OpenStream(&rc, &resumed, resume);
    ASSERT_TRUE(rs->Read(replay));
    rs->WritesDone();
    EXPECT_TRUE(rs->Finish().ok());
  }

  // Expects the stream to end with `code` and a message containing `text` after writing `bad`.
  void ExpectStreamError(Stream* s, grpc::ClientContext*, const v1::StreamRequest& bad, grpc::StatusCode code,
                         const std::string& text) {
    s->Write(bad);
    v1::StreamResponse r;
    while (s->Read(&r)) {
    }
    grpc::Status st = s->Finish();
    EXPECT_EQ(st.error_code(), code) << st.error_message();
    EXPECT_NE(st.error_message().find(text), std::string::npos) << st.error_message();
  }

  static inline fs::path* dir_ = nullptr;
  static inline std::vector<std::string>* frames_ = nullptr;
  std::unique_ptr<server::DepthServer> server_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::DepthService::Stub> stub_;
};

}  // namespace depth
