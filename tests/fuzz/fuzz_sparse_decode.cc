// libFuzzer target: the sparse-depth decoder on arbitrary bytes. Byte 0 picks a KITTI
// uint16 PNG or a list of points; bytes 1 and 3 give the frame size (1-256 each way); the rest is the
// PNG, or (u, v, depth) float triples taken bit for bit (NaN, inf, huge values included).
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <string>

#include "core/serving/frame_codec.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 5) return 0;
  const int width = 1 + data[1], height = 1 + data[3];  // bytes 2 and 4 reserved
  const uint8_t* rest = data + 5;
  const size_t n = size - 5;
  depth::CodecLimits limits;
  limits.max_image_dimension = 512;
  limits.max_sparse_points = 4096;
  depth::v1::SparseDepth sparse;
  if (data[0] % 2 == 0) {
    sparse.set_kitti_png(std::string(reinterpret_cast<const char*>(rest), n));
  } else {
    auto* points = sparse.mutable_points();
    for (size_t i = 0; i + 12 <= n; i += 12) {
      float f[3];
      std::memcpy(f, rest + i, sizeof(f));
      auto* p = points->add_points();
      p->set_u(f[0]);
      p->set_v(f[1]);
      p->set_depth_m(f[2]);
    }
  }
  (void)depth::DecodeSparse(sparse, width, height, limits);
  return 0;
}
