// libFuzzer target: what a client can put in one StreamRequest, parsed from arbitrary
// bytes and taken through every check the server applies before a session or a forward pass:
// the open message's options, the frame's odometry, image and sparse depth, the answer's encoding.
#include <cstddef>
#include <cstdint>
#include <string>

#include "core/serving/frame_codec.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  depth::v1::StreamRequest request;
  if (!request.ParseFromArray(data, static_cast<int>(size))) return 0;
  depth::CodecLimits limits;
  limits.max_image_dimension = 512;
  limits.max_sparse_points = 4096;
  if (request.has_open()) {
    const auto& options = request.open().options();
    if (depth::ValidateSessionOptions(options, limits).ok()) {
      // A valid format must encode any depth map (here a small ramp).
      cv::Mat depth(8, 8, CV_32FC1);
      for (int i = 0; i < 64; ++i) depth.at<float>(i / 8, i % 8) = 0.5f * static_cast<float>(i);
      (void)depth::EncodeDepth(depth, cv::Size(5, 3), options.format());
    }
  }
  if (request.has_frame()) {
    (void)depth::ReadOdometry(request.frame());
    auto image = depth::DecodeImage(request.frame().image(), limits);
    if (image.ok() && request.frame().has_sparse()) {
      (void)depth::DecodeSparse(request.frame().sparse(), image->width, image->height, limits);
    }
  }
  return 0;
}
