// core/serving/metrics.h: prometheus-cpp families with the names /metrics has always served, and
// session gauges read at scrape time.
#include "core/serving/metrics.h"

#include <gtest/gtest.h>

#include <string>

#include "core/serving/session.h"

namespace depth {
namespace {

bool Has(const std::string& text, const std::string& line) { return text.find(line + "\n") != std::string::npos; }

TEST(ServingMetrics, CountersHistogramsAndSessionGaugesInThePrometheusTextFormat) {
  SessionManager sessions({});
  ServingMetrics metrics(sessions);
  metrics.CountSessionOpened();
  metrics.CountDropped(2);
  metrics.CountDropped(0);
  metrics.CountStreamError();
  metrics.ObserveFrame(/*latency_ms=*/30, /*infer_ms=*/12, /*queue_ms=*/0.2, /*batch_size=*/2);
  metrics.ObserveFrame(/*latency_ms=*/3000, /*infer_ms=*/40, /*queue_ms=*/1, /*batch_size=*/1);
  const std::string text = metrics.Render();
  EXPECT_TRUE(Has(text, "# TYPE depth_frames_total counter")) << text;
  EXPECT_TRUE(Has(text, "depth_frames_total 2")) << text;
  EXPECT_TRUE(Has(text, "depth_dropped_frames_total 2")) << text;
  EXPECT_TRUE(Has(text, "depth_sessions_opened_total 1")) << text;
  EXPECT_TRUE(Has(text, "depth_stream_errors_total 1")) << text;
  EXPECT_TRUE(Has(text, "# TYPE depth_frame_latency_ms histogram")) << text;
  EXPECT_TRUE(Has(text, "depth_frame_latency_ms_bucket{le=\"50\"} 1")) << text;
  EXPECT_TRUE(Has(text, "depth_frame_latency_ms_bucket{le=\"+Inf\"} 2")) << text;
  EXPECT_TRUE(Has(text, "depth_batch_size_count 2")) << text;
  EXPECT_TRUE(Has(text, "# TYPE depth_active_sessions gauge")) << text;
  EXPECT_TRUE(Has(text, "depth_active_sessions 0")) << text;
  EXPECT_TRUE(Has(text, "depth_session_state_bytes 0")) << text;
}

}  // namespace
}  // namespace depth
