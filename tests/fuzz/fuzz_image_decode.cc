// libFuzzer target: the frame image decoder on arbitrary bytes. The first byte picks the
// container (PNG, JPEG, raw RGB8 with a 4-byte size header); the rest is the payload. Must never
// crash, hang or allocate beyond the limits; errors are statuses.
#include <cstddef>
#include <cstdint>
#include <string>

#include "core/serving/frame_codec.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return 0;
  const std::string payload(reinterpret_cast<const char*>(data) + 1, size - 1);
  depth::CodecLimits limits;
  limits.max_image_dimension = 512;  // keeps each run fast; the checks are the same at any limit
  depth::v1::Image image;
  switch (data[0] % 3) {
    case 0:
      (void)depth::ReadPngHeader(payload);
      image.set_png(payload);
      break;
    case 1:
      (void)depth::ReadJpegHeader(payload);
      image.set_jpeg(payload);
      break;
    default: {
      if (payload.size() < 4) return 0;
      auto* raw = image.mutable_raw();
      raw->set_width(static_cast<uint8_t>(payload[0]) | (static_cast<uint8_t>(payload[1]) << 8));
      raw->set_height(static_cast<uint8_t>(payload[2]) | (static_cast<uint8_t>(payload[3]) << 8));
      raw->set_rgb(payload.substr(4));
    }
  }
  (void)depth::DecodeImage(image, limits);
  (void)depth::DecodeImage(image, limits, cv::Size(1, 1));  // a JPEG decodes at 1/8 of its size
  return 0;
}
