#include "core/serving/metrics.h"

#include <prometheus/gauge.h>
#include <prometheus/text_serializer.h>

#include <optional>
#include <vector>

#include "core/serving/session.h"
#include "core/util/heap_stats.h"

namespace depth {
namespace {

prometheus::Counter* AddCounter(prometheus::Registry& registry, const std::string& name, const std::string& help) {
  return &prometheus::BuildCounter().Name(name).Help(help).Register(registry).Add({});
}

prometheus::Histogram* AddHistogram(prometheus::Registry& registry, const std::string& name, const std::string& help,
                                    const std::vector<double>& bounds) {
  return &prometheus::BuildHistogram().Name(name).Help(help).Register(registry).Add({}, bounds);
}

prometheus::MetricFamily Gauge(const std::string& name, const std::string& help, double value) {
  prometheus::MetricFamily f{name, help, prometheus::MetricType::Gauge, {}};
  prometheus::ClientMetric m;
  m.gauge.value = value;
  f.metric.push_back(m);
  return f;
}

// The registry's families plus gauges read from the session manager at scrape time.
class ServingCollectable : public prometheus::Collectable {
 public:
  ServingCollectable(std::shared_ptr<prometheus::Registry> registry, const SessionManager& sessions)
      : registry_(std::move(registry)), sessions_(sessions) {}

  std::vector<prometheus::MetricFamily> Collect() const override {
    std::vector<prometheus::MetricFamily> out;
    out.push_back(Gauge("depth_active_sessions", "Sessions currently held.", sessions_.size()));
    out.push_back(Gauge("depth_session_state_bytes", "Bytes of recurrent state held over all sessions.",
                        static_cast<double>(sessions_.StateBytes())));
    out.push_back(Gauge("depth_adapting_sessions", "Sessions adapting online.",
                        static_cast<double>(sessions_.AdaptingSessions())));
    out.push_back(Gauge("depth_adaptation_bytes",
                        "Bytes the adapting sessions' adaptation holds (weights, optimiser state, frames).",
                        static_cast<double>(sessions_.AdaptationBytes())));
    out.push_back(Gauge("depth_store_fallback_handoffs",
                        "Sessions handed off to the local state_dir because the "
                        "session store refused them (read back at the next start).",
                        static_cast<double>(sessions_.fallback_handoffs())));
    prometheus::MetricFamily evictions{
        "depth_evictions_total", "Sessions evicted, by reason.", prometheus::MetricType::Counter, {}};
    for (const auto& [reason, n] : sessions_.EvictionCounts()) {
      prometheus::ClientMetric m;
      m.label.push_back({"reason", reason});
      m.counter.value = static_cast<double>(n);
      evictions.metric.push_back(m);
    }
    out.push_back(evictions);
    // The allocator's view beside RSS: allocated bytes that keep growing are a leak; free bytes
    // that grow are tcmalloc keeping the high-water mark of concurrent allocations (not returned).
    if (const std::optional<HeapStats> heap = ReadHeapStats()) {
      out.push_back(Gauge("depth_heap_allocated_bytes", "Bytes the server has allocated (tcmalloc).",
                          static_cast<double>(heap->allocated_bytes)));
      out.push_back(Gauge("depth_heap_free_bytes", "Freed bytes tcmalloc keeps mapped for reuse (part of RSS).",
                          static_cast<double>(heap->free_bytes)));
      out.push_back(Gauge("depth_heap_unmapped_bytes", "Freed bytes tcmalloc has given back to the OS.",
                          static_cast<double>(heap->unmapped_bytes)));
    }
    for (prometheus::MetricFamily& f : registry_->Collect()) out.push_back(std::move(f));
    return out;
  }

 private:
  std::shared_ptr<prometheus::Registry> registry_;
  const SessionManager& sessions_;
};

}  // namespace

ServingMetrics::ServingMetrics(const SessionManager& sessions) {
  prometheus::Registry& r = *registry_;
  frames_ = AddCounter(r, "depth_frames_total", "Frames answered.");
  dropped_frames_ = AddCounter(r, "depth_dropped_frames_total", "Frames dropped by the DROP_OLDEST policy.");
  sessions_opened_ = AddCounter(r, "depth_sessions_opened_total", "Sessions opened (streams and CreateSession).");
  stream_errors_ = AddCounter(r, "depth_stream_errors_total", "Streams ended with an error status.");
  store_restores_ = AddCounter(r, "depth_store_restores_total",
                               "Sessions this replica loaded from the session store when their client resumed.");
  store_frames_not_in_state_ =
      AddCounter(r, "depth_store_frames_not_in_state_total",
                 "Answered frames a session restored from the store no longer had in its state.");
  store_errors_ = AddCounter(r, "depth_store_errors_total", "Periodic snapshots the session store refused.");
  listener_restarts_ = AddCounter(r, "depth_listener_restarts_total",
                                  "gRPC listeners rebuilt after they stopped accepting connections.");
  adaptation_steps_ = AddCounter(r, "depth_adaptation_steps_total", "Online adaptation steps run.");
  adaptation_failures_ = AddCounter(r, "depth_adaptation_failures_total", "Online adaptation steps that failed.");
  adaptation_waits_ = AddCounter(r, "depth_adaptation_waits_total",
                                 "Frames that waited for the adaptation step whose weights answer them "
                                 "(the worker fell behind its budget).");
  frame_latency_ms_ = AddHistogram(r, "depth_frame_latency_ms", "Frame received to answer ready, milliseconds.",
                                   {1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000});
  infer_ms_ = AddHistogram(r, "depth_infer_ms", "Forward pass per batch, milliseconds.",
                           {1, 2, 5, 10, 20, 50, 100, 200, 500, 1000});
  queue_ms_ =
      AddHistogram(r, "depth_queue_ms", "Wait for a batch slot, milliseconds.", {0.1, 0.5, 1, 2, 5, 10, 20, 50, 100});
  batch_size_ =
      AddHistogram(r, "depth_batch_size", "Sessions per forward pass (batch fill).", {1, 2, 3, 4, 6, 8, 12, 16, 32});
  collectable_ = std::make_shared<ServingCollectable>(registry_, sessions);
}

void ServingMetrics::ObserveFrame(double latency_ms, double infer_ms, double queue_ms, int batch_size) {
  frames_->Increment();
  frame_latency_ms_->Observe(latency_ms);
  infer_ms_->Observe(infer_ms);
  queue_ms_->Observe(queue_ms);
  batch_size_->Observe(batch_size);
}

std::string ServingMetrics::Render() const { return prometheus::TextSerializer().Serialize(collectable_->Collect()); }

}  // namespace depth
