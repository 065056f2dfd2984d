// Security of the server: listen addresses, tokens, signed snapshots and quotas, sessions owned by
// their creator, TLS and mutual TLS.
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
