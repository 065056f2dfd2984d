#include "core/losses/photometric.h"

namespace depth {
namespace {
using torch::indexing::Slice;

torch::Tensor Pool3(const torch::Tensor& x) { return torch::avg_pool2d(x, 3, 1); }
}  // namespace

torch::Tensor SsimDissimilarity(const torch::Tensor& x_in, const torch::Tensor& y_in) {
  constexpr double kC1 = 0.01 * 0.01, kC2 = 0.03 * 0.03;
  const torch::Tensor x = torch::reflection_pad2d(x_in, {1, 1, 1, 1});
  const torch::Tensor y = torch::reflection_pad2d(y_in, {1, 1, 1, 1});
  const torch::Tensor mu_x = Pool3(x), mu_y = Pool3(y);
  const torch::Tensor sigma_x = Pool3(x * x) - mu_x * mu_x;
  const torch::Tensor sigma_y = Pool3(y * y) - mu_y * mu_y;
  const torch::Tensor sigma_xy = Pool3(x * y) - mu_x * mu_y;
  const torch::Tensor n = (2 * mu_x * mu_y + kC1) * (2 * sigma_xy + kC2);
  const torch::Tensor d = (mu_x * mu_x + mu_y * mu_y + kC1) * (sigma_x + sigma_y + kC2);
  return torch::clamp((1 - n / d) / 2, 0, 1);
}

torch::Tensor PhotometricError(const torch::Tensor& predicted, const torch::Tensor& target, double alpha) {
  const torch::Tensor l1 = (target - predicted).abs().mean(1, /*keepdim=*/true);
  const torch::Tensor ssim = SsimDissimilarity(predicted, target).mean(1, /*keepdim=*/true);
  return alpha * ssim + (1 - alpha) * l1;
}

MinReprojection MinReprojectionError(const torch::Tensor& target, const std::vector<torch::Tensor>& warped_sources,
                                     const std::vector<torch::Tensor>& raw_sources, bool automask, double alpha) {
  TORCH_CHECK(!warped_sources.empty(), "MinReprojectionError needs at least one source");
  std::vector<torch::Tensor> errors;
  if (automask) {
    for (const auto& raw : raw_sources) {
      // Noise breaks ties with the warped error (Monodepth2's choice of scale).
      errors.push_back(PhotometricError(raw, target, alpha) + torch::randn_like(target.narrow(1, 0, 1)) * 1e-5);
    }
  }
  const int64_t num_identity = static_cast<int64_t>(errors.size());
  for (const auto& warped : warped_sources) errors.push_back(PhotometricError(warped, target, alpha));
  const auto [loss, index] = torch::cat(errors, 1).min(1, /*keepdim=*/true);
  MinReprojection out;
  out.loss = loss;
  out.automask_ratio = (index < num_identity).to(torch::kFloat32).mean();
  return out;
}

torch::Tensor EdgeAwareSmoothness(const torch::Tensor& disparity, const torch::Tensor& image) {
  const torch::Tensor d = disparity / (disparity.mean({2, 3}, /*keepdim=*/true) + 1e-7);
  const auto dx = [](const torch::Tensor& t) {
    return (t.index({Slice(), Slice(), Slice(), Slice(0, -1)}) -
            t.index({Slice(), Slice(), Slice(), Slice(1, torch::indexing::None)}))
        .abs();
  };
  const auto dy = [](const torch::Tensor& t) {
    return (t.index({Slice(), Slice(), Slice(0, -1), Slice()}) -
            t.index({Slice(), Slice(), Slice(1, torch::indexing::None), Slice()}))
        .abs();
  };
  const torch::Tensor gx = dx(d) * torch::exp(-dx(image).mean(1, true));
  const torch::Tensor gy = dy(d) * torch::exp(-dy(image).mean(1, true));
  return gx.mean() + gy.mean();
}

}  // namespace depth
