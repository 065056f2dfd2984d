// core/serving/metrics.h: prometheus-cpp families under the stable names /metrics serves, and
// session gauges read at scrape time.
#include "core/serving/metrics.h"

#include <gtest/gtest.h>

#include <cstring>
#include <memory>
#include <string>

#include "core/serving/session.h"
#include "core/util/heap_stats.h"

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

// The sanitizer builds replace the allocator (no tcmalloc there); every other build links tcmalloc.
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
constexpr bool kOnTcmalloc = false;
#elif defined(__has_feature)
#if __has_feature(address_sanitizer) || __has_feature(thread_sanitizer)
constexpr bool kOnTcmalloc = false;
#else
constexpr bool kOnTcmalloc = true;
#endif
#else
constexpr bool kOnTcmalloc = true;
#endif

TEST(HeapStats, AllocatedBytesFollowAnAllocationAndMetricsServeThem) {
  if (!kOnTcmalloc) GTEST_SKIP() << "sanitizer build: its own allocator, no tcmalloc statistics";
  const std::optional<HeapStats> before = ReadHeapStats();
  ASSERT_TRUE(before.has_value()) << "this test binary links tcmalloc (depth::tcmalloc) but its C API was not found";
  constexpr size_t kBytes = 64 << 20;
  auto block = std::make_unique<char[]>(kBytes);
  std::memset(block.get(), 1, kBytes);
  const std::optional<HeapStats> during = ReadHeapStats();
  ASSERT_TRUE(during.has_value());
  EXPECT_GE(during->allocated_bytes, before->allocated_bytes + kBytes - (1 << 20));
  EXPECT_GE(during->heap_bytes, during->allocated_bytes);
  block.reset();
  const std::optional<HeapStats> after = ReadHeapStats();
  ASSERT_TRUE(after.has_value());
  EXPECT_LE(after->allocated_bytes + kBytes - (1 << 20), during->allocated_bytes);

  SessionManager sessions({});
  ServingMetrics metrics(sessions);
  const std::string text = metrics.Render();
  EXPECT_TRUE(Has(text, "# TYPE depth_heap_allocated_bytes gauge")) << text;
  EXPECT_TRUE(Has(text, "# TYPE depth_heap_free_bytes gauge")) << text;
  EXPECT_TRUE(Has(text, "# TYPE depth_heap_unmapped_bytes gauge")) << text;
}

}  // namespace
}  // namespace depth
