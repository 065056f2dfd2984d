#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>

#include "core/model/conv_lstm.h"
#include "core/model/depth_net.h"
#include "core/model/model_config.h"

namespace depth {
namespace {

double Sigmoid(double x) { return 1.0 / (1.0 + std::exp(-x)); }

double Act(v1::LstmActivation a, double x) {
  switch (a) {
    case v1::LSTM_NONE:
      return x;
    case v1::LSTM_TANH:
      return std::tanh(x);
    case v1::LSTM_RELU:
      return x > 0 ? x : 0;
    default:
      return x > 0 ? x : std::exp(x) - 1;
  }
}

class ConvLstmHandComputation : public testing::TestWithParam<v1::LstmActivation> {};

TEST_P(ConvLstmHandComputation, MatchesScalarLstmEquations) {
  const v1::LstmActivation act = GetParam();
  // One input channel, one hidden channel, 1x1 kernel: the cell is a scalar LSTM per pixel.
  ConvLstmCell cell(1, 1, 1, act);
  const double w[4][2] = {{0.5, -0.3}, {0.2, 0.4}, {-0.7, 0.1}, {1.5, -0.8}};  // gates i, f, o, g; (x, h)
  const double bias[4] = {0.1, 1.0, -0.2, 0.3};
  {
    torch::NoGradGuard no_grad;
    for (int g = 0; g < 4; ++g) {
      cell->gate_conv()->weight[g][0][0][0] = w[g][0];
      cell->gate_conv()->weight[g][1][0][0] = w[g][1];
      cell->gate_conv()->bias[g] = bias[g];
    }
  }
  const double xs[2] = {0.8, -1.3}, h0 = 0.25, c0 = -0.6;  // two pixels
  const torch::Tensor x = torch::tensor({xs[0], xs[1]}, torch::kFloat32).view({1, 1, 1, 2});
  LstmState state{torch::full({1, 1, 1, 2}, h0), torch::full({1, 1, 1, 2}, c0)};
  const auto [out, next] = cell->forward(x, state);
  for (int p = 0; p < 2; ++p) {
    double pre[4];
    for (int g = 0; g < 4; ++g) pre[g] = w[g][0] * xs[p] + w[g][1] * h0 + bias[g];
    const double c = Sigmoid(pre[1]) * c0 + Sigmoid(pre[0]) * Act(act, pre[3]);
    const double h = Sigmoid(pre[2]) * Act(act, c);
    EXPECT_NEAR(next.c[0][0][0][p].item<double>(), c, 1e-6) << "pixel " << p;
    EXPECT_NEAR(next.h[0][0][0][p].item<double>(), h, 1e-6) << "pixel " << p;
    EXPECT_NEAR(out[0][0][0][p].item<double>(), h, 1e-6);
  }
}

INSTANTIATE_TEST_SUITE_P(Activations, ConvLstmHandComputation,
                         testing::Values(v1::LSTM_NONE, v1::LSTM_TANH, v1::LSTM_RELU, v1::LSTM_ELU));

TEST(ConvLstm, ForgetGateBiasStartsAtOneOthersAtZero) {
  ConvLstmCell cell(8, 4, 3, v1::LSTM_ELU);
  const torch::Tensor b = cell->gate_conv()->bias;
  EXPECT_TRUE(torch::equal(b.narrow(0, 0, 4), torch::zeros({4})));
  EXPECT_TRUE(torch::equal(b.narrow(0, 4, 4), torch::ones({4})));
  EXPECT_TRUE(torch::equal(b.narrow(0, 8, 8), torch::zeros({8})));
  EXPECT_EQ(cell->gate_conv()->weight.sizes(), (std::vector<int64_t>{16, 12, 3, 3}));
}

TEST(ConvLstm, RejectsMismatchedState) {
  ConvLstmCell cell(8, 4, 3, v1::LSTM_ELU);
  const torch::Tensor x = torch::rand({2, 8, 3, 5});
  EXPECT_THROW(cell->forward(x, {torch::zeros({2, 5, 3, 5}), torch::zeros({2, 5, 3, 5})}), c10::Error);
  EXPECT_THROW(cell->forward(x, {}), c10::Error);
}

v1::ModelConfig TinyRecurrent() {
  v1::ModelConfig c;
  c.set_setting(v1::SELF_SUPERVISED);
  c.set_variant(v1::RECURRENT);
  c.set_input_height(64);
  c.set_input_width(64);
  c.set_lstm_hidden_channels(16);
  return WithDefaults(c);
}

TEST(LearnedInitialState, StartsAtZeroAndReceivesGradients) {
  DepthNet net(TinyRecurrent());
  EXPECT_EQ(net->initial_hidden().abs().sum().item<float>(), 0.0f);
  EXPECT_TRUE(net->initial_hidden().requires_grad());
  LstmState state = net->InitialState(3);
  EXPECT_EQ(state.h.size(0), 3);
  // Two steps, so the gradient reaches H0 through the recurrence as well as directly.
  for (int t = 0; t < 2; ++t) {
    DepthNetOutput out = net->forward(torch::rand({3, 3, 64, 64}), {}, state);
    state = out.state;
    if (t == 1) out.disparities[0].mean().backward();
  }
  ASSERT_TRUE(net->initial_hidden().grad().defined());
  ASSERT_TRUE(net->initial_cell().grad().defined());
  EXPECT_GT(net->initial_hidden().grad().abs().sum().item<float>(), 0.0f);
  EXPECT_GT(net->initial_cell().grad().abs().sum().item<float>(), 0.0f);
}

TEST(LearnedInitialState, OutputDependsOnTheCarriedState) {
  DepthNet net(TinyRecurrent());
  net->eval();
  torch::NoGradGuard no_grad;
  const torch::Tensor frame = torch::rand({1, 3, 64, 64});
  const DepthNetOutput first = net->forward(frame, {}, net->InitialState(1));
  const DepthNetOutput again = net->forward(frame, {}, first.state);
  const DepthNetOutput fresh = net->forward(frame, {}, net->InitialState(1));
  EXPECT_TRUE(torch::equal(first.disparities[0], fresh.disparities[0]));
  EXPECT_FALSE(torch::allclose(first.disparities[0], again.disparities[0], 0, 1e-7));
}

}  // namespace
}  // namespace depth
