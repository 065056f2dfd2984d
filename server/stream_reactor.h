// StreamDepth's reactor: open or resume a session, then its frames, one answer per frame in order,
// the replay of an answer a broken stream lost, and the hand-off when a drain asks. The rules of the
// frames are the core's (SessionStream, ServingCore); the reactor sequences reads, writes and the
// core's callbacks and never waits inside one.
#pragma once

#include <grpcpp/grpcpp.h>

#include <string>

#include "absl/status/statusor.h"
#include "core/serving/serving_core.h"

namespace depth::server {

// `identity`: the caller's, or why it has none (the stream then ends with that status). Deletes
// itself when the call is done and no task of the core's points to it.
grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>* NewStreamReactor(ServingCore& core,
                                                                              absl::StatusOr<std::string> identity);

}  // namespace depth::server
