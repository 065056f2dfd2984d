#include "core/model/fast_elu.h"

#include <ATen/Parallel.h>
#include <immintrin.h>

#include <algorithm>
#include <cstdint>

namespace depth {
namespace {

bool CpuHasAvx512BwVl() {
  static const bool has =
      __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512vl");
  return has;
}

// elu(x) on 16 floats. For x <= 0, exp(x) - 1 = 2^n (1 + q(r)) - 1 = 2^n q(r) + (2^n - 1), with
// r = x - n ln2 in [-ln2/2, ln2/2] and q(r) = exp(r) - 1 as a degree-6 polynomial: relative error
// about 1e-7 also near x = 0 (no cancellation: for n = 0 the answer is q itself), far below bf16's 2^-9.
__attribute__((target("avx512f,avx512bw,avx512vl"))) inline __m512 Elu16(__m512 x) {
  const __m512 clamped = _mm512_max_ps(x, _mm512_set1_ps(-87.0f));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(clamped, _mm512_set1_ps(1.44269504f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693145752f), clamped);  // ln2, high part
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.42860677e-6f), r);             // ln2, low part
  __m512 q = _mm512_set1_ps(1.0f / 720);
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(1.0f / 120));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(1.0f / 24));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(1.0f / 6));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(0.5f));
  q = _mm512_fmadd_ps(q, r, _mm512_set1_ps(1.0f));
  q = _mm512_mul_ps(q, r);
  const __m512 two_n = _mm512_scalef_ps(_mm512_set1_ps(1.0f), n);
  const __m512 em1 = _mm512_fmadd_ps(two_n, q, _mm512_sub_ps(two_n, _mm512_set1_ps(1.0f)));
  // x > 0 (and NaN, which compares false) keeps x.
  const __mmask16 negative = _mm512_cmp_ps_mask(x, _mm512_setzero_ps(), _CMP_LE_OQ);
  return _mm512_mask_blend_ps(negative, x, em1);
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

__attribute__((target("avx512f,avx512bw,avx512vl"))) void EluRow(uint16_t* out, const uint16_t* in, int64_t n) {
  int64_t i = 0;
  for (; i + 16 <= n; i += 16) StoreBf16(out + i, Elu16(LoadBf16(in + i, 0xFFFF)), 0xFFFF);
  if (i < n) {
    const __mmask16 m = static_cast<__mmask16>((1u << (n - i)) - 1);
    StoreBf16(out + i, Elu16(LoadBf16(in + i, m)), m);
  }
}

}  // namespace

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
  at::parallel_for(0, b * h, std::max<int64_t>(1, 16384 / (w * c)), [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const uint16_t* src_row = in + (r / h) * xs[0] + (r % h) * xs[2];
      uint16_t* dst_row = dst + (r / h) * os[0] + (r % h) * os[2];
      if (rows_contiguous) {
        EluRow(dst_row, src_row, w * c);
      } else {
        for (int64_t wi = 0; wi < w; ++wi) EluRow(dst_row + wi * os[3], src_row + wi * xs[3], c);
      }
    }
  });
}

}  // namespace depth
