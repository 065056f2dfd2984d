// Serving metrics through prometheus-cpp: counters and histograms the server updates, and gauges
// read from the session manager when scraped (no session lock is taken for them). server/ serves
// Render() (prometheus-cpp's text format) over HTTP at /metrics.
#pragma once

#include <prometheus/collectable.h>
#include <prometheus/counter.h>
#include <prometheus/histogram.h>
#include <prometheus/registry.h>

#include <cstdint>
#include <memory>
#include <string>

namespace depth {

class SessionManager;

class ServingMetrics {
 public:
  // `sessions` must outlive this object's collectable.
  explicit ServingMetrics(const SessionManager& sessions);

  void CountSessionOpened() { sessions_opened_->Increment(); }
  void CountStreamError() { stream_errors_->Increment(); }
  void CountStoreRestore(int64_t frames_not_in_state) {
    store_restores_->Increment();
    if (frames_not_in_state > 0) store_frames_not_in_state_->Increment(static_cast<double>(frames_not_in_state));
  }
  void CountStoreError() { store_errors_->Increment(); }
  void CountListenerRestart() { listener_restarts_->Increment(); }
  void CountDropped(int frames) {
    if (frames > 0) dropped_frames_->Increment(frames);
  }
  // Online adaptation: a step that ran (or failed), and a frame that waited for the step whose
  // weights answer it.
  void CountAdaptationStep(bool ok) { (ok ? adaptation_steps_ : adaptation_failures_)->Increment(); }
  void CountAdaptationWait() { adaptation_waits_->Increment(); }
  // One answered frame: receive -> answer ready, the forward pass, the batch wait, the batch size.
  void ObserveFrame(double latency_ms, double infer_ms, double queue_ms, int batch_size);

  // Everything /metrics serves: these families plus the session gauges (a prometheus-cpp
  // Collectable, for an exposer or a push gateway).
  std::shared_ptr<prometheus::Collectable> collectable() const { return collectable_; }
  // The Prometheus text exposition of collectable().
  std::string Render() const;

 private:
  std::shared_ptr<prometheus::Registry> registry_ = std::make_shared<prometheus::Registry>();
  prometheus::Counter* frames_;
  prometheus::Counter* dropped_frames_;
  prometheus::Counter* sessions_opened_;
  prometheus::Counter* stream_errors_;
  prometheus::Counter* store_restores_;
  prometheus::Counter* store_frames_not_in_state_;
  prometheus::Counter* store_errors_;
  prometheus::Counter* listener_restarts_;
  prometheus::Counter* adaptation_steps_;
  prometheus::Counter* adaptation_failures_;
  prometheus::Counter* adaptation_waits_;
  prometheus::Histogram* frame_latency_ms_;
  prometheus::Histogram* infer_ms_;
  prometheus::Histogram* queue_ms_;
  prometheus::Histogram* batch_size_;
  std::shared_ptr<prometheus::Collectable> collectable_;
};

}  // namespace depth
