#include "core/losses/photometric.h"

namespace depth {
namespace {
using torch::indexing::Slice;

// Sum over each 3x3 window, as a row sum then a column sum of shifted views.
torch::Tensor BoxSum3(const torch::Tensor& x) {
  const int64_t h = x.size(2) - 2, w = x.size(3) - 2;
  const torch::Tensor rows = x.narrow(3, 0, w) + x.narrow(3, 1, w) + x.narrow(3, 2, w);
  return rows.narrow(2, 0, h) + rows.narrow(2, 1, h) + rows.narrow(2, 2, h);
}

// Each input pixel feeds the 3x3 windows around it: its gradient is the window sum of the output's
// gradient zero-padded by 2.
struct BoxMean3Function : public torch::autograd::Function<BoxMean3Function> {
  static torch::Tensor forward(torch::autograd::AutogradContext* /*ctx*/, const torch::Tensor& x) {
    return BoxSum3(x).mul_(1.0 / 9);
  }
  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* /*ctx*/,
                                                 torch::autograd::variable_list grad) {
    return {BoxSum3(torch::constant_pad_nd(grad[0], {2, 2, 2, 2})).mul_(1.0 / 9)};
  }
};

constexpr double kC1 = 0.01 * 0.01, kC2 = 0.03 * 0.03;
}  // namespace

torch::Tensor BoxMean3(const torch::Tensor& x) {
  TORCH_CHECK(x.dim() == 4 && x.size(2) >= 3 && x.size(3) >= 3, "BoxMean3 needs [B, C, H>=3, W>=3], got ", x.sizes());
  return BoxMean3Function::apply(x);
}

PhotometricTarget::PhotometricTarget(const torch::Tensor& target) : image(target) {
  padded = torch::reflection_pad2d(target, {1, 1, 1, 1});
  mean = BoxMean3(padded);
  variance = BoxMean3(padded * padded) - mean * mean;
}

torch::Tensor SsimDissimilarity(const torch::Tensor& x_in, const PhotometricTarget& y) {
  const torch::Tensor x = torch::reflection_pad2d(x_in, {1, 1, 1, 1});
  const torch::Tensor mu_x = BoxMean3(x);
  const torch::Tensor sigma_x = BoxMean3(x * x) - mu_x * mu_x;
  const torch::Tensor sigma_xy = BoxMean3(x * y.padded) - mu_x * y.mean;
  const torch::Tensor n = (2 * mu_x * y.mean + kC1) * (2 * sigma_xy + kC2);
  const torch::Tensor d = (mu_x * mu_x + y.mean * y.mean + kC1) * (sigma_x + y.variance + kC2);
  return torch::clamp((1 - n / d) / 2, 0, 1);
}

torch::Tensor SsimDissimilarity(const torch::Tensor& x, const torch::Tensor& y) {
  return SsimDissimilarity(x, PhotometricTarget(y));
}

torch::Tensor PhotometricError(const torch::Tensor& predicted, const PhotometricTarget& target, double alpha) {
  const torch::Tensor l1 = (target.image - predicted).abs().mean(1, /*keepdim=*/true);
  const torch::Tensor ssim = SsimDissimilarity(predicted, target).mean(1, /*keepdim=*/true);
  return alpha * ssim + (1 - alpha) * l1;
}

torch::Tensor PhotometricError(const torch::Tensor& predicted, const torch::Tensor& target, double alpha) {
  return PhotometricError(predicted, PhotometricTarget(target), alpha);
}

std::vector<torch::Tensor> IdentityErrors(const PhotometricTarget& target,
                                          const std::vector<torch::Tensor>& raw_sources, double alpha) {
  std::vector<torch::Tensor> errors;
  for (const auto& raw : raw_sources) errors.push_back(PhotometricError(raw, target, alpha));
  return errors;
}

MinReprojection MinReprojectionError(const PhotometricTarget& target, const std::vector<torch::Tensor>& warped_sources,
                                     const std::vector<torch::Tensor>& identity_errors, double alpha, bool tie_noise,
                                     const std::vector<torch::Tensor>& unseen_samples) {
  TORCH_CHECK(!warped_sources.empty(), "MinReprojectionError needs at least one source");
  TORCH_CHECK(unseen_samples.empty() || unseen_samples.size() == warped_sources.size(),
              "MinReprojectionError: one unseen-sample mask per warped source");
  std::vector<torch::Tensor> errors;
  for (const auto& identity : identity_errors) {
    // Noise breaks ties with the warped error (Monodepth2's choice of scale).
    errors.push_back(tie_noise ? identity + torch::randn_like(identity) * 1e-5 : identity);
  }
  const int64_t num_identity = static_cast<int64_t>(errors.size());
  for (size_t s = 0; s < warped_sources.size(); ++s) {
    torch::Tensor error = PhotometricError(warped_sources[s], target, alpha);
    if (!unseen_samples.empty()) error = error + (unseen_samples[s] > 0).to(error.scalar_type()) * kUnseenSampleError;
    errors.push_back(error);
  }
  const auto [loss, index] = torch::cat(errors, 1).min(1, /*keepdim=*/true);
  MinReprojection out;
  out.loss = loss;
  out.automask_ratio = (index < num_identity).to(torch::kFloat32).mean();
  return out;
}

MinReprojection MinReprojectionError(const torch::Tensor& target, const std::vector<torch::Tensor>& warped_sources,
                                     const std::vector<torch::Tensor>& raw_sources, bool automask, double alpha) {
  const PhotometricTarget reference(target);
  return MinReprojectionError(reference, warped_sources,
                              automask ? IdentityErrors(reference, raw_sources, alpha) : std::vector<torch::Tensor>{},
                              alpha);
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
