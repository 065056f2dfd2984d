#include "core/model/depth_net.h"

#include "core/data/depth_fill.h"
#include "core/geometry/camera.h"
#include "core/model/model_config.h"
#include "core/model/tensors.h"

namespace depth {

DepthNetImpl::DepthNetImpl(const v1::ModelConfig& config) : config_(config) {
  const bool completion = TakesSparseDepth(config);
  const bool prior = completion && config.classical_fill_prior();
  encoder_ =
      register_module("encoder", ResNetEncoder(3, completion ? config.sparse_stem_channels() : 0, prior ? 3 : 2));
  std::array<int64_t, 5> channels{};
  for (int i = 0; i < 5; ++i) channels[i] = kEncoderChannels[i];
  if (IsRecurrent(config)) {
    const int64_t hidden = config.lstm_hidden_channels();
    lstm_ = register_module(
        "lstm", ConvLstmCell(kEncoderChannels[4], hidden, config.lstm_kernel_size(), config.lstm_activation()));
    // The learned initial state starts at zero (paper Sec. IV-B, stage 1).
    const std::vector<int64_t> shape = {1, hidden, config.input_height() / 32, config.input_width() / 32};
    h0_ = register_parameter("initial_hidden", torch::zeros(shape));
    c0_ = register_parameter("initial_cell", torch::zeros(shape));
    channels[4] = hidden;
  }
  decoder_ = register_module("decoder", DepthDecoder(channels));
  if (prior) decoder_->ZeroHeads();
}

torch::Tensor DepthNetImpl::ClassicalFillPrior(const torch::Tensor& sparse_depth) const {
  torch::NoGradGuard no_grad;
  const torch::Tensor cpu = sparse_depth.detach().to(torch::kCPU, torch::kFloat32);
  std::vector<torch::Tensor> filled;
  ClassicalFillOptions options;
  options.nearest_for_scattered_points = config_.scattered_points_nearest_fill();
  for (int64_t b = 0; b < cpu.size(0); ++b)
    filled.push_back(MapToTensor(ClassicalFill(TensorToMap(cpu[b][0]), options)));
  return torch::stack(filled).to(sparse_depth.device(), sparse_depth.scalar_type());
}

torch::Tensor DepthNetImpl::DepthToLogit(const torch::Tensor& depth) const {
  // Inverse of DisparityToDepth followed by the sigmoid's inverse; a pixel without depth (0) gets
  // logit 0, i.e. the network alone decides there.
  const double min_disp = 1.0 / config_.max_depth_m(), max_disp = 1.0 / config_.min_depth_m();
  const torch::Tensor scaled = ((1.0 / depth.clamp_min(1e-3) - min_disp) / (max_disp - min_disp)).clamp(1e-4, 1 - 1e-4);
  return torch::where(depth > 0, torch::log(scaled / (1 - scaled)), torch::zeros_like(depth));
}

DepthNetOutput DepthNetImpl::forward(const torch::Tensor& image, const torch::Tensor& sparse_depth,
                                     const LstmState& state) {
  EncodedFrame encoded = Encode(image, sparse_depth, state);
  DepthNetOutput out;
  out.disparities = Decode(encoded);
  out.state = std::move(encoded.state);
  out.bottleneck = std::move(encoded.bottleneck);
  return out;
}

EncodedFrame DepthNetImpl::Encode(const torch::Tensor& image, const torch::Tensor& sparse_depth,
                                  const LstmState& state) {
  TORCH_CHECK(image.dim() == 4 && image.size(1) == 3, "DepthNet expects [B, 3, H, W] images, got ", image.sizes());
  TORCH_CHECK(image.size(2) == config_.input_height() && image.size(3) == config_.input_width(), "DepthNet expects ",
              config_.input_height(), "x", config_.input_width(), " input, got ", image.size(2), "x", image.size(3));
  // The convolutions' dtype: float32 in training, bfloat16 after PrepareModule for bf16 serving.
  // The sparse branch and the fill prior are computed in float32 and only their network input is cast.
  const torch::ScalarType dtype = ComputeDtype();
  EncodedFrame out;
  torch::Tensor sparse;
  if (TakesSparseDepth(config_)) {
    TORCH_CHECK(sparse_depth.defined(), "the completion setting needs sparse depth");
    TORCH_CHECK(sparse_depth.dim() == 4 && sparse_depth.size(1) == 1, "sparse depth must be [B, 1, H, W], got ",
                sparse_depth.sizes());
    const torch::Tensor metres = sparse_depth.to(torch::kFloat32);
    const torch::Tensor valid = (metres > 0).to(torch::kFloat32);
    const torch::Tensor scaled = metres / config_.sparse_depth_scale_m() * valid;
    if (config_.classical_fill_prior()) {
      const torch::Tensor fill = ClassicalFillPrior(metres);
      out.prior_logit = DepthToLogit(fill);
      sparse = torch::cat({scaled, valid, fill / config_.sparse_depth_scale_m()}, 1).to(dtype);
    } else {
      sparse = torch::cat({scaled, valid}, 1).to(dtype);
    }
  }
  out.features = encoder_->forward(image.to(dtype), sparse);
  if (recurrent()) {
    TORCH_CHECK(state.defined(), "a recurrent DepthNet needs a state: pass InitialState(batch) for a new sequence");
    out.bottleneck = out.features[4];
    auto [h, new_state] = lstm_->forward(out.features[4], state);
    out.features[4] = h.to(dtype);
    out.state = std::move(new_state);
  }
  return out;
}

std::vector<torch::Tensor> DepthNetImpl::Decode(const EncodedFrame& encoded, DepthDecoderImpl* decoder) {
  const double correction_scale = config_.fill_correction_scale() > 0 ? config_.fill_correction_scale() : 1.0;
  DepthDecoderImpl& d = decoder != nullptr ? *decoder : *decoder_;
  if (decoder == nullptr || d.ComputeDtype() == ComputeDtype()) {
    return d.forward(encoded.features, encoded.prior_logit, correction_scale);
  }
  std::vector<torch::Tensor> features;
  for (const torch::Tensor& f : encoded.features) features.push_back(f.to(d.ComputeDtype()));
  return d.forward(features, encoded.prior_logit, correction_scale);
}

std::array<int64_t, 5> DepthNetImpl::DecoderChannels() const {
  std::array<int64_t, 5> channels{};
  for (int i = 0; i < 5; ++i) channels[i] = kEncoderChannels[i];
  if (recurrent()) channels[4] = config_.lstm_hidden_channels();
  return channels;
}

torch::ScalarType DepthNetImpl::ComputeDtype() const { return decoder_->ComputeDtype(); }

LstmState DepthNetImpl::InitialState(int64_t batch) const {
  if (!recurrent()) return {};
  return {h0_.expand({batch, -1, -1, -1}), c0_.expand({batch, -1, -1, -1})};
}

LstmState DepthNetImpl::StateOrInitial(const LstmState& state, int64_t batch) const {
  if (!recurrent()) return {};
  return state.defined() ? state : InitialState(batch);
}

LstmState DepthNetImpl::StackStates(const std::vector<LstmState>& states) const {
  if (!recurrent()) return {};
  std::vector<LstmState> resolved;
  for (const LstmState& s : states) resolved.push_back(StateOrInitial(s, 1));
  return LstmState::Stack(resolved);
}

std::vector<StateTensor> DepthNetImpl::StateTensors(const LstmState& state) const {
  std::vector<StateTensor> out = state.Tensors();
  for (StateTensor& t : out) t.value = t.value.detach().to(torch::kCPU, torch::kFloat32).contiguous();
  return out;
}

absl::StatusOr<LstmState> DepthNetImpl::StateFromTensors(const std::vector<StateTensor>& tensors,
                                                         const torch::Device& device) const {
  if (!recurrent()) return absl::FailedPreconditionError("an image-based network keeps no state");
  const LstmState initial = InitialState(1);
  LstmState state;
  try {
    state = LstmState::FromTensors(tensors);
  } catch (const std::exception& e) {
    return absl::FailedPreconditionError(e.what());
  }
  if (state.h.sizes() != initial.h.sizes() || state.c.sizes() != initial.c.sizes()) {
    return absl::FailedPreconditionError("the state's shape does not fit this network");
  }
  return LstmState{state.h.to(device, torch::kFloat32), state.c.to(device, torch::kFloat32)};
}

torch::Tensor DepthNetImpl::ToDepth(const torch::Tensor& disparity) const {
  return DisparityToDepth(disparity, config_.min_depth_m(), config_.max_depth_m());
}

int64_t DepthNetImpl::Macs() const {
  const int64_t h = config_.input_height(), w = config_.input_width();
  int64_t macs = encoder_->Macs(h, w) + decoder_->Macs(h, w);
  if (recurrent()) macs += lstm_->Macs(h / 32, w / 32);
  return macs;
}

int64_t CountParameters(const torch::nn::Module& module) {
  int64_t n = 0;
  for (const auto& p : module.parameters()) n += p.numel();
  return n;
}

}  // namespace depth
