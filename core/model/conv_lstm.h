// ConvLSTM cell on the encoder bottleneck (paper Eq. 11): one convolution over concat(X_t, H_{t-1})
// gives the four gates. The activations a standard LSTM takes as tanh (candidate g and the cell
// output) are configurable; the paper uses ELU to match the scale of the encoder's ReLU features.
//
// Parameters: (input + hidden) * 4 * hidden * k^2 + 4 * hidden. With the paper-like default
// (512 input, 512 hidden, 3x3) that is 18,876,416 parameters (18.9M): more than the ResNet-18
// encoder itself. Choose hidden channels and kernel to fit a size budget.
//
// The module keeps no state: forward(x, state) returns (output, new state), like
// torch::nn::LSTMCell. The caller (a training loop or a serving session) owns the state.
#pragma once

#include <torch/torch.h>

#include <string>
#include <utility>
#include <vector>

#include "core/model/packed_conv.h"
#include "depth/v1/model.pb.h"

namespace depth {

// A named tensor of a recurrent state, as snapshots store it.
struct StateTensor {
  std::string name;
  torch::Tensor value;
};

// Hidden and cell state, [B, hidden, h, w] each. Undefined tensors mean "no state": for a recurrent
// network the learned initial state (DepthNet::StateOrInitial decides), for an image-based one none.
struct LstmState {
  torch::Tensor h;
  torch::Tensor c;
  bool defined() const { return h.defined() && c.defined(); }
  // The same state cut from the autograd graph (truncated BPTT, serving).
  LstmState Detached() const { return {h.detach(), c.detach()}; }
  // Sample i of a batched state, in its own storage (so the batch can be freed).
  LstmState Row(int64_t i) const { return {h.narrow(0, i, 1).clone(), c.narrow(0, i, 1).clone()}; }
  // Bytes held (float32 h and c); 0 when undefined.
  int64_t bytes() const { return defined() ? (h.numel() + c.numel()) * 4 : 0; }
  // Batch of states along dimension 0 (each [1, ...], all defined).
  static LstmState Stack(const std::vector<LstmState>& states);
  // The tensors by name ("hidden", "cell") and back; FromTensors needs exactly those names.
  std::vector<StateTensor> Tensors() const;
  static LstmState FromTensors(const std::vector<StateTensor>& tensors);
};

class ConvLstmCellImpl : public torch::nn::Module {
 public:
  ConvLstmCellImpl(int64_t input_channels, int64_t hidden_channels, int64_t kernel_size, v1::LstmActivation activation);

  // x: [B, input, h, w]; state: [B, hidden, h, w] each. Returns (H_t, {H_t, C_t}).
  std::pair<torch::Tensor, LstmState> forward(const torch::Tensor& x, const LstmState& state);

  int64_t hidden_channels() const { return hidden_channels_; }
  int64_t Macs(int64_t h, int64_t w) const { return conv_->weight.numel() * h * w; }
  // The gate convolution, in the order i, f, o, g along its output channels.
  const torch::nn::Conv2d& gate_conv() const { return conv_; }

  // Inference only: the gate convolution as a PackedConv for inputs of `dtype`, so that a step does
  // not reorder its weights (at paper size 19 M weights, read once per frame: reordering them every
  // step costs a large part of the ConvLSTM's time). Training must not follow.
  void PackForInference(PackTarget target);

 private:
  torch::Tensor Activate(const torch::Tensor& x) const;
  torch::Tensor Gates(const torch::Tensor& input);

  int64_t hidden_channels_;
  int64_t padding_;  // "same" padding of the gate convolution
  v1::LstmActivation activation_;
  torch::nn::Conv2d conv_{nullptr};
  PackedConv packed_gates_;
};
TORCH_MODULE(ConvLstmCell);

}  // namespace depth
