// A convolution in int8 on oneDNN's VNNI kernels (libdnnl, the oneDNN LibTorch itself runs on):
// weights quantised once per output channel (symmetric, s8), each image's input quantised when it
// arrives (one scale per image from its largest magnitude: u8 where the image has no negative value,
// else s8), int32 accumulation, then the scales, the float32 bias and an optional ReLU, written as
// bf16. Per-image scales keep an answer independent of its batch company; integer sums and
// per-element scaling keep it independent of the thread count. Torch-free: bf16 travels as its bits.
#pragma once

#include <cstdint>
#include <memory>
#include <utility>
#include <vector>

namespace depth {

class Int8Conv {
 public:
  struct Geometry {
    int64_t out_channels = 0, in_channels = 0, kernel_h = 0, kernel_w = 0;
    int64_t stride_h = 1, stride_w = 1, pad_h = 0, pad_w = 0, dilation_h = 1, dilation_w = 1;
  };
  // weight: float32 [out, in, kh, kw] row-major; bias: float32 [out], or null.
  Int8Conv(const Geometry& geometry, const float* weight, const float* bias, bool relu);
  ~Int8Conv();
  Int8Conv(const Int8Conv&) = delete;
  Int8Conv& operator=(const Int8Conv&) = delete;

  std::pair<int64_t, int64_t> OutputSize(int64_t height, int64_t width) const;
  // One image: x bf16 bits, NHWC [height, width, in]; out bf16 bits, NHWC [out_h, out_w, out].
  // False (nothing written) where oneDNN has no int8 kernel for this shape: the caller computes it
  // another way.
  bool Run(const uint16_t* x, int64_t height, int64_t width, uint16_t* out) const;
  const Geometry& geometry() const { return geometry_; }
  // The thread counts kernels were built for so far (oneDNN fixes a kernel's count when it is built:
  // each caller's count gets its own), ascending.
  std::vector<int> built_thread_counts() const;

 private:
  struct Impl;
  Geometry geometry_;
  std::unique_ptr<Impl> impl_;
};

// The thread count an int8 kernel called from this thread runs on: the thread's OpenMP count, 1
// inside a parallel region (oneDNN runs nested calls serially).
int Int8ThreadsOfThisThread();

// Whether this CPU runs oneDNN's int8 convolutions on VNNI (AVX512-VNNI).
bool CpuHasAvx512Vnni();

}  // namespace depth
