#include "server/depth_service.h"

#include <utility>

#include "absl/strings/match.h"
#include "server/stream_reactor.h"

namespace depth::server {

std::string AnonymousIdentity(const std::string& peer) {
  // "ipv4:127.0.0.1:54321" / "ipv6:[::1]:54321": the host, without the port that changes per connection.
  const size_t colon = peer.rfind(':');
  return "anonymous@" + (colon == std::string::npos ? peer : peer.substr(0, colon));
}

grpc::Status ToGrpc(const absl::Status& s) {
  if (s.ok()) return grpc::Status::OK;
  return grpc::Status(static_cast<grpc::StatusCode>(static_cast<int>(s.code())), std::string(s.message()));
}

DepthServiceImpl::DepthServiceImpl(ServingCore& core, std::map<std::string, std::string> tokens)
    : core_(core), tokens_(std::move(tokens)) {}

absl::StatusOr<std::string> DepthServiceImpl::Identity(grpc::CallbackServerContext* ctx) const {
  if (tokens_.empty()) return AnonymousIdentity(ctx->peer());
  const auto& md = ctx->client_metadata();
  auto it = md.find("authorization");
  if (it == md.end()) return absl::UnauthenticatedError("missing 'authorization: Bearer <token>' metadata");
  const std::string value(it->second.data(), it->second.size());
  if (!absl::StartsWith(value, "Bearer "))
    return absl::UnauthenticatedError("authorization metadata is not a bearer token");
  auto id = tokens_.find(value.substr(7));
  if (id == tokens_.end()) return absl::UnauthenticatedError("unknown bearer token");
  return id->second;
}

grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>* DepthServiceImpl::StreamDepth(
    grpc::CallbackServerContext* ctx) {
  return NewStreamReactor(core_, Identity(ctx));
}

// Unary RPCs: bookkeeping on the reactor thread; what waits (the store, a frame in flight, a
// forward pass) finishes the call from the core's callback.
namespace {
// Runs `body` with the caller's identity, or finishes the call as UNAUTHENTICATED.
template <typename Body>
grpc::ServerUnaryReactor* WithIdentity(grpc::CallbackServerContext* ctx, absl::StatusOr<std::string> identity,
                                       Body body) {
  grpc::ServerUnaryReactor* reactor = ctx->DefaultReactor();
  if (!identity.ok()) {
    reactor->Finish(ToGrpc(identity.status()));
  } else {
    body(reactor, *identity);
  }
  return reactor;
}
}  // namespace

grpc::ServerUnaryReactor* DepthServiceImpl::CreateSession(grpc::CallbackServerContext* ctx,
                                                          const v1::CreateSessionRequest* req, v1::SessionInfo* resp) {
  return WithIdentity(ctx, Identity(ctx), [&](grpc::ServerUnaryReactor* reactor, const std::string& owner) {
    absl::StatusOr<std::shared_ptr<Session>> s = core_.Open(req->options(), owner);
    if (s.ok()) core_.Describe(**s, true, resp);
    reactor->Finish(ToGrpc(s.status()));
  });
}

grpc::ServerUnaryReactor* DepthServiceImpl::GetSession(grpc::CallbackServerContext* ctx,
                                                       const v1::GetSessionRequest* req, v1::SessionInfo* resp) {
  return WithIdentity(ctx, Identity(ctx), [&](grpc::ServerUnaryReactor* reactor, const std::string& owner) {
    absl::StatusOr<std::shared_ptr<Session>> s = core_.sessions().Get(req->session_id(), owner);
    if (s.ok()) core_.Describe(**s, false, resp);
    reactor->Finish(ToGrpc(s.status()));
  });
}

grpc::ServerUnaryReactor* DepthServiceImpl::ResetSession(grpc::CallbackServerContext* ctx,
                                                         const v1::ResetSessionRequest* req, v1::SessionInfo* resp) {
  return WithIdentity(ctx, Identity(ctx), [&](grpc::ServerUnaryReactor* reactor, const std::string& owner) {
    absl::Status reset = core_.sessions().Reset(req->session_id(), owner);
    absl::StatusOr<std::shared_ptr<Session>> s = reset.ok() ? core_.sessions().Get(req->session_id(), owner) : reset;
    if (s.ok()) core_.Describe(**s, false, resp);
    reactor->Finish(ToGrpc(s.status()));
  });
}

grpc::ServerUnaryReactor* DepthServiceImpl::CloseSession(grpc::CallbackServerContext* ctx,
                                                         const v1::CloseSessionRequest* req,
                                                         v1::CloseSessionResponse* resp) {
  return WithIdentity(ctx, Identity(ctx), [&](grpc::ServerUnaryReactor* reactor, const std::string& owner) {
    core_.Close(req->session_id(), owner, [reactor, resp](absl::StatusOr<bool> existed) {
      if (existed.ok()) resp->set_existed(*existed);
      reactor->Finish(ToGrpc(existed.status()));
    });
  });
}

grpc::ServerUnaryReactor* DepthServiceImpl::ExportSession(grpc::CallbackServerContext* ctx,
                                                          const v1::ExportSessionRequest* req,
                                                          v1::SessionSnapshot* resp) {
  return WithIdentity(ctx, Identity(ctx), [&](grpc::ServerUnaryReactor* reactor, const std::string& owner) {
    core_.Export(req->session_id(), owner, [reactor, resp](absl::StatusOr<v1::SessionSnapshot> snapshot) {
      if (snapshot.ok()) *resp = std::move(*snapshot);
      reactor->Finish(ToGrpc(snapshot.status()));
    });
  });
}

grpc::ServerUnaryReactor* DepthServiceImpl::ImportSession(grpc::CallbackServerContext* ctx,
                                                          const v1::ImportSessionRequest* req, v1::SessionInfo* resp) {
  return WithIdentity(ctx, Identity(ctx), [&](grpc::ServerUnaryReactor* reactor, const std::string& owner) {
    absl::StatusOr<std::shared_ptr<Session>> s = core_.Import(req->blob(), owner);
    if (s.ok()) core_.Describe(**s, true, resp);
    reactor->Finish(ToGrpc(s.status()));
  });
}

grpc::ServerUnaryReactor* DepthServiceImpl::ListModels(grpc::CallbackServerContext* ctx, const v1::ListModelsRequest*,
                                                       v1::ListModelsResponse* resp) {
  return WithIdentity(ctx, Identity(ctx), [&](grpc::ServerUnaryReactor* reactor, const std::string&) {
    for (const auto& m : core_.registry().LatestOfEach()) core_.Describe(*m, resp->add_models());
    resp->set_default_model(core_.registry().DefaultName());
    reactor->Finish(grpc::Status::OK);
  });
}

grpc::ServerUnaryReactor* DepthServiceImpl::GetModelInfo(grpc::CallbackServerContext* ctx,
                                                         const v1::GetModelInfoRequest* req, v1::ModelInfo* resp) {
  return WithIdentity(ctx, Identity(ctx), [&](grpc::ServerUnaryReactor* reactor, const std::string&) {
    absl::StatusOr<std::shared_ptr<const ServedModel>> m = core_.registry().Latest(req->model());
    if (m.ok()) core_.Describe(**m, resp);
    reactor->Finish(ToGrpc(m.status()));
  });
}

grpc::ServerUnaryReactor* DepthServiceImpl::Predict(grpc::CallbackServerContext* ctx, const v1::PredictRequest* req,
                                                    v1::DepthFrame* resp) {
  return WithIdentity(ctx, Identity(ctx), [&](grpc::ServerUnaryReactor* reactor, const std::string&) {
    // gRPC owns the request until Finish: the core borrows it.
    std::shared_ptr<const v1::PredictRequest> request(req, [](const v1::PredictRequest*) {});
    core_.Predict(request, [reactor, resp](FrameResult result) {
      if (result.status.ok()) *resp = std::move(result.answer);
      reactor->Finish(ToGrpc(result.status));
    });
  });
}

}  // namespace depth::server
