#include "server/listener_watchdog.h"

#include <dirent.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/stat.h>

#include <cerrno>
#include <cstdlib>
#include <cstring>
#include <iostream>

#include "absl/strings/str_cat.h"

namespace depth::server {
namespace {

// The port a socket is bound to, or -1 (not an IPv4/IPv6 socket).
int BoundPort(int fd) {
  sockaddr_storage addr{};
  socklen_t len = sizeof(addr);
  if (getsockname(fd, reinterpret_cast<sockaddr*>(&addr), &len) != 0) return -1;
  if (addr.ss_family == AF_INET) return ntohs(reinterpret_cast<sockaddr_in*>(&addr)->sin_port);
  if (addr.ss_family == AF_INET6) return ntohs(reinterpret_cast<sockaddr_in6*>(&addr)->sin6_port);
  return -1;
}

}  // namespace

absl::StatusOr<ListenerSample> SampleListener(int port) {
  ListenerSample sample;
  rlimit limit{};
  if (getrlimit(RLIMIT_NOFILE, &limit) == 0) sample.descriptor_limit = static_cast<int>(limit.rlim_cur);
  DIR* dir = opendir("/proc/self/fd");
  if (dir == nullptr) {
    return absl::UnavailableError(absl::StrCat("cannot list /proc/self/fd: ", std::strerror(errno)));
  }
  const int own = dirfd(dir);
  while (const dirent* e = readdir(dir)) {
    if (e->d_name[0] == '.') continue;
    const int fd = std::atoi(e->d_name);
    if (fd == own) continue;
    ++sample.open_descriptors;
    struct stat st {};
    if (fstat(fd, &st) != 0 || !S_ISSOCK(st.st_mode)) continue;
    int listening = 0;
    socklen_t len = sizeof(listening);
    if (getsockopt(fd, SOL_SOCKET, SO_ACCEPTCONN, &listening, &len) != 0 || !listening) continue;
    if (BoundPort(fd) != port) continue;
    tcp_info info{};
    len = sizeof(info);
    if (getsockopt(fd, IPPROTO_TCP, TCP_INFO, &info, &len) != 0) continue;
    ++sample.listening_sockets;
    // For a listening socket Linux reports its accept queue's length in tcpi_unacked.
    sample.queued_connections += static_cast<int>(info.tcpi_unacked);
  }
  closedir(dir);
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
