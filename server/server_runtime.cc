#include "server/server_runtime.h"

#include <google/protobuf/text_format.h>
#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/health_check_service_interface.h>

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"
#include "core/util/files.h"
#include "core/util/status.h"
#include "core/util/threads.h"

namespace depth::server {
namespace fs = std::filesystem;
namespace {

// The configured snapshot keys, or <state_dir>/snapshot.key (created on first use), or none (the
// session manager then makes a key of this process only).
absl::StatusOr<SnapshotKeys> LoadSnapshotKeys(const v1::ServerConfig& config) {
  SnapshotKeys keys;
  std::vector<std::string> files(config.snapshot_key_files().begin(), config.snapshot_key_files().end());
  if (files.empty() && !config.state_dir().empty()) {
    const fs::path path = fs::path(config.state_dir()) / "snapshot.key";
    if (!fs::exists(path)) {
      std::error_code ec;
      fs::create_directories(config.state_dir(), ec);
      fs::permissions(config.state_dir(), fs::perms::owner_all, fs::perm_options::replace, ec);
      std::string secret;
      while (secret.size() < 32) secret += RandomHex128();
      DEPTH_RETURN_IF_ERROR(WritePrivateFile(path.string(), secret));
      std::cerr << "depth_server: created the snapshot signing key " << path.string() << "\n";
    }
    files.push_back(path.string());
  }
  for (const std::string& f : files) {
    DEPTH_ASSIGN_OR_RETURN(std::string secret, ReadFile(f));
    if (secret.size() < 32) {
      return absl::InvalidArgumentError(
          absl::StrCat("snapshot key ", f, " has ", secret.size(), " bytes; at least 32 needed"));
    }
    std::error_code ec;
    const fs::perms p = fs::status(f, ec).permissions();
    if (!ec && (p & (fs::perms::group_all | fs::perms::others_all)) != fs::perms::none) {
      std::cerr << "depth_server: WARNING: snapshot key " << f << " is readable by other users (chmod 600 it)\n";
    }
    keys.keys.push_back(std::move(secret));
  }
  return keys;
}

}  // namespace

absl::StatusOr<v1::ServerConfig> ReadServerConfig(const std::string& path) {
  DEPTH_ASSIGN_OR_RETURN(std::string text, ReadFile(path));
  v1::ServerConfig config;
  if (!google::protobuf::TextFormat::ParseFromString(text, &config)) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": not a valid ServerConfig text proto"));
  }
  return config;
}

v1::ServerConfig WithDefaults(v1::ServerConfig c) {
  if (c.listen().empty()) c.set_listen("127.0.0.1:50051");
  if (c.device().empty()) c.set_device("cpu");
  if (c.max_batch() == 0) c.set_max_batch(8);
  if (c.max_queue_delay_us() == 0) c.set_max_queue_delay_us(2000);
  if (c.max_sessions() == 0) c.set_max_sessions(256);
  if (c.idle_timeout_s() == 0) c.set_idle_timeout_s(300);
  if (c.resume_ttl_s() == 0) c.set_resume_ttl_s(60);
  if (c.max_image_dimension() == 0) c.set_max_image_dimension(4096);
  if (c.max_sparse_points() == 0) c.set_max_sparse_points(500000);
  if (c.max_message_bytes() == 0) c.set_max_message_bytes(64 << 20);
  if (c.default_queue_policy().empty()) c.set_default_queue_policy("block");
  if (c.drop_queue_frames() == 0) c.set_drop_queue_frames(2);
  if (c.drain_deadline_s() == 0) c.set_drain_deadline_s(20);
  if (c.decode_threads() == 0) c.set_decode_threads(2);
  if (c.max_sessions_per_identity() == 0) c.set_max_sessions_per_identity(std::max(1, c.max_sessions() / 2));
  if (!c.has_session_creations_per_second()) c.set_session_creations_per_second(50);
  if (c.inference_workers() == 0) c.set_inference_workers(1);
  if (c.precision().empty()) c.set_precision("auto");
  if (c.session_store().empty() && !c.state_dir().empty()) c.set_session_store("dir:" + c.state_dir());
  if (c.session_store_ttl_s() == 0) c.set_session_store_ttl_s(3600);
  if (c.listener_stall_ms() == 0) c.set_listener_stall_ms(1500);
  if (c.sessions_reserved_for_new_identities() == 0) c.set_sessions_reserved_for_new_identities(c.max_sessions() / 16);
  if (c.omp_wait_policy().empty()) c.set_omp_wait_policy("inherit");
  if (!c.has_max_adapting_sessions()) c.set_max_adapting_sessions(2);
  if (c.adaptation_threads() == 0) c.set_adaptation_threads(1);
  if (c.adaptation_cpu_share() == 0) c.set_adaptation_cpu_share(0.5);
  return c;
}

absl::Status AddTokensFromFile(const std::string& path, v1::ServerConfig* config) {
  DEPTH_ASSIGN_OR_RETURN(std::string text, ReadFile(path));
  int line_no = 0, added = 0;
  for (absl::string_view line : absl::StrSplit(text, '\n')) {
    ++line_no;
    line = absl::StripAsciiWhitespace(line);
    if (line.empty() || line.front() == '#') continue;
    std::vector<std::string> fields = absl::StrSplit(line, absl::ByAnyChar(" \t"), absl::SkipEmpty());
    if (fields.size() != 2 || fields[0].size() < 16) {
      return absl::InvalidArgumentError(
          absl::StrCat(path, ":", line_no, ": expected 'TOKEN IDENTITY' with a token of at least 16 characters"));
    }
    v1::AuthToken* t = config->add_tokens();
    t->set_token(fields[0]);
    t->set_identity(fields[1]);
    ++added;
  }
  if (added == 0) return absl::InvalidArgumentError(absl::StrCat(path, ": no tokens"));
  return absl::OkStatus();
}

namespace {
ServingCoreOptions CoreOptionsFromConfig(const v1::ServerConfig& c) {
  ServingCoreOptions options;
  ServingCoreOptions& o = options;
  o.sessions.max_sessions = c.max_sessions();
  o.sessions.max_output_dimension = c.max_image_dimension();
  o.sessions.max_depth_format = v1::DepthFormat_MAX;
  o.sessions.idle_timeout = absl::Seconds(c.idle_timeout_s());
  o.sessions.resume_ttl = absl::Seconds(c.resume_ttl_s());
  o.sessions.max_sessions_per_identity = c.max_sessions_per_identity();
  o.sessions.reserved_for_new_identities = c.sessions_reserved_for_new_identities();
  o.sessions.creations_per_second = c.session_creations_per_second();
  o.sessions.creation_burst = std::max(1, static_cast<int>(2 * c.session_creations_per_second()));
  o.batcher.max_batch = c.max_batch();
  o.batcher.max_queue_delay = absl::Microseconds(c.max_queue_delay_us());
  o.batcher.workers = c.inference_workers();
  if (c.adaptive_threads()) o.batcher.choose_threads_up_to = c.threads() > 0 ? c.threads() : UsableCpus();
  o.limits.max_image_dimension = c.max_image_dimension();
  o.limits.max_sparse_points = c.max_sparse_points();
  o.limits.max_message_bytes = c.max_message_bytes();
  o.default_policy = c.default_queue_policy() == "drop_oldest" ? QueuePolicy::kDropOldest : QueuePolicy::kBlock;
  o.drop_queue_frames = c.drop_queue_frames();
  o.decode_threads = c.decode_threads();
  o.reduced_jpeg_decode = !c.full_size_jpeg_decode();
  o.snapshot_every_frames = c.snapshot_every_frames();
  o.reload_every = absl::Seconds(c.reload_interval_s());
  o.sessions.max_adapting_sessions = c.max_adapting_sessions();
  o.adaptation.threads = c.adaptation_threads();
  o.adaptation.cpu_share = c.adaptation_cpu_share();
  return options;
}
}  // namespace

ServingOptions ServingOptionsFromConfig(const v1::ServerConfig& c) {
  ServingOptions options;
  options.core = CoreOptionsFromConfig(c);
  for (const auto& t : c.tokens()) options.tokens[t.token()] = t.identity();
  return options;
}

bool IsLoopbackAddress(const std::string& listen) {
  std::string host = listen.substr(0, listen.rfind(':'));
  if (host.size() >= 2 && host.front() == '[' && host.back() == ']') host = host.substr(1, host.size() - 2);
  return host == "localhost" || host == "::1" || absl::StartsWith(host, "127.");
}

absl::Status ValidateServerConfig(const v1::ServerConfig& c) {
  if (c.listen().rfind(':') == std::string::npos) {
    return absl::InvalidArgumentError(absl::StrCat("listen '", c.listen(), "' is not host:port"));
  }
  const bool authenticated = !c.tokens().empty() || !c.tls_cert().empty();
  if (!IsLoopbackAddress(c.listen()) && !authenticated && !c.insecure()) {
    return absl::PermissionDeniedError(
        absl::StrCat("listen ", c.listen(),
                     " is reachable from other machines but no tokens or TLS are configured; "
                     "configure tokens { } or tls_cert/tls_key, listen on 127.0.0.1, or set insecure: true"));
  }
  if (c.model_dir().empty()) return absl::InvalidArgumentError("model_dir is required");
  if (c.max_batch() < 1 || c.max_sessions() < 1 || c.max_queue_delay_us() < 0 || c.inference_workers() < 1) {
    return absl::InvalidArgumentError(
        "max_batch, max_sessions and inference_workers must be >= 1, max_queue_delay_us >= 0");
  }
  if (c.default_queue_policy() != "block" && c.default_queue_policy() != "drop_oldest") {
    return absl::InvalidArgumentError(
        absl::StrCat("default_queue_policy '", c.default_queue_policy(), "' (block or drop_oldest)"));
  }
  DEPTH_RETURN_IF_ERROR(CheckOmpWaitPolicy(c.omp_wait_policy()));

  if (c.precision() != "auto") {
    DEPTH_ASSIGN_OR_RETURN(InferencePrecision p, ParseInferencePrecision(c.precision()));
    DEPTH_RETURN_IF_ERROR(CheckPrecisionSupported(p));
  }
  if (c.enable_reflection() && !c.tokens().empty()) {
    return absl::InvalidArgumentError(
        "enable_reflection with tokens: gRPC's reflection service answers without a token; turn one off");
  }
  if (c.tls_cert().empty() != c.tls_key().empty())
    return absl::InvalidArgumentError("tls_cert and tls_key go together");
  if (!c.tls_client_ca().empty() && c.tls_cert().empty())
    return absl::InvalidArgumentError("tls_client_ca needs tls_cert/tls_key");
  for (const auto& t : c.tokens()) {
    if (t.token().empty() || t.identity().empty())
      return absl::InvalidArgumentError("every token needs a token and an identity");
  }
  if (c.max_sessions_per_identity() < 0 || c.session_creations_per_second() < 0) {
    return absl::InvalidArgumentError("max_sessions_per_identity and session_creations_per_second must be >= 0");
  }
  if (c.sessions_reserved_for_new_identities() < 0 || c.sessions_reserved_for_new_identities() >= c.max_sessions()) {
    return absl::InvalidArgumentError(absl::StrCat("sessions_reserved_for_new_identities ",
                                                   c.sessions_reserved_for_new_identities(), " must be in 0..",
                                                   c.max_sessions() - 1, " (below max_sessions)"));
  }
  if (c.max_adapting_sessions() < 0 || c.max_adapting_sessions() > c.max_sessions() || c.adaptation_threads() < 1 ||
      !(c.adaptation_cpu_share() > 0 && c.adaptation_cpu_share() <= 1)) {
    return absl::InvalidArgumentError(absl::StrCat(
        "max_adapting_sessions ", c.max_adapting_sessions(), " must be in 0..max_sessions, adaptation_threads ",
        c.adaptation_threads(), " >= 1 and adaptation_cpu_share ", c.adaptation_cpu_share(), " in (0, 1]"));
  }
  if (c.snapshot_every_frames() < 0 || c.session_store_ttl_s() < 0) {
    return absl::InvalidArgumentError("snapshot_every_frames and session_store_ttl_s must be >= 0");
  }
  if (c.snapshot_every_frames() > 0 && c.session_store().empty()) {
    return absl::InvalidArgumentError("snapshot_every_frames needs a session_store (or state_dir)");
  }
  // Replicas verify each other's snapshots: a key of this process only would refuse them all.
  if (absl::StartsWith(c.session_store(), "redis://") && c.snapshot_key_files().empty()) {
    return absl::InvalidArgumentError(
        "a redis session_store is shared by replicas: configure the same snapshot_key_files on each");
  }
  return absl::OkStatus();
}

absl::StatusOr<std::unique_ptr<DepthServer>> DepthServer::Start(const v1::ServerConfig& raw, ServingCore::Clock clock) {
  const v1::ServerConfig config = WithDefaults(raw);
  DEPTH_RETURN_IF_ERROR(ValidateServerConfig(config));
  std::unique_ptr<DepthServer> s(new DepthServer());
  s->config_ = config;
  torch::Device device(torch::kCPU);
  DEPTH_RETURN_IF_ERROR(CallGuarded("device", [&] { device = torch::Device(config.device()); }));
  const InferencePrecision precision =
      config.precision() == "auto" ? FastestPrecision() : *ParseInferencePrecision(config.precision());
  std::cerr << "depth_server: inference precision " << PrecisionName(precision)
            << (config.precision() == "auto" ? " (auto: the fastest this CPU supports)" : "") << "\n";
  auto registry = std::make_unique<ModelRegistry>(config.model_dir(), device, precision, config.max_batch());
  DEPTH_RETURN_IF_ERROR(registry->Rescan().status());
  if (!config.default_model().empty()) {
    DEPTH_RETURN_IF_ERROR(registry->Latest(config.default_model()).status());
    registry->SetDefault(config.default_model());
  }
  ServingOptions options = ServingOptionsFromConfig(config);
  DEPTH_ASSIGN_OR_RETURN(SnapshotKeys keys, LoadSnapshotKeys(config));
  std::unique_ptr<SessionStore> store, fallback;
  if (!config.session_store().empty()) {
    SessionStoreOptions store_options;
    store_options.ttl_s = config.session_store_ttl_s();
    if (!config.session_store_password_file().empty()) {
      DEPTH_ASSIGN_OR_RETURN(std::string password, ReadFile(config.session_store_password_file()));
      store_options.password = password.substr(0, password.find_first_of("\r\n"));
    }
    DEPTH_ASSIGN_OR_RETURN(store, OpenSessionStore(config.session_store(), store_options));
    std::cerr << "depth_server: session store: " << store->Describe()
              << (config.snapshot_every_frames() > 0
                      ? absl::StrCat(", a snapshot every ", config.snapshot_every_frames(), " frames")
                      : std::string(", snapshots on drain"))
              << "\n";
    // With a shared store, the state_dir takes what a drain cannot hand to it (the store is down).
    if (store->shared() && !config.state_dir().empty()) {
      DEPTH_ASSIGN_OR_RETURN(fallback, OpenSessionStore("dir:" + config.state_dir(), store_options));
      std::cerr << "depth_server: fallback for hand-offs: " << fallback->Describe() << "\n";
    }
  }
  std::vector<std::string> problems;
  DEPTH_ASSIGN_OR_RETURN(s->core_,
                         ServingCore::Create(options.core, std::move(registry), std::move(keys), std::move(store),
                                             std::move(fallback), std::move(clock), &problems));
  for (const std::string& p : problems) std::cerr << "depth_server: cannot restore session " << p << "\n";
  s->service_ = std::make_unique<DepthServiceImpl>(*s->core_, options.tokens);

  if (!IsLoopbackAddress(config.listen()) && config.tokens().empty() && config.tls_cert().empty()) {
    std::cerr << "depth_server: WARNING: insecure: true: " << config.listen()
              << " serves every session to anyone who can reach it (no tokens, no TLS)\n";
  }
  grpc::EnableDefaultHealthCheckService(true);
  if (config.enable_reflection()) grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  s->credentials_ = grpc::InsecureServerCredentials();
  if (!config.tls_cert().empty()) {
    grpc::SslServerCredentialsOptions ssl(config.tls_client_ca().empty()
                                              ? GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE
                                              : GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY);
    DEPTH_ASSIGN_OR_RETURN(std::string cert, ReadFile(config.tls_cert()));
    DEPTH_ASSIGN_OR_RETURN(std::string key, ReadFile(config.tls_key()));
    ssl.pem_key_cert_pairs.push_back({key, cert});
    if (!config.tls_client_ca().empty()) {
      DEPTH_ASSIGN_OR_RETURN(ssl.pem_root_certs, ReadFile(config.tls_client_ca()));
    }
    s->credentials_ = grpc::SslServerCredentials(ssl);
  }
  {
    absl::MutexLock lock(&s->server_mu_);
    s->server_ = s->BuildGrpcServer(config.listen(), &s->port_);
    if (!s->server_ || s->port_ == 0) return absl::UnavailableError(absl::StrCat("cannot listen on ", config.listen()));
    s->server_->GetHealthCheckService()->SetServingStatus(true);
  }
  if (config.listener_stall_ms() > 0) {
    ListenerWatchdogOptions watchdog;
    watchdog.stall = absl::Milliseconds(config.listener_stall_ms());
    s->watchdog_ = std::make_unique<ListenerWatchdog>([srv = s.get()] { return srv->port_; }, watchdog,
                                                      [srv = s.get()] { srv->RestartListener(); });
  }
  if (!config.metrics_listen().empty()) {
    // prometheus-cpp's families, served by our small HTTP endpoint: its civetweb Exposer cannot
    // start threads in a process with LibTorch loaded here (its fixed thread stack is smaller than
    // the static TLS of OpenBLAS, glog and LibTorch: "Cannot create threads").
    DEPTH_ASSIGN_OR_RETURN(s->metrics_, MetricsHttpServer::Start(config.metrics_listen(), [srv = s.get()] {
                             return srv->core_->metrics().Render();
                           }));
  }

  return s;
}

namespace {

// Keeps the reflection plugin, which linking grpc++_reflection registers with every builder, out
// of servers whose config does not enable it.
class WithoutReflection final : public grpc::ServerBuilderOption {
 public:
  void UpdateArguments(grpc::ChannelArguments*) override {}
  void UpdatePlugins(std::vector<std::unique_ptr<grpc::ServerBuilderPlugin>>* plugins) override {
    plugins->erase(std::remove_if(plugins->begin(), plugins->end(),
                                  [](const std::unique_ptr<grpc::ServerBuilderPlugin>& p) {
                                    return dynamic_cast<grpc::reflection::ProtoServerReflectionPlugin*>(p.get()) !=
                                           nullptr;
                                  }),
                   plugins->end());
  }
};

}  // namespace

std::unique_ptr<grpc::Server> DepthServer::BuildGrpcServer(const std::string& listen, int* port) {
  grpc::ServerBuilder builder;
  builder.AddListeningPort(listen, credentials_, port);
  builder.SetMaxReceiveMessageSize(config_.max_message_bytes());
  builder.SetMaxSendMessageSize(config_.max_message_bytes());
  if (!config_.enable_reflection()) builder.SetOption(std::make_unique<WithoutReflection>());
  builder.RegisterService(service_.get());
  return builder.BuildAndStart();
}

void DepthServer::RestartListener() {
  absl::MutexLock lock(&server_mu_);
  if (drained_) return;
  // Calls on the old server end (streams detach; their clients resume on the new one).
  server_->Shutdown(std::chrono::system_clock::now() + std::chrono::milliseconds(500));
  server_->Wait();
  const std::string listen = absl::StrCat(config_.listen().substr(0, config_.listen().rfind(':')), ":", port_);
  int port = 0;
  std::unique_ptr<grpc::Server> fresh = BuildGrpcServer(listen, &port);
  if (!fresh || port != port_) {
    std::cerr << "depth_server: cannot listen on " << listen << " again; the watchdog retries\n";
    return;
  }
  fresh->GetHealthCheckService()->SetServingStatus(true);
  retired_.push_back(std::move(server_));
  server_ = std::move(fresh);
  core_->metrics().CountListenerRestart();
  std::cerr << "depth_server: listening on port " << port_ << " again\n";
}

absl::StatusOr<int> DepthServer::Drain(absl::Duration deadline) {
  watchdog_.reset();  // no listener restarts while draining
  absl::MutexLock lock(&server_mu_);
  if (drained_) return 0;
  drained_ = true;
  const absl::Time until = absl::Now() + deadline;
  server_->GetHealthCheckService()->SetServingStatus(false);  // first: a draining core is seen NOT_SERVING
  core_->StartDraining();
  // Let open streams finish their in-flight frames; clients see the stream end and resume elsewhere.
  core_->WaitForStreamsToEnd(until);
  server_->Shutdown(std::chrono::system_clock::now() +
                    std::chrono::milliseconds(std::max<int64_t>(0, absl::ToInt64Milliseconds(until - absl::Now()))));
  // Streams handed their sessions off as they ended; the detached ones follow.
  return core_->FinishDrain();
}

DepthServer::~DepthServer() {
  watchdog_.reset();
  metrics_.reset();
  {
    absl::MutexLock lock(&server_mu_);
    if (server_ && !drained_) server_->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(2));
  }
  // Shutdown returns after every stream's OnDone; a stream's last frame task may still run on the
  // core's threads, which the core joins before the service (which the reactors never touch) goes.
  if (core_) core_->WaitForStreamsToEnd(absl::Now() + absl::Seconds(2));
  core_.reset();
}

}  // namespace depth::server
