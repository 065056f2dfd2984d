// A running depth server: configuration, the serving core (models, sessions, store, batcher,
// housekeeping), the gRPC service over it with health checking and reflection, optional TLS/mTLS
// and bearer tokens, the listener watchdog, /metrics, and the SIGTERM drain (refuse new sessions,
// finish in-flight frames, hand sessions off to the store).
#pragma once

#include <grpcpp/grpcpp.h>

#include <map>
#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "absl/time/time.h"
#include "core/serving/serving_core.h"
#include "depth/v1/server_config.pb.h"
#include "server/depth_service.h"
#include "server/listener_watchdog.h"
#include "server/metrics_http.h"

namespace depth::server {

absl::StatusOr<v1::ServerConfig> ReadServerConfig(const std::string& path);
// Appends the bearer tokens of a file (a mounted secret) to config.tokens: one "TOKEN IDENTITY" per
// line, '#' comments and blank lines skipped, tokens of at least 16 characters. INVALID_ARGUMENT
// naming the line otherwise.
absl::Status AddTokensFromFile(const std::string& path, v1::ServerConfig* config);
// Every default of server_config.proto, in one place.
v1::ServerConfig WithDefaults(v1::ServerConfig config);

// What the serving engine is configured with, built from a ServerConfig (after WithDefaults) by
// ServingOptionsFromConfig only; the structs' own defaults serve tests and embedders.
struct ServingOptions {
  ServingCoreOptions core;
  std::map<std::string, std::string> tokens;  // bearer token -> identity; empty = no auth
};
ServingOptions ServingOptionsFromConfig(const v1::ServerConfig& config);
// Also refuses a non-loopback listen address without tokens or TLS unless config.insecure.
absl::Status ValidateServerConfig(const v1::ServerConfig& config);
// Whether host:port names a loopback host (127.0.0.0/8, ::1, localhost).
bool IsLoopbackAddress(const std::string& listen);

class DepthServer {
 public:
  // Loads models (and session snapshots from state_dir), binds, starts serving.
  // `clock`: the serving core's (ServingCore::Create; tests: a fake clock).
  static absl::StatusOr<std::unique_ptr<DepthServer>> Start(
      const v1::ServerConfig& config, ServingCore::Clock clock = [] { return absl::Now(); });
  ~DepthServer();

  int port() const { return port_; }
  int metrics_port() const { return metrics_ ? metrics_->port() : 0; }
  ServingCore& core() { return *core_; }
  // Refuses new sessions, marks health NOT_SERVING; with a session store, hands every session off
  // to it (streams as soon as their in-flight frame is answered, then the detached ones), else waits
  // for streams to end (up to the deadline); shuts down. Returns how many sessions were stored.
  absl::StatusOr<int> Drain(absl::Duration deadline);
  // How often the listener watchdog rebuilt the gRPC listener (server/listener_watchdog.h).
  int listener_restarts() const { return watchdog_ ? watchdog_->restarts() : 0; }

  SessionManager& sessions() { return core_->sessions(); }
  ModelRegistry& registry() { return core_->registry(); }

 private:
  DepthServer() = default;
  std::unique_ptr<grpc::Server> BuildGrpcServer(const std::string& listen, int* port)
      ABSL_EXCLUSIVE_LOCKS_REQUIRED(server_mu_);
  // The watchdog's remedy: the gRPC server rebuilt on the same port around the same service.
  void RestartListener();

  v1::ServerConfig config_;
  std::unique_ptr<ServingCore> core_;
  std::unique_ptr<DepthServiceImpl> service_;
  std::shared_ptr<grpc::ServerCredentials> credentials_;
  absl::Mutex server_mu_;
  std::unique_ptr<grpc::Server> server_ ABSL_GUARDED_BY(server_mu_);
  // Listeners the watchdog replaced, shut down but destroyed only with this object: destroying one
  // right after its Shutdown, while its successor serves the same service, corrupts the heap.
  std::vector<std::unique_ptr<grpc::Server>> retired_ ABSL_GUARDED_BY(server_mu_);
  std::unique_ptr<ListenerWatchdog> watchdog_;
  std::unique_ptr<MetricsHttpServer> metrics_;
  int port_ = 0;
  bool drained_ ABSL_GUARDED_BY(server_mu_) = false;
};

}  // namespace depth::server
