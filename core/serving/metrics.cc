#include "core/serving/metrics.h"

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/serving/session.h"

namespace depth {

Histogram::Histogram(std::vector<double> upper_bounds) : bounds_(std::move(upper_bounds)), counts_(bounds_.size() + 1, 0) {}

void Histogram::Observe(double v) {
  std::lock_guard<std::mutex> lock(mutex_);
  size_t i = 0;
  while (i < bounds_.size() && v > bounds_[i]) ++i;
  ++counts_[i];
  sum_ += v;
  ++count_;
}

void Histogram::Render(const std::string& name, const std::string& help, std::string* out) const {
  std::lock_guard<std::mutex> lock(mutex_);
  absl::StrAppend(out, "# HELP ", name, " ", help, "\n# TYPE ", name, " histogram\n");
  int64_t cumulative = 0;
  for (size_t i = 0; i < bounds_.size(); ++i) {
    cumulative += counts_[i];
    absl::StrAppend(out, name, "_bucket{le=\"", absl::StrFormat("%g", bounds_[i]), "\"} ", cumulative, "\n");
  }
  cumulative += counts_.back();
  absl::StrAppend(out, name, "_bucket{le=\"+Inf\"} ", cumulative, "\n", name, "_sum ", absl::StrFormat("%.6f", sum_), "\n",
                  name, "_count ", count_, "\n");
}

std::string ServingMetrics::Render(const SessionManager& sessions) const {
  std::string out;
  auto counter = [&](const char* name, const char* help, int64_t v) {
    absl::StrAppend(&out, "# HELP ", name, " ", help, "\n# TYPE ", name, " counter\n", name, " ", v, "\n");
  };
  auto gauge = [&](const char* name, const char* help, int64_t v) {
    absl::StrAppend(&out, "# HELP ", name, " ", help, "\n# TYPE ", name, " gauge\n", name, " ", v, "\n");
  };
  gauge("depth_active_sessions", "Sessions currently held.", sessions.size());
  gauge("depth_session_state_bytes", "Bytes of recurrent state held over all sessions.", sessions.StateBytes());
  counter("depth_frames_total", "Frames answered.", frames.load());
  counter("depth_dropped_frames_total", "Frames dropped by the DROP_OLDEST policy.", dropped_frames.load());
  counter("depth_sessions_opened_total", "Sessions opened (streams and CreateSession).", sessions_opened.load());
  counter("depth_stream_errors_total", "Streams ended with an error status.", stream_errors.load());
  absl::StrAppend(&out, "# HELP depth_evictions_total Sessions evicted, by reason.\n# TYPE depth_evictions_total counter\n");
  for (const auto& [reason, n] : sessions.EvictionCounts()) {
    absl::StrAppend(&out, "depth_evictions_total{reason=\"", reason, "\"} ", n, "\n");
  }
  frame_latency_ms.Render("depth_frame_latency_ms", "Frame received to response written, milliseconds.", &out);
  infer_ms.Render("depth_infer_ms", "Forward pass per batch, milliseconds.", &out);
  queue_ms.Render("depth_queue_ms", "Wait for a batch slot, milliseconds.", &out);
  batch_size.Render("depth_batch_size", "Sessions per forward pass (batch fill).", &out);
  return out;
}

}  // namespace depth
