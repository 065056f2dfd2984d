// depth_server: the gRPC depth service.
//   depth_server --config=deploy/server.textproto [--listen=127.0.0.1:50051] [--model_dir=models]
// SIGTERM / SIGINT drain: stop accepting sessions, hand every session off to the session store
// (state_dir or Redis; streams as soon as their in-flight frame is answered), exit before
// drain_deadline_s.
#include <pthread.h>
#include <signal.h>
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <string>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "core/model/torch_threads.h"
#include "core/util/threads.h"
#include "server/server_runtime.h"

ABSL_FLAG(std::string, config, "", "ServerConfig text proto");
ABSL_FLAG(std::string, listen, "", "Override listen address");
ABSL_FLAG(std::string, model_dir, "", "Override model directory");
ABSL_FLAG(std::string, state_dir, "", "Override state directory");
ABSL_FLAG(int, threads, -1, "Override LibTorch intra-op threads");
ABSL_FLAG(int, max_batch, 0, "Override max_batch");
ABSL_FLAG(std::string, metrics_listen, "", "Override metrics_listen (host:port, or 'off')");
ABSL_FLAG(std::string, precision, "", "Override precision (auto, fp32, bf16)");
ABSL_FLAG(std::string, tokens_file, "", "Add bearer tokens from a file of 'TOKEN IDENTITY' lines (a mounted secret)");

int main(int argc, char** argv) {
  // SIGTERM and SIGINT are taken by sigwait below, never by a handler: blocked here, before any
  // thread exists, so that every thread inherits the mask and none is interrupted by them.
  sigset_t stop_signals;
  sigemptyset(&stop_signals);
  sigaddset(&stop_signals, SIGTERM);
  sigaddset(&stop_signals, SIGINT);
  pthread_sigmask(SIG_BLOCK, &stop_signals, nullptr);
  absl::SetProgramUsageMessage("depth_server --config=FILE [overrides]; see README.md");
  absl::ParseCommandLine(argc, argv);
  depth::v1::ServerConfig config;
  if (const std::string path = absl::GetFlag(FLAGS_config); !path.empty()) {
    auto c = depth::server::ReadServerConfig(path);
    if (!c.ok()) {
      std::fprintf(stderr, "depth_server: %s\n", std::string(c.status().message()).c_str());
      return 2;
    }
    config = *c;
  }
  if (!absl::GetFlag(FLAGS_listen).empty()) config.set_listen(absl::GetFlag(FLAGS_listen));
  if (!absl::GetFlag(FLAGS_model_dir).empty()) config.set_model_dir(absl::GetFlag(FLAGS_model_dir));
  if (!absl::GetFlag(FLAGS_state_dir).empty()) config.set_state_dir(absl::GetFlag(FLAGS_state_dir));
  if (absl::GetFlag(FLAGS_threads) >= 0) config.set_threads(absl::GetFlag(FLAGS_threads));
  if (const std::string m = absl::GetFlag(FLAGS_metrics_listen); !m.empty()) {
    config.set_metrics_listen(m == "off" ? "" : m);
  }
  if (!absl::GetFlag(FLAGS_precision).empty()) config.set_precision(absl::GetFlag(FLAGS_precision));
  if (absl::GetFlag(FLAGS_max_batch) > 0) config.set_max_batch(absl::GetFlag(FLAGS_max_batch));
  if (const std::string f = absl::GetFlag(FLAGS_tokens_file); !f.empty()) {
    if (absl::Status s = depth::server::AddTokensFromFile(f, &config); !s.ok()) {
      std::fprintf(stderr, "depth_server: --tokens_file: %s\n", std::string(s.message()).c_str());
      return 2;
    }
  }
  config = depth::server::WithDefaults(config);
  if (absl::Status s = depth::server::ValidateServerConfig(config); !s.ok()) {
    std::fprintf(stderr, "depth_server: config: %s\n", std::string(s.message()).c_str());
    return 2;
  }
  if (absl::Status s = depth::ReexecWithOmpWaitPolicy(config.omp_wait_policy(), argv); !s.ok()) {
    std::fprintf(stderr, "depth_server: %s\n", std::string(s.message()).c_str());
    return 2;
  }
  const int threads = depth::ConfigureTorchThreads(config.threads());
  depth::RunTorchSeriallyOnThisThread();  // model loading; the batcher's thread runs the forward passes
  auto server = depth::server::DepthServer::Start(config);
  if (!server.ok()) {
    std::fprintf(stderr, "depth_server: %s\n", std::string(server.status().message()).c_str());
    return 1;
  }
  std::fprintf(stderr,
               "depth_server: listening on port %d (%d LibTorch threads of %d usable CPUs, OpenMP waits %s, "
               "max_batch %d), models:",
               (*server)->port(), threads, depth::UsableCpus(),
               std::getenv("OMP_WAIT_POLICY") != nullptr ? std::getenv("OMP_WAIT_POLICY") : "as libgomp's default",
               config.max_batch());
  for (const auto& m : (*server)->registry().LatestOfEach())
    std::fprintf(stderr, " %s@%s", m->name.c_str(), m->version.c_str());
  std::fprintf(stderr, "\n");
  int signal = 0;
  sigwait(&stop_signals, &signal);
  std::fprintf(stderr, "depth_server: draining (deadline %d s)\n", config.drain_deadline_s());
  auto saved = (*server)->Drain(absl::Seconds(config.drain_deadline_s()));
  if (saved.ok()) std::fprintf(stderr, "depth_server: snapshotted %d sessions; bye\n", *saved);
  return 0;
}
