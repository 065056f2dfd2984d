// The reverse Huber (berHu) loss of Laina et al. 2016, used for LiDAR supervision (paper Eq. 3)
// and for the sparse-depth term of completion (Eq. 10), and a log-depth L1 alternative for supervision.
#pragma once

#include <torch/torch.h>

#include <cstdint>

namespace depth {

// Mean over pixels where mask is true of B(r) = |r| if |r| <= c, else (r^2 + c^2) / (2c), with
// r = predicted - target and c = 0.2 * max |r| over those pixels (detached: a threshold, not a
// path for gradients). Zero (still in the graph) when no pixel is valid.
torch::Tensor BerHuLoss(const torch::Tensor& predicted, const torch::Tensor& target, const torch::Tensor& mask);

// Mean over pixels where mask is true of |log(predicted) - log(target)|: an error weighed by its size
// relative to the depth, as abs_rel weighs it (berHu weighs metres, so far pixels dominate).
// predicted must be > 0 where mask is true. Zero (still in the graph) when no pixel is valid.
torch::Tensor LogDepthL1Loss(const torch::Tensor& predicted, const torch::Tensor& target, const torch::Tensor& mask);

// The sparse-term weight of completion, ramped up so the network does not learn the identity on
// the few input points: lambda(i) = 1e-2 * min(1, i / ramp_steps); the paper ramps over 1000 iterations.
double SparseBerHuWeight(int64_t iteration, int64_t ramp_steps = 1000);

}  // namespace depth
