// Operating the server: health, model listing, drain with and without a session store, restore,
// Prometheus metrics, hot reload.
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

TEST_F(ServerTest, DrainWithoutAStoreRefusesNewSessionsAndLetsOpenStreamsFinish) {
  StartServer(v1::ServerConfig());
  grpc::ClientContext open_ctx;
  v1::SessionInfo info;
  auto open_stream = OpenStream(&open_ctx, &info);
  absl::StatusOr<int> saved;
  std::thread drain([&] { saved = server_->Drain(absl::Seconds(10)); });
  ASSERT_TRUE(WaitUntil([&] { return server_->core().draining(); }));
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

}  // namespace
}  // namespace depth
