#include "core/adapt/online_adapter.h"

#include <cmath>
#include <cstring>
#include <limits>
#include <set>
#include <utility>

#include "absl/strings/str_cat.h"
#include "core/geometry/camera.h"
#include "core/losses/objectives.h"
#include "core/model/model_config.h"
#include "core/model/tensors.h"
#include "core/util/status.h"

namespace depth {

DecoderWeights CopyDecoderWeights(DepthNetImpl& net) {
  torch::NoGradGuard no_grad;
  DecoderWeights out;
  for (const auto& p : net.decoder()->named_parameters()) {
    out[p.key()] = p.value().detach().to(torch::kCPU, torch::kFloat32).clone();
  }
  return out;
}

namespace {

// The decoder level a weight belongs to: N of "upconv_N_*" and "dispconv_N" (0: full resolution).
int DecoderLevel(const std::string& name) {
  for (const char* prefix : {"upconv_", "dispconv_"}) {
    const size_t n = std::strlen(prefix);
    if (name.compare(0, n, prefix) == 0 && name.size() > n) return name[n] - '0';
  }
  return 99;
}

// A float32 decoder of `net`'s shape with `weights` (by name) over `initial`.
DepthDecoder DecoderWith(DepthNetImpl& net, const DecoderWeights& initial,
                         const std::map<std::string, torch::Tensor>& weights) {
  torch::NoGradGuard no_grad;
  DepthDecoder decoder(net.DecoderChannels());
  for (auto& p : decoder->named_parameters()) {
    auto it = weights.find(p.key());
    p.value().copy_(it != weights.end() ? it->second : initial.at(p.key()));
  }
  return decoder;
}

int64_t TensorBytes(const torch::Tensor& t) {
  return t.defined() ? t.numel() * static_cast<int64_t>(t.element_size()) : 0;
}

CameraIntrinsics CameraOf(const AdaptationSnapshot::FrameMeta& meta) { return meta.camera; }

}  // namespace

absl::StatusOr<std::unique_ptr<OnlineAdapter>> OnlineAdapter::Create(DepthNet net,
                                                                     std::shared_ptr<const DecoderWeights> initial,
                                                                     PoseNet pose, InferencePrecision precision,
                                                                     const AdaptationOptions& options) {
  DEPTH_RETURN_IF_ERROR(ValidateAdaptationOptions(options));
  if (net.is_empty() || initial == nullptr) return absl::InvalidArgumentError("adaptation needs a network");
  // Every weight of this network's decoder, of its shape: anything else is another model's.
  DepthDecoder probe(net->DecoderChannels());
  for (const auto& p : probe->named_parameters()) {
    auto it = initial->find(p.key());
    if (it == initial->end() || !it->second.sizes().equals(p.value().sizes())) {
      return absl::InvalidArgumentError(absl::StrCat("adaptation: the initial weights lack decoder weight ", p.key()));
    }
  }
  if (pose.is_empty() && net->config().setting() != v1::COMPLETION) {
    return absl::FailedPreconditionError(
        "adaptation needs a pose network in the model file (view synthesis), or a completion model");
  }
  return std::unique_ptr<OnlineAdapter>(
      new OnlineAdapter(std::move(net), std::move(initial), std::move(pose), precision, options));
}

OnlineAdapter::OnlineAdapter(DepthNet net, std::shared_ptr<const DecoderWeights> initial, PoseNet pose,
                             InferencePrecision precision, const AdaptationOptions& options)
    : net_(std::move(net)),
      initial_(std::move(initial)),
      pose_(std::move(pose)),
      precision_(precision),
      options_(options),
      last_loss_(std::numeric_limits<double>::quiet_NaN()) {
  if (!pose_.is_empty()) pose_->eval();
  for (const auto& [name, value] : *initial_)
    if (DecoderLevel(name) < options_.adapted_levels) adapted_names_.push_back(name);
  absl::MutexLock step(&step_mutex_);
  BuildWorkLocked();
  absl::MutexLock lock(&mutex_);
  CountBytesLocked();
}

void OnlineAdapter::BuildWorkLocked() {
  work_ = DecoderWith(*net_, *initial_, {});
  work_->train();
  trainable_.clear();
  exp_avg_.clear();
  exp_avg_sq_.clear();
  adam_step_ = 0;
  for (auto& p : work_->named_parameters()) {
    const bool adapted = DecoderLevel(p.key()) < options_.adapted_levels;
    p.value().set_requires_grad(adapted);
    if (!adapted) continue;
    trainable_[p.key()] = p.value();
    exp_avg_[p.key()] = torch::zeros_like(p.value());
    exp_avg_sq_[p.key()] = torch::zeros_like(p.value());
  }
}

void OnlineAdapter::ClearLocked() {
  ++generation_;
  next_index_ = 0;
  frames_seen_ = 0;
  window_.clear();
  queued_.clear();
  answering_weights_.reset();
  answering_.reset();
  steps_ = 0;
  last_loss_ = std::numeric_limits<double>::quiet_NaN();
  step_done_.SignalAll();
}

void OnlineAdapter::Reset() {
  absl::MutexLock step(&step_mutex_);
  BuildWorkLocked();
  absl::MutexLock lock(&mutex_);
  ClearLocked();
  CountBytesLocked();
}

int64_t OnlineAdapter::next_index() const {
  absl::MutexLock lock(&mutex_);
  return next_index_;
}

int64_t OnlineAdapter::steps() const {
  absl::MutexLock lock(&mutex_);
  return steps_;
}

double OnlineAdapter::last_loss() const {
  absl::MutexLock lock(&mutex_);
  return last_loss_;
}

bool OnlineAdapter::ReadyForLocked(int64_t index) const {
  for (const Step& s : queued_) {
    if (s.effect_index > index) break;
    if (!s.weights) return false;
  }
  return true;
}

bool OnlineAdapter::ReadyFor(int64_t index) const {
  absl::MutexLock lock(&mutex_);
  return ReadyForLocked(index);
}

bool OnlineAdapter::WaitReady(int64_t index, absl::Duration timeout) const {
  const absl::Time deadline = absl::Now() + timeout;
  absl::MutexLock lock(&mutex_);
  while (!ReadyForLocked(index)) {
    if (step_done_.WaitWithDeadline(&mutex_, deadline) && !ReadyForLocked(index)) return false;
  }
  return true;
}

absl::StatusOr<OnlineAdapter::Answering> OnlineAdapter::DecoderFor(int64_t index) {
  absl::MutexLock lock(&mutex_);
  if (!ReadyForLocked(index)) {
    return absl::FailedPreconditionError(
        absl::StrCat("adaptation: the step that answers frame ", index, " has not run yet"));
  }
  while (!queued_.empty() && queued_.front().effect_index <= index) {
    answering_weights_ = std::move(queued_.front().weights);
    answering_ = std::move(queued_.front().decoder);
    queued_.pop_front();
  }
  CountBytesLocked();
  return Answering{answering_, generation_};
}

bool OnlineAdapter::Observe(AdaptationFrame frame, uint64_t generation) {
  absl::MutexLock lock(&mutex_);
  if (generation != generation_) return false;  // reset while the frame was in the forward pass
  frame.index = next_index_++;
  window_.push_back(std::move(frame));
  while (static_cast<int>(window_.size()) > options_.window_frames) window_.pop_front();
  ++frames_seen_;
  bool due = false;
  if (window_.size() >= 3 && frames_seen_ % options_.every_n_frames == 0) {
    Step step;
    step.effect_index = window_.back().index + options_.lag_frames;
    step.frames.assign(window_.begin(), window_.end());
    queued_.push_back(std::move(step));
    due = true;
  }
  CountBytesLocked();
  return due;
}

bool OnlineAdapter::StepDue() const {
  absl::MutexLock lock(&mutex_);
  for (const Step& s : queued_)
    if (!s.weights) return true;
  return false;
}

torch::Tensor OnlineAdapter::StepLoss(const std::vector<AdaptationFrame>& window, EncodedFrame* encoded_out) {
  const v1::ModelConfig& config = net_->config();
  LossOptions loss_options;
  loss_options.min_depth = config.min_depth_m();
  loss_options.max_depth = config.max_depth_m();
  loss_options.automask_tie_noise = false;  // answers must not depend on a shared random generator

  // Every frame of the window with both neighbours in it is a target, all in one batch.
  std::vector<torch::Tensor> targets, previous, next, sparse, K;
  std::vector<LstmState> states;
  for (size_t i = 1; i + 1 < window.size(); ++i) {
    const AdaptationFrame& t = window[i];
    targets.push_back(t.image);
    previous.push_back(window[i - 1].image);
    next.push_back(window[i + 1].image);
    states.push_back(t.state_before);
    const CameraIntrinsics& k = t.camera;
    K.push_back(IntrinsicsMatrix(NormalizedIntrinsics{static_cast<float>(k.fx_norm()), static_cast<float>(k.fy_norm()),
                                                      static_cast<float>(k.cx_norm()), static_cast<float>(k.cy_norm())},
                                 t.image.size(3), t.image.size(2))
                    .unsqueeze(0));
    if (t.sparse.defined()) sparse.push_back(t.sparse);
  }
  const torch::Tensor target = torch::cat(targets);
  torch::Tensor input_sparse, held_out;
  if (!sparse.empty() && sparse.size() == targets.size()) {
    // Every other point down each image column (for a scan's lines: the lines between the kept ones,
    // as held-out evaluation drops LiDAR rings) is kept out of the input and learned; the halves
    // swap from step to step.
    const torch::Tensor all = torch::cat(sparse);
    const torch::Tensor valid = all > 0;
    const torch::Tensor rank = valid.to(torch::kInt32).cumsum(2);
    const torch::Tensor hold = valid & (rank.remainder(2) == window.back().index % 2);
    held_out = torch::where(hold, all, torch::zeros_like(all));
    input_sparse = torch::where(hold, torch::zeros_like(all), all);
  } else if (TakesSparseDepth(config)) {
    input_sparse = torch::zeros({target.size(0), 1, target.size(2), target.size(3)});
  }
  EncodedFrame encoded;
  {
    torch::NoGradGuard no_grad;
    encoded = net_->Encode(PrepareInput(target, precision_), input_sparse, net_->StackStates(states));
  }
  const std::vector<torch::Tensor> disparities = net_->Decode(encoded, work_.get());
  *encoded_out = encoded;

  torch::Tensor loss = torch::zeros({}, torch::kFloat32);
  if (!pose_.is_empty()) {
    ViewSynthesisBatch batch;
    batch.target = target;
    const torch::Tensor prev = torch::cat(previous), nxt = torch::cat(next);
    batch.sources = {prev, nxt};
    {
      torch::NoGradGuard no_grad;
      const torch::Tensor t = PrepareInput(target, precision_);
      batch.target_to_source = {pose_->TargetToSource(t, PrepareInput(prev, precision_), -1),
                                pose_->TargetToSource(t, PrepareInput(nxt, precision_), +1)};
    }
    batch.K = torch::cat(K);
    batch.inv_K = torch::inverse(batch.K);
    loss = loss + SelfSupervisedLoss(disparities, batch, loss_options).total;
  }
  if (held_out.defined()) {
    const double weight = pose_.is_empty() ? 1.0 : options_.sparse_weight;
    loss = loss + weight * SupervisedLoss(disparities, held_out, loss_options).berhu;
  }
  if (options_.anchor_weight > 0) {
    torch::Tensor drift = torch::zeros({}, torch::kFloat32);
    int64_t n = 0;
    for (const auto& [name, w] : trainable_) {
      drift = drift + (w - initial_->at(name)).pow(2).sum();
      n += w.numel();
    }
    loss = loss + options_.anchor_weight * drift / static_cast<double>(n);
  }
  return loss;
}

std::shared_ptr<DepthDecoderImpl> OnlineAdapter::AnsweringDecoder(const Weights& adapted) {
  DepthDecoder decoder = DecoderWith(*net_, *initial_, adapted);
  decoder->eval();
  PrepareModule(*decoder, precision_);
  return decoder.ptr();
}

absl::Status OnlineAdapter::RunStep() {
  absl::MutexLock step_lock(&step_mutex_);
  std::vector<AdaptationFrame> frames;
  int64_t effect_index = 0;
  uint64_t generation = 0;
  {
    absl::MutexLock lock(&mutex_);
    const Step* due = nullptr;
    for (const Step& s : queued_) {
      if (!s.weights) {
        due = &s;
        break;
      }
    }
    if (due == nullptr) return absl::OkStatus();
    frames = due->frames;
    effect_index = due->effect_index;
    generation = generation_;
  }
  double loss_value = 0;
  Weights after;
  std::shared_ptr<DepthDecoderImpl> decoder;
  DEPTH_RETURN_IF_ERROR(CallGuarded("adaptation step", [&] {
    std::vector<torch::Tensor> params;
    for (auto& [name, w] : trainable_) {
      w.mutable_grad() = torch::Tensor();
      params.push_back(w);
    }
    EncodedFrame encoded;
    const torch::Tensor loss = StepLoss(frames, &encoded);
    const std::vector<torch::Tensor> grads = torch::autograd::grad({loss}, params, {}, false, false, true);
    loss_value = loss.item<double>();
    // Adam (Kingma & Ba), written out so that its state is plain tensors a snapshot carries.
    torch::NoGradGuard no_grad;
    constexpr double kBeta1 = 0.9, kBeta2 = 0.999, kEps = 1e-8;
    ++adam_step_;
    const double c1 = 1 - std::pow(kBeta1, static_cast<double>(adam_step_));
    const double c2 = 1 - std::pow(kBeta2, static_cast<double>(adam_step_));
    size_t i = 0;
    for (auto& [name, w] : trainable_) {
      const torch::Tensor& g = grads[i++];
      if (!g.defined()) continue;
      exp_avg_[name].mul_(kBeta1).add_(g, 1 - kBeta1);
      exp_avg_sq_[name].mul_(kBeta2).addcmul_(g, g, 1 - kBeta2);
      const torch::Tensor denom = (exp_avg_sq_[name] / c2).sqrt_().add_(kEps);
      w.addcdiv_(exp_avg_[name], denom, -options_.learning_rate / c1);
    }
    for (const auto& [name, w] : trainable_) after[name] = w.detach().clone();
    decoder = AnsweringDecoder(after);
    // One pass here, on a frame of the step's size: its kernels' first-use set-up (the int8
    // convolutions' plans) happens on the worker, not in a session's frame.
    EncodedFrame one;
    for (const torch::Tensor& f : encoded.features) one.features.push_back(f.narrow(0, 0, 1));
    if (encoded.prior_logit.defined()) one.prior_logit = encoded.prior_logit.narrow(0, 0, 1);
    (void)net_->Decode(one, decoder.get());
  }));
  absl::MutexLock lock(&mutex_);
  if (generation != generation_) return absl::OkStatus();  // reset meanwhile: Reset rebuilt the weights
  for (Step& s : queued_) {
    if (s.effect_index == effect_index && !s.weights) {
      s.weights = std::move(after);
      s.decoder = std::move(decoder);
      break;
    }
  }
  ++steps_;
  last_loss_ = loss_value;
  CountBytesLocked();
  step_done_.SignalAll();
  return absl::OkStatus();
}

void OnlineAdapter::CountBytesLocked() {
  int64_t bytes = 0;
  auto weights = [&](const Weights& w) {
    for (const auto& [name, t] : w) bytes += TensorBytes(t);
  };
  // The optimiser's copy and its two moments (read without step_mutex_: only sizes, fixed at build).
  for (const std::string& name : adapted_names_) bytes += 3 * TensorBytes(initial_->at(name));
  if (answering_weights_) weights(*answering_weights_);
  std::set<int64_t> frames;
  auto frame = [&](const AdaptationFrame& f) {
    if (!frames.insert(f.index).second) return;
    bytes +=
        TensorBytes(f.image) + TensorBytes(f.sparse) + TensorBytes(f.state_before.h) + TensorBytes(f.state_before.c);
  };
  for (const AdaptationFrame& f : window_) frame(f);
  for (const Step& s : queued_) {
    for (const AdaptationFrame& f : s.frames) frame(f);
    if (s.weights) weights(*s.weights);
  }
  // A packed answering decoder holds about the adapted weights again (its other weights too, packed).
  if (answering_ != nullptr) {
    for (const auto& p : answering_->parameters()) bytes += TensorBytes(p);
  }
  bytes_.store(bytes, std::memory_order_relaxed);
}

AdaptationSnapshot OnlineAdapter::Save() const {
  absl::MutexLock step_lock(&step_mutex_);
  absl::MutexLock lock(&mutex_);
  AdaptationSnapshot out;
  out.options = options_;
  out.next_index = next_index_;
  out.frames_seen = frames_seen_;
  out.steps = steps_;
  out.adam_step = adam_step_;
  auto add = [&](std::string name, const torch::Tensor& t) {
    out.tensors.push_back({std::move(name), t.detach().to(torch::kCPU, torch::kFloat32).contiguous()});
  };
  for (const auto& [name, w] : trainable_) {
    add("trainable." + name, w);
    add("exp_avg." + name, exp_avg_.at(name));
    add("exp_avg_sq." + name, exp_avg_sq_.at(name));
  }
  if (answering_weights_) {
    out.answering = true;
    for (const auto& [name, w] : *answering_weights_) add("answering." + name, w);
  }
  std::set<int64_t> saved;
  auto frame = [&](const AdaptationFrame& f) {
    if (!saved.insert(f.index).second) return;
    const std::string prefix = absl::StrCat("frame.", f.index, ".");
    add(prefix + "image", f.image);
    if (f.sparse.defined()) add(prefix + "sparse", f.sparse);
    if (f.state_before.defined()) {
      add(prefix + "hidden", f.state_before.h);
      add(prefix + "cell", f.state_before.c);
    }
    out.frames.push_back({f.index, f.camera});
  };
  for (const AdaptationFrame& f : window_) {
    frame(f);
    out.window.push_back(f.index);
  }
  for (size_t k = 0; k < queued_.size(); ++k) {
    const Step& s = queued_[k];
    AdaptationSnapshot::StepMeta meta{s.effect_index, {}, s.weights.has_value()};
    for (const AdaptationFrame& f : s.frames) {
      frame(f);
      meta.frame_indices.push_back(f.index);
    }
    if (s.weights) {
      for (const auto& [name, w] : *s.weights) add(absl::StrCat("step.", k, ".", name), w);
    }
    out.queued.push_back(std::move(meta));
  }
  return out;
}

absl::Status OnlineAdapter::Restore(const AdaptationSnapshot& snapshot) {
  std::map<std::string, torch::Tensor> tensors;
  for (const StateTensor& t : snapshot.tensors) tensors[t.name] = t.value;
  auto take = [&](const std::string& name, const torch::Tensor& like) -> absl::StatusOr<torch::Tensor> {
    auto it = tensors.find(name);
    if (it == tensors.end()) return absl::InvalidArgumentError(absl::StrCat("adaptation state lacks ", name));
    if (like.defined() && !it->second.sizes().equals(like.sizes())) {
      return absl::InvalidArgumentError(absl::StrCat("adaptation state's ", name, " has the wrong shape"));
    }
    return it->second.to(torch::kFloat32);
  };
  auto weights = [&](const std::string& prefix) -> absl::StatusOr<Weights> {
    Weights w;
    for (const std::string& name : adapted_names_) {
      DEPTH_ASSIGN_OR_RETURN(w[name], take(prefix + name, initial_->at(name)));
    }
    return w;
  };
  const int64_t h = net_->config().input_height(), w = net_->config().input_width();
  const torch::Tensor image_like = torch::empty({1, 3, h, w});
  const LstmState initial_state = net_->InitialState(1);
  std::map<int64_t, AdaptationFrame> frames;
  for (const AdaptationSnapshot::FrameMeta& meta : snapshot.frames) {
    AdaptationFrame f;
    f.index = meta.index;
    f.camera = CameraOf(meta);
    const std::string prefix = absl::StrCat("frame.", meta.index, ".");
    DEPTH_ASSIGN_OR_RETURN(f.image, take(prefix + "image", image_like));
    if (tensors.count(prefix + "sparse")) {
      DEPTH_ASSIGN_OR_RETURN(f.sparse, take(prefix + "sparse", torch::empty({1, 1, h, w})));
    }
    if (tensors.count(prefix + "hidden")) {
      DEPTH_ASSIGN_OR_RETURN(f.state_before.h, take(prefix + "hidden", initial_state.h));
      DEPTH_ASSIGN_OR_RETURN(f.state_before.c, take(prefix + "cell", initial_state.c));
    }
    frames[meta.index] = std::move(f);
  }
  auto frame = [&](int64_t index) -> absl::StatusOr<AdaptationFrame> {
    auto it = frames.find(index);
    if (it == frames.end()) return absl::InvalidArgumentError(absl::StrCat("adaptation state lacks frame ", index));
    return it->second;
  };
  DEPTH_ASSIGN_OR_RETURN(Weights trainable, weights("trainable."));
  DEPTH_ASSIGN_OR_RETURN(Weights exp_avg, weights("exp_avg."));
  DEPTH_ASSIGN_OR_RETURN(Weights exp_avg_sq, weights("exp_avg_sq."));
  std::optional<Weights> answering;
  if (snapshot.answering) {
    DEPTH_ASSIGN_OR_RETURN(answering, weights("answering."));
  }
  std::deque<AdaptationFrame> window;
  for (int64_t index : snapshot.window) {
    DEPTH_ASSIGN_OR_RETURN(AdaptationFrame f, frame(index));
    window.push_back(std::move(f));
  }
  std::deque<Step> queued;
  for (size_t k = 0; k < snapshot.queued.size(); ++k) {
    const AdaptationSnapshot::StepMeta& meta = snapshot.queued[k];
    Step s;
    s.effect_index = meta.effect_index;
    for (int64_t index : meta.frame_indices) {
      DEPTH_ASSIGN_OR_RETURN(AdaptationFrame f, frame(index));
      s.frames.push_back(std::move(f));
    }
    if (meta.ran) {
      DEPTH_ASSIGN_OR_RETURN(s.weights, weights(absl::StrCat("step.", k, ".")));
    }
    queued.push_back(std::move(s));
  }
  std::shared_ptr<DepthDecoderImpl> answering_decoder;
  DEPTH_RETURN_IF_ERROR(CallGuarded("adaptation restore", [&] {
    if (answering) answering_decoder = AnsweringDecoder(*answering);
    for (Step& s : queued)
      if (s.weights) s.decoder = AnsweringDecoder(*s.weights);
  }));

  absl::MutexLock step_lock(&step_mutex_);
  BuildWorkLocked();
  {
    torch::NoGradGuard no_grad;
    for (auto& [name, value] : trainable_) value.copy_(trainable.at(name));
  }
  exp_avg_ = std::move(exp_avg);
  exp_avg_sq_ = std::move(exp_avg_sq);
  adam_step_ = snapshot.adam_step;
  absl::MutexLock lock(&mutex_);
  ClearLocked();
  next_index_ = snapshot.next_index;
  frames_seen_ = snapshot.frames_seen;
  steps_ = snapshot.steps;
  window_ = std::move(window);
  queued_ = std::move(queued);
  answering_weights_ = std::move(answering);
  answering_ = std::move(answering_decoder);
  CountBytesLocked();
  return absl::OkStatus();
}

}  // namespace depth
