// The gRPC layer of the depth service (callback API) over core/serving: it decodes requests, maps
// absl::Status to gRPC statuses and hands all inference to the Batcher, so no forward pass ever runs
// on a gRPC reactor thread. Decoding and encoding run on a small worker pool.
#pragma once

#include <grpcpp/grpcpp.h>

#include <atomic>
#include <condition_variable>
#include <deque>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "core/data/tensors.h"
#include "core/serving/batcher.h"
#include "core/serving/metrics.h"
#include "core/serving/model_registry.h"
#include "core/serving/session.h"
#include "core/util/log_limiter.h"
#include "depth/v1/depth_service.grpc.pb.h"
#include "server/frame_codec.h"

namespace depth::server {

// A fixed set of threads running posted tasks in order of posting.
class WorkPool {
 public:
  explicit WorkPool(int threads);
  ~WorkPool();
  void Post(std::function<void()> task);

 private:
  std::mutex mutex_;
  std::condition_variable wake_;
  std::deque<std::function<void()>> tasks_;
  bool stopping_ = false;
  std::vector<std::thread> threads_;
};

// The gRPC layer's options (server_config.proto documents each; ServingOptionsFromConfig maps them).
struct ServiceOptions {
  CodecLimits limits;                          // image size and sparse point bounds per frame
  v1::QueuePolicy default_policy = v1::BLOCK;  // for sessions that do not choose one
  int drop_queue_frames = 2;                   // DROP_OLDEST: frames kept waiting per session
  std::map<std::string, std::string> tokens;   // bearer token -> identity; empty = no auth
  int decode_threads = 2;                      // decode / encode pool
  bool reduced_jpeg_decode = true;             // large JPEGs decode at the scale the model needs
};

grpc::Status ToGrpc(const absl::Status& status);
// Without tokens, a client is known by its host: sessions and quotas belong to "anonymous@<host>".
std::string AnonymousIdentity(const std::string& peer);

// StreamDepth takes raw bytes and parses them itself: gRPC's typed callback API reports a message
// it cannot parse exactly as the client's half-close, so garbage would end a stream with OK.
using ServiceBase = v1::DepthService::WithRawCallbackMethod_StreamDepth<
    v1::DepthService::WithCallbackMethod_CreateSession<v1::DepthService::WithCallbackMethod_GetSession<
        v1::DepthService::WithCallbackMethod_ResetSession<v1::DepthService::WithCallbackMethod_CloseSession<
            v1::DepthService::WithCallbackMethod_ExportSession<v1::DepthService::WithCallbackMethod_ImportSession<
                v1::DepthService::WithCallbackMethod_ListModels<v1::DepthService::WithCallbackMethod_GetModelInfo<
                    v1::DepthService::WithCallbackMethod_Predict<v1::DepthService::Service>>>>>>>>>>;

class DepthServiceImpl final : public ServiceBase {
 public:
  DepthServiceImpl(ModelRegistry& registry, SessionManager& sessions, Batcher& batcher, ServiceOptions options);

  // SIGTERM drain: refuse new sessions. Without a session store, existing streams continue; with
  // one, each stream hands its session off to the store as soon as no frame is in flight and ends
  // with UNAVAILABLE, so that its client resumes it elsewhere (or here after a restart).
  void StartDraining();
  bool draining() const { return draining_; }
  int handed_off() const { return handed_off_; }  // sessions the streams handed off while draining
  int active_streams() const { return active_streams_; }
  const ServingMetrics& metrics() const { return metrics_; }
  ServingMetrics& metrics() { return metrics_; }

  grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>* StreamDepth(grpc::CallbackServerContext* ctx) override;
  grpc::ServerUnaryReactor* CreateSession(grpc::CallbackServerContext*, const v1::CreateSessionRequest*,
                                          v1::SessionInfo*) override;
  grpc::ServerUnaryReactor* GetSession(grpc::CallbackServerContext*, const v1::GetSessionRequest*,
                                       v1::SessionInfo*) override;
  grpc::ServerUnaryReactor* ResetSession(grpc::CallbackServerContext*, const v1::ResetSessionRequest*,
                                         v1::SessionInfo*) override;
  grpc::ServerUnaryReactor* CloseSession(grpc::CallbackServerContext*, const v1::CloseSessionRequest*,
                                         v1::CloseSessionResponse*) override;
  grpc::ServerUnaryReactor* ExportSession(grpc::CallbackServerContext*, const v1::ExportSessionRequest*,
                                          v1::SessionSnapshot*) override;
  grpc::ServerUnaryReactor* ImportSession(grpc::CallbackServerContext*, const v1::ImportSessionRequest*,
                                          v1::SessionInfo*) override;
  grpc::ServerUnaryReactor* ListModels(grpc::CallbackServerContext*, const v1::ListModelsRequest*,
                                       v1::ListModelsResponse*) override;
  grpc::ServerUnaryReactor* GetModelInfo(grpc::CallbackServerContext*, const v1::GetModelInfoRequest*,
                                         v1::ModelInfo*) override;
  grpc::ServerUnaryReactor* Predict(grpc::CallbackServerContext*, const v1::PredictRequest*, v1::DepthFrame*) override;

  // Used by the stream reactor (and Predict).
  struct Prepared {
    ModelInput input;           // at the model's resolution (core/data/tensors.h, shared with training)
    int width = 0, height = 0;  // the decoded image
    int64_t decode_us = 0;
    std::optional<OdometryReading> odometry;             // Frame.odometer_m / speed_mps, checked
    std::shared_ptr<const Session::CanonicalView> view;  // the session's camera mapping, if any
  };
  // Decode and resize; an exception anywhere (OpenCV, LibTorch) becomes a status for this frame only.
  // `session` (may be null: Predict) maps the frame into the model's own camera where it has one.
  absl::StatusOr<Prepared> Prepare(const v1::Frame& frame, const ServedModel& model, Session* session = nullptr) const;
  absl::StatusOr<Prepared> PrepareUnguarded(const v1::Frame& frame, const ServedModel& model, Session* session) const;
  absl::Status Encode(const cv::Mat& depth_at_model, int out_w, int out_h, v1::DepthFormat format,
                      v1::DepthFrame* out) const;
  absl::StatusOr<std::string> Identity(grpc::CallbackServerContext* ctx) const;
  absl::StatusOr<std::shared_ptr<Session>> OpenFromOptions(const v1::SessionOptions& options, const std::string& owner);
  void FillInfo(const Session& s, bool with_token, v1::SessionInfo* info) const;

  ModelRegistry& registry_;
  SessionManager& sessions_;
  Batcher& batcher_;
  ServiceOptions options_;
  ServingMetrics metrics_;                         // before pool_: pool tasks count into it until the pool is joined
  LogLimiter store_error_log_{absl::Seconds(10)};  // snapshot failures: one line per 10 s
  WorkPool pool_;
  std::atomic<bool> draining_{false};
  std::atomic<int> active_streams_{0};
  std::atomic<int> handed_off_{0};

  // The open streams, so that a drain can reach the idle ones (blocked reading their client).
  class Drainable {
   public:
    virtual ~Drainable() = default;
    virtual void HandOffWhenIdle() = 0;
  };
  void Register(Drainable* stream);
  void Unregister(Drainable* stream);
  std::mutex streams_mutex_;  // taken before any stream's own lock, never inside one
  std::set<Drainable*> streams_;
};

}  // namespace depth::server
