#include "server/listener_watchdog.h"

#include <dirent.h>
#include <sys/resource.h>

#include <cerrno>
#include <cstring>
#include <fstream>
#include <iostream>
#include <sstream>
#include <string>

#include "absl/strings/str_cat.h"

namespace depth::server {
namespace {

// Listening TCP sockets on `port` in a /proc/net/tcp-format table, and the connections waiting in
// their accept queues (for a LISTEN socket the kernel reports the queue's length as rx_queue).
void ReadListeners(const char* table, int port, ListenerSample* sample) {
  std::ifstream in(table);
  std::string line;
  std::getline(in, line);  // header
  while (std::getline(in, line)) {
    std::istringstream fields(line);
    std::string slot, local, remote, state, queues;
    if (!(fields >> slot >> local >> remote >> state >> queues)) continue;
    if (state != "0A") continue;  // TCP_LISTEN
    const size_t colon = local.rfind(':'), queue_colon = queues.find(':');
    if (colon == std::string::npos || queue_colon == std::string::npos) continue;
    if (std::stoi(local.substr(colon + 1), nullptr, 16) != port) continue;
    ++sample->listening_sockets;
    sample->queued_connections += static_cast<int>(std::stol(queues.substr(queue_colon + 1), nullptr, 16));
  }
}

}  // namespace

absl::StatusOr<ListenerSample> SampleListener(int port) {
  ListenerSample sample;
  rlimit limit{};
  if (getrlimit(RLIMIT_NOFILE, &limit) == 0) sample.descriptor_limit = static_cast<int>(limit.rlim_cur);
  // Counted by name only: the descriptors themselves belong to other threads and are not touched.
  DIR* dir = opendir("/proc/self/fd");
  if (dir == nullptr) {
    return absl::UnavailableError(absl::StrCat("cannot list /proc/self/fd: ", std::strerror(errno)));
  }
  while (const dirent* e = readdir(dir)) {
    if (e->d_name[0] != '.') ++sample.open_descriptors;
  }
  closedir(dir);
  --sample.open_descriptors;  // the listing's own
  // This network namespace's listeners on the port: a container's (or this test's) own.
  ReadListeners("/proc/self/net/tcp", port, &sample);
  ReadListeners("/proc/self/net/tcp6", port, &sample);
  return sample;
}

ListenerWatchdog::ListenerWatchdog(std::function<int()> port, ListenerWatchdogOptions options,
                                   std::function<void()> restart)
    : port_(std::move(port)), options_(options), restart_(std::move(restart)) {
  thread_ = std::thread([this] { Run(); });
}

ListenerWatchdog::~ListenerWatchdog() {
  stop_.Notify();
  thread_.join();
}

int ListenerWatchdog::restarts() const {
  absl::MutexLock lock(&mu_);
  return restarts_;
}

void ListenerWatchdog::Run() {
  absl::Time stalled_since = absl::InfiniteFuture();
  while (!stop_.WaitForNotificationWithTimeout(options_.period)) {
    absl::StatusOr<ListenerSample> s = SampleListener(port_());
    const bool waiting = s.ok() && s->queued_connections > 0;
    const bool descriptors_free = s.ok() && s->open_descriptors < s->descriptor_limit - options_.descriptor_margin;
    if (!waiting || !descriptors_free) {
      stalled_since = absl::InfiniteFuture();
      continue;
    }
    const absl::Time now = absl::Now();
    if (stalled_since == absl::InfiniteFuture()) stalled_since = now;
    if (now - stalled_since < options_.stall) continue;
    std::cerr << "depth_server: " << s->queued_connections << " connections waited "
              << absl::FormatDuration(now - stalled_since) << " in the accept queue with descriptors free ("
              << s->open_descriptors << " of " << s->descriptor_limit
              << " open): the listener stopped accepting; restarting it\n";
    restart_();
    {
      absl::MutexLock lock(&mu_);
      ++restarts_;
    }
    stalled_since = absl::InfiniteFuture();
  }
}

}  // namespace depth::server
