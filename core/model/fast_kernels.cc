#include "core/model/fast_kernels.h"

#include <ATen/Parallel.h>
#include <cpuid.h>
#include <immintrin.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <limits>

namespace depth {
namespace {

bool CpuHasAvx512BwVl() {
  static const bool has =
      __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512vl");
  return has;
}

// The lanes of a 16-wide step that lie before `left` (all of them from 16 on).
inline __mmask16 FirstLanes(int64_t left) {
  return left >= 16 ? __mmask16{0xFFFF} : static_cast<__mmask16>((1u << left) - 1);
}

// exp(x) = 2^n (1 + q(r)), with r = x - n ln2 in [-ln2/2, ln2/2] and q(r) = exp(r) - 1 as a degree-6
// polynomial: relative error about 1e-7. x must lie in [-87, 88].
__attribute__((target("avx512f,avx512bw,avx512vl"))) inline void ExpParts(__m512 x, __m512* two_n, __m512* q) {
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693145752f), x);  // ln2, high part
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.42860677e-6f), r);       // ln2, low part
  __m512 p = _mm512_set1_ps(1.0f / 720);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 120));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 24));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f / 6));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.5f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.0f));
  *q = _mm512_mul_ps(p, r);
  *two_n = _mm512_scalef_ps(_mm512_set1_ps(1.0f), n);
}

// elu(x) on 16 floats. For x <= 0, exp(x) - 1 = 2^n q(r) + (2^n - 1): relative error about 1e-7
// also near x = 0 (no cancellation: for n = 0 the answer is q itself), far below bf16's 2^-9.
__attribute__((target("avx512f,avx512bw,avx512vl"))) inline __m512 Elu16(__m512 x) {
  __m512 two_n, q;
  ExpParts(_mm512_max_ps(x, _mm512_set1_ps(-87.0f)), &two_n, &q);
  const __m512 em1 = _mm512_fmadd_ps(two_n, q, _mm512_sub_ps(two_n, _mm512_set1_ps(1.0f)));
  // x > 0 (and NaN, which compares false) keeps x.
  const __mmask16 negative = _mm512_cmp_ps_mask(x, _mm512_setzero_ps(), _CMP_LE_OQ);
  return _mm512_mask_blend_ps(negative, x, em1);
}

// 1 / (1 + exp(-x)); saturates to 0 and 1 (within 1e-38) outside [-87, 87].
__attribute__((target("avx512f,avx512bw,avx512vl"))) inline __m512 Sigmoid16(__m512 x) {
  __m512 two_n, q;
  const __m512 minus_x = _mm512_min_ps(_mm512_max_ps(_mm512_sub_ps(_mm512_setzero_ps(), x), _mm512_set1_ps(-87.0f)),
                                       _mm512_set1_ps(87.0f));
  ExpParts(minus_x, &two_n, &q);
  const __m512 one = _mm512_set1_ps(1.0f);
  return _mm512_div_ps(one, _mm512_add_ps(one, _mm512_fmadd_ps(two_n, q, two_n)));
}

__attribute__((target("avx512f,avx512bw,avx512vl"))) inline __m512 LoadBf16(const uint16_t* p, __mmask16 m) {
  const __m256i h = _mm256_maskz_loadu_epi16(m, p);
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(h), 16));
}

// float -> bf16, round to nearest even (as c10::BFloat16's conversion); NaN stays NaN.
__attribute__((target("avx512f,avx512bw,avx512vl"))) inline void StoreBf16(uint16_t* p, __m512 v, __mmask16 m) {
  const __m512i bits = _mm512_castps_si512(v);
  const __m512i lsb = _mm512_and_si512(_mm512_srli_epi32(bits, 16), _mm512_set1_epi32(1));
  __m512i rounded = _mm512_add_epi32(bits, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7FFF)));
  const __mmask16 nan = _mm512_cmp_ps_mask(v, v, _CMP_UNORD_Q);
  rounded = _mm512_mask_mov_epi32(rounded, nan, _mm512_set1_epi32(0x7FC00000));
  _mm256_mask_storeu_epi16(p, m, _mm512_cvtepi32_epi16(_mm512_srli_epi32(rounded, 16)));
}

// float -> bf16 by the CPU's own conversion (round to nearest even; denormals flush to zero): a
// third of StoreBf16's instructions.
__attribute__((target("avx512f,avx512bw,avx512vl,avx512bf16"))) inline void StoreBf16Native(uint16_t* p, __m512 v,
                                                                                            __mmask16 m) {
  const __m256bh bf = _mm512_cvtneps_pbh(v);
  _mm256_mask_storeu_epi16(p, m, reinterpret_cast<const __m256i&>(bf));
}

__attribute__((target("avx512f,avx512bw,avx512vl"))) void EluRow(uint16_t* out, const uint16_t* in, int64_t n) {
  int64_t i = 0;
  for (; i + 16 <= n; i += 16) StoreBf16(out + i, Elu16(LoadBf16(in + i, 0xFFFF)), 0xFFFF);
  if (i < n) {
    const __mmask16 m = FirstLanes(n - i);
    StoreBf16(out + i, Elu16(LoadBf16(in + i, m)), m);
  }
}

// EluRow with the CPU's conversion (the target attribute must be the caller's for it to inline).
__attribute__((target("avx512f,avx512bw,avx512vl,avx512bf16"))) void EluRowNative(uint16_t* out, const uint16_t* in,
                                                                                  int64_t n) {
  int64_t i = 0;
  for (; i + 16 <= n; i += 16) StoreBf16Native(out + i, Elu16(LoadBf16(in + i, 0xFFFF)), 0xFFFF);
  if (i < n) {
    const __mmask16 m = FirstLanes(n - i);
    StoreBf16Native(out + i, Elu16(LoadBf16(in + i, m)), m);
  }
}

// The head's dot products, for 16 output pixels of one row. Each dpbf16 multiplies two adjacent
// pixels' 16 channels (32 bf16, one load) by the tap's weights and adds channel pairs into 8 float
// lanes per pixel; acc[k] holds pixels 2k and 2k + 1. Three rounds of "add the even lanes of (u, v)
// to their odd lanes" then leave the 16 pixels' sums in order.
__attribute__((target("avx512f,avx512bw,avx512bf16"))) inline __m512 PairSum(__m512 u, __m512 v) {
  const __m512i even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
  const __m512i odd = _mm512_add_epi32(even, _mm512_set1_epi32(1));
  return _mm512_add_ps(_mm512_permutex2var_ps(u, even, v), _mm512_permutex2var_ps(u, odd, v));
}

__attribute__((target("avx512f,avx512bw,avx512bf16"))) void HeadRow(float* out, const uint16_t* const rows[3],
                                                                    const HeadWeights& weights, int64_t width) {
  constexpr int64_t kChannels = 16;
  __m512i taps[9];
  for (int t = 0; t < 9; ++t) taps[t] = _mm512_loadu_si512(weights.taps.data() + t * 32);
  const float* taps_float = weights.taps_float.data();
  int64_t x = 0;
  for (; x + 16 <= width; x += 16) {
    __m512 acc[8];
    for (int k = 0; k < 8; ++k) {
      acc[k] = _mm512_setzero_ps();
      for (int dy = 0; dy < 3; ++dy) {
        const uint16_t* p = rows[dy] + (x + 2 * k) * kChannels;
        for (int dx = 0; dx < 3; ++dx) {
          const __m512i a = _mm512_loadu_si512(p + dx * kChannels);
          acc[k] =
              _mm512_dpbf16_ps(acc[k], reinterpret_cast<__m512bh>(a), reinterpret_cast<__m512bh>(taps[dy * 3 + dx]));
        }
      }
    }
    const __m512 sums = PairSum(PairSum(PairSum(acc[0], acc[1]), PairSum(acc[2], acc[3])),
                                PairSum(PairSum(acc[4], acc[5]), PairSum(acc[6], acc[7])));
    _mm512_storeu_ps(out + x, _mm512_add_ps(sums, _mm512_set1_ps(weights.bias)));
  }
  for (; x < width; ++x) {  // the row's last pixels when the width is no multiple of 16
    float sum = weights.bias;
    for (int dy = 0; dy < 3; ++dy)
      for (int dx = 0; dx < 3; ++dx)
        for (int64_t c = 0; c < kChannels; ++c) {
          const uint32_t bits = static_cast<uint32_t>(rows[dy][(x + dx) * kChannels + c]) << 16;
          float v;
          std::memcpy(&v, &bits, sizeof v);
          sum += v * taps_float[(dy * 3 + dx) * kChannels + c];
        }
    out[x] = sum;
  }
}

// bf16 as a 16-bit integer whose signed order is the number's order (sign-magnitude to two's
// complement); the map is its own inverse.
__attribute__((target("avx512f,avx512bw"))) inline __m512i OrderedBf16(__m512i v) {
  return _mm512_xor_si512(v, _mm512_and_si512(_mm512_srai_epi16(v, 15), _mm512_set1_epi16(0x7FFF)));
}

__attribute__((target("avx512f,avx512bw"))) void MaxPoolRow(uint16_t* out, const uint16_t* const rows[3], int row_count,
                                                            int64_t in_width, int64_t out_width, int64_t channels) {
  for (int64_t ox = 0; ox < out_width; ++ox) {
    const int64_t x0 = std::max<int64_t>(0, 2 * ox - 1), x1 = std::min<int64_t>(in_width - 1, 2 * ox + 1);
    for (int64_t c = 0; c < channels; c += 32) {
      const __mmask32 m =
          channels - c >= 32 ? ~__mmask32{0} : static_cast<__mmask32>((uint64_t{1} << (channels - c)) - 1);
      __m512i best = _mm512_set1_epi16(std::numeric_limits<int16_t>::min());
      for (int r = 0; r < row_count; ++r)
        for (int64_t x = x0; x <= x1; ++x)
          best = _mm512_max_epi16(best, OrderedBf16(_mm512_maskz_loadu_epi16(m, rows[r] + x * channels + c)));
      _mm512_mask_storeu_epi16(out + ox * channels + c, m, OrderedBf16(best));
    }
  }
}

__attribute__((target("avx512f,avx512bw,avx512vl"))) inline __m512 Activate16(__m512 x, LstmActivationKind kind) {
  switch (kind) {
    case LstmActivationKind::kElu:
      return Elu16(x);
    case LstmActivationKind::kRelu:
      return _mm512_max_ps(x, _mm512_setzero_ps());
    default:
      return x;
  }
}

// One pixel's cell: c' = sigmoid(f) c + sigmoid(i) act(g), h' = sigmoid(o) act(c').
__attribute__((target("avx512f,avx512bw,avx512vl"))) void LstmPixel(float* h, float* c, const uint16_t* gates,
                                                                    const float* c_prev, int64_t hidden,
                                                                    LstmActivationKind kind) {
  for (int64_t k = 0; k < hidden; k += 16) {
    const __mmask16 m = FirstLanes(hidden - k);
    const __m512 i = Sigmoid16(LoadBf16(gates + k, m));
    const __m512 f = Sigmoid16(LoadBf16(gates + hidden + k, m));
    const __m512 o = Sigmoid16(LoadBf16(gates + 2 * hidden + k, m));
    const __m512 g = Activate16(LoadBf16(gates + 3 * hidden + k, m), kind);
    const __m512 c_new = _mm512_fmadd_ps(f, _mm512_maskz_loadu_ps(m, c_prev + k), _mm512_mul_ps(i, g));
    _mm512_mask_storeu_ps(c + k, m, c_new);
    _mm512_mask_storeu_ps(h + k, m, _mm512_mul_ps(o, Activate16(c_new, kind)));
  }
}

__attribute__((target("avx512f,avx512bw,avx512vl,avx512bf16"))) void AddReluRun(uint16_t* out, const uint16_t* residual,
                                                                                int64_t n) {
  for (int64_t i = 0; i < n; i += 16) {
    const __mmask16 m = FirstLanes(n - i);
    const __m512 sum = _mm512_add_ps(LoadBf16(out + i, m), LoadBf16(residual + i, m));
    StoreBf16Native(out + i, _mm512_max_ps(sum, _mm512_setzero_ps()), m);
  }
}

bool DenseChannelsLastBf16(const torch::Tensor& x) {
  return x.dim() == 4 && x.scalar_type() == torch::kBFloat16 && !x.requires_grad() &&
         x.is_contiguous(torch::MemoryFormat::ChannelsLast);
}

}  // namespace

bool CpuHasAvx512Bf16() {
  static const bool has = [] {
    unsigned eax = 0, ebx = 0, ecx = 0, edx = 0;
    return __get_cpuid_count(7, 1, &eax, &ebx, &ecx, &edx) && ((eax >> 5) & 1u) && CpuHasAvx512BwVl();
  }();
  return has;
}

std::optional<HeadWeights> HeadWeights::Pack(const torch::Tensor& weight, const torch::Tensor& bias) {
  if (weight.dim() != 4 || weight.size(0) != 1 || weight.size(1) != 16 || weight.size(2) != 3 || weight.size(3) != 3) {
    return std::nullopt;
  }
  torch::NoGradGuard no_grad;
  // [1, 16, 3, 3] -> [3, 3, 16]: a tap's 16 channels side by side, as a channels_last pixel holds them.
  const torch::Tensor rounded = weight.to(torch::kBFloat16).permute({0, 2, 3, 1}).contiguous();
  const torch::Tensor as_float = rounded.to(torch::kFloat32).contiguous();
  const auto* bits = reinterpret_cast<const uint16_t*>(rounded.data_ptr<at::BFloat16>());
  HeadWeights w;
  for (int t = 0; t < 9; ++t)
    for (int c = 0; c < 32; ++c) w.taps[t * 32 + c] = bits[t * 16 + c % 16];
  std::memcpy(w.taps_float.data(), as_float.data_ptr<float>(), sizeof(float) * w.taps_float.size());
  w.bias = bias.defined() ? bias.to(torch::kFloat32).item<float>() : 0.0f;
  return w;
}

bool SingleChannelConv3x3Applies(const torch::Tensor& padded) {
  return CpuHasAvx512Bf16() && DenseChannelsLastBf16(padded) && padded.size(1) == 16 && padded.size(2) >= 3 &&
         padded.size(3) >= 3;
}

torch::Tensor SingleChannelConv3x3(const torch::Tensor& padded, const HeadWeights& weights) {
  TORCH_CHECK(SingleChannelConv3x3Applies(padded), "SingleChannelConv3x3 does not take ", padded.sizes(), " ",
              padded.scalar_type());
  const int64_t batch = padded.size(0), h = padded.size(2) - 2, w = padded.size(3) - 2, cols = padded.size(3);
  torch::Tensor out = torch::empty({batch, 1, h, w}, padded.options().dtype(torch::kFloat32));
  const auto* in = reinterpret_cast<const uint16_t*>(padded.data_ptr<at::BFloat16>());
  float* dst = out.data_ptr<float>();
  at::parallel_for(0, batch * h, 8, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t n = r / h, y = r % h;
      const uint16_t* image = in + n * (h + 2) * cols * 16;
      const uint16_t* rows[3] = {image + y * cols * 16, image + (y + 1) * cols * 16, image + (y + 2) * cols * 16};
      HeadRow(dst + r * w, rows, weights, w);
    }
  });
  return out;
}

bool MaxPool3x3Stride2Applies(const torch::Tensor& x) {
  return CpuHasAvx512BwVl() && DenseChannelsLastBf16(x) && x.size(2) >= 1 && x.size(3) >= 1;
}

torch::Tensor MaxPool3x3Stride2(const torch::Tensor& x) {
  TORCH_CHECK(MaxPool3x3Stride2Applies(x), "MaxPool3x3Stride2 does not take ", x.sizes(), " ", x.scalar_type());
  const int64_t batch = x.size(0), c = x.size(1), h = x.size(2), w = x.size(3);
  const int64_t oh = (h - 1) / 2 + 1, ow = (w - 1) / 2 + 1;  // floor((h + 2 - 3) / 2) + 1
  torch::Tensor out = torch::empty({batch, c, oh, ow}, x.options().memory_format(torch::MemoryFormat::ChannelsLast));
  const auto* in = reinterpret_cast<const uint16_t*>(x.data_ptr<at::BFloat16>());
  auto* dst = reinterpret_cast<uint16_t*>(out.data_ptr<at::BFloat16>());
  at::parallel_for(0, batch * oh, 4, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t n = r / oh, oy = r % oh;
      const uint16_t* rows[3];
      int count = 0;
      for (int64_t y = std::max<int64_t>(0, 2 * oy - 1); y <= std::min<int64_t>(h - 1, 2 * oy + 1); ++y)
        rows[count++] = in + ((n * h + y) * w) * c;
      MaxPoolRow(dst + r * ow * c, rows, count, w, ow, c);
    }
  });
  return out;
}

void AddReluInPlace(torch::Tensor& out, const torch::Tensor& residual) {
  if (!(CpuHasAvx512Bf16() && DenseChannelsLastBf16(out) && DenseChannelsLastBf16(residual) &&
        out.sizes() == residual.sizes())) {
    out.add_(residual).relu_();
    return;
  }
  auto* o = reinterpret_cast<uint16_t*>(out.data_ptr<at::BFloat16>());
  const auto* r = reinterpret_cast<const uint16_t*>(residual.data_ptr<at::BFloat16>());
  at::parallel_for(0, out.numel(), 16384,
                   [&](int64_t begin, int64_t end) { AddReluRun(o + begin, r + begin, end - begin); });
}

bool FusedLstmCellApplies(const torch::Tensor& gates, const torch::Tensor& cell) {
  return CpuHasAvx512BwVl() && DenseChannelsLastBf16(gates) && cell.dim() == 4 &&
         cell.scalar_type() == torch::kFloat32 && !(torch::GradMode::is_enabled() && cell.requires_grad()) &&
         cell.size(0) == gates.size(0) && 4 * cell.size(1) == gates.size(1) && cell.size(2) == gates.size(2) &&
         cell.size(3) == gates.size(3);
}

LstmCellResult FusedLstmCell(const torch::Tensor& gates, const torch::Tensor& cell, LstmActivationKind activation) {
  TORCH_CHECK(FusedLstmCellApplies(gates, cell), "FusedLstmCell does not take gates ", gates.sizes(), " ",
              gates.scalar_type(), " with cell ", cell.sizes(), " ", cell.scalar_type());
  const auto cl = torch::MemoryFormat::ChannelsLast;
  const torch::Tensor c_prev = cell.contiguous(cl);
  LstmCellResult out{torch::empty_like(c_prev, c_prev.options(), cl), torch::empty_like(c_prev, c_prev.options(), cl)};
  const int64_t hidden = cell.size(1), pixels = cell.size(0) * cell.size(2) * cell.size(3);
  const auto* g = reinterpret_cast<const uint16_t*>(gates.data_ptr<at::BFloat16>());
  const float* cp = c_prev.data_ptr<float>();
  float* h = out.h.data_ptr<float>();
  float* c = out.c.data_ptr<float>();
  at::parallel_for(0, pixels, std::max<int64_t>(1, 4096 / hidden), [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p)
      LstmPixel(h + p * hidden, c + p * hidden, g + p * 4 * hidden, cp + p * hidden, hidden, activation);
  });
  return out;
}

bool FastEluApplies(const torch::Tensor& out, const torch::Tensor& x) {
  return CpuHasAvx512BwVl() && x.dim() == 4 && x.scalar_type() == torch::kBFloat16 &&
         out.scalar_type() == torch::kBFloat16 && out.sizes() == x.sizes() && x.stride(1) == 1 && out.stride(1) == 1 &&
         !x.requires_grad();
}

void EluOut(torch::Tensor& out, const torch::Tensor& x) {
  if (!FastEluApplies(out, x)) {
    at::elu_out(out, x);
    return;
  }
  const int64_t b = x.size(0), c = x.size(1), h = x.size(2), w = x.size(3);
  const auto* in = reinterpret_cast<const uint16_t*>(x.data_ptr<at::BFloat16>());
  auto* dst = reinterpret_cast<uint16_t*>(out.data_ptr<at::BFloat16>());
  const auto xs = x.strides(), os = out.strides();
  // A row's pixels are one contiguous run of w * c values in both tensors when their pixel stride is
  // c (channels_last, also the interior of a padded tensor); else each pixel's c channels are.
  const bool rows_contiguous = xs[3] == c && os[3] == c;
  const auto row = CpuHasAvx512Bf16() ? EluRowNative : EluRow;
  at::parallel_for(0, b * h, std::max<int64_t>(1, 16384 / (w * c)), [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const uint16_t* src_row = in + (r / h) * xs[0] + (r % h) * xs[2];
      uint16_t* dst_row = dst + (r / h) * os[0] + (r % h) * os[2];
      if (rows_contiguous) {
        row(dst_row, src_row, w * c);
      } else {
        for (int64_t wi = 0; wi < w; ++wi) row(dst_row + wi * os[3], src_row + wi * xs[3], c);
      }
    }
  });
}

}  // namespace depth
