#include "core/losses/berhu.h"

#include <algorithm>

namespace depth {

torch::Tensor BerHuLoss(const torch::Tensor& predicted, const torch::Tensor& target, const torch::Tensor& mask) {
  const torch::Tensor valid = mask.to(torch::kBool);
  const torch::Tensor r = (predicted - target).masked_select(valid).abs();
  if (r.numel() == 0) return predicted.sum() * 0.0;
  // The clamp keeps the quadratic branch finite when every residual is zero.
  const torch::Tensor c = (0.2 * r.max()).detach().clamp_min(1e-6);
  const torch::Tensor quadratic = (r * r + c * c) / (2 * c);
  return torch::where(r <= c, r, quadratic).mean();
}

torch::Tensor LogDepthL1Loss(const torch::Tensor& predicted, const torch::Tensor& target, const torch::Tensor& mask) {
  const torch::Tensor valid = mask.to(torch::kBool);
  const torch::Tensor p = predicted.masked_select(valid), t = target.masked_select(valid);
  if (p.numel() == 0) return predicted.sum() * 0.0;
  return (p.log() - t.log()).abs().mean();
}

double SparseBerHuWeight(int64_t iteration, int64_t ramp_steps) {
  const double ramp = static_cast<double>(std::max<int64_t>(ramp_steps, 1));
  return 1e-2 * std::min(1.0, static_cast<double>(std::max<int64_t>(iteration, 0)) / ramp);
}

}  // namespace depth
