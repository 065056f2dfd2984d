#include "core/train/state_contraction.h"

#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>

namespace depth {
namespace {

constexpr int64_t kHidden = 4;

// A cell whose gates ignore their input (zero weights): i = o = 1/2, f_k = sigmoid(forget bias k),
// g = 0, so from c = 0: c' = f * c, h' = o * ELU(c'). Its Jacobian on a c-difference of channel k
// is (h: f_k / 2, c: f_k), a gain of f_k * sqrt(5) / 2; h-differences do not propagate.
ConvLstmCell GatesThatIgnoreTheirInput(const std::vector<double>& forget) {
  ConvLstmCell cell(3, kHidden, 3, v1::LSTM_ELU);
  torch::NoGradGuard no_grad;
  cell->gate_conv()->weight.zero_();
  cell->gate_conv()->bias.zero_();
  for (int64_t k = 0; k < kHidden; ++k) {
    const double f = forget[static_cast<size_t>(k)];
    cell->gate_conv()->bias[kHidden + k] = std::log(f / (1 - f));
  }
  return cell;
}

LstmState ZeroState() { return {torch::zeros({1, kHidden, 2, 3}), torch::zeros({1, kHidden, 2, 3})}; }

TEST(StateGain, IsTheCellsJacobianAlongTheDirection) {
  ConvLstmCell cell = GatesThatIgnoreTheirInput({0.8, 0.8, 0.8, 0.8});
  const torch::Tensor x = torch::randn({1, 3, 2, 3});
  LstmState along_c{torch::zeros({1, kHidden, 2, 3}), torch::randn({1, kHidden, 2, 3})};
  const StateGain g = MeasureStateGain(cell, x, ZeroState(), along_c);
  EXPECT_NEAR(g.gain.item<double>(), 0.8 * std::sqrt(5.0) / 2, 1e-3);
  LstmState along_h{torch::randn({1, kHidden, 2, 3}), torch::zeros({1, kHidden, 2, 3})};
  EXPECT_NEAR(MeasureStateGain(cell, x, ZeroState(), along_h).gain.item<double>(), 0.0, 1e-6);
}

TEST(StateGain, ACarriedDirectionFindsTheFastestGrowingOne) {
  // Channel 0 keeps 95 % of a difference, the others 10 %. A random direction (half of it in h, which
  // does not propagate) first sees a mix; the carried one converges to channel 0 and its growth rate
  // per step, 0.95 (the difference's h part, f/2 of its c part, dies the step after).
  torch::manual_seed(3);
  ConvLstmCell cell = GatesThatIgnoreTheirInput({0.95, 0.1, 0.1, 0.1});
  const torch::Tensor x = torch::randn({1, 3, 2, 3});
  StateGain g = MeasureStateGain(cell, x, ZeroState(), {});
  const double first = g.gain.item<double>();
  for (int i = 0; i < 15; ++i) g = MeasureStateGain(cell, x, ZeroState(), g.difference);
  EXPECT_LT(first, 0.7);
  EXPECT_NEAR(g.gain.item<double>(), 0.95, 1e-3);
}

TEST(StateGain, PerSequenceInABatch) {
  ConvLstmCell cell = GatesThatIgnoreTheirInput({0.5, 0.5, 0.5, 0.5});
  const LstmState zero{torch::zeros({2, kHidden, 2, 3}), torch::zeros({2, kHidden, 2, 3})};
  // Sequence 0 differs in c, sequence 1 in h.
  LstmState direction{torch::zeros({2, kHidden, 2, 3}), torch::zeros({2, kHidden, 2, 3})};
  direction.c[0].normal_();
  direction.h[1].normal_();
  const StateGain g = MeasureStateGain(cell, torch::randn({2, 3, 2, 3}), zero, direction);
  ASSERT_EQ(g.gain.sizes(), (std::vector<int64_t>{2}));
  EXPECT_NEAR(g.gain[0].item<double>(), 0.5 * std::sqrt(5.0) / 2, 1e-3);
  EXPECT_NEAR(g.gain[1].item<double>(), 0.0, 1e-6);
}

TEST(ContractionPenalty, CountsOnlyTheGainAboveTheTarget) {
  EXPECT_NEAR(ContractionPenalty(torch::tensor({0.5, 1.0, 1.5}), 0.9).item<double>(), (0.01 + 0.36) / 3, 1e-6);
}

TEST(ContractionPenalty, GradientDescentMakesAnExpandingCellContract) {
  // A random cell with large weights amplifies differences (gain above 1); the penalty alone makes it
  // contract, most of the way to its target of 0.5 in 200 Adam steps (below 0.75).
  torch::manual_seed(5);
  ConvLstmCell cell(3, kHidden, 3, v1::LSTM_ELU);
  {
    torch::NoGradGuard no_grad;
    cell->gate_conv()->weight.mul_(4);
    cell->gate_conv()->bias.narrow(0, kHidden, kHidden).fill_(2);  // remember most of the cell
  }
  torch::optim::Adam adam(cell->parameters(), torch::optim::AdamOptions(0.03));
  const torch::Tensor x = torch::randn({2, 3, 2, 3});
  const LstmState s{0.5 * torch::randn({2, kHidden, 2, 3}), torch::randn({2, kHidden, 2, 3})};
  LstmState direction;
  double first = 0, last = 0;
  for (int i = 0; i < 200; ++i) {
    const StateGain g = MeasureStateGain(cell, x, s, direction);
    direction = g.difference;
    const torch::Tensor penalty = ContractionPenalty(g.gain, 0.5);
    if (i == 0) first = g.gain.max().item<double>();
    last = g.gain.max().item<double>();
    adam.zero_grad();
    penalty.backward();
    adam.step();
  }
  EXPECT_GT(first, 1.0) << "the test cell should start expanding";
  EXPECT_LT(last, 0.75) << "first " << first;
}

}  // namespace
}  // namespace depth
