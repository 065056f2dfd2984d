// Client library for vehicle code: a depth session over the generated stub. Opens or resumes a
// session, sends frames one at a time and returns their answers in order; when the connection fails
// (UNAVAILABLE, a server restart) it reconnects with exponential backoff, resumes the session by id
// and token and either receives the answer the server already computed (replay) or resends the
// frame, so no frame is lost or answered twice. No LibTorch here.
#pragma once

#include <grpcpp/grpcpp.h>
#include <opencv2/core.hpp>

#include <chrono>
#include <memory>
#include <optional>
#include <string>

#include "absl/status/statusor.h"
#include "depth/v1/depth_service.grpc.pb.h"

namespace depth::client {

struct ConnectionOptions {
  std::string target = "127.0.0.1:50051";
  std::string token;              // bearer token (empty: none)
  std::string tls_ca;             // PEM file of the server's CA: TLS when set
  std::string tls_cert, tls_key;  // client certificate for mutual TLS
  std::string tls_server_name;    // override the name checked in the server certificate
  std::chrono::milliseconds unary_deadline{10000};
  std::chrono::milliseconds frame_deadline{30000};  // per frame on a stream
  // After a stream breaks, reconnect and resume for this long (a server restart, an outage) with
  // backoff from first_backoff doubling to max_backoff between tries, then give up.
  std::chrono::milliseconds reconnect_timeout{60000};
  std::chrono::milliseconds first_backoff{100};
  std::chrono::milliseconds max_backoff{2000};
  // When a reconnect finds the session gone (NOT_FOUND: the server was killed without a drain, or
  // the session expired), open a fresh session with the same options and carry on from the learned
  // initial state instead of failing; lost_sessions() counts it and lost_session_note() says why.
  bool continue_on_lost_session = true;
};

// The request header a session-affine proxy hashes on: set on every stream that resumes a session.
inline constexpr char kSessionIdHeader[] = "x-depth-session-id";

// Channel with keepalive and the configured credentials.
absl::StatusOr<std::shared_ptr<grpc::Channel>> MakeChannel(const ConnectionOptions& options);
// Adds the bearer token and a deadline to a context.
void Prepare(grpc::ClientContext* ctx, const ConnectionOptions& options, std::chrono::milliseconds deadline);
absl::Status FromGrpc(const grpc::Status& status);

// grpc.health.v1.Health/Check for the whole server (empty service name), through the generic stub
// (Debian ships no C++ health stubs): 1 = SERVING, 2 = NOT_SERVING, 0 = unknown.
absl::StatusOr<int> CheckHealth(const std::shared_ptr<grpc::Channel>& channel, const ConnectionOptions& options);

class DepthStream {
 public:
  DepthStream(std::shared_ptr<grpc::Channel> channel, ConnectionOptions options);
  ~DepthStream();

  absl::StatusOr<v1::SessionInfo> Open(const v1::SessionOptions& options);
  absl::StatusOr<v1::SessionInfo> Resume(const std::string& session_id, const std::string& resume_token);
  // Sends one frame and waits for its answer (reconnecting and resuming as needed).
  absl::StatusOr<v1::DepthFrame> Send(const v1::Frame& frame);
  // Convenience: a BGR image (JPEG-encoded for the wire) and optional sparse depth (CV_32FC1 metres at
  // the image size, sent as a KITTI PNG).
  absl::StatusOr<v1::DepthFrame> SendImage(int64_t frame_index, const cv::Mat& bgr, const cv::Mat& sparse_m = {});
  // The session's state as a checksummed blob (to move it to another replica), and back.
  absl::StatusOr<std::string> Export();
  absl::StatusOr<v1::SessionInfo> Import(const std::string& blob);
  // Ends the stream; with close_session also closes the session on the server.
  absl::Status Close(bool close_session = true);

  const v1::SessionInfo& session() const { return session_; }
  int reconnects() const { return reconnects_; }
  int replays() const { return replays_; }
  int lost_sessions() const { return lost_sessions_; }
  const std::string& lost_session_note() const { return lost_session_note_; }
  // Resumes answered by a replica that loaded the session from the shared store, the answered frames
  // its state lacked in all (at most the servers' snapshot_every_frames each time), and what the last
  // such resume said.
  int store_restores() const { return store_restores_; }
  int64_t frames_not_in_state() const { return frames_not_in_state_; }
  const std::string& store_note() const { return store_note_; }

 private:
  absl::Status Connect(const v1::StreamRequest& first, std::optional<int64_t> awaiting, v1::DepthFrame* replayed,
                       bool* got_replay);
  absl::Status Reconnect(int64_t awaiting_index, v1::DepthFrame* replayed, bool* got_replay);
  void DropStream();

  std::shared_ptr<grpc::Channel> channel_;
  ConnectionOptions options_;
  std::unique_ptr<v1::DepthService::Stub> stub_;
  std::unique_ptr<grpc::ClientContext> ctx_;
  std::unique_ptr<grpc::ClientReaderWriter<v1::StreamRequest, v1::StreamResponse>> stream_;
  v1::SessionInfo session_;
  std::optional<v1::SessionOptions> open_options_;  // what Open was given, for a fresh session
  int reconnects_ = 0, replays_ = 0, lost_sessions_ = 0, store_restores_ = 0;
  int64_t frames_not_in_state_ = 0;
  std::string lost_session_note_, store_note_;
};

}  // namespace depth::client
