#include "core/model/conv_lstm.h"

#include "core/model/fast_kernels.h"

namespace depth {

LstmState LstmState::Stack(const std::vector<LstmState>& states) {
  std::vector<torch::Tensor> hs, cs;
  for (const LstmState& s : states) {
    hs.push_back(s.h);
    cs.push_back(s.c);
  }
  return {torch::cat(hs), torch::cat(cs)};
}

std::vector<StateTensor> LstmState::Tensors() const {
  if (!defined()) return {};
  return {{"hidden", h}, {"cell", c}};
}

LstmState LstmState::FromTensors(const std::vector<StateTensor>& tensors) {
  LstmState s;
  for (const StateTensor& t : tensors) {
    TORCH_CHECK(t.name == "hidden" || t.name == "cell", "unknown ConvLSTM state tensor '", t.name, "'");
    (t.name == "hidden" ? s.h : s.c) = t.value;
  }
  TORCH_CHECK(tensors.size() == 2 && s.defined(), "a ConvLSTM state is exactly 'hidden' and 'cell'");
  return s;
}

ConvLstmCellImpl::ConvLstmCellImpl(int64_t input_channels, int64_t hidden_channels, int64_t kernel_size,
                                   v1::LstmActivation activation)
    : hidden_channels_(hidden_channels), padding_(kernel_size / 2), activation_(activation) {
  conv_ = register_module("conv", torch::nn::Conv2d(torch::nn::Conv2dOptions(input_channels + hidden_channels,
                                                                             4 * hidden_channels, kernel_size)
                                                        .padding(padding_)
                                                        .bias(true)));
  torch::NoGradGuard no_grad;
  // He initialisation; biases zero except the forget gate's, set to 1 so that early in training
  // the cell keeps what the (learned) initial state holds (paper Sec. IV-C).
  torch::nn::init::kaiming_normal_(conv_->weight, 0.0, torch::kFanIn, torch::kReLU);
  conv_->bias.zero_();
  conv_->bias.narrow(0, hidden_channels, hidden_channels).fill_(1.0);
}

torch::Tensor ConvLstmCellImpl::Activate(const torch::Tensor& x) const {
  switch (activation_) {
    case v1::LSTM_NONE:
      return x;
    case v1::LSTM_TANH:
      return torch::tanh(x);
    case v1::LSTM_RELU:
      return torch::relu(x);
    default:
      return torch::elu(x);
  }
}

void ConvLstmCellImpl::PackForInference(PackTarget target) {
  packed_gates_ = PackedConv::Pack(*conv_, nullptr, /*relu=*/false, target);
}

torch::Tensor ConvLstmCellImpl::Gates(const torch::Tensor& input) {
  if (is_training() || !packed_gates_.Accepts(input)) return conv_->forward(input);
  return packed_gates_(input);
}

std::pair<torch::Tensor, LstmState> ConvLstmCellImpl::forward(const torch::Tensor& x, const LstmState& state) {
  TORCH_CHECK(state.defined(), "ConvLSTM needs a state; use DepthNet::InitialState");
  TORCH_CHECK(state.h.size(0) == x.size(0) && state.h.size(1) == hidden_channels_ && state.h.size(2) == x.size(2) &&
                  state.h.size(3) == x.size(3),
              "ConvLSTM state ", state.h.sizes(), " does not match input ", x.sizes(), " with ", hidden_channels_,
              " hidden channels");
  // The gates' convolution runs in the input's dtype; the cell arithmetic in the state's (float32).
  torch::Tensor gates = Gates(torch::cat({x, state.h.to(x.scalar_type())}, 1));
  if (activation_ != v1::LSTM_TANH && !is_training() && FusedLstmCellApplies(gates, state.c)) {
    const LstmCellResult next = FusedLstmCell(gates, state.c,
                                              activation_ == v1::LSTM_NONE   ? LstmActivationKind::kIdentity
                                              : activation_ == v1::LSTM_RELU ? LstmActivationKind::kRelu
                                                                             : LstmActivationKind::kElu);
    return {next.h, LstmState{next.h, next.c}};
  }
  gates = gates.to(state.c.scalar_type());
  const auto chunks = gates.chunk(4, 1);
  const torch::Tensor i = torch::sigmoid(chunks[0]);
  const torch::Tensor f = torch::sigmoid(chunks[1]);
  const torch::Tensor o = torch::sigmoid(chunks[2]);
  const torch::Tensor g = Activate(chunks[3]);
  torch::Tensor c = f * state.c + i * g;
  torch::Tensor h = o * Activate(c);
  return {h, LstmState{h, c}};
}

}  // namespace depth
