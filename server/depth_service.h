// The gRPC layer of the depth service (callback API) over the serving core (core/serving/
// serving_core.h): authentication, the stream's reactor state machine and the mapping of protos and
// statuses. Everything that takes time runs on the core's threads; no reactor ever waits.
#pragma once

#include <grpcpp/grpcpp.h>

#include <map>
#include <string>

#include "absl/status/statusor.h"
#include "core/serving/serving_core.h"
#include "depth/v1/depth_service.grpc.pb.h"

namespace depth::server {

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
  // tokens: bearer token -> identity; empty = no authentication.
  DepthServiceImpl(ServingCore& core, std::map<std::string, std::string> tokens);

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

 private:
  absl::StatusOr<std::string> Identity(grpc::CallbackServerContext* ctx) const;

  ServingCore& core_;
  const std::map<std::string, std::string> tokens_;
};

}  // namespace depth::server
