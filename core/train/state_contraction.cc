#include "core/train/state_contraction.h"

namespace depth {
namespace {

// Per-sequence Euclidean norm of h and c together: [B].
torch::Tensor PairNorm(const LstmState& s) {
  // The epsilon keeps the gradient finite where a difference vanishes.
  return (s.h.pow(2).flatten(1).sum(1) + s.c.pow(2).flatten(1).sum(1) + 1e-20).sqrt();
}

torch::Tensor PerSequence(const torch::Tensor& v) { return v.view({-1, 1, 1, 1}); }

}  // namespace

StateGain MeasureStateGain(ConvLstmCell& cell, const torch::Tensor& x, const LstmState& state,
                           const LstmState& direction, double relative_offset) {
  const LstmState base = state.Detached();
  const bool usable =
      direction.defined() && direction.h.sizes() == base.h.sizes() && direction.c.sizes() == base.c.sizes();
  LstmState d = usable ? direction.Detached() : LstmState{torch::randn_like(base.h), torch::randn_like(base.c)};
  // Unit direction per sequence, then the offset's length; a zero difference (a cell that forgot
  // everything) starts again from a random direction.
  torch::Tensor norm = PairNorm(d);
  if ((norm == 0).any().item<bool>()) {
    d = {torch::randn_like(base.h), torch::randn_like(base.c)};
    norm = PairNorm(d);
  }
  const torch::Tensor length = relative_offset * (PairNorm(base) + 1.0);
  const torch::Tensor scale = PerSequence(length / norm);
  const LstmState offset{base.h + d.h * scale, base.c + d.c * scale};

  const torch::Tensor input = x.detach();
  const LstmState from_base = cell->forward(input, base).second;
  const LstmState from_offset = cell->forward(input, offset).second;
  const LstmState difference{from_offset.h - from_base.h, from_offset.c - from_base.c};
  return {PairNorm(difference) / length, difference.Detached()};
}

torch::Tensor ContractionPenalty(const torch::Tensor& gain, double target) {
  return torch::relu(gain - target).pow(2).mean();
}

}  // namespace depth
