#include "core/model/int8_conv.h"

#include <immintrin.h>
#include <omp.h>
#include <oneapi/dnnl/dnnl.hpp>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <map>
#include <memory>
#include <mutex>
#include <new>
#include <stdexcept>
#include <string>
#include <tuple>
#include <unordered_map>
#include <vector>

namespace depth {
namespace {

using dt = dnnl::memory::data_type;
using tag = dnnl::memory::format_tag;

dnnl::engine& Engine() {
  static dnnl::engine engine(dnnl::engine::kind::cpu, 0);
  return engine;
}

// The image's largest magnitude and whether any value is negative, from bf16 bits: for finite
// values the magnitude's order is the order of the bits without the sign, and a value is negative
// (not -0) when its bits exceed 0x8000. Two unsigned maxima, 32 values a step (int8 runs only where
// AVX512-VNNI, hence AVX512-BW, exists).
__attribute__((target("avx512f,avx512bw"))) std::pair<float, bool> MagnitudeAndSign(const uint16_t* x, int64_t n) {
  __m512i magnitudes = _mm512_setzero_si512(), tops = _mm512_setzero_si512();
  const __m512i no_sign = _mm512_set1_epi16(0x7FFF);
  int64_t i = 0;
  for (; i + 32 <= n; i += 32) {
    const __m512i v = _mm512_loadu_si512(x + i);
    magnitudes = _mm512_max_epu16(magnitudes, _mm512_and_si512(v, no_sign));
    tops = _mm512_max_epu16(tops, v);
  }
  alignas(64) uint16_t m[32], t[32];
  _mm512_store_si512(m, magnitudes);
  _mm512_store_si512(t, tops);
  uint16_t magnitude = 0, top = 0;
  for (int k = 0; k < 32; ++k) {
    magnitude = std::max(magnitude, m[k]);
    top = std::max(top, t[k]);
  }
  for (; i < n; ++i) {
    magnitude = std::max<uint16_t>(magnitude, x[i] & 0x7FFF);
    top = std::max(top, x[i]);
  }
  const uint32_t bits = static_cast<uint32_t>(magnitude) << 16;
  float value;
  std::memcpy(&value, &bits, sizeof(value));
  return {value, top > 0x8000};
}

// Where an image's quantised copy goes: a buffer per thread, kept between calls.
// Aligned to a page: the kernels read it in 64-byte lines, and a buffer that straddles them costs
// up to 10 % of the step.
class ThreadBuffer {
 public:
  uint8_t* Get(size_t bytes) {
    if (capacity_ < bytes) {
      capacity_ = (bytes + 4095) / 4096 * 4096;
      buffer_.reset(static_cast<uint8_t*>(std::aligned_alloc(4096, capacity_)));
      if (!buffer_) throw std::bad_alloc();
    }
    return buffer_.get();
  }

 private:
  struct Free {
    void operator()(uint8_t* p) const { std::free(p); }
  };
  std::unique_ptr<uint8_t, Free> buffer_;
  size_t capacity_ = 0;
};

uint8_t* Scratch(size_t bytes) {
  thread_local ThreadBuffer buffer;
  return buffer.Get(bytes);
}

// The kernels' own working memory, per calling thread: oneDNN's library-managed scratchpad is one per
// primitive, and two threads running one primitive at once (a batch's images on their own threads,
// or two inference workers) would share it.
uint8_t* KernelScratchpad(size_t bytes) {
  thread_local ThreadBuffer buffer;
  return buffer.Get(std::max<size_t>(bytes, 1));
}

}  // namespace

int Int8ThreadsOfThisThread() { return omp_in_parallel() ? 1 : omp_get_max_threads(); }

bool CpuHasAvx512Vnni() {
  static const bool has = __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
                          __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512vnni");
  return has;
}

struct Int8Conv::Impl {
  bool relu = false;
  std::vector<int8_t> weight;  // [out, in, kh, kw], quantised
  std::vector<float> weight_scale, bias;

  // Primitives for one input size, input sign and thread count, built on first use. oneDNN fixes a
  // primitive's thread count when it is built (the calling thread's OpenMP count then): one built on
  // a serial thread (a model loading) would run serially on the batcher's threads. oneDNN 2.6 takes an int8
  // convolution's output scales when it is built, so they are the weights' (per output channel);
  // the image's own scale comes in at run time as a binary multiplication, and the bias (which
  // oneDNN adds to the int32 sum) divided by both.
  struct Plan {
    dnnl::reorder quantize;
    dnnl::convolution_forward conv;
    dnnl::memory::desc src_bf16, src_q, dst;
    dnnl::memory::desc quantize_scratchpad, conv_scratchpad;  // user-managed: one per calling thread
    dnnl::memory weights;  // in the convolution's own layout (with its s8 compensation)
  };
  mutable std::mutex mutex;
  mutable std::map<std::tuple<int64_t, int64_t, bool, int>, std::shared_ptr<const Plan>> plans;

  // Both signs' plans for a new size at once: building one (a JIT kernel, the weights reordered)
  // takes milliseconds, which a frame whose input first turns negative must not wait for.
  std::shared_ptr<const Plan> PlanFor(const Geometry& g, int64_t h, int64_t w, int64_t oh, int64_t ow,
                                      bool negative) const {
    const int threads = Int8ThreadsOfThisThread();
    std::lock_guard<std::mutex> lock(mutex);
    const auto key = std::make_tuple(h, w, negative, threads);
    if (auto found = plans.find(key); found != plans.end()) return found->second;
    Build(g, h, w, oh, ow, !negative, threads);
    return Build(g, h, w, oh, ow, negative, threads);
  }

  // Under `mutex`.
  std::shared_ptr<const Plan> Build(const Geometry& g, int64_t h, int64_t w, int64_t oh, int64_t ow, bool negative,
                                    int threads) const {
    auto& slot = plans[std::make_tuple(h, w, negative, threads)];
    if (slot) return slot;
    auto plan = std::make_shared<Plan>();
    const dt q = negative ? dt::s8 : dt::u8;
    plan->src_bf16 = dnnl::memory::desc({1, g.in_channels, h, w}, dt::bf16, tag::nhwc);
    plan->src_q = dnnl::memory::desc({1, g.in_channels, h, w}, q, tag::nhwc);
    plan->dst = dnnl::memory::desc({1, g.out_channels, oh, ow}, dt::bf16, tag::nhwc);
    dnnl::primitive_attr quantize_attr;
    quantize_attr.set_output_scales(0, {DNNL_RUNTIME_F32_VAL});
    quantize_attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
    const dnnl::reorder::primitive_desc quantize_pd(Engine(), plan->src_bf16, Engine(), plan->src_q, quantize_attr);
    plan->quantize = dnnl::reorder(quantize_pd);
    plan->quantize_scratchpad = quantize_pd.scratchpad_desc();
    const dnnl::memory::desc any_weights({g.out_channels, g.in_channels, g.kernel_h, g.kernel_w}, dt::s8, tag::any);
    const dnnl::memory::desc bias_md({g.out_channels}, dt::f32, tag::a);
    const dnnl::convolution_forward::desc desc(dnnl::prop_kind::forward_inference, dnnl::algorithm::convolution_direct,
                                               plan->src_q, any_weights, bias_md, plan->dst, {g.stride_h, g.stride_w},
                                               {g.dilation_h - 1, g.dilation_w - 1}, {g.pad_h, g.pad_w},
                                               {g.pad_h, g.pad_w});
    dnnl::primitive_attr attr;
    attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
    attr.set_output_scales(1 << 1, weight_scale);
    dnnl::post_ops ops;
    ops.append_binary(dnnl::algorithm::binary_mul, dnnl::memory::desc({1, 1, 1, 1}, dt::f32, tag::nchw));
    if (relu) ops.append_eltwise(1.0f, dnnl::algorithm::eltwise_relu, 0.0f, 0.0f);
    attr.set_post_ops(ops);
    dnnl::convolution_forward::primitive_desc pd;
    try {
      pd = dnnl::convolution_forward::primitive_desc(desc, attr, Engine());
    } catch (const dnnl::error&) {
      return nullptr;  // kept null: this shape is computed elsewhere from now on
    }
    plan->conv = dnnl::convolution_forward(pd);
    plan->conv_scratchpad = pd.scratchpad_desc();
    // The plain weights into the kernel's layout (which adds the compensation s8 inputs need), once
    // per layout.
    for (const auto& [key, other] : plans) {
      if (other && other->weights.get_desc() == pd.weights_desc()) plan->weights = other->weights;
    }
    if (!plan->weights) {
      const dnnl::memory::desc plain({g.out_channels, g.in_channels, g.kernel_h, g.kernel_w}, dt::s8, tag::oihw);
      dnnl::memory user(plain, Engine(), const_cast<int8_t*>(weight.data()));
      plan->weights = dnnl::memory(pd.weights_desc(), Engine());
      dnnl::stream stream(Engine());
      dnnl::reorder(user, plan->weights).execute(stream, user, plan->weights);
      stream.wait();
    }
    slot = std::move(plan);
    return slot;
  }
};

Int8Conv::Int8Conv(const Geometry& geometry, const float* weight, const float* bias, bool relu)
    : geometry_(geometry), impl_(std::make_unique<Impl>()) {
  const int64_t out = geometry.out_channels;
  const int64_t per = geometry.in_channels * geometry.kernel_h * geometry.kernel_w;
  impl_->relu = relu;
  impl_->weight.resize(static_cast<size_t>(out * per));
  impl_->weight_scale.resize(static_cast<size_t>(out));
  impl_->bias.assign(static_cast<size_t>(out), 0.0f);
  for (int64_t o = 0; o < out; ++o) {
    const float* w = weight + o * per;
    float largest = 0;
    for (int64_t i = 0; i < per; ++i) largest = std::max(largest, std::abs(w[i]));
    const float scale = largest > 0 ? largest / 127.0f : 1.0f;
    impl_->weight_scale[o] = scale;
    for (int64_t i = 0; i < per; ++i) {
      impl_->weight[o * per + i] = static_cast<int8_t>(std::clamp(std::nearbyint(w[i] / scale), -127.0f, 127.0f));
    }
    if (bias != nullptr) impl_->bias[o] = bias[o];
  }
}

Int8Conv::~Int8Conv() = default;

std::vector<int> Int8Conv::built_thread_counts() const {
  std::lock_guard<std::mutex> lock(impl_->mutex);
  std::vector<int> counts;
  for (const auto& [key, plan] : impl_->plans) counts.push_back(std::get<3>(key));
  std::sort(counts.begin(), counts.end());
  counts.erase(std::unique(counts.begin(), counts.end()), counts.end());
  return counts;
}

std::pair<int64_t, int64_t> Int8Conv::OutputSize(int64_t height, int64_t width) const {
  const Geometry& g = geometry_;
  const int64_t oh = (height + 2 * g.pad_h - g.dilation_h * (g.kernel_h - 1) - 1) / g.stride_h + 1;
  const int64_t ow = (width + 2 * g.pad_w - g.dilation_w * (g.kernel_w - 1) - 1) / g.stride_w + 1;
  return {oh, ow};
}

bool Int8Conv::Run(const uint16_t* x, int64_t height, int64_t width, uint16_t* out) const {
  const Geometry& g = geometry_;
  const auto [oh, ow] = OutputSize(height, width);
  if (oh < 1 || ow < 1) throw std::invalid_argument("Int8Conv: input smaller than the kernel");
  const auto [largest, negative] = MagnitudeAndSign(x, height * width * g.in_channels);
  // The image's scale: its largest magnitude maps to the type's largest value.
  const float levels = negative ? 127.0f : 255.0f;
  float input_scale = largest > 0 && std::isfinite(largest) ? largest / levels : 1.0f;
  const std::shared_ptr<const Impl::Plan> plan = impl_->PlanFor(g, height, width, oh, ow, negative);
  if (!plan) return false;

  dnnl::stream stream(Engine());
  dnnl::memory src(plan->src_bf16, Engine(), const_cast<uint16_t*>(x));
  dnnl::memory quantised(plan->src_q, Engine(), Scratch(plan->src_q.get_size()));
  float inverse = 1.0f / input_scale;
  dnnl::memory inverse_scale({{1}, dt::f32, tag::x}, Engine(), &inverse);
  const size_t scratchpad_bytes = std::max(plan->quantize_scratchpad.get_size(), plan->conv_scratchpad.get_size());
  uint8_t* const scratchpad = KernelScratchpad(scratchpad_bytes);
  plan->quantize.execute(stream,
                         {{DNNL_ARG_FROM, src},
                          {DNNL_ARG_TO, quantised},
                          {DNNL_ARG_ATTR_OUTPUT_SCALES, inverse_scale},
                          {DNNL_ARG_SCRATCHPAD, dnnl::memory(plan->quantize_scratchpad, Engine(), scratchpad)}});
  thread_local std::vector<float> bias;
  bias.resize(static_cast<size_t>(g.out_channels));
  for (int64_t o = 0; o < g.out_channels; ++o) bias[o] = impl_->bias[o] / (input_scale * impl_->weight_scale[o]);
  dnnl::memory bias_memory({{g.out_channels}, dt::f32, tag::a}, Engine(), bias.data());
  dnnl::memory image_scale({{1, 1, 1, 1}, dt::f32, tag::nchw}, Engine(), &input_scale);
  dnnl::memory dst(plan->dst, Engine(), out);
  plan->conv.execute(stream, {{DNNL_ARG_SRC, quantised},
                              {DNNL_ARG_WEIGHTS, plan->weights},
                              {DNNL_ARG_BIAS, bias_memory},
                              {DNNL_ARG_DST, dst},
                              {DNNL_ARG_SCRATCHPAD, dnnl::memory(plan->conv_scratchpad, Engine(), scratchpad)},
                              {DNNL_ARG_ATTR_MULTIPLE_POST_OP(0) | DNNL_ARG_SRC_1, image_scale}});
  stream.wait();
  return true;
}

}  // namespace depth
