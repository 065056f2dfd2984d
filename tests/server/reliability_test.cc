// The server against an attacker or an unlucky operator: a connection flood to the descriptor
// limit, reflection only when configured.
#include <gtest/gtest.h>

#include <arpa/inet.h>
#include <dirent.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <thread>
#include <vector>

#include <torch/torch.h>

#include <functional>
#include <limits>

#include "client/depth_stream.h"
#include "core/serving/model_registry.h"
#include "core/serving/session.h"
#include "core/serving/session_stream.h"
#include "core/util/crc32.h"
#include "core/util/hmac.h"
#include "depth/v1/session_state.pb.h"
#include "server/listener_watchdog.h"
#include "tests/server/server_fixture.h"

namespace depth {
namespace {

int OpenDescriptors() {
  absl::StatusOr<server::ListenerSample> s = server::SampleListener(0);
  return s.ok() ? s->open_descriptors : -1;
}

// The soft descriptor limit lowered for the scope of a test (this process is the server).
class LoweredDescriptorLimit {
 public:
  explicit LoweredDescriptorLimit(rlim_t soft) {
    getrlimit(RLIMIT_NOFILE, &saved_);
    rlimit lowered = saved_;
    lowered.rlim_cur = soft;
    ok_ = setrlimit(RLIMIT_NOFILE, &lowered) == 0;
  }
  ~LoweredDescriptorLimit() { setrlimit(RLIMIT_NOFILE, &saved_); }
  bool ok() const { return ok_; }

 private:
  rlimit saved_{};
  bool ok_ = false;
};

// Idle TCP connections to `port` until socket() runs out of descriptors (or `max`), then one
// more after closing one, so that a connection waits in the accept queue with the table full:
// gRPC's next accept4 then fails with EMFILE.
std::vector<int> Flood(int port, int max) {
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  std::vector<int> fds;
  auto connect_one = [&] {
    const int fd = socket(AF_INET, SOCK_STREAM | SOCK_NONBLOCK, 0);
    if (fd < 0) return false;
    connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr));  // completes in the kernel's backlog
    fds.push_back(fd);
    return true;
  };
  while (static_cast<int>(fds.size()) < max && connect_one()) {
  }
  for (int i = 0; i < 5; ++i) {  // the server accepts as we connect: top the table up again
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
    while (static_cast<int>(fds.size()) < max && connect_one()) {
    }
  }
  if (!fds.empty()) {
    close(fds.back());
    fds.pop_back();
    connect_one();
  }
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  return fds;
}

// Whether a fresh client is answered (ListModels) within `within`; the time it took.
bool ServedWithin(int port, std::chrono::seconds within, double* seconds) {
  const auto start = std::chrono::steady_clock::now();
  const auto until = start + within;
  while (std::chrono::steady_clock::now() < until) {
    grpc::ChannelArguments args;
    args.SetInt("grpc.use_local_subchannel_pool", 1);  // a connection of its own, not a pooled one
    auto channel =
        grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(port), grpc::InsecureChannelCredentials(), args);
    auto stub = v1::DepthService::NewStub(channel);
    grpc::ClientContext ctx;
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::milliseconds(500));
    v1::ListModelsResponse models;
    if (stub->ListModels(&ctx, v1::ListModelsRequest(), &models).ok()) {
      *seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
      return true;
    }
  }
  return false;
}

TEST_F(ServerTest, AConnectionFloodToTheDescriptorLimitLeavesTheServerServingAfterwards) {
  v1::ServerConfig config;
  if (const char* stall = std::getenv("DEPTH_TEST_LISTENER_STALL_MS")) config.set_listener_stall_ms(std::atoi(stall));
  StartServer(config);
  double first = 0;
  ASSERT_TRUE(ServedWithin(server_->port(), std::chrono::seconds(5), &first));
  channel_.reset();  // the fixture's client holds no connection through the flood
  stub_.reset();
  const int open = OpenDescriptors();
  ASSERT_GT(open, 0);
  LoweredDescriptorLimit limit(static_cast<rlim_t>(open + 200));
  ASSERT_TRUE(limit.ok());
  std::vector<int> flood = Flood(server_->port(), 1000);
  EXPECT_GT(flood.size(), 50u);
  for (int fd : flood) close(fd);
  double after = 0;
  EXPECT_TRUE(ServedWithin(server_->port(), std::chrono::seconds(5), &after))
      << "a new client is not served 5 s after the flood ended";
  std::cerr << "served " << after << " s after the flood ended; listener restarts: " << server_->listener_restarts()
            << "\n";
}

TEST(ListenerSample, SeesConnectionsWaitingInTheAcceptQueue) {
  const int listener = socket(AF_INET, SOCK_STREAM, 0);
  ASSERT_GE(listener, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  ASSERT_EQ(bind(listener, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)), 0);
  ASSERT_EQ(listen(listener, 16), 0);
  socklen_t len = sizeof(addr);
  getsockname(listener, reinterpret_cast<sockaddr*>(&addr), &len);
  const int port = ntohs(addr.sin_port);
  absl::StatusOr<server::ListenerSample> before = server::SampleListener(port);
  ASSERT_TRUE(before.ok()) << before.status();
  EXPECT_EQ(before->listening_sockets, 1);
  EXPECT_EQ(before->queued_connections, 0);
  std::vector<int> clients;
  for (int i = 0; i < 3; ++i) {
    clients.push_back(socket(AF_INET, SOCK_STREAM, 0));
    ASSERT_EQ(connect(clients.back(), reinterpret_cast<sockaddr*>(&addr), sizeof(addr)), 0);
  }
  absl::StatusOr<server::ListenerSample> queued = server::SampleListener(port);
  ASSERT_TRUE(queued.ok());
  EXPECT_EQ(queued->queued_connections, 3);  // nobody accepts
  EXPECT_GE(queued->open_descriptors, 4);
  EXPECT_GT(queued->descriptor_limit, queued->open_descriptors);
  close(accept(listener, nullptr, nullptr));
  EXPECT_EQ(server::SampleListener(port)->queued_connections, 2);
  for (int fd : clients) close(fd);
  close(listener);
  EXPECT_EQ(server::SampleListener(port)->listening_sockets, 0);
}

TEST_F(ServerTest, ReflectionAnswersOnlyWhenTheConfigEnablesIt) {
  StartServer();  // enable_reflection unset: off
  absl::StatusOr<std::string> off = ListServicesByReflection(channel_);
  EXPECT_EQ(off.status().code(), absl::StatusCode::kUnimplemented) << off.status();
  server_.reset();
  v1::ServerConfig c;
  c.set_enable_reflection(true);
  StartServer(c);
  absl::StatusOr<std::string> on = ListServicesByReflection(channel_);
  ASSERT_TRUE(on.ok()) << on.status();
  EXPECT_NE(on->find("depth.v1.DepthService"), std::string::npos);
}

// Random bytes and a truncated message on StreamDepth: INVALID_ARGUMENT, not the OK of a half-close.
TEST_F(ServerTest, GarbageOnTheStreamIsInvalidArgument) {
  StartServer();
  std::string random(64, '\0');
  for (size_t i = 0; i < random.size(); ++i) random[i] = static_cast<char>((i * 197 + 89) % 251);
  const std::string truncated = FrameRequest(0, (*frames_)[0]).SerializeAsString().substr(0, 40);
  for (const std::string& bad : {random, truncated}) {
    absl::StatusOr<std::string> answer = RawStreamingCall(channel_, "/depth.v1.DepthService/StreamDepth", bad);
    EXPECT_EQ(answer.status().code(), absl::StatusCode::kInvalidArgument) << answer.status();
    EXPECT_NE(answer.status().message().find("does not parse"), std::string::npos) << answer.status();
  }
  // A well-formed open still works on the same server.
  absl::StatusOr<std::string> open =
      RawStreamingCall(channel_, "/depth.v1.DepthService/StreamDepth", Open().SerializeAsString());
  ASSERT_TRUE(open.ok()) << open.status();
  v1::StreamResponse info;
  EXPECT_TRUE(info.ParseFromString(*open) && info.has_session());
}

TEST(ServerConfig, ReflectionIsRefusedWhereTokensAreRequired) {
  v1::ServerConfig c;
  c.set_model_dir("/nonexistent");
  c.set_enable_reflection(true);
  v1::AuthToken* t = c.add_tokens();
  t->set_token("0123456789abcdef0123");
  t->set_identity("fleet");
  const absl::Status s = server::ValidateServerConfig(server::WithDefaults(c));
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("reflection"), std::string::npos) << s;
}

// A snapshot whose signature is good (as if written by a buggy or older server with our key) but
// whose fields would break the session later: refused at import, naming what is wrong.
TEST(SessionManager, ASignedSnapshotIsRefusedWhenAFieldWouldBreakTheSession) {
  testing_util::TinyModelRegistry tiny("reliability_snapshot");
  ModelRegistry& registry = tiny.registry();
  const std::string key(40, 'k');
  SessionLimits limits;
  limits.max_depth_format = v1::DepthFormat_MAX;
  SessionManager manager(
      limits, [] { return absl::FromUnixSeconds(1000); }, SnapshotKeys{{key}});
  auto session = manager.Create(tiny.model(), "alice");
  ASSERT_TRUE(session.ok()) << session.status();
  v1::SessionSnapshotBlob blob;
  ASSERT_TRUE(blob.ParseFromString(manager.Export((*session)->id(), "alice").value()));
  ASSERT_TRUE(manager.Close((*session)->id(), "alice").ok());
  auto resigned = [&](const std::function<void(v1::SessionState*)>& edit) {
    v1::SessionState state;
    EXPECT_TRUE(state.ParseFromString(blob.state()));
    edit(&state);
    v1::SessionSnapshotBlob out = blob;
    out.set_state(state.SerializeAsString());
    out.set_crc32(Crc32(out.state().data(), out.state().size()));
    out.set_hmac_sha256(HmacSha256(key, out.state()));
    return out.SerializeAsString();
  };
  EXPECT_TRUE(manager.Import(resigned([](v1::SessionState*) {}), registry, "alice").ok()) << "the unedited one imports";
  ASSERT_TRUE(manager.Close((*session)->id(), "alice").ok());
  absl::Status format =
      manager.Import(resigned([](v1::SessionState* s) { s->set_depth_format(99); }), registry, "alice").status();
  EXPECT_EQ(format.code(), absl::StatusCode::kDataLoss) << format;
  EXPECT_NE(format.message().find("depth format 99"), std::string::npos) << format;
  absl::Status index =
      manager
          .Import(
              resigned([](v1::SessionState* s) { s->set_next_frame_index(std::numeric_limits<int64_t>::max() - 1); }),
              registry, "alice")
          .status();
  EXPECT_EQ(index.code(), absl::StatusCode::kDataLoss) << index;
}

// Without tokens every local client is one identity, and a crashed client's broken streams wait
// for a resume: restarting 40 times must not lock it (or its neighbours) out.
TEST(SessionManager, ACrashingClientReusesItsOwnSlotsAndANewIdentityIsAlwaysServed) {
  testing_util::TinyModelRegistry tiny("reliability_quota");
  auto model = tiny.model();
  absl::Time now = absl::FromUnixSeconds(1000);
  SessionLimits limits;
  limits.max_sessions = 8;
  limits.max_sessions_per_identity = 4;
  limits.reserved_for_new_identities = 2;
  SessionManager manager(limits, [&now] { return now; });
  std::string first;
  for (int restart = 0; restart < 40; ++restart) {  // open, stream, crash (the stream breaks)
    auto s = manager.Create(model, "anonymous@127.0.0.1");
    ASSERT_TRUE(s.ok()) << "start " << restart + 1 << ": " << s.status();
    if (first.empty()) first = (*s)->id();
    manager.Attach((*s)->id());
    manager.Detach((*s)->id());
    now += absl::Seconds(1);
  }
  absl::Status gone = manager.Get(first, "anonymous@127.0.0.1").status();
  EXPECT_EQ(gone.code(), absl::StatusCode::kNotFound);
  EXPECT_NE(gone.message().find("replaced"), std::string::npos) << gone;
  // The four newest broken streams are still resumable; a session in use is never replaced.
  auto live = manager.Create(model, "other@host");
  ASSERT_TRUE(live.ok());
  manager.Attach((*live)->id());

  SessionManager busy(limits, [&now] { return now; });  // two busy identities and the reserve
  for (int i = 0; i < 4; ++i) ASSERT_TRUE(busy.Create(model, "a").ok());
  ASSERT_TRUE(busy.Create(model, "b").ok());
  ASSERT_TRUE(busy.Create(model, "b").ok());
  absl::Status reserved = busy.Create(model, "b").status();  // 2 free: kept for new identities
  EXPECT_EQ(reserved.code(), absl::StatusCode::kResourceExhausted);
  EXPECT_NE(reserved.message().find("kept for identities that hold none"), std::string::npos) << reserved;
  EXPECT_TRUE(busy.Create(model, "c").ok());
  EXPECT_TRUE(busy.Create(model, "d").ok());
  EXPECT_EQ(busy.Create(model, "e").status().code(), absl::StatusCode::kResourceExhausted);  // full
}

TEST(FrameIndex, EveryAcceptedIndexLeavesRoomForTheNext) {
  EXPECT_TRUE(ValidateFrameIndex(kMaxFrameIndex).ok());
  EXPECT_FALSE(ValidateFrameIndex(kMaxFrameIndex + 1).ok());
  EXPECT_FALSE(ValidateFrameIndex(std::numeric_limits<int64_t>::max() - 1).ok());
  EXPECT_FALSE(ValidateFrameIndex(-1).ok());
}

TEST_F(ServerTest, AnAnswerThatCannotFitTheWireIsRefusedBeforeTheStateAdvances) {
  {  // At open: 4096 x 4096 float32 is 64 MiB, above the default message limit.
    StartServer();
    v1::StreamRequest open = Open();
    open.mutable_open()->mutable_options()->set_output_width(4096);
    open.mutable_open()->mutable_options()->set_output_height(4096);
    grpc::ClientContext ctx;
    auto s = stub_->StreamDepth(&ctx);
    ExpectStreamError(s.get(), &ctx, open, grpc::StatusCode::INVALID_ARGUMENT, "message limit");
    open.mutable_open()->mutable_options()->set_format(v1::DEPTH_FLOAT16);  // 32 MiB: fits
    grpc::ClientContext ok_ctx;
    v1::SessionInfo info;
    auto fits = OpenStream(&ok_ctx, &info, open);
    fits->WritesDone();
    fits->Finish();
    server_.reset();
  }
  // At a frame: the answer takes the frame's size (192x64 float32, 49 KB + the message) and the
  // limit is 40 KB. The frame is refused and the session has processed nothing.
  v1::ServerConfig c;
  c.set_max_message_bytes(40000);
  StartServer(c);
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info);
  ExpectStreamError(s.get(), &ctx, FrameRequest(0, (*frames_)[0]), grpc::StatusCode::INVALID_ARGUMENT, "message limit");
  grpc::ClientContext get_ctx;
  v1::GetSessionRequest get;
  get.set_session_id(info.session_id());
  v1::SessionInfo after;
  ASSERT_TRUE(stub_->GetSession(&get_ctx, get, &after).ok());
  EXPECT_EQ(after.frames_processed(), 0);
}

}  // namespace
}  // namespace depth
