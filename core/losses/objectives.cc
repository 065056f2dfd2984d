#include "core/losses/objectives.h"

#include "core/geometry/camera.h"
#include "core/losses/berhu.h"
#include "core/losses/photometric.h"

namespace depth {

torch::Tensor ResizeBilinear(const torch::Tensor& x, int64_t height, int64_t width) {
  if (x.size(2) == height && x.size(3) == width) return x;
  return torch::upsample_bilinear2d(x, {height, width}, /*align_corners=*/false);
}

namespace {

// A depth error (berHu, or L1 on log depth) over the scales, each upsampled to the target's
// resolution, averaged.
torch::Tensor MultiScaleDepthError(const std::vector<torch::Tensor>& disparities, const torch::Tensor& target,
                                   const LossOptions& options, SupervisedTerm term_kind) {
  const torch::Tensor mask = target > 0;
  torch::Tensor total;
  for (const auto& disp : disparities) {
    const torch::Tensor depth =
        DisparityToDepth(ResizeBilinear(disp, target.size(2), target.size(3)), options.min_depth, options.max_depth);
    const torch::Tensor term =
        term_kind == SupervisedTerm::kLogL1 ? LogDepthL1Loss(depth, target, mask) : BerHuLoss(depth, target, mask);
    total = total.defined() ? total + term : term;
  }
  return total / static_cast<double>(disparities.size());
}

// A mask grown by one pixel: SSIM compares 3x3 windows, so a pixel next to padding sees it too.
torch::Tensor GrowBy3x3(const torch::Tensor& mask) { return torch::max_pool2d(mask, {3, 3}, {1, 1}, {1, 1}); }

}  // namespace

LossBreakdown SupervisedLoss(const std::vector<torch::Tensor>& disparities, const torch::Tensor& ground_truth,
                             const LossOptions& options) {
  LossBreakdown out;
  out.berhu = MultiScaleDepthError(disparities, ground_truth, options, options.supervised_term);
  out.total = out.berhu;
  return out;
}

LossBreakdown SelfSupervisedLoss(const std::vector<torch::Tensor>& disparities, const ViewSynthesisBatch& batch,
                                 const LossOptions& options) {
  TORCH_CHECK(!batch.sources.empty() && batch.sources.size() == batch.target_to_source.size(),
              "view synthesis needs one pose per source frame");
  const int64_t h = batch.target.size(2), w = batch.target.size(3);
  torch::Tensor photometric, smoothness, automask;
  const PhotometricTarget target(batch.target);
  // Target pixels whose SSIM window shows no padding (the same at every scale).
  const torch::Tensor target_seen = batch.seen.defined() ? (1 - GrowBy3x3(1 - batch.seen)).detach() : torch::Tensor();
  const std::vector<torch::Tensor> identity =
      options.automask ? IdentityErrors(target, batch.sources, options.ssim_weight) : std::vector<torch::Tensor>{};
  for (size_t scale = 0; scale < disparities.size(); ++scale) {
    const torch::Tensor& disp = disparities[scale];
    const torch::Tensor depth = DisparityToDepth(ResizeBilinear(disp, h, w), options.min_depth, options.max_depth);
    std::vector<torch::Tensor> warped, unseen;
    for (size_t s = 0; s < batch.sources.size(); ++s) {
      if (!batch.seen.defined()) {
        warped.push_back(WarpWithDepth(batch.sources[s], depth, batch.K, batch.inv_K, batch.target_to_source[s]));
        continue;
      }
      // The seen mask travels as a fourth channel: one warp; a sample touching padding is unseen.
      const torch::Tensor both = WarpWithDepth(torch::cat({batch.sources[s], batch.seen}, 1), depth, batch.K,
                                               batch.inv_K, batch.target_to_source[s]);
      warped.push_back(both.narrow(1, 0, 3));
      unseen.push_back(GrowBy3x3((both.narrow(1, 3, 1) < 0.999).to(both.scalar_type())).detach());
    }
    const MinReprojection reprojection =
        MinReprojectionError(target, warped, identity, options.ssim_weight, options.automask_tie_noise, unseen);
    torch::Tensor vs;
    if (batch.seen.defined()) {
      // The mean over target pixels that show the scene and have a seen sample (or an unwarped one).
      const torch::Tensor weight = (target_seen * (reprojection.loss < kUnseenSampleError)).detach();
      vs = (reprojection.loss * weight).sum() / weight.sum().clamp_min(1);
    } else {
      vs = reprojection.loss.mean();
    }
    const torch::Tensor image = ResizeBilinear(batch.target, disp.size(2), disp.size(3));
    const torch::Tensor smooth = EdgeAwareSmoothness(disp, image) * (options.smoothness_weight / double(1 << scale));
    photometric = photometric.defined() ? photometric + vs : vs;
    smoothness = smoothness.defined() ? smoothness + smooth : smooth;
    if (scale == 0) automask = reprojection.automask_ratio;
  }
  const double n = static_cast<double>(disparities.size());
  LossBreakdown out;
  out.photometric = photometric / n;
  out.smoothness = smoothness / n;
  out.automask_ratio = automask;
  out.total = out.photometric + out.smoothness;
  return out;
}

LossBreakdown CompletionLoss(const std::vector<torch::Tensor>& disparities, const ViewSynthesisBatch& batch,
                             const torch::Tensor& sparse_depth, int64_t iteration, const LossOptions& options) {
  LossBreakdown out = SelfSupervisedLoss(disparities, batch, options);
  out.sparse_berhu = MultiScaleDepthError(disparities, sparse_depth, options, SupervisedTerm::kBerHu);
  out.sparse_weight = SparseBerHuWeight(iteration, options.sparse_ramp_steps);
  out.total = out.total + out.sparse_weight * out.sparse_berhu;
  return out;
}

}  // namespace depth
