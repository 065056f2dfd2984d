// Wire formats of the depth service: decoding images and sparse depth from StreamRequest frames and
// encoding depth maps, with the limits that keep one bad message from hurting the server.
#pragma once

#include <opencv2/core.hpp>

#include <string>

#include "absl/status/statusor.h"
#include "depth/v1/depth_service.pb.h"

namespace depth::server {

struct CodecLimits {
  int max_image_dimension = 4096;
  int max_sparse_points = 500000;
};

// RGB CV_8UC3. INVALID_ARGUMENT naming the problem for undecodable or oversized images.
absl::StatusOr<cv::Mat> DecodeImage(const v1::Image& image, const CodecLimits& limits);
// CV_32FC1 metres at width x height (0 = missing). Rejects NaN/inf/negative depths, size mismatches,
// points outside the image, too many points.
absl::StatusOr<cv::Mat> DecodeSparse(const v1::SparseDepth& sparse, int width, int height, const CodecLimits& limits);
// Depth (CV_32FC1 metres) in the requested format.
absl::StatusOr<std::string> EncodeDepth(const cv::Mat& depth, v1::DepthFormat format);

}  // namespace depth::server
