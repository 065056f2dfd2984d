// Wire formats of the depth service: decoding images and sparse depth from StreamRequest frames and
// encoding depth maps, with the limits that keep one bad message from hurting the server.
#pragma once

#include <opencv2/core.hpp>

#include <optional>
#include <string>

#include "absl/status/statusor.h"
#include "core/adapt/adaptation_options.h"
#include "core/data/client_camera.h"
#include "core/geometry/metric_scale.h"
#include "depth/v1/depth_service.pb.h"

namespace depth {

struct CodecLimits {
  int max_image_dimension = 4096;
  int max_sparse_points = 500000;
  int64_t max_message_bytes = 64 << 20;  // the server's gRPC send and receive limit
};

// Width and height declared in a PNG's IHDR or a JPEG's SOF segment, read without decoding the
// pixels, so that a small file declaring a huge image (a decompression bomb) is refused before it
// costs memory. INVALID_ARGUMENT for a truncated or malformed header.
struct ImageHeader {
  int width = 0, height = 0;
};
absl::StatusOr<ImageHeader> ReadPngHeader(const std::string& bytes);
absl::StatusOr<ImageHeader> ReadJpegHeader(const std::string& bytes);

// A frame's image as decoded: `rgb` (CV_8UC3) has the image's own `width` x `height`, or is a
// reduced decode of it (DecodeImage's `at_least`).
struct DecodedImage {
  cv::Mat rgb;
  int width = 0, height = 0;
};
// INVALID_ARGUMENT naming the problem for undecodable or oversized images; the size is checked from
// the header before decoding. `at_least`: the network input size the image is for (empty: any).
// A JPEG at least twice as large in both directions is decoded at 1/2, 1/4 or 1/8 of its size
// (libjpeg's DCT-domain scaling; the smallest that still covers `at_least`), since the network
// sees it shrunk anyway: decode, colour order and resize cost much less (docs/PERFORMANCE.md).
absl::StatusOr<DecodedImage> DecodeImage(const v1::Image& image, const CodecLimits& limits,
                                         cv::Size at_least = cv::Size());
// The 1, 2, 4 or 8 a JPEG of width x height decodes reduced by for a network input of `at_least`.
int JpegReduction(int width, int height, cv::Size at_least);
// CV_32FC1 metres at width x height (0 = missing). Rejects NaN/inf/negative depths, size mismatches,
// points outside the image, too many points.
absl::StatusOr<cv::Mat> DecodeSparse(const v1::SparseDepth& sparse, int width, int height, const CodecLimits& limits);
// The frame's odometry (Frame.odometer_m, speed_mps), nullopt when it has neither. INVALID_ARGUMENT
// naming the field for a non-finite or negative odometer, a speed outside [0, 150] m/s, or a speed
// with a non-finite timestamp. Whether it may follow the previous frame's is Session::AdmitOdometry's.
absl::StatusOr<std::optional<OdometryReading>> ReadOdometry(const v1::Frame& frame);
// Every field of a session's options, checked before the session exists: output size within
// 0..max_image_dimension, known format and queue policy, usable camera (all zero = the model's;
// otherwise finite, fx and fy > 0, principal point inside the image). INVALID_ARGUMENT naming the field.
absl::Status ValidateSessionOptions(const v1::SessionOptions& options, const CodecLimits& limits);
// The session's online adaptation (nullopt: frozen), zero fields at the defaults (AdaptationOptions).
// INVALID_ARGUMENT naming the field ("options.adaptation.<field>") when a value is out of range.
absl::StatusOr<std::optional<AdaptationOptions>> SessionAdaptation(const v1::SessionOptions& options);
// The wire's camera as core declares it (distortion coefficients beyond the fifth are dropped:
// ValidateSessionOptions refuses them).
ClientCamera ClientCameraOf(const v1::CameraIntrinsics& camera);
// The most bytes an answer of width x height in `format` can take on the wire (the encoded map and
// the message around it), and INVALID_ARGUMENT when that cannot fit limits.max_message_bytes: an
// answer that cannot be sent must be refused before the session's state advances.
int64_t MaxAnswerBytes(v1::DepthFormat format, int width, int height);
absl::Status CheckAnswerFits(v1::DepthFormat format, int width, int height, const CodecLimits& limits);

// Depth (CV_32FC1 metres) at `size` (bilinear when it is not the map's own) in the requested format.
absl::StatusOr<std::string> EncodeDepth(const cv::Mat& depth, cv::Size size, v1::DepthFormat format);
// The same into an answer: its data, size and format (UNSPECIFIED answered as DEPTH_FLOAT32); an
// exception while encoding becomes INTERNAL for this answer only.
absl::Status EncodeAnswer(const cv::Mat& depth, int width, int height, v1::DepthFormat format, v1::DepthFrame* out);

}  // namespace depth
