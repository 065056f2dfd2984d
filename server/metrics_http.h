// A minimal HTTP/1.0 endpoint for Prometheus scraping: GET /metrics answers the rendered text, any
// other path 404. One accept thread; requests are tiny and handled inline.
#pragma once

#include <atomic>
#include <functional>
#include <string>
#include <thread>

#include "absl/status/statusor.h"

namespace depth::server {

class MetricsHttpServer {
 public:
  // listen: "host:port" (port 0 picks a free one).
  static absl::StatusOr<std::unique_ptr<MetricsHttpServer>> Start(const std::string& listen,
                                                                  std::function<std::string()> render);
  ~MetricsHttpServer();
  int port() const { return port_; }

 private:
  MetricsHttpServer() = default;
  void Serve();
  int fd_ = -1, port_ = 0;
  std::function<std::string()> render_;
  std::atomic<bool> stop_{false};
  std::thread thread_;
};

}  // namespace depth::server
