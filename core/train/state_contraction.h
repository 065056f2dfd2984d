// How much the ConvLSTM amplifies a small difference in the state it carries from frame to frame.
// Summation-order differences (1e-7, from oneDNN's split of a convolution by
// thread count and batch size) enter the state every frame; a recurrence whose one-step gain is
// above 1 grows them until two servers answer the same stream differently. Training (stage 2,
// TrainingConfig.contraction_weight) penalises a gain above a target so that they die out instead.
#pragma once

#include <torch/torch.h>

#include "core/model/conv_lstm.h"

namespace depth {

inline constexpr double kDefaultContractionTarget = 0.9;

struct StateGain {
  // [B]: |cell(x, s + d) - cell(x, s)| / |d| per sequence (h and c together), with gradient into
  // the cell's weights.
  torch::Tensor gain;
  // cell(x, s + d) - cell(x, s), detached: where the difference went, the next step's direction.
  LstmState difference;
};

// Reruns `cell` on `x` (detached: the probe shapes the recurrence, not the encoder) from `state`
// and from `state` offset along `direction` by `relative_offset` * (|state| + 1) per sequence.
// `direction` is random where it is undefined or of another shape (a sequence's first step); carried
// from step to step it turns toward the direction that grows fastest, as a Lyapunov probe does.
StateGain MeasureStateGain(ConvLstmCell& cell, const torch::Tensor& x, const LstmState& state,
                           const LstmState& direction, double relative_offset = 1e-3);

// mean over sequences of max(0, gain - target)^2.
torch::Tensor ContractionPenalty(const torch::Tensor& gain, double target);

}  // namespace depth
