// Keeps the server reachable after a connection flood. gRPC 1.51's accept loop stops for good the
// first time accept4 fails with EMFILE (the process reached its descriptor limit; grpc/grpc#16058):
// every later client waits in the kernel's accept queue until the process restarts. The watchdog
// samples the listening socket's accept queue (/proc/net/tcp) and, when connections have waited there
// for `stall` while descriptors are free again, calls `restart` (DepthServer rebuilds its gRPC
// server on the same port; sessions live outside it, so clients resume).
#pragma once

#include <functional>
#include <thread>
#include <vector>

#include "absl/status/statusor.h"
#include "absl/synchronization/mutex.h"
#include "absl/synchronization/notification.h"
#include "absl/time/time.h"

namespace depth::server {

// The listening TCP sockets on `port` in this network namespace (/proc/self/net/tcp and tcp6) and
// the connections waiting in their accept queues; with this process's count of open descriptors
// and its soft limit. UNAVAILABLE when no descriptor is free to read them with.
struct ListenerSample {
  int listening_sockets = 0;
  int queued_connections = 0;
  int open_descriptors = 0;
  int descriptor_limit = 0;
};
absl::StatusOr<ListenerSample> SampleListener(int port);

struct ListenerWatchdogOptions {
  absl::Duration period = absl::Milliseconds(250);
  // A live listener empties its queue within milliseconds; connections waiting this long mean it stopped.
  absl::Duration stall = absl::Milliseconds(1500);
  // Below this many free descriptors a restart could not accept either: wait for the flood to end.
  int descriptor_margin = 32;
};

class ListenerWatchdog {
 public:
  // `port()` is read at every sample (a restart keeps the port, but callers need not know that).
  ListenerWatchdog(std::function<int()> port, ListenerWatchdogOptions options, std::function<void()> restart);
  ~ListenerWatchdog();
  ListenerWatchdog(const ListenerWatchdog&) = delete;
  ListenerWatchdog& operator=(const ListenerWatchdog&) = delete;

  int restarts() const;

 private:
  void Run();

  const std::function<int()> port_;
  const ListenerWatchdogOptions options_;
  const std::function<void()> restart_;
  absl::Notification stop_;
  mutable absl::Mutex mu_;
  int restarts_ ABSL_GUARDED_BY(mu_) = 0;
  std::thread thread_;
};

}  // namespace depth::server
