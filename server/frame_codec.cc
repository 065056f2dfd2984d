#include "server/frame_codec.h"

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <cmath>
#include <cstring>

#include "absl/strings/str_cat.h"
#include "core/data/depth_io.h"

namespace depth::server {

absl::StatusOr<cv::Mat> DecodeImage(const v1::Image& image, const CodecLimits& limits) {
  cv::Mat rgb;
  if (image.has_raw()) {
    const v1::RawRgb8& raw = image.raw();
    if (raw.width() <= 0 || raw.height() <= 0 || raw.width() > limits.max_image_dimension ||
        raw.height() > limits.max_image_dimension) {
      return absl::InvalidArgumentError(absl::StrCat("raw image size ", raw.width(), "x", raw.height(), " outside 1..",
                                                     limits.max_image_dimension));
    }
    const size_t expected = static_cast<size_t>(raw.width()) * static_cast<size_t>(raw.height()) * 3;
    if (raw.rgb().size() != expected) {
      return absl::InvalidArgumentError(absl::StrCat("raw RGB8 image of ", raw.width(), "x", raw.height(), " needs ",
                                                     expected, " bytes, got ", raw.rgb().size()));
    }
    rgb = cv::Mat(raw.height(), raw.width(), CV_8UC3);
    std::memcpy(rgb.data, raw.rgb().data(), expected);
    return rgb;
  }
  const std::string* bytes = image.has_jpeg() ? &image.jpeg() : image.has_png() ? &image.png() : nullptr;
  if (bytes == nullptr || bytes->empty()) return absl::InvalidArgumentError("frame has no image data");
  cv::Mat encoded(1, static_cast<int>(bytes->size()), CV_8UC1, const_cast<char*>(bytes->data()));
  cv::Mat bgr;
  try {
    bgr = cv::imdecode(encoded, cv::IMREAD_COLOR);
  } catch (const cv::Exception&) {
    bgr.release();
  }
  if (bgr.empty()) return absl::InvalidArgumentError(absl::StrCat("cannot decode the ", image.has_jpeg() ? "JPEG" : "PNG", " image"));
  if (bgr.cols > limits.max_image_dimension || bgr.rows > limits.max_image_dimension) {
    return absl::InvalidArgumentError(absl::StrCat("image ", bgr.cols, "x", bgr.rows, " exceeds ", limits.max_image_dimension,
                                                   " pixels per side"));
  }
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  return rgb;
}

absl::StatusOr<cv::Mat> DecodeSparse(const v1::SparseDepth& sparse, int width, int height, const CodecLimits& limits) {
  if (sparse.has_kitti_png()) {
    const std::string& b = sparse.kitti_png();
    cv::Mat encoded(1, static_cast<int>(b.size()), CV_8UC1, const_cast<char*>(b.data()));
    cv::Mat raw;
    try {
      raw = cv::imdecode(encoded, cv::IMREAD_ANYDEPTH | cv::IMREAD_GRAYSCALE);
    } catch (const cv::Exception&) {
      raw.release();
    }
    if (raw.empty() || raw.type() != CV_16UC1) return absl::InvalidArgumentError("sparse depth is not a 16-bit KITTI PNG");
    if (raw.cols != width || raw.rows != height) {
      return absl::InvalidArgumentError(absl::StrCat("sparse depth map is ", raw.cols, "x", raw.rows, ", the image is ", width,
                                                     "x", height));
    }
    cv::Mat depth;
    raw.convertTo(depth, CV_32FC1, 1.0 / 256.0);
    return depth;
  }
  cv::Mat depth(height, width, CV_32FC1, cv::Scalar(0));
  if (!sparse.has_points()) return depth;
  if (sparse.points().points_size() > limits.max_sparse_points) {
    return absl::InvalidArgumentError(absl::StrCat(sparse.points().points_size(), " sparse points exceed the limit of ",
                                                   limits.max_sparse_points));
  }
  for (int i = 0; i < sparse.points().points_size(); ++i) {
    const v1::SparsePoint& p = sparse.points().points(i);
    if (!std::isfinite(p.depth_m()) || p.depth_m() <= 0) {
      return absl::InvalidArgumentError(absl::StrCat("sparse point ", i, " has depth ", p.depth_m(), " (must be finite and > 0)"));
    }
    if (!std::isfinite(p.u()) || !std::isfinite(p.v())) return absl::InvalidArgumentError(absl::StrCat("sparse point ", i, " has a non-finite position"));
    const int u = static_cast<int>(std::lround(p.u())), v = static_cast<int>(std::lround(p.v()));
    if (u < 0 || v < 0 || u >= width || v >= height) {
      return absl::InvalidArgumentError(absl::StrCat("sparse point ", i, " at (", p.u(), ", ", p.v(), ") lies outside the ",
                                                     width, "x", height, " image"));
    }
    float& d = depth.at<float>(v, u);
    if (d == 0 || p.depth_m() < d) d = p.depth_m();
  }
  return depth;
}

absl::StatusOr<std::string> EncodeDepth(const cv::Mat& depth, v1::DepthFormat format) {
  switch (format) {
    case v1::DEPTH_FORMAT_UNSPECIFIED:
    case v1::DEPTH_FLOAT32:
      return std::string(reinterpret_cast<const char*>(depth.data), depth.total() * sizeof(float));
    case v1::DEPTH_FLOAT16: {
      cv::Mat half;
      depth.convertTo(half, CV_16F);
      return std::string(reinterpret_cast<const char*>(half.data), half.total() * 2);
    }
    case v1::DEPTH_KITTI_PNG: {
      cv::Mat u16;
      depth.convertTo(u16, CV_16UC1, 256.0);
      std::vector<uchar> out;
      cv::imencode(".png", u16, out);
      return std::string(out.begin(), out.end());
    }
    case v1::DEPTH_PREVIEW_JPEG: {
      ColorizeOptions o;
      o.colour_bar = false;
      std::vector<uchar> out;
      cv::imencode(".jpg", ColorizeDepth(depth, o), out, {cv::IMWRITE_JPEG_QUALITY, 85});
      return std::string(out.begin(), out.end());
    }
    default:
      return absl::InvalidArgumentError(absl::StrCat("unknown depth format ", static_cast<int>(format)));
  }
}

}  // namespace depth::server
