#include "core/train/trainer.h"

#include <ATen/CPUGeneratorImpl.h>
#include <ATen/autocast_mode.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <ctime>
#include <filesystem>
#include <sstream>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/eval/evaluator.h"
#include "core/model/checkpoint.h"
#include "core/model/inference_precision.h"
#include "core/model/model_config.h"
#include "core/train/state_contraction.h"
#include "core/util/random.h"
#include "core/util/status.h"

namespace depth {
namespace fs = std::filesystem;
namespace {

// Copies `from`'s parameters and buffers into `to`: a network with the same layers, or a completion
// network started from a camera-only one, where every tensor of `from` exists in `to` with the same
// shape or, where completion gives part of the image stem's channels to the sparse stem, a smaller
// one (its leading slice is copied); the layers only completion has (the sparse-depth stem, the
// fill prior's) keep their initialisation. Returns how many tensors were copied.
absl::StatusOr<int> CopySharedWeights(const torch::nn::Module& from, torch::nn::Module& to) {
  torch::NoGradGuard no_grad;
  auto params = to.named_parameters(), buffers = to.named_buffers();
  int copied = 0;
  for (const auto& dict : {from.named_parameters(), from.named_buffers()}) {
    for (const auto& item : dict) {
      torch::Tensor* target = params.find(item.key());
      if (target == nullptr) target = buffers.find(item.key());
      bool fits = target != nullptr && target->dim() == item.value().dim();
      for (int64_t d = 0; fits && d < target->dim(); ++d) fits = target->size(d) <= item.value().size(d);
      if (!fits) {
        return absl::FailedPreconditionError(
            absl::StrCat("the checkpoint's tensor ", item.key(), " has no tensor of its shape in the new network"));
      }
      torch::Tensor source = item.value();
      for (int64_t d = 0; d < target->dim(); ++d) source = source.narrow(d, 0, target->size(d));
      target->copy_(source);
      ++copied;
    }
  }
  return copied;
}

std::string UtcNow() {
  const std::time_t t = std::time(nullptr);
  char buf[32];
  std::strftime(buf, sizeof(buf), "%Y-%m-%dT%H:%M:%SZ", std::gmtime(&t));
  return buf;
}

torch::Tensor BytesToTensor(const std::string& bytes) {
  torch::Tensor t = torch::empty({static_cast<int64_t>(bytes.size())}, torch::kUInt8);
  std::memcpy(t.data_ptr(), bytes.data(), bytes.size());
  return t;
}

std::string TensorToBytes(const torch::Tensor& t) {
  torch::Tensor c = t.contiguous();
  return std::string(static_cast<const char*>(c.data_ptr()), static_cast<size_t>(c.numel()));
}

std::string FormatDuration(double s) {
  const int64_t total = static_cast<int64_t>(s);
  return total >= 3600 ? absl::StrFormat("%dh%02dm", total / 3600, (total / 60) % 60)
                       : absl::StrFormat("%dm%02ds", total / 60, total % 60);
}

double Item(const torch::Tensor& t) { return t.defined() ? t.item<double>() : 0.0; }

// Lanes [first, first + count) of a batched state (a view), and lanes of several parts in order.
LstmState Lanes(const LstmState& s, int64_t first, int64_t count) {
  if (first == 0 && count == s.h.size(0)) return s;
  return {s.h.narrow(0, first, count), s.c.narrow(0, first, count)};
}

LstmState ConcatLanes(const std::vector<LstmState>& parts) {
  if (parts.size() == 1) return parts.front();
  std::vector<torch::Tensor> h, c;
  for (const LstmState& s : parts) {
    h.push_back(s.h);
    c.push_back(s.c);
  }
  return {torch::cat(h, 0), torch::cat(c, 0)};
}

// precision "bf16": LibTorch's CPU autocast for the scope's forward passes (what
// torch.autocast("cpu", dtype=torch.bfloat16) does in Python).
class AutocastScope {
 public:
  explicit AutocastScope(bool enabled)
      : enabled_(enabled),
        was_enabled_(at::autocast::is_cpu_enabled()),
        dtype_(at::autocast::get_autocast_cpu_dtype()) {
    if (!enabled_) return;
    at::autocast::set_autocast_cpu_dtype(at::kBFloat16);
    at::autocast::set_cpu_enabled(true);
    at::autocast::increment_nesting();
  }
  ~AutocastScope() {
    if (!enabled_) return;
    at::autocast::set_cpu_enabled(was_enabled_);
    at::autocast::set_autocast_cpu_dtype(dtype_);
    if (at::autocast::decrement_nesting() == 0) at::autocast::clear_cache();
  }
  AutocastScope(const AutocastScope&) = delete;
  AutocastScope& operator=(const AutocastScope&) = delete;

 private:
  bool enabled_, was_enabled_;
  at::ScalarType dtype_;
};

torch::Tensor Float32(const torch::Tensor& t) { return t.defined() ? t.to(torch::kFloat32) : t; }

}  // namespace

absl::StatusOr<std::unique_ptr<Trainer>> Trainer::Create(const v1::TrainingConfig& config, SourceList train,
                                                         SourceList validation,
                                                         std::shared_ptr<DistributedGroup> group) {
  DEPTH_RETURN_IF_ERROR(ValidateTrainingConfig(config));
  std::unique_ptr<Trainer> t(new Trainer());
  t->config_ = config;
  t->group_ = group ? std::move(group) : std::shared_ptr<DistributedGroup>(DistributedGroup::Single());
  t->train_ = std::move(train);
  t->validation_ = std::move(validation);
  for (const auto& s : t->train_) t->train_lengths_.push_back(s->num_frames());
  DEPTH_RETURN_IF_ERROR(CallGuarded("device", [&] { t->device_ = torch::Device(config.device()); }));
  if (t->device_.is_cuda() && !torch::cuda::is_available()) {
    return absl::FailedPreconditionError(
        absl::StrCat("device ", config.device(), " requested but CUDA is not available"));
  }
  if (config.precision() == "bf16") {
    if (t->device_.is_cuda()) return absl::InvalidArgumentError("precision bf16 is a CPU mode; use fp32 on CUDA");
    DEPTH_RETURN_IF_ERROR(CheckPrecisionSupported(InferencePrecision::kBFloat16));
  }
  DEPTH_RETURN_IF_ERROR(CallGuarded("building the networks", [&] {
    torch::manual_seed(config.seed());
    t->net_ = DepthNet(config.model());
    t->net_->to(t->device_);
    if (config.model().setting() != v1::SUPERVISED || config.view_synthesis_weight() > 0) {
      t->pose_ = PoseNet();
      t->pose_->to(t->device_);
    }
  }));
  if (!config.init_checkpoint().empty()) {
    const std::string& path = config.init_checkpoint();
    DEPTH_ASSIGN_OR_RETURN(LoadedCheckpoint ck, LoadCheckpoint(path, t->device_));
    // A camera-only pre-training may start a completion model with the same layers otherwise.
    v1::ModelConfig as_camera_only = config.model();
    as_camera_only.set_setting(ck.header.model().setting());
    for (auto clear : {&v1::ModelConfig::clear_classical_fill_prior, &v1::ModelConfig::clear_fill_correction_scale,
                       &v1::ModelConfig::clear_scattered_points_nearest_fill})
      (as_camera_only.*clear)();
    const bool camera_to_completion = TakesSparseDepth(config.model()) && !TakesSparseDepth(ck.header.model()) &&
                                      SameDepthNetwork(ck.header.model(), as_camera_only);
    if (!SameDepthNetwork(ck.header.model(), config.model()) && !camera_to_completion) {
      return absl::FailedPreconditionError(
          absl::StrCat("init_checkpoint ", path, " holds a different depth network than the config: {",
                       ck.header.model().ShortDebugString(), "} against {", config.model().ShortDebugString(), "}"));
    }
    if (!t->pose_.is_empty() && ck.pose.is_empty() && !config.pose_only()) {
      return absl::FailedPreconditionError(absl::StrCat(
          "init_checkpoint ", path, " has no pose network (a serving export?): use a training checkpoint"));
    }
    // Copied into the network built above, which keeps this config's setting for its checkpoints.
    DEPTH_ASSIGN_OR_RETURN(int copied, CopySharedWeights(*ck.net, *t->net_));
    if (camera_to_completion) {
      std::printf("init_checkpoint %s: %d of %zu tensors copied; the completion-only layers start fresh\n",
                  path.c_str(), copied, t->net_->named_parameters().size() + t->net_->named_buffers().size());
    }
    if (!t->pose_.is_empty() && !ck.pose.is_empty()) t->pose_ = ck.pose;
  }
  if (config.pose_only()) {
    // The depth network is fixed: no gradient, and its batch norm keeps the statistics it had.
    for (torch::Tensor& p : t->net_->parameters()) p.set_requires_grad(false);
  }
  t->loss_options_.ssim_weight = config.ssim_weight();
  t->loss_options_.smoothness_weight = config.smoothness_weight();
  t->loss_options_.sparse_ramp_steps = config.sparse_ramp_steps();
  t->loss_options_.automask = !config.disable_automask();
  t->loss_options_.supervised_term =
      config.supervised_loss() == "log_l1" ? SupervisedTerm::kLogL1 : SupervisedTerm::kBerHu;
  t->loss_options_.min_depth = config.model().min_depth_m();
  t->loss_options_.max_depth = config.model().max_depth_m();
  t->BuildOptimizer();
  // Check that every epoch has batches before spending time on the first one.
  for (int stage : {1, 2}) {
    if ((stage == 1 ? t->Stage1EpochCount() : t->Stage2EpochCount()) == 0) continue;
    DEPTH_ASSIGN_OR_RETURN(std::vector<BatchSpec> plan, t->EpochPlan(stage, 0));
    if (plan.empty()) {
      return absl::FailedPreconditionError(absl::StrCat(
          "stage ", stage, " has no batches: too few frames for batch size ", t->GlobalBatchSize(),
          t->group_->world_size() > 1 ? " (all ranks)" : "", stage == 2 ? " and sub-sequence length" : ""));
    }
  }
  DEPTH_RETURN_IF_ERROR(t->BroadcastWeights());
  return t;
}

std::vector<torch::Tensor> Trainer::TrainedParameters() const {
  std::vector<torch::Tensor> params;
  if (!config_.pose_only()) params = net_->parameters();
  if (!pose_.is_empty()) {
    for (const torch::Tensor& p : pose_->parameters()) params.push_back(p);
  }
  return params;
}

absl::Status Trainer::BroadcastWeights() {
  if (group_->world_size() == 1) return absl::OkStatus();
  std::vector<torch::Tensor> tensors;
  for (const torch::Tensor& p : TrainedParameters()) tensors.push_back(p.detach());
  for (const torch::Tensor& b : net_->buffers()) tensors.push_back(b);
  if (!pose_.is_empty()) {
    for (const torch::Tensor& b : pose_->buffers()) tensors.push_back(b);
  }
  return group_->Broadcast(tensors);
}

absl::Status Trainer::AverageBuffers() {
  if (group_->world_size() == 1) return absl::OkStatus();
  std::vector<torch::Tensor> floating;
  auto add = [&](const std::vector<torch::Tensor>& buffers) {
    // Running mean and variance; num_batches_tracked (an integer) is the same on every rank.
    for (const torch::Tensor& b : buffers) {
      if (b.is_floating_point()) floating.push_back(b);
    }
  };
  add(net_->buffers());
  if (!pose_.is_empty()) add(pose_->buffers());
  return group_->AllReduceMean(floating);
}

void Trainer::BuildOptimizer() {
  optimizer_ =
      std::make_unique<torch::optim::Adam>(TrainedParameters(), torch::optim::AdamOptions(config_.learning_rate()));
}

void Trainer::SetInitialStateTrainable(bool trainable) {
  if (!net_->recurrent() || config_.pose_only()) return;
  for (torch::Tensor* p : {&net_->initial_hidden(), &net_->initial_cell()}) {
    p->set_requires_grad(trainable);
    // No gradient at all (not a zero one): Adam would otherwise keep moving it on stage-1 momentum.
    if (!trainable) p->mutable_grad() = torch::Tensor();
  }
}

int Trainer::Stage1EpochCount() const {
  return config_.model().variant() == v1::RECURRENT ? config_.stage1_epochs()
                                                    : config_.stage1_epochs() + config_.stage2_epochs();
}

int Trainer::Stage2EpochCount() const {
  return config_.model().variant() == v1::RECURRENT ? config_.stage2_epochs() : 0;
}

LoaderOptions Trainer::loader_options() const {
  LoaderOptions o;
  o.width = config_.model().input_width();
  o.height = config_.model().input_height();
  o.neighbours = config_.model().setting() != v1::SUPERVISED || config_.view_synthesis_weight() > 0;
  if (config_.model().setting() == v1::COMPLETION) o.sparse = SparsePattern::Parse(config_.sparse_pattern()).value();
  o.augment.enabled = !config_.disable_augmentation();
  o.augment.zoom_probability = config_.zoom_probability();
  o.augment.zoom_max = config_.zoom_max();
  o.seed = config_.seed();
  o.workers = config_.workers();
  o.cache_frames = std::max(96, 4 * config_.batch_size());
  o.max_frame_stride = std::max(1, config_.max_frame_stride());
  return o;
}

absl::StatusOr<std::vector<BatchSpec>> Trainer::EpochPlan(int stage, int epoch) const {
  const LoaderOptions lo = loader_options();
  std::vector<BatchSpec> plan;
  const int cap = config_.max_steps_per_epoch();
  if (stage == 1) {
    plan = Stage1Batches(train_lengths_, GlobalBatchSize(), lo, epoch);
    if (cap > 0 && static_cast<int>(plan.size()) > cap) plan.resize(static_cast<size_t>(cap));
  } else {
    Stage2Options so;
    so.length = config_.subsequence_length();
    so.batch_size = GlobalBatchSize();
    so.neighbours = lo.neighbours;
    DEPTH_ASSIGN_OR_RETURN(Stage2Epoch e, PlanStage2Epoch(train_lengths_, so, config_.seed(), epoch));
    plan = Stage2Batches(e, lo, epoch);
    if (cap > 0 && static_cast<int>(plan.size()) > cap) {
      // Whole sub-sequences only (at least one group).
      const int l = config_.subsequence_length();
      plan.resize(static_cast<size_t>(std::max(l, (cap / l) * l)));
    }
  }
  return plan;
}

int64_t Trainer::TotalSteps() const {
  int64_t total = 0;
  for (int stage : {1, 2}) {
    const int epochs = stage == 1 ? Stage1EpochCount() : Stage2EpochCount();
    for (int e = 0; e < epochs; ++e) {
      auto plan = EpochPlan(stage, e);
      if (plan.ok()) total += static_cast<int64_t>(plan->size());
    }
  }
  return total;
}

LossBreakdown Trainer::Forward(const Batch& batch, int stage, const LstmState& carried, const LstmState& probe,
                               LstmState* next, LstmState* next_probe) {
  const v1::Setting setting = config_.model().setting();
  const torch::Tensor image = batch.image.to(device_);
  const int64_t b = image.size(0);
  torch::Tensor sparse = batch.sparse.defined() ? batch.sparse.to(device_) : torch::Tensor();
  LstmState state;
  const bool fresh = stage == 1 || batch.sequence_start || !carried.defined() || carried.h.size(0) != b;
  if (net_->recurrent()) {
    state = net_->StateOrInitial(fresh ? LstmState{} : carried, b);
    if (fresh && stage == 2) state = state.Detached();  // H0/C0 stay fixed in stage 2
    if (!fresh && stage == 2 && config_.state_noise() > 0) {
      const auto perturbed = [&](const torch::Tensor& t) {
        const torch::Tensor rms = t.pow(2).mean().sqrt();
        return t + torch::randn_like(t) * (rms * config_.state_noise());
      };
      state = LstmState{perturbed(state.h), perturbed(state.c)};
    }
  }
  const bool bf16 = config_.precision() == "bf16";
  DepthNetOutput out;
  {
    AutocastScope autocast(bf16);
    out = net_->forward(image, sparse, state);
  }
  if (config_.pose_only()) {
    // The fixed depth network runs in eval mode, which answers the full-resolution scale only.
    out.disparities.resize(1);
  }
  if (bf16) {
    for (torch::Tensor& d : out.disparities) d = Float32(d);
    out.bottleneck = Float32(out.bottleneck);
    if (out.state.defined()) out.state = LstmState{Float32(out.state.h), Float32(out.state.c)};
  }
  torch::Tensor contraction, state_gain;
  if (stage == 2 && net_->recurrent()) {
    *next = out.state.Detached();
    if (config_.contraction_weight() > 0) {
      // The probe's direction goes on along a carried state; a new sequence starts it at random.
      const StateGain g = MeasureStateGain(net_->lstm(), out.bottleneck, state, fresh ? LstmState{} : probe);
      *next_probe = g.difference;
      const double target = config_.contraction_target() > 0 ? config_.contraction_target() : kDefaultContractionTarget;
      contraction = ContractionPenalty(g.gain, target);
      state_gain = g.gain.mean().detach();
    }
  }

  LossBreakdown loss;
  if (setting == v1::SUPERVISED) loss = SupervisedLoss(out.disparities, batch.depth.to(device_), loss_options_);
  if (setting != v1::SUPERVISED || config_.view_synthesis_weight() > 0) {
    ViewSynthesisBatch vs;
    vs.target = batch.target.to(device_);
    vs.sources = {batch.prev_target.to(device_), batch.next_target.to(device_)};
    const torch::Tensor prev = batch.prev.to(device_), next_image = batch.next.to(device_);
    if (config_.ground_truth_pose()) {
      TORCH_CHECK(batch.target_to_prev.defined(),
                  "ground_truth_pose: a frame of this batch or a neighbour has no pose (", batch.ids.front(), ", ...)");
      vs.target_to_source = {batch.target_to_prev.to(device_), batch.target_to_next.to(device_)};
    } else {
      AutocastScope autocast(bf16);
      vs.target_to_source = {pose_->TargetToSource(image, prev, -1), pose_->TargetToSource(image, next_image, +1)};
    }
    vs.K = batch.K.to(device_);
    vs.inv_K = torch::inverse(vs.K);
    if (batch.seen.defined()) vs.seen = batch.seen.to(device_);
    if (setting == v1::SUPERVISED) {
      // Semi-supervised: the ground-truth term plus the weighted view-synthesis objective.
      const LossBreakdown frames = SelfSupervisedLoss(out.disparities, vs, loss_options_);
      loss.total = loss.total + config_.view_synthesis_weight() * frames.total;
      loss.photometric = frames.photometric;
      loss.smoothness = frames.smoothness;
      loss.automask_ratio = frames.automask_ratio;
    } else {
      loss = setting == v1::SELF_SUPERVISED ? SelfSupervisedLoss(out.disparities, vs, loss_options_)
                                            : CompletionLoss(out.disparities, vs, sparse, step_, loss_options_);
    }
    if (setting == v1::COMPLETION && config_.completion_supervision_weight() > 0) {
      loss.berhu = SupervisedLoss(out.disparities, batch.depth.to(device_), loss_options_).berhu;
      loss.total = loss.total + config_.completion_supervision_weight() * loss.berhu;
    }
  }
  if (contraction.defined()) {
    loss.total = loss.total + config_.contraction_weight() * contraction;
    loss.state_gain = state_gain;
  }
  return loss;
}

absl::StatusOr<LossBreakdown> Trainer::Step(const Batch& batch, int stage) {
  if (stage == 2 && net_->recurrent() && net_->initial_hidden().requires_grad()) SetInitialStateTrainable(false);
  if (stage == 1 && net_->recurrent() && !net_->initial_hidden().requires_grad()) SetInitialStateTrainable(true);
  const int64_t b = batch.image.size(0);
  const int64_t micro = config_.micro_batch_size() > 0 ? std::min<int64_t>(config_.micro_batch_size(), b) : b;
  if (b % micro != 0) {
    return absl::InvalidArgumentError(absl::StrCat("batch of ", b, " does not split into micro-batches of ", micro));
  }
  const int64_t parts = b / micro;
  LossBreakdown mean;
  DEPTH_RETURN_IF_ERROR(CallGuarded("training step", [&] {
    net_->train(!config_.pose_only());
    if (!pose_.is_empty()) pose_->train();
    optimizer_->zero_grad();
    const bool carried_fits = carried_.defined() && carried_.h.size(0) == b;
    const bool probe_fits = probe_.defined() && probe_.h.size(0) == b;
    std::vector<LstmState> next_states, next_probes;
    auto accumulate = [&](torch::Tensor* sum, const torch::Tensor& part) {
      if (!part.defined()) return;
      const torch::Tensor v = part.detach() / static_cast<double>(parts);
      *sum = sum->defined() ? *sum + v : v;
    };
    for (int64_t p = 0; p < parts; ++p) {
      const Batch part = parts == 1 ? batch : SliceBatch(batch, p * micro, micro);
      const LstmState carried = !carried_fits ? LstmState{} : Lanes(carried_, p * micro, micro);
      const LstmState probe = !probe_fits ? LstmState{} : Lanes(probe_, p * micro, micro);
      // The automask's tie-breaking noise is drawn from the generator: seed it from the step and the
      // micro-batch's place in the global batch, so that the noise a sample gets does not depend on how
      // the batch is split across ranks and micro-batches.
      torch::manual_seed(
          MixSeed(config_.seed(), 40, static_cast<uint64_t>(step_), static_cast<uint64_t>(group_->rank() * parts + p)));
      LstmState next, next_probe;
      LossBreakdown loss = Forward(part, stage, carried, probe, &next, &next_probe);
      // Summed here, averaged below: the same arithmetic as an all-reduce over ranks of micro-batches.
      loss.total.backward();
      if (next.defined()) next_states.push_back(next);
      if (next_probe.defined()) next_probes.push_back(next_probe);
      accumulate(&mean.total, loss.total);
      accumulate(&mean.photometric, loss.photometric);
      accumulate(&mean.smoothness, loss.smoothness);
      accumulate(&mean.berhu, loss.berhu);
      accumulate(&mean.sparse_berhu, loss.sparse_berhu);
      accumulate(&mean.automask_ratio, loss.automask_ratio);
      accumulate(&mean.state_gain, loss.state_gain);
      mean.sparse_weight = loss.sparse_weight;
    }
    if (!next_states.empty()) carried_ = ConcatLanes(next_states);
    probe_ = next_probes.empty() ? LstmState{} : ConcatLanes(next_probes);
    if (parts > 1) {
      torch::NoGradGuard no_grad;
      for (const torch::Tensor& param : TrainedParameters()) {
        if (param.grad().defined()) param.mutable_grad().div_(static_cast<double>(parts));
      }
    }
  }));
  DEPTH_RETURN_IF_ERROR(group_->AverageGradients(TrainedParameters()));
  DEPTH_RETURN_IF_ERROR(CallGuarded("optimizer step", [&] { optimizer_->step(); }));
  ++step_;
  return mean;
}

absl::Status Trainer::Save(const std::string& path) {
  DEPTH_RETURN_IF_ERROR(AverageBuffers());
  // Stage 2: every rank's lanes, in rank order, so that a resumed run hands each rank its own again.
  const auto all_lanes = [&](const LstmState& mine) -> absl::StatusOr<LstmState> {
    if (group_->world_size() == 1 || !mine.defined()) return mine;
    LstmState all;
    DEPTH_ASSIGN_OR_RETURN(all.h, group_->AllGather(mine.h));
    DEPTH_ASSIGN_OR_RETURN(all.c, group_->AllGather(mine.c));
    return all;
  };
  DEPTH_ASSIGN_OR_RETURN(const LstmState carried, all_lanes(carried_));
  DEPTH_ASSIGN_OR_RETURN(const LstmState probe, all_lanes(probe_));
  if (!group_->is_main()) return absl::OkStatus();
  v1::TrainingMetadata meta;
  meta.set_software_version(DEPTH_VERSION);
  meta.set_model_version(config_.model_version());
  // Intrinsics of the training data (first source), normalised.
  if (!train_.empty()) {
    auto f = train_[0]->LoadFrame(0);
    if (f.ok()) {
      meta.set_fx_norm(static_cast<float>(f->camera.fx_norm()));
      meta.set_fy_norm(static_cast<float>(f->camera.fy_norm()));
      meta.set_cx_norm(static_cast<float>(f->camera.cx_norm()));
      meta.set_cy_norm(static_cast<float>(f->camera.cy_norm()));
    }
  }
  meta.set_step(step_);
  meta.set_stage(net_->recurrent() ? position_.stage : 0);
  meta.set_epoch(position_.epoch);
  std::string licence;
  meta.set_dataset(DescribeData(config_.train(), &licence));
  meta.set_data_licence(licence);
  meta.set_created_utc(UtcNow());
  (*meta.mutable_notes())["position"] = absl::StrCat(position_.stage, " ", position_.epoch, " ", position_.batch);
  (*meta.mutable_notes())["global_batch"] = absl::StrCat(GlobalBatchSize());
  std::string config_text;
  config_.SerializeToString(&config_text);
  CheckpointWriteOptions options;
  if (!pose_.is_empty()) options.pose = &pose_;
  DEPTH_RETURN_IF_ERROR(CallGuarded("serialising trainer state", [&] {
    std::ostringstream opt;
    torch::serialize::OutputArchive archive;
    optimizer_->save(archive);
    archive.save_to(opt);
    options.extra["optimizer"] = BytesToTensor(opt.str());
    auto gen = at::detail::getDefaultCPUGenerator();
    std::lock_guard<std::mutex> lock(gen.mutex());
    options.extra["rng_cpu"] = gen.get_state();
    options.extra["config"] = BytesToTensor(config_text);
    if (carried.h.defined()) {
      options.extra["carried_h"] = carried.h;
      options.extra["carried_c"] = carried.c;
    }
    if (probe.h.defined()) {
      options.extra["probe_h"] = probe.h;
      options.extra["probe_c"] = probe.c;
    }
  }));
  return SaveCheckpoint(path, net_, meta, options);
}

absl::Status Trainer::Resume(const std::string& path) {
  DEPTH_ASSIGN_OR_RETURN(LoadedCheckpoint ck, LoadCheckpoint(path, device_));
  if (ck.header.model().SerializeAsString() != config_.model().SerializeAsString()) {
    return absl::FailedPreconditionError(absl::StrCat(path, " holds a different model configuration than the config"));
  }
  if (!pose_.is_empty() && ck.pose.is_empty())
    return absl::FailedPreconditionError(absl::StrCat(path, " has no pose network"));
  for (const char* key : {"optimizer", "rng_cpu"}) {
    if (!ck.extra.count(key))
      return absl::FailedPreconditionError(absl::StrCat(path, " is not a training checkpoint (no ", key, ")"));
  }
  net_ = ck.net;
  if (!pose_.is_empty()) pose_ = ck.pose;
  BuildOptimizer();
  DEPTH_RETURN_IF_ERROR(CallGuarded("restoring trainer state", [&] {
    std::istringstream opt(TensorToBytes(ck.extra["optimizer"]));
    torch::serialize::InputArchive archive;
    archive.load_from(opt, device_);
    optimizer_->load(archive);
    auto gen = at::detail::getDefaultCPUGenerator();
    std::lock_guard<std::mutex> lock(gen.mutex());
    gen.set_state(ck.extra["rng_cpu"]);
  }));
  const auto stored_lanes = [&](const std::string& name) -> LstmState {
    if (!ck.extra.count(name + "_h") || !ck.extra.count(name + "_c")) return {};
    return {ck.extra[name + "_h"].to(device_), ck.extra[name + "_c"].to(device_)};
  };
  carried_ = stored_lanes("carried");
  probe_ = stored_lanes("probe");
  step_ = ck.header.training().step();
  int stage = 1, epoch = 0, batch = 0;
  const auto it = ck.header.training().notes().find("position");
  if (it == ck.header.training().notes().end() ||
      std::sscanf(it->second.c_str(), "%d %d %d", &stage, &epoch, &batch) != 3) {
    return absl::DataLossError(absl::StrCat(path, ": no schedule position"));
  }
  position_ = {stage, epoch, batch};
  // The plan depends on the global batch: mid-epoch, a different one would visit other samples.
  const auto global = ck.header.training().notes().find("global_batch");
  if (global != ck.header.training().notes().end() && global->second != absl::StrCat(GlobalBatchSize()) &&
      position_.batch > 0) {
    return absl::FailedPreconditionError(
        absl::StrCat(path, " stopped mid-epoch with a global batch of ", global->second, " samples; this run has ",
                     GlobalBatchSize(), " (", group_->world_size(), " x ", config_.batch_size(),
                     "): resume with the same ranks and batch size, or from an end-of-epoch checkpoint"));
  }
  for (LstmState* lanes : {&carried_, &probe_}) {
    if (!lanes->defined()) continue;
    if (lanes->h.size(0) != GlobalBatchSize()) {
      *lanes = {};  // only at an epoch boundary (checked above), where the next step starts fresh
    } else if (group_->world_size() > 1) {
      const int64_t b = config_.batch_size(), first = b * group_->rank();
      *lanes = {lanes->h.narrow(0, first, b).clone(), lanes->c.narrow(0, first, b).clone()};
    }
  }
  return BroadcastWeights();
}

absl::StatusOr<ValidationSummary> Trainer::Validate() {
  ValidationSummary summary;
  if (validation_.empty()) return summary;
  DEPTH_RETURN_IF_ERROR(AverageBuffers());
  if (!group_->is_main()) return summary;  // the others wait in their next collective
  DepthPredictor predictor(net_, device_);
  EvalOptions eo;
  eo.metrics.median_scaling = config_.model().setting() == v1::SELF_SUPERVISED;
  if (config_.model().setting() == v1::COMPLETION) {
    eo.sparse = SparsePattern::Parse(config_.validation_sparse_pattern()).value();
  }
  std::vector<DepthMetrics> per_frame;
  for (const auto& source : validation_) {
    // The evaluation protocol's Garg crop applies to LiDAR ground truth (real drives), as in depth_eval.
    DEPTH_ASSIGN_OR_RETURN(const Frame first, source->LoadFrame(0));
    eo.metrics.garg_crop = !first.dense_depth;
    DEPTH_ASSIGN_OR_RETURN(SequenceReport r, EvaluateSequence(predictor, *source, eo));
    for (const FrameResult& f : r.frames) per_frame.push_back(f.metrics);
  }
  summary.metrics = MeanMetrics(per_frame);
  summary.frames = static_cast<int>(per_frame.size());
  net_->train(!config_.pose_only());
  return summary;
}

absl::Status Trainer::Run(const std::function<bool()>& stop) {
  const bool main = group_->is_main();  // only rank 0 writes files and progress
  std::error_code ec;
  if (main) fs::create_directories(config_.out_dir(), ec);
  if (ec) return absl::InternalError(absl::StrCat("cannot create ", config_.out_dir(), ": ", ec.message()));
  const bool fresh_logs = step_ == 0;
  if (main) {
    loss_csv_.open(fs::path(config_.out_dir()) / "losses.csv", fresh_logs ? std::ios::trunc : std::ios::app);
    validation_csv_.open(fs::path(config_.out_dir()) / "validation.csv", fresh_logs ? std::ios::trunc : std::ios::app);
  }
  if (main && fresh_logs) {
    loss_csv_
        << "step,stage,epoch,total,photometric,smoothness,berhu,sparse_berhu,sparse_weight,automask_ratio,state_gain,"
           "seconds\n";
    validation_csv_ << "step,stage,epoch,frames,abs_rel,sq_rel,rmse,rmse_log,a1,a2,a3\n";
  }
  const bool tty = isatty(fileno(stderr));
  const int64_t total = TotalSteps();
  const auto run_start = std::chrono::steady_clock::now();
  const int64_t first_step = step_;
  const double comm_start = group_->stats().seconds;
  double smoothed = -1;

  auto validate = [&]() -> absl::Status {
    if (validation_.empty()) return absl::OkStatus();
    DEPTH_ASSIGN_OR_RETURN(ValidationSummary v, Validate());
    if (!main) return absl::OkStatus();
    const DepthMetrics& m = v.metrics;
    validation_csv_ << absl::StrFormat("%d,%d,%d,%d,%.5f,%.5f,%.4f,%.5f,%.4f,%.4f,%.4f\n", step_, position_.stage,
                                       position_.epoch, v.frames, m.abs_rel, m.sq_rel, m.rmse, m.rmse_log, m.a1, m.a2,
                                       m.a3);
    validation_csv_.flush();
    std::fprintf(stderr, "%svalidation at step %lld: %d frames, abs_rel %.4f rmse %.3f a1 %.3f\n", tty ? "\n" : "",
                 static_cast<long long>(step_), v.frames, m.abs_rel, m.rmse, m.a1);
    return absl::OkStatus();
  };

  for (int stage = position_.stage; stage <= 2; ++stage) {
    const int epochs = stage == 1 ? Stage1EpochCount() : Stage2EpochCount();
    if (stage == 2 && net_->recurrent() && epochs > 0) SetInitialStateTrainable(false);
    if (stage == 1) SetInitialStateTrainable(true);
    for (int epoch = (stage == position_.stage ? position_.epoch : 0); epoch < epochs; ++epoch) {
      DEPTH_ASSIGN_OR_RETURN(std::vector<BatchSpec> plan, EpochPlan(stage, epoch));
      if (group_->world_size() > 1) plan = ShardBatches(plan, group_->rank(), group_->world_size());
      const int skip = (stage == position_.stage && epoch == position_.epoch) ? position_.batch : 0;
      const int epoch_batches = static_cast<int>(plan.size());
      plan.erase(plan.begin(), plan.begin() + std::min<long>(skip, static_cast<long>(plan.size())));
      DEPTH_ASSIGN_OR_RETURN(auto loader, BatchLoader::Start(train_, plan, loader_options()));
      position_ = {stage, epoch, skip};
      for (;;) {
        DEPTH_ASSIGN_OR_RETURN(std::optional<Batch> batch, loader->Next());
        if (!batch) break;
        const auto step_start = std::chrono::steady_clock::now();
        DEPTH_ASSIGN_OR_RETURN(LossBreakdown loss, Step(*batch, stage));
        ++position_.batch;
        // One small all-reduce: the losses logged are the mean over ranks, and every rank takes the same
        // decision on a non-finite loss and on stopping (a signal may reach the ranks at different steps).
        torch::Tensor agreed =
            torch::tensor({stop && stop() ? 1.0 : 0.0, Item(loss.total), Item(loss.photometric), Item(loss.smoothness),
                           Item(loss.berhu), Item(loss.sparse_berhu), Item(loss.automask_ratio), Item(loss.state_gain)},
                          torch::kFloat64);
        DEPTH_RETURN_IF_ERROR(group_->AllReduceMean({agreed}));
        const auto a = agreed.accessor<double, 1>();
        const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - step_start).count();
        const double value = a[1];
        if (!std::isfinite(value)) return absl::InternalError(absl::StrCat("loss became ", value, " at step ", step_));
        smoothed = smoothed < 0 ? value : 0.9 * smoothed + 0.1 * value;
        if (main && step_ % config_.log_every() == 0) {
          loss_csv_ << absl::StrFormat("%d,%d,%d,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f,%.4f,%.4f,%.3f\n", step_, stage, epoch,
                                       value, a[2], a[3], a[4], a[5], loss.sparse_weight, a[6], a[7], seconds);
          loss_csv_.flush();
        }
        const double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - run_start).count();
        const double per_step = elapsed / static_cast<double>(step_ - first_step);
        const double eta = per_step * static_cast<double>(std::max<int64_t>(0, total - step_));
        const int bar = total > 0 ? static_cast<int>(30 * step_ / total) : 0;
        std::string line = absl::StrFormat(
            "[stage %d epoch %d/%d] %d/%d [%s%s] step %lld/%lld loss %.4f (avg %.4f) %.2f s/step ETA %s", stage,
            epoch + 1, epochs, position_.batch, epoch_batches, std::string(static_cast<size_t>(std::min(bar, 30)), '#'),
            std::string(static_cast<size_t>(30 - std::min(bar, 30)), '.'), static_cast<long long>(step_),
            static_cast<long long>(total), value, smoothed, per_step, FormatDuration(eta));
        if (loss.state_gain.defined()) absl::StrAppendFormat(&line, " state gain %.3f", a[7]);
        if (group_->world_size() > 1) {
          absl::StrAppendFormat(
              &line, " (%d ranks, collectives %.0f ms/step)", group_->world_size(),
              1000 * (group_->stats().seconds - comm_start) / static_cast<double>(step_ - first_step));
        }
        if (!main) {
          // rank 0 reports for all
        } else if (tty) {
          std::fprintf(stderr, "\r%s", line.c_str());
        } else if (step_ % 10 == 0 || step_ == first_step + 1) {
          std::fprintf(stderr, "%s\n", line.c_str());
        }
        if (a[0] > 0) {
          const std::string path = (fs::path(config_.out_dir()) / "last.ckpt").string();
          DEPTH_RETURN_IF_ERROR(Save(path));
          if (main) {
            std::fprintf(stderr, "\ninterrupted at step %lld: saved %s (resume with --resume=%s)\n",
                         static_cast<long long>(step_), path.c_str(), path.c_str());
          }
          return absl::CancelledError("training interrupted");
        }
        if (config_.validate_every() > 0 && step_ % config_.validate_every() == 0) DEPTH_RETURN_IF_ERROR(validate());
        if (config_.checkpoint_every() > 0 && step_ % config_.checkpoint_every() == 0) {
          DEPTH_RETURN_IF_ERROR(Save((fs::path(config_.out_dir()) / "last.ckpt").string()));
        }
      }
      position_ = {stage, epoch + 1, 0};
      if (config_.validate_every() == 0) DEPTH_RETURN_IF_ERROR(validate());
      if (config_.checkpoint_every() == 0)
        DEPTH_RETURN_IF_ERROR(Save((fs::path(config_.out_dir()) / "last.ckpt").string()));
    }
    position_ = {stage + 1, 0, 0};
  }
  const std::string final_path = (fs::path(config_.out_dir()) / "final.ckpt").string();
  DEPTH_RETURN_IF_ERROR(Save(final_path));
  if (main) {
    std::fprintf(stderr, "%sdone: %lld steps, saved %s\n", tty ? "\n" : "", static_cast<long long>(step_),
                 final_path.c_str());
  }
  return absl::OkStatus();
}

}  // namespace depth
