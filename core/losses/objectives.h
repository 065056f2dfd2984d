// The paper's three total losses, as the trainer calls them:
//   supervised       (Eq. 3):  berHu on LiDAR ground truth (or, as an option, L1 on log depth);
//   self-supervised  (Eq. 8):  mu * L_vs + nu * L_smooth;
//   completion       (Eq. 10): lambda(i) * sparse berHu + mu * L_vs + nu * L_smooth.
// Every term is computed on each decoder scale upsampled to the input resolution, then averaged
// over scales (Monodepth2); smoothness is computed at the scale's own resolution with weight
// nu / 2^scale.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <vector>

namespace depth {

// The term on ground truth (supervised, and completion's optional supervision): berHu on metres
// (the paper) or L1 on log depth.
enum class SupervisedTerm { kBerHu, kLogL1 };

struct LossOptions {
  double ssim_weight = 0.85;        // alpha of the photometric error
  double smoothness_weight = 1e-3;  // nu
  bool automask = true;             // Monodepth2's auto-masking (mu)
  bool automask_tie_noise = true;   // off: no random draw (MinReprojectionError's tie_noise)
  double min_depth = 0.1;           // disparity-to-depth range, metres
  double max_depth = 100.0;
  int64_t sparse_ramp_steps = 1000;  // completion: lambda reaches 1e-2 after this many iterations
  SupervisedTerm supervised_term = SupervisedTerm::kBerHu;
};

// What the loss functions return: the total to backpropagate and each term for logging.
// Terms that the objective does not use are undefined.
struct LossBreakdown {
  torch::Tensor total;
  torch::Tensor photometric;
  torch::Tensor smoothness;
  torch::Tensor berhu;         // supervised: on ground truth (berHu or log L1: supervised_term)
  torch::Tensor sparse_berhu;  // completion: on the sparse input (before lambda)
  torch::Tensor automask_ratio;
  torch::Tensor state_gain;    // stage 2 with contraction_weight: mean one-step gain of a state difference
  double sparse_weight = 0.0;  // lambda(i) used
};

// The frames and camera the view-synthesis term needs. All images [B, 3, H, W], unaugmented.
struct ViewSynthesisBatch {
  torch::Tensor target;                         // frame t
  std::vector<torch::Tensor> sources;           // frames t-1 and t+1 (any number >= 1)
  std::vector<torch::Tensor> target_to_source;  // [B, 4, 4] per source (pose network output)
  torch::Tensor K;                              // [B, 4, 4] at the input resolution
  torch::Tensor inv_K;
  // [B, 1, H, W] 1 where the frames show the scene, 0 on a view's padding (the same for the target
  // and its sources: one camera, one augmentation); undefined: seen everywhere. Padding, and source
  // samples taken from it, stay out of the photometric term.
  torch::Tensor seen;
};

// disparities: the decoder's sigmoid outputs, index = scale. ground_truth: [B, 1, H, W] metres,
// 0 where missing; it may be at a higher resolution than the network input (predictions are
// bilinearly upsampled to it).
LossBreakdown SupervisedLoss(const std::vector<torch::Tensor>& disparities, const torch::Tensor& ground_truth,
                             const LossOptions& options);

LossBreakdown SelfSupervisedLoss(const std::vector<torch::Tensor>& disparities, const ViewSynthesisBatch& batch,
                                 const LossOptions& options);

// sparse_depth: [B, 1, H, W] metres, 0 where missing (the network's own sparse input).
LossBreakdown CompletionLoss(const std::vector<torch::Tensor>& disparities, const ViewSynthesisBatch& batch,
                             const torch::Tensor& sparse_depth, int64_t iteration, const LossOptions& options);

// Bilinear (align_corners = false) resize of [B, C, h, w] to height x width.
torch::Tensor ResizeBilinear(const torch::Tensor& x, int64_t height, int64_t width);

}  // namespace depth
