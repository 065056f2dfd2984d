// Serving metrics in the Prometheus text format: counters and fixed-bucket histograms, thread-safe,
// no dependencies (server/ exposes them over HTTP at /metrics).
#pragma once

#include <atomic>
#include <cstdint>
#include <map>
#include <mutex>
#include <string>
#include <vector>

namespace depth {

class Histogram {
 public:
  explicit Histogram(std::vector<double> upper_bounds);
  void Observe(double value);
  // Appends "# HELP", "# TYPE" and the _bucket/_sum/_count lines.
  void Render(const std::string& name, const std::string& help, std::string* out) const;

 private:
  std::vector<double> bounds_;
  mutable std::mutex mutex_;
  std::vector<int64_t> counts_;  // per bucket, plus +Inf
  double sum_ = 0;
  int64_t count_ = 0;
};

class SessionManager;

struct ServingMetrics {
  std::atomic<int64_t> frames{0};
  std::atomic<int64_t> dropped_frames{0};
  std::atomic<int64_t> sessions_opened{0};
  std::atomic<int64_t> stream_errors{0};
  Histogram frame_latency_ms{{1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000}};  // receive -> response written
  Histogram infer_ms{{1, 2, 5, 10, 20, 50, 100, 200, 500, 1000}};
  Histogram queue_ms{{0.1, 0.5, 1, 2, 5, 10, 20, 50, 100}};
  Histogram batch_size{{1, 2, 3, 4, 6, 8, 12, 16, 32}};

  // The whole exposition, with gauges read from the session manager.
  std::string Render(const SessionManager& sessions) const;
};

}  // namespace depth
