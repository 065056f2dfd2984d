#include "core/serving/frame_codec.h"

#include <jpeglib.h>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <cmath>
#include <csetjmp>
#include <cstdio>
#include <cstring>
#include <limits>

#include "absl/strings/str_cat.h"
#include "core/data/client_camera.h"
#include "core/data/depth_io.h"
#include "core/util/status.h"

namespace depth {
namespace {

constexpr double kMaxSpeedMps = 150;  // 540 km/h: anything faster is a unit or encoding mistake

uint32_t BigEndian32(const std::string& b, size_t at) {
  return (uint32_t{static_cast<uint8_t>(b[at])} << 24) | (uint32_t{static_cast<uint8_t>(b[at + 1])} << 16) |
         (uint32_t{static_cast<uint8_t>(b[at + 2])} << 8) | uint32_t{static_cast<uint8_t>(b[at + 3])};
}

uint32_t BigEndian16(const std::string& b, size_t at) {
  return (uint32_t{static_cast<uint8_t>(b[at])} << 8) | uint32_t{static_cast<uint8_t>(b[at + 1])};
}

absl::Status CheckDimensions(const ImageHeader& h, const char* what, const CodecLimits& limits) {
  if (h.width <= 0 || h.height <= 0 || h.width > limits.max_image_dimension || h.height > limits.max_image_dimension) {
    return absl::InvalidArgumentError(absl::StrCat(what, " declares ", h.width, "x", h.height, " pixels: outside 1..",
                                                   limits.max_image_dimension, " per side"));
  }
  return absl::OkStatus();
}

// imdecode of bytes whose header passed CheckDimensions; OpenCV errors become an empty Mat.
cv::Mat DecodeBytes(const std::string& bytes, int flags) {
  cv::Mat encoded(1, static_cast<int>(bytes.size()), CV_8UC1, const_cast<char*>(bytes.data()));
  try {
    return cv::imdecode(encoded, flags);
  } catch (const cv::Exception&) {
    return cv::Mat();
  }
}

// libjpeg's error handler: back to DecodeJpegRgb's setjmp instead of exit(); warnings (corrupt
// but decodable data) stay quiet, as OpenCV's.
struct JpegErrors {
  jpeg_error_mgr manager;
  std::jmp_buf back;
};
[[noreturn]] void JpegErrorExit(j_common_ptr c) { std::longjmp(reinterpret_cast<JpegErrors*>(c->err)->back, 1); }
void JpegQuiet(j_common_ptr, int) {}

// A JPEG decoded by libjpeg itself into `rgb` (allocated by the caller at the expected size), scaled
// by 1/reduction while decoding (the IDCT computes the smaller picture), straight to RGB: the same
// pixels as OpenCV's reduced decode without its separate colour-conversion pass. False where
// libjpeg refuses the data or its size is not rgb's (the caller then tries OpenCV, which also reads
// what libjpeg's RGB output cannot, such as CMYK). Only libjpeg's own C structs live across setjmp.
bool DecodeJpegRgb(const std::string& bytes, int reduction, cv::Mat* rgb) {
  jpeg_decompress_struct c;
  JpegErrors errors;
  c.err = jpeg_std_error(&errors.manager);
  errors.manager.error_exit = JpegErrorExit;
  errors.manager.emit_message = JpegQuiet;
  jpeg_create_decompress(&c);
  if (setjmp(errors.back) != 0) {
    jpeg_destroy_decompress(&c);
    return false;
  }
  jpeg_mem_src(&c, reinterpret_cast<const unsigned char*>(bytes.data()), static_cast<unsigned long>(bytes.size()));
  jpeg_read_header(&c, TRUE);
  c.scale_num = 1;
  c.scale_denom = static_cast<unsigned int>(reduction);
  c.out_color_space = JCS_RGB;
  jpeg_calc_output_dimensions(&c);
  if (static_cast<int>(c.output_width) != rgb->cols || static_cast<int>(c.output_height) != rgb->rows ||
      c.output_components != 3) {
    jpeg_destroy_decompress(&c);
    return false;
  }
  jpeg_start_decompress(&c);
  while (c.output_scanline < c.output_height) {
    JSAMPROW row = rgb->ptr(static_cast<int>(c.output_scanline));
    jpeg_read_scanlines(&c, &row, 1);
  }
  jpeg_finish_decompress(&c);
  jpeg_destroy_decompress(&c);
  return true;
}

}  // namespace

absl::StatusOr<ImageHeader> ReadPngHeader(const std::string& b) {
  // Signature (8 bytes), then the IHDR chunk: length (4), "IHDR", width (4), height (4), big-endian.
  static const char kSignature[] = "\x89PNG\r\n\x1a\n";
  if (b.size() < 24 || b.compare(0, 8, kSignature, 8) != 0) return absl::InvalidArgumentError("not a PNG file");
  if (b.compare(12, 4, "IHDR") != 0) return absl::InvalidArgumentError("PNG without an IHDR header");
  const uint32_t w = BigEndian32(b, 16), h = BigEndian32(b, 20);
  ImageHeader out;
  out.width = w > 0x7fffffffu ? -1 : static_cast<int>(w);
  out.height = h > 0x7fffffffu ? -1 : static_cast<int>(h);
  return out;
}

absl::StatusOr<ImageHeader> ReadJpegHeader(const std::string& b) {
  if (b.size() < 4 || static_cast<uint8_t>(b[0]) != 0xFF || static_cast<uint8_t>(b[1]) != 0xD8) {
    return absl::InvalidArgumentError("not a JPEG file");
  }
  size_t at = 2;
  while (at + 4 <= b.size()) {
    if (static_cast<uint8_t>(b[at]) != 0xFF) return absl::InvalidArgumentError("malformed JPEG segment");
    const uint8_t marker = static_cast<uint8_t>(b[at + 1]);
    if (marker == 0xFF) {  // fill byte
      ++at;
      continue;
    }
    if (marker == 0x01 || (marker >= 0xD0 && marker <= 0xD7)) {  // no length field
      at += 2;
      continue;
    }
    if (marker == 0xD9 || marker == 0xDA) break;  // end of image / start of scan before any frame header
    const uint32_t length = BigEndian16(b, at + 2);
    if (length < 2) return absl::InvalidArgumentError("malformed JPEG segment length");
    // SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC): precision (1), height (2), width (2).
    const bool frame_header = marker >= 0xC0 && marker <= 0xCF && marker != 0xC4 && marker != 0xC8 && marker != 0xCC;
    if (frame_header) {
      if (at + 9 > b.size() || length < 7) return absl::InvalidArgumentError("truncated JPEG frame header");
      ImageHeader out;
      out.height = static_cast<int>(BigEndian16(b, at + 5));
      out.width = static_cast<int>(BigEndian16(b, at + 7));
      return out;
    }
    at += 2 + length;
  }
  return absl::InvalidArgumentError("JPEG without a frame header");
}

int JpegReduction(int width, int height, cv::Size at_least) {
  if (at_least.width <= 0 || at_least.height <= 0) return 1;
  for (int f : {8, 4, 2}) {
    // libjpeg's scaled size rounds up.
    if ((width + f - 1) / f >= at_least.width && (height + f - 1) / f >= at_least.height) return f;
  }
  return 1;
}

absl::StatusOr<DecodedImage> DecodeImage(const v1::Image& image, const CodecLimits& limits, cv::Size at_least) {
  DecodedImage out;
  if (image.has_raw()) {
    const v1::RawRgb8& raw = image.raw();
    if (raw.width() <= 0 || raw.height() <= 0 || raw.width() > limits.max_image_dimension ||
        raw.height() > limits.max_image_dimension) {
      return absl::InvalidArgumentError(
          absl::StrCat("raw image size ", raw.width(), "x", raw.height(), " outside 1..", limits.max_image_dimension));
    }
    const size_t expected = static_cast<size_t>(raw.width()) * static_cast<size_t>(raw.height()) * 3;
    if (raw.rgb().size() != expected) {
      return absl::InvalidArgumentError(absl::StrCat("raw RGB8 image of ", raw.width(), "x", raw.height(), " needs ",
                                                     expected, " bytes, got ", raw.rgb().size()));
    }
    out.rgb = cv::Mat(raw.height(), raw.width(), CV_8UC3);
    std::memcpy(out.rgb.data, raw.rgb().data(), expected);
    out.width = raw.width();
    out.height = raw.height();
    return out;
  }
  const std::string* bytes = image.has_jpeg() ? &image.jpeg() : image.has_png() ? &image.png() : nullptr;
  if (bytes == nullptr || bytes->empty()) return absl::InvalidArgumentError("frame has no image data");
  const char* kind = image.has_jpeg() ? "JPEG image" : "PNG image";
  absl::StatusOr<ImageHeader> header = image.has_jpeg() ? ReadJpegHeader(*bytes) : ReadPngHeader(*bytes);
  if (!header.ok())
    return absl::InvalidArgumentError(absl::StrCat("cannot decode the ", kind, ": ", header.status().message()));
  DEPTH_RETURN_IF_ERROR(CheckDimensions(*header, kind, limits));
  // Only JPEG scales while decoding; OpenCV would decode a PNG whole and then resize it.
  const int reduction = image.has_jpeg() ? JpegReduction(header->width, header->height, at_least) : 1;
  const int expected_w = (header->width + reduction - 1) / reduction,
            expected_h = (header->height + reduction - 1) / reduction;
  if (image.has_jpeg()) {
    out.rgb.create(expected_h, expected_w, CV_8UC3);
    if (DecodeJpegRgb(*bytes, reduction, &out.rgb)) {
      out.width = header->width;
      out.height = header->height;
      return out;
    }
  }
  const int flags = reduction == 8   ? cv::IMREAD_REDUCED_COLOR_8
                    : reduction == 4 ? cv::IMREAD_REDUCED_COLOR_4
                    : reduction == 2 ? cv::IMREAD_REDUCED_COLOR_2
                                     : cv::IMREAD_COLOR;
  cv::Mat bgr = DecodeBytes(*bytes, flags);
  if (bgr.empty()) return absl::InvalidArgumentError(absl::StrCat("cannot decode the ", kind));
  if (bgr.cols != expected_w || bgr.rows != expected_h) {
    return absl::InvalidArgumentError(absl::StrCat(kind, " decodes to ", bgr.cols * reduction, "x",
                                                   bgr.rows * reduction, " but its header says ", header->width, "x",
                                                   header->height));
  }
  cv::cvtColor(bgr, out.rgb, cv::COLOR_BGR2RGB);
  out.width = header->width;
  out.height = header->height;
  return out;
}

absl::StatusOr<cv::Mat> DecodeSparse(const v1::SparseDepth& sparse, int width, int height, const CodecLimits& limits) {
  if (sparse.has_kitti_png()) {
    const std::string& b = sparse.kitti_png();
    absl::StatusOr<ImageHeader> header = ReadPngHeader(b);
    if (!header.ok()) return absl::InvalidArgumentError("sparse depth is not a 16-bit KITTI PNG");
    // The map must match the image exactly, so its header alone decides before any decoding.
    if (header->width != width || header->height != height) {
      return absl::InvalidArgumentError(absl::StrCat("sparse depth map is ", header->width, "x", header->height,
                                                     ", the image is ", width, "x", height));
    }
    cv::Mat raw = DecodeBytes(b, cv::IMREAD_ANYDEPTH | cv::IMREAD_GRAYSCALE);
    if (raw.empty() || raw.type() != CV_16UC1)
      return absl::InvalidArgumentError("sparse depth is not a 16-bit KITTI PNG");
    if (raw.cols != width || raw.rows != height) {
      return absl::InvalidArgumentError(
          absl::StrCat("sparse depth map decodes to ", raw.cols, "x", raw.rows, ", the image is ", width, "x", height));
    }
    cv::Mat depth;
    raw.convertTo(depth, CV_32FC1, 1.0 / 256.0);
    return depth;
  }
  cv::Mat depth(height, width, CV_32FC1, cv::Scalar(0));
  if (!sparse.has_points()) return depth;
  if (sparse.points().points_size() > limits.max_sparse_points) {
    return absl::InvalidArgumentError(
        absl::StrCat(sparse.points().points_size(), " sparse points exceed the limit of ", limits.max_sparse_points));
  }
  for (int i = 0; i < sparse.points().points_size(); ++i) {
    const v1::SparsePoint& p = sparse.points().points(i);
    if (!std::isfinite(p.depth_m()) || p.depth_m() <= 0) {
      return absl::InvalidArgumentError(
          absl::StrCat("sparse point ", i, " has depth ", p.depth_m(), " (must be finite and > 0)"));
    }
    if (!std::isfinite(p.u()) || !std::isfinite(p.v()))
      return absl::InvalidArgumentError(absl::StrCat("sparse point ", i, " has a non-finite position"));
    // Bounds on the float position first: rounding 1e30 to an int is undefined behaviour.
    if (p.u() < -0.5f || p.v() < -0.5f || p.u() >= width - 0.5f || p.v() >= height - 0.5f) {
      return absl::InvalidArgumentError(absl::StrCat("sparse point ", i, " at (", p.u(), ", ", p.v(),
                                                     ") lies outside the ", width, "x", height, " image"));
    }
    const int u = static_cast<int>(std::lround(p.u())), v = static_cast<int>(std::lround(p.v()));
    if (u < 0 || v < 0 || u >= width || v >= height) {
      return absl::InvalidArgumentError(absl::StrCat("sparse point ", i, " at (", p.u(), ", ", p.v(),
                                                     ") lies outside the ", width, "x", height, " image"));
    }
    float& d = depth.at<float>(v, u);
    if (d == 0 || p.depth_m() < d) d = p.depth_m();
  }
  return depth;
}

absl::StatusOr<std::optional<OdometryReading>> ReadOdometry(const v1::Frame& frame) {
  if (!frame.has_odometer_m() && !frame.has_speed_mps()) return std::nullopt;
  OdometryReading r;
  r.timestamp_s = frame.timestamp_s();
  if (frame.has_odometer_m()) {
    if (!std::isfinite(frame.odometer_m()) || frame.odometer_m() < 0) {
      return absl::InvalidArgumentError(
          absl::StrCat("frame.odometer_m ", frame.odometer_m(), " must be a finite distance >= 0 metres"));
    }
    r.odometer_m = frame.odometer_m();
  }
  if (frame.has_speed_mps()) {
    if (!(frame.speed_mps() >= 0 && frame.speed_mps() <= kMaxSpeedMps)) {
      return absl::InvalidArgumentError(
          absl::StrCat("frame.speed_mps ", frame.speed_mps(), " must be in [0, ", kMaxSpeedMps, "] m/s"));
    }
    if (!std::isfinite(frame.timestamp_s())) {
      return absl::InvalidArgumentError(
          absl::StrCat("frame.timestamp_s ", frame.timestamp_s(), " must be finite with frame.speed_mps"));
    }
    r.speed_mps = frame.speed_mps();
  }
  return r;
}

int64_t MaxAnswerBytes(v1::DepthFormat format, int width, int height) {
  const int64_t pixels = static_cast<int64_t>(width) * height;
  constexpr int64_t kMessage = 4096;  // the DepthFrame's other fields, timing, framing
  switch (format) {
    case v1::DEPTH_FLOAT16:
      return 2 * pixels + kMessage;
    case v1::DEPTH_KITTI_PNG:  // 16-bit grey, no worse than zlib's stored blocks (5 bytes per 16 KB)
      return 2 * pixels + height + (2 * pixels + height) / 16384 * 5 + kMessage;
    case v1::DEPTH_PREVIEW_JPEG:  // colour JPEG: bounded by the raw pixels plus headers
      return 3 * pixels + kMessage;
    default:
      return 4 * pixels + kMessage;
  }
}

absl::Status CheckAnswerFits(v1::DepthFormat format, int width, int height, const CodecLimits& limits) {
  const int64_t bytes = MaxAnswerBytes(format, width, height);
  if (bytes <= limits.max_message_bytes) return absl::OkStatus();
  return absl::InvalidArgumentError(absl::StrCat(
      "an answer of ", width, "x", height, " in ", v1::DepthFormat_Name(format), " takes up to ", bytes,
      " bytes, above the server's message limit of ", limits.max_message_bytes,
      ": ask for a smaller options.output_width/output_height or a smaller format (DEPTH_FLOAT16, DEPTH_KITTI_PNG)"));
}

ClientCamera ClientCameraOf(const v1::CameraIntrinsics& c) {
  ClientCamera camera{c.fx_norm(), c.fy_norm(), c.cx_norm(), c.cy_norm()};
  // Coefficients beyond the fifth are refused by ValidateSessionOptions before this matters.
  for (int i = 0; i < c.distortion_size() && i < static_cast<int>(camera.distortion.size()); ++i) {
    camera.distortion[static_cast<size_t>(i)] = c.distortion(i);
  }
  camera.ignore_bottom_norm = c.ignore_bottom_norm();
  return camera;
}

absl::Status ValidateSessionOptions(const v1::SessionOptions& o, const CodecLimits& limits) {
  const int max = limits.max_image_dimension;
  if (o.output_width() < 0 || o.output_width() > max) {
    return absl::InvalidArgumentError(absl::StrCat("options.output_width ", o.output_width(), " outside 0..", max));
  }
  if (o.output_height() < 0 || o.output_height() > max) {
    return absl::InvalidArgumentError(absl::StrCat("options.output_height ", o.output_height(), " outside 0..", max));
  }
  if (!v1::DepthFormat_IsValid(o.format())) {
    return absl::InvalidArgumentError(
        absl::StrCat("options.format ", static_cast<int>(o.format()), " is not a DepthFormat"));
  }
  if (o.output_width() > 0 && o.output_height() > 0) {
    DEPTH_RETURN_IF_ERROR(CheckAnswerFits(o.format(), o.output_width(), o.output_height(), limits));
  }
  if (!v1::QueuePolicy_IsValid(o.queue_policy())) {
    return absl::InvalidArgumentError(
        absl::StrCat("options.queue_policy ", static_cast<int>(o.queue_policy()), " is not a QueuePolicy"));
  }
  if (o.has_camera_height_m() && !(o.camera_height_m() > 0 && o.camera_height_m() <= 100)) {
    return absl::InvalidArgumentError(
        absl::StrCat("options.camera_height_m ", o.camera_height_m(), " must be in (0, 100] metres"));
  }
  if (!(std::abs(o.camera_pitch_deg()) <= kMaxCameraPitchDeg)) {
    return absl::InvalidArgumentError(absl::StrCat("options.camera_pitch_deg ", o.camera_pitch_deg(), " must be in [-",
                                                   kMaxCameraPitchDeg, ", ", kMaxCameraPitchDeg, "] degrees"));
  }
  const v1::CameraIntrinsics& c = o.camera();
  if (c.distortion_size() > 5) {
    return absl::InvalidArgumentError(absl::StrCat("options.camera.distortion has ", c.distortion_size(),
                                                   " coefficients; at most 5 (k1, k2, p1, p2, k3)"));
  }
  if (absl::Status s = ValidateClientCamera(ClientCameraOf(c)); !s.ok()) {
    return absl::InvalidArgumentError(absl::StrCat("options.", s.message()));
  }
  return SessionAdaptation(o).status();
}

absl::StatusOr<std::optional<AdaptationOptions>> SessionAdaptation(const v1::SessionOptions& o) {
  const v1::AdaptationOptions& a = o.adaptation();
  if (!a.enabled()) {
    if (a.ByteSizeLong() > 0) {
      return absl::InvalidArgumentError("options.adaptation has settings but enabled is false: set enabled: true");
    }
    return std::nullopt;
  }
  AdaptationOptions out;
  if (a.every_n_frames() != 0) out.every_n_frames = a.every_n_frames();
  if (a.lag_frames() != 0) out.lag_frames = a.lag_frames();
  if (a.window_frames() != 0) out.window_frames = a.window_frames();
  if (a.learning_rate() != 0) out.learning_rate = a.learning_rate();
  if (absl::Status s = ValidateAdaptationOptions(out); !s.ok()) {
    return absl::InvalidArgumentError(absl::StrCat("options.", s.message()));
  }
  return out;
}

absl::StatusOr<std::string> EncodeDepth(const cv::Mat& depth_map, cv::Size size, v1::DepthFormat format) {
  if (format == v1::DEPTH_FORMAT_UNSPECIFIED || format == v1::DEPTH_FLOAT32) {
    // Resized straight into the answer's bytes: a float32 frame-sized map is megabytes.
    std::string bytes(static_cast<size_t>(size.area()) * sizeof(float), '\0');
    cv::Mat into(size, CV_32FC1, bytes.data());
    if (depth_map.size() == size) {
      depth_map.copyTo(into);
    } else {
      cv::resize(depth_map, into, size, 0, 0, cv::INTER_LINEAR);
    }
    return bytes;
  }
  cv::Mat depth = depth_map;
  if (depth_map.size() != size) cv::resize(depth_map, depth, size, 0, 0, cv::INTER_LINEAR);
  switch (format) {
    case v1::DEPTH_FLOAT16: {
      cv::Mat half;
      depth.convertTo(half, CV_16F);
      return std::string(reinterpret_cast<const char*>(half.data), half.total() * 2);
    }
    case v1::DEPTH_KITTI_PNG: {
      cv::Mat u16;
      cv::Mat seen = depth.clone();
      cv::patchNaNs(seen, 0);  // pixels the model did not see: 0, KITTI's "no depth"
      seen.convertTo(u16, CV_16UC1, 256.0);
      std::vector<uchar> out;
      cv::imencode(".png", u16, out);
      return std::string(out.begin(), out.end());
    }
    case v1::DEPTH_PREVIEW_JPEG: {
      ColorizeOptions o;
      o.colour_bar = false;
      std::vector<uchar> out;
      cv::Mat seen = depth.clone();
      cv::patchNaNs(seen, 0);
      cv::imencode(".jpg", ColorizeDepth(seen, o), out, {cv::IMWRITE_JPEG_QUALITY, 85});
      return std::string(out.begin(), out.end());
    }
    default:
      return absl::InvalidArgumentError(absl::StrCat("unknown depth format ", static_cast<int>(format)));
  }
}

absl::Status EncodeAnswer(const cv::Mat& depth, int width, int height, v1::DepthFormat format, v1::DepthFrame* out) {
  std::string data;
  DEPTH_RETURN_IF_ERROR(CallGuarded("encoding the depth map", [&]() -> absl::Status {
    DEPTH_ASSIGN_OR_RETURN(data, EncodeDepth(depth, cv::Size(width, height), format));
    return absl::OkStatus();
  }));
  out->set_width(width);
  out->set_height(height);
  out->set_format(format == v1::DEPTH_FORMAT_UNSPECIFIED ? v1::DEPTH_FLOAT32 : format);
  out->set_data(std::move(data));
  return absl::OkStatus();
}

}  // namespace depth
