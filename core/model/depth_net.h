// DepthNet: one facade for the paper's three settings (supervised, self-supervised, completion)
// times two variants (image-based: encoder -> decoder; recurrent: encoder -> ConvLSTM -> decoder).
// One Step takes a batch of frames (plus sparse depth in completion) and a recurrent state and
// returns multi-scale disparities and the new state. Training and serving share this code path;
// it runs on whatever device and dtype the module and inputs are moved to.
#pragma once

#include <torch/torch.h>

#include <vector>

#include "absl/status/statusor.h"
#include "core/model/conv_lstm.h"
#include "core/model/depth_decoder.h"
#include "core/model/resnet_encoder.h"
#include "depth/v1/model.pb.h"

namespace depth {

struct DepthNetOutput {
  // Sigmoid disparities, index = decoder scale (0: full input resolution ... 3: 1/8).
  std::vector<torch::Tensor> disparities;
  // State after this frame; undefined for image-based models.
  LstmState state;
  // What the ConvLSTM read (the encoder's bottleneck features), for training's contraction probe;
  // undefined for image-based models.
  torch::Tensor bottleneck;
};

// A frame through the encoder (and the ConvLSTM): what the decoder reads.
struct EncodedFrame {
  std::vector<torch::Tensor> features;  // five levels, finest first; the ConvLSTM's output last (recurrent)
  torch::Tensor prior_logit;            // completion with a classical-fill prior, else undefined
  LstmState state;                      // after this frame; undefined for image-based models
  torch::Tensor bottleneck;             // what the ConvLSTM read; undefined for image-based models
};

class DepthNetImpl : public torch::nn::Module {
 public:
  // `config` must have passed ValidateModelConfig (after WithDefaults).
  explicit DepthNetImpl(const v1::ModelConfig& config);

  // image: [B, 3, H, W] RGB in [0, 1] at the configured resolution.
  // sparse_depth: [B, 1, H, W] metres, 0 = missing; required for COMPLETION, ignored otherwise.
  // state: the previous state (InitialState(B) for a new sequence); ignored if image-based.
  DepthNetOutput forward(const torch::Tensor& image, const torch::Tensor& sparse_depth = {},
                         const LstmState& state = {});

  // The learned initial state (H0, C0) broadcast to a batch of `batch` sequences. Gradients flow
  // into H0/C0 (training stage 1). Undefined for image-based models.
  LstmState InitialState(int64_t batch) const;
  // forward in its two halves, so that a decoder of the same shape (a session's adapted copy,
  // core/adapt/online_adapter.h) can answer from this network's encoder: forward(...) is
  // Decode(Encode(...)). decoder null: this network's own.
  EncodedFrame Encode(const torch::Tensor& image, const torch::Tensor& sparse_depth, const LstmState& state);
  std::vector<torch::Tensor> Decode(const EncodedFrame& encoded, DepthDecoderImpl* decoder = nullptr);
  // The channels of the five levels the decoder reads (DepthDecoder's constructor argument).
  std::array<int64_t, 5> DecoderChannels() const;
  // `state` itself, or the learned initial state where it is undefined (a new or reset sequence):
  // the one place that decides what "no state yet" means.
  LstmState StateOrInitial(const LstmState& state, int64_t batch = 1) const;
  // One batch of per-sequence states ([1, ...] each, undefined = initial), in order.
  LstmState StackStates(const std::vector<LstmState>& states) const;
  // A state of one sequence as named tensors (float32, CPU) for a snapshot, and back onto `device`:
  // StateFromTensors checks names and shapes against this network (FAILED_PRECONDITION otherwise).
  std::vector<StateTensor> StateTensors(const LstmState& state) const;
  absl::StatusOr<LstmState> StateFromTensors(const std::vector<StateTensor>& tensors,
                                             const torch::Device& device) const;

  // Depth in metres from sigmoid disparity, with the configured depth range.
  torch::Tensor ToDepth(const torch::Tensor& disparity) const;

  const v1::ModelConfig& config() const { return config_; }
  bool recurrent() const { return !lstm_.is_empty(); }

  ResNetEncoder& encoder() { return encoder_; }
  ConvLstmCell& lstm() { return lstm_; }
  DepthDecoder& decoder() { return decoder_; }
  // [1, hidden, H/32, W/32] each; undefined for image-based models.
  torch::Tensor& initial_hidden() { return h0_; }
  torch::Tensor& initial_cell() { return c0_; }

  int64_t Macs() const;
  // The dtype the convolutions run in (float32; bfloat16 after PrepareModule for bf16).
  torch::ScalarType ComputeDtype() const;

  // Completion with classical_fill_prior: ClassicalFill of each sparse map ([B, 1, H, W] metres; the
  // version the config names, see scattered_points_nearest_fill), on the CPU (OpenCV), returned on the
  // input's device; and a depth map as the disparity heads' logit.
  torch::Tensor ClassicalFillPrior(const torch::Tensor& sparse_depth) const;
  torch::Tensor DepthToLogit(const torch::Tensor& depth) const;

 private:
  v1::ModelConfig config_;
  ResNetEncoder encoder_{nullptr};
  ConvLstmCell lstm_{nullptr};
  torch::Tensor h0_, c0_;
  DepthDecoder decoder_{nullptr};
};
TORCH_MODULE(DepthNet);

// Number of elements over all parameters of a module (buffers excluded).
int64_t CountParameters(const torch::nn::Module& module);

}  // namespace depth
