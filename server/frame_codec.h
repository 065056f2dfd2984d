// Wire formats of the depth service: decoding images and sparse depth from StreamRequest frames and
// encoding depth maps, with the limits that keep one bad message from hurting the server.
#pragma once

#include <opencv2/core.hpp>

#include <optional>
#include <string>

#include "absl/status/statusor.h"
#include "core/geometry/metric_scale.h"
#include "depth/v1/depth_service.pb.h"

namespace depth::server {

struct CodecLimits {
  int max_image_dimension = 4096;
  int max_sparse_points = 500000;
};

// Width and height declared in a PNG's IHDR or a JPEG's SOF segment, read without decoding the
// pixels, so that a small file declaring a huge image (a decompression bomb) is refused before it
// costs memory. INVALID_ARGUMENT for a truncated or malformed header.
struct ImageHeader {
  int width = 0, height = 0;
};
absl::StatusOr<ImageHeader> ReadPngHeader(const std::string& bytes);
absl::StatusOr<ImageHeader> ReadJpegHeader(const std::string& bytes);

// RGB CV_8UC3. INVALID_ARGUMENT naming the problem for undecodable or oversized images; the size is
// checked from the header before decoding.
absl::StatusOr<cv::Mat> DecodeImage(const v1::Image& image, const CodecLimits& limits);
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

// Depth (CV_32FC1 metres) in the requested format.
absl::StatusOr<std::string> EncodeDepth(const cv::Mat& depth, v1::DepthFormat format);

}  // namespace depth::server
