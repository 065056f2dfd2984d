#include "client/depth_stream.h"

#include <opencv2/imgcodecs.hpp>

#include <grpcpp/generic/generic_stub.h>

#include <thread>

#include "absl/strings/str_cat.h"
#include "core/util/files.h"

namespace depth::client {
namespace {

bool Retryable(const absl::Status& s) {
  return absl::IsUnavailable(s) || absl::IsDeadlineExceeded(s) || absl::IsAborted(s) ||
         (absl::IsCancelled(s) && s.message().find("draining") == std::string::npos) ||
         // A proxy resets the stream (RST_STREAM INTERNAL_ERROR) when the replica behind it dies.
         (absl::IsInternal(s) && s.message().find("RST_STREAM") != std::string::npos);
}

}  // namespace

absl::Status FromGrpc(const grpc::Status& s) {
  if (s.ok()) return absl::OkStatus();
  return absl::Status(static_cast<absl::StatusCode>(static_cast<int>(s.error_code())), s.error_message());
}

absl::StatusOr<std::shared_ptr<grpc::Channel>> MakeChannel(const ConnectionOptions& o) {
  grpc::ChannelArguments args;
  args.SetInt(GRPC_ARG_KEEPALIVE_TIME_MS, 20000);
  args.SetInt(GRPC_ARG_KEEPALIVE_TIMEOUT_MS, 10000);
  args.SetInt(GRPC_ARG_KEEPALIVE_PERMIT_WITHOUT_CALLS, 1);
  // The channel's own reconnect backoff (default up to 120 s) would leave the stream's retries
  // waiting on a channel in back-off long after the server is back: keep it short.
  args.SetInt(GRPC_ARG_INITIAL_RECONNECT_BACKOFF_MS, 100);
  args.SetInt(GRPC_ARG_MIN_RECONNECT_BACKOFF_MS, 100);
  args.SetInt(GRPC_ARG_MAX_RECONNECT_BACKOFF_MS, 1000);
  args.SetMaxReceiveMessageSize(64 << 20);
  args.SetMaxSendMessageSize(64 << 20);
  std::shared_ptr<grpc::ChannelCredentials> creds = grpc::InsecureChannelCredentials();
  if (!o.tls_ca.empty()) {
    grpc::SslCredentialsOptions ssl;
    auto ca = ReadFile(o.tls_ca);
    if (!ca.ok()) return ca.status();
    ssl.pem_root_certs = *ca;
    if (!o.tls_cert.empty()) {
      auto cert = ReadFile(o.tls_cert);
      auto key = ReadFile(o.tls_key);
      if (!cert.ok()) return cert.status();
      if (!key.ok()) return key.status();
      ssl.pem_cert_chain = *cert;
      ssl.pem_private_key = *key;
    }
    if (!o.tls_server_name.empty()) args.SetSslTargetNameOverride(o.tls_server_name);
    creds = grpc::SslCredentials(ssl);
  }
  return grpc::CreateCustomChannel(o.target, creds, args);
}

void Prepare(grpc::ClientContext* ctx, const ConnectionOptions& o, std::chrono::milliseconds deadline) {
  if (!o.token.empty()) ctx->AddMetadata("authorization", "Bearer " + o.token);
  if (deadline.count() > 0) ctx->set_deadline(std::chrono::system_clock::now() + deadline);
}

absl::StatusOr<int> CheckHealth(const std::shared_ptr<grpc::Channel>& channel, const ConnectionOptions& options) {
  grpc::GenericStub generic(channel);
  grpc::ClientContext ctx;
  Prepare(&ctx, options, options.unary_deadline);
  grpc::Slice empty("");
  grpc::ByteBuffer request(&empty, 1), response;
  grpc::Status status;
  // On a completion queue of our own: the answer is read on this thread (no callback thread to
  // hand it over from).
  grpc::CompletionQueue cq;
  std::unique_ptr<grpc::GenericClientAsyncResponseReader> call =
      generic.PrepareUnaryCall(&ctx, "/grpc.health.v1.Health/Check", request, &cq);
  call->StartCall();
  call->Finish(&response, &status, &cq);
  void* tag = nullptr;
  bool ok = false;
  if (!cq.Next(&tag, &ok) || !ok) return absl::UnavailableError("health check: the call did not complete");
  cq.Shutdown();
  while (cq.Next(&tag, &ok)) {
  }
  if (!status.ok()) return FromGrpc(status);
  std::vector<grpc::Slice> slices;
  response.Dump(&slices);
  std::string bytes;
  for (auto& sl : slices) bytes += std::string(reinterpret_cast<const char*>(sl.begin()), sl.size());
  // HealthCheckResponse{status = 1}: tag 0x08, then the enum value.
  return bytes.size() == 2 && bytes[0] == 0x08 ? static_cast<int>(bytes[1]) : 0;
}

DepthStream::DepthStream(std::shared_ptr<grpc::Channel> channel, ConnectionOptions options)
    : channel_(std::move(channel)), options_(std::move(options)), stub_(v1::DepthService::NewStub(channel_)) {}

DepthStream::~DepthStream() { DropStream(); }

void DepthStream::DropStream() {
  if (stream_) {
    ctx_->TryCancel();
    stream_->Finish();
  }
  stream_.reset();
  ctx_.reset();
}

absl::Status DepthStream::Connect(const v1::StreamRequest& first, std::optional<int64_t> awaiting,
                                  v1::DepthFrame* replayed, bool* got_replay) {
  DropStream();
  ctx_ = std::make_unique<grpc::ClientContext>();
  // Streams live long: no overall deadline, frames are bounded by keepalive and the server.
  Prepare(ctx_.get(), options_, std::chrono::milliseconds(0));
  // A session-affine proxy routes a resume to the replica holding the session (deploy/proxy).
  if (first.has_resume()) ctx_->AddMetadata(kSessionIdHeader, first.resume().session_id());
  stream_ = stub_->StreamDepth(ctx_.get());
  v1::StreamResponse response;
  if (!stream_->Write(first) || !stream_->Read(&response)) {
    absl::Status s = FromGrpc(stream_->Finish());
    stream_.reset();
    ctx_.reset();
    return s.ok() ? absl::UnavailableError("stream closed during open") : s;
  }
  if (!response.has_session()) return absl::InternalError("server did not answer the open with session info");
  session_ = response.session();
  if (session_.restored_from_store()) {
    ++store_restores_;
    frames_not_in_state_ += session_.frames_not_in_state();
    store_note_ = absl::StrCat(
        "session ", session_.session_id().substr(0, 8), "... resumed from the session store (another replica held it)",
        session_.frames_not_in_state() > 0 ? absl::StrCat("; its state lacks the last ", session_.frames_not_in_state(),
                                                          " answered frames (the replica died between snapshots)")
                                           : std::string("; state complete"));
  }
  if (got_replay) *got_replay = false;
  // The server replays a lost answer only when it had already processed that frame.
  if (awaiting && session_.next_frame_index() > *awaiting) {
    if (!stream_->Read(&response) || !response.has_depth() || response.depth().frame_index() != *awaiting) {
      return absl::DataLossError(
          absl::StrCat("frame ", *awaiting, " was processed but its answer could not be replayed"));
    }
    *replayed = response.depth();
    if (got_replay) *got_replay = true;
    ++replays_;
  }
  return absl::OkStatus();
}

absl::StatusOr<v1::SessionInfo> DepthStream::Open(const v1::SessionOptions& options) {
  v1::StreamRequest r;
  *r.mutable_open()->mutable_options() = options;
  absl::Status s = Connect(r, std::nullopt, nullptr, nullptr);
  if (!s.ok()) return s;
  open_options_ = options;
  return session_;
}

absl::StatusOr<v1::SessionInfo> DepthStream::Resume(const std::string& id, const std::string& token) {
  v1::StreamRequest r;
  r.mutable_resume()->set_session_id(id);
  r.mutable_resume()->set_resume_token(token);
  absl::Status s = Connect(r, std::nullopt, nullptr, nullptr);
  if (!s.ok()) return s;
  return session_;
}

absl::Status DepthStream::Reconnect(int64_t awaiting, v1::DepthFrame* replayed, bool* got_replay) {
  const std::string id = session_.session_id(), token = session_.resume_token();
  auto backoff = options_.first_backoff;
  absl::Status last;
  const auto until = std::chrono::steady_clock::now() + options_.reconnect_timeout;
  int attempts = 0;
  while (std::chrono::steady_clock::now() < until) {
    std::this_thread::sleep_for(std::min<std::chrono::steady_clock::duration>(
        backoff, std::max<std::chrono::steady_clock::duration>(until - std::chrono::steady_clock::now(),
                                                               std::chrono::milliseconds(1))));
    backoff = std::min(backoff * 2, options_.max_backoff);
    ++attempts;
    v1::StreamRequest r;
    r.mutable_resume()->set_session_id(id);
    r.mutable_resume()->set_resume_token(token);
    r.mutable_resume()->set_awaiting_frame_index(awaiting);
    last = Connect(r, awaiting, replayed, got_replay);
    ++reconnects_;
    if (last.ok()) {
      session_.set_resume_token(token);  // resume answers carry the token too; keep ours if not
      return last;
    }
    if (absl::IsNotFound(last) && options_.continue_on_lost_session && open_options_) {
      v1::StreamRequest open;
      *open.mutable_open()->mutable_options() = *open_options_;
      const std::string why(last.message());
      last = Connect(open, std::nullopt, nullptr, nullptr);
      if (last.ok()) {
        ++lost_sessions_;
        lost_session_note_ = absl::StrCat("session ", id.substr(0, 8), "... was lost (", why,
                                          "); continuing on a fresh session ", session_.session_id().substr(0, 8),
                                          "... from the learned initial state, frame ", awaiting, " onwards");
        return last;
      }
    }
    if (!Retryable(last)) return last;
  }
  return absl::UnavailableError(absl::StrCat("could not resume session ", id, " within ",
                                             options_.reconnect_timeout.count() / 1000.0, " s (", attempts,
                                             " attempts): ", last.message()));
}

absl::StatusOr<v1::DepthFrame> DepthStream::Send(const v1::Frame& frame) {
  if (!stream_) return absl::FailedPreconditionError("open or resume a session first");
  v1::StreamRequest request;
  *request.mutable_frame() = frame;
  // Each round is one break of the stream; Reconnect bounds the time spent on each.
  for (int round = 0; round < 100; ++round) {
    v1::StreamResponse response;
    if (stream_->Write(request) && stream_->Read(&response)) {
      if (!response.has_depth()) return absl::InternalError("unexpected message on the stream");
      return std::move(*response.mutable_depth());  // the depth bytes are megabytes: not copied
    }
    absl::Status s = FromGrpc(stream_->Finish());
    stream_.reset();
    ctx_.reset();
    if (s.ok()) s = absl::UnavailableError("stream ended");
    if (!Retryable(s)) return s;  // a bad frame: the server named the problem
    v1::DepthFrame replayed;
    bool got_replay = false;
    absl::Status r = Reconnect(frame.frame_index(), &replayed, &got_replay);
    if (!r.ok()) return r;
    if (got_replay) return replayed;
  }
  return absl::UnavailableError("too many reconnects");
}

absl::StatusOr<v1::DepthFrame> DepthStream::SendImage(int64_t frame_index, const cv::Mat& bgr,
                                                      const cv::Mat& sparse_m) {
  v1::Frame frame;
  frame.set_frame_index(frame_index);
  std::vector<uchar> bytes;
  if (bgr.empty() || !cv::imencode(".jpg", bgr, bytes))
    return absl::InvalidArgumentError("cannot JPEG-encode the image");
  frame.mutable_image()->set_jpeg(std::string(bytes.begin(), bytes.end()));
  if (!sparse_m.empty()) {
    if (sparse_m.type() != CV_32FC1 || sparse_m.size() != bgr.size()) {
      return absl::InvalidArgumentError("sparse depth must be CV_32FC1 metres at the image size");
    }
    cv::Mat u16;
    sparse_m.convertTo(u16, CV_16UC1, 256.0);
    cv::imencode(".png", u16, bytes);
    frame.mutable_sparse()->set_kitti_png(std::string(bytes.begin(), bytes.end()));
  }
  return Send(frame);
}

absl::StatusOr<std::string> DepthStream::Export() {
  grpc::ClientContext ctx;
  Prepare(&ctx, options_, options_.unary_deadline);
  v1::ExportSessionRequest req;
  req.set_session_id(session_.session_id());
  v1::SessionSnapshot snap;
  if (grpc::Status s = stub_->ExportSession(&ctx, req, &snap); !s.ok()) return FromGrpc(s);
  return snap.blob();
}

absl::StatusOr<v1::SessionInfo> DepthStream::Import(const std::string& blob) {
  grpc::ClientContext ctx;
  Prepare(&ctx, options_, options_.unary_deadline);
  v1::ImportSessionRequest req;
  req.set_blob(blob);
  v1::SessionInfo info;
  if (grpc::Status s = stub_->ImportSession(&ctx, req, &info); !s.ok()) return FromGrpc(s);
  return Resume(info.session_id(), info.resume_token());
}

absl::Status DepthStream::Close(bool close_session) {
  if (stream_) {
    stream_->WritesDone();
    grpc::Status st = stream_->Finish();
    stream_.reset();
    ctx_.reset();
    if (!st.ok() && !close_session) return FromGrpc(st);
  }
  if (close_session && !session_.session_id().empty()) {
    grpc::ClientContext ctx;
    Prepare(&ctx, options_, options_.unary_deadline);
    v1::CloseSessionRequest req;
    req.set_session_id(session_.session_id());
    v1::CloseSessionResponse resp;
    return FromGrpc(stub_->CloseSession(&ctx, req, &resp));
  }
  return absl::OkStatus();
}

}  // namespace depth::client
