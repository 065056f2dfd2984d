#include "core/train/training_config.h"

#include <google/protobuf/io/tokenizer.h>
#include <google/protobuf/text_format.h>

#include <fstream>
#include <optional>
#include <sstream>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "core/data/kitti_raw.h"
#include "core/data/lens_camera.h"
#include "core/data/sources.h"
#include "core/data/sparse_pattern.h"
#include "core/data/synthetic.h"
#include "core/model/model_config.h"
#include "core/util/status.h"

namespace depth {
namespace {

class CollectErrors : public google::protobuf::io::ErrorCollector {
 public:
  void AddError(int line, int column, const std::string& message) override {
    absl::StrAppend(&errors_, errors_.empty() ? "" : "; ", "line ", line + 1, ":", column + 1, ": ", message);
  }
  std::string errors_;
};

}  // namespace

absl::StatusOr<v1::TrainingConfig> ParseTrainingConfig(const std::string& text, const std::string& origin) {
  v1::TrainingConfig config;
  google::protobuf::TextFormat::Parser parser;
  CollectErrors errors;
  parser.RecordErrorsTo(&errors);
  if (!parser.ParseFromString(text, &config)) {
    return absl::InvalidArgumentError(absl::StrCat(origin, ": ", errors.errors_));
  }
  return config;
}

absl::StatusOr<v1::TrainingConfig> ReadTrainingConfig(const std::string& path) {
  std::ifstream in(path);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot open training config ", path));
  std::stringstream text;
  text << in.rdbuf();
  return ParseTrainingConfig(text.str(), path);
}

namespace {

v1::DataSource WithDefaults(v1::DataSource s) {
  if (s.has_synthetic()) {
    v1::SyntheticData* d = s.mutable_synthetic();
    if (d->sequences() == 0) d->set_sequences(8);
    if (d->frames() == 0) d->set_frames(60);
    if (d->seed() == 0) d->set_seed(1);
    const SyntheticOptions generator;  // the generator's own defaults
    if (!d->has_lead_car_probability()) d->set_lead_car_probability(static_cast<float>(generator.lead_car_probability));
    if (d->lead_car_min_m() == 0) d->set_lead_car_min_m(static_cast<float>(generator.lead_car_min_m));
    if (d->lead_car_max_m() == 0) d->set_lead_car_max_m(static_cast<float>(generator.lead_car_max_m));
  }
  return s;
}

}  // namespace

v1::TrainingConfig WithDefaults(v1::TrainingConfig c) {
  *c.mutable_model() = WithDefaults(c.model());
  if (c.batch_size() == 0) c.set_batch_size(12);
  // Unset, not zero, takes the paper's schedule: "stage2_epochs: 0" means stage 1 only.
  if (!c.has_stage1_epochs()) c.set_stage1_epochs(10);
  if (!c.has_stage2_epochs() && c.model().variant() == v1::RECURRENT) c.set_stage2_epochs(20);
  if (c.subsequence_length() == 0) c.set_subsequence_length(30);
  if (c.learning_rate() == 0) c.set_learning_rate(1e-4);
  if (c.sparse_pattern().empty() && c.model().setting() == v1::COMPLETION) c.set_sparse_pattern("lines8");
  if (c.smoothness_weight() == 0) c.set_smoothness_weight(1e-3);
  if (c.ssim_weight() == 0) c.set_ssim_weight(0.85);
  if (c.sparse_ramp_steps() == 0) c.set_sparse_ramp_steps(1000);
  if (c.validation_sparse_pattern().empty()) {
    c.set_validation_sparse_pattern(c.sparse_pattern() == "mix" ? "lines8" : c.sparse_pattern());
  }
  if (c.supervised_loss().empty()) c.set_supervised_loss("berhu");
  if (c.log_every() == 0) c.set_log_every(1);
  if (c.seed() == 0) c.set_seed(1);
  if (c.device().empty()) c.set_device("cpu");
  if (c.workers() == 0) c.set_workers(2);
  if (c.model_version().empty()) {
    c.set_model_version(absl::StrCat(SettingName(c.model().setting()), "-", VariantName(c.model().variant())));
  }
  for (auto* list : {c.mutable_train(), c.mutable_validation()}) {
    for (v1::DataSource& s : *list) {
      s = WithDefaults(s);
    }
  }
  return c;
}

absl::Status ValidateTrainingConfig(const v1::TrainingConfig& c) {
  DEPTH_RETURN_IF_ERROR(ValidateModelConfig(c.model()));
  if (c.train().empty()) return absl::InvalidArgumentError("config has no training data (train { ... })");
  for (const auto* list : {&c.train(), &c.validation()}) {
    for (const v1::DataSource& s : *list) {
      if (s.kind_case() == v1::DataSource::KIND_NOT_SET) {
        return absl::InvalidArgumentError("a data source needs one of synthetic, kitti_drive or video");
      }
      if (s.first_frame() < 0 || s.last_frame() < 0 || (s.last_frame() > 0 && s.last_frame() <= s.first_frame())) {
        return absl::InvalidArgumentError(
            absl::StrCat("bad frame range [", s.first_frame(), ", ", s.last_frame(), ")"));
      }
      if (s.has_synthetic()) {
        const v1::SyntheticData d = WithDefaults(s).synthetic();
        if (absl::Status lead = CheckLeadCar(d.lead_car_probability(), d.lead_car_min_m(), d.lead_car_max_m());
            !lead.ok()) {
          return absl::InvalidArgumentError(absl::StrCat("synthetic ", lead.message()));
        }
      }
      if (s.repeat() < 0) return absl::InvalidArgumentError(absl::StrCat("repeat must be >= 0, got ", s.repeat()));
      if (s.has_video() && c.model().setting() != v1::SELF_SUPERVISED) {
        return absl::InvalidArgumentError("video sources have no ground truth or LiDAR: self-supervised only");
      }
      if (s.has_video()) {
        const v1::VideoData& v = s.video();
        if (v.has_camera() && !v.camera_file().empty()) {
          return absl::InvalidArgumentError("video: give camera or camera_file, not both");
        }
        if (v.has_camera()) {
          if (absl::Status lens = ValidateLensCamera(v.camera()); !lens.ok()) {
            return absl::InvalidArgumentError(absl::StrCat("video ", v.path(), ": ", lens.message()));
          }
        }
        if (!(v.min_frame_difference() >= 0 && v.min_frame_difference() < 255)) {
          return absl::InvalidArgumentError(absl::StrCat("video ", v.path(), ": min_frame_difference ",
                                                         v.min_frame_difference(), " not in [0, 255)"));
        }
      }
    }
  }
  if (c.batch_size() < 1) return absl::InvalidArgumentError("batch_size must be >= 1");
  if (c.max_frame_stride() < 0 || c.max_frame_stride() > 5) {
    return absl::InvalidArgumentError(absl::StrCat("max_frame_stride ", c.max_frame_stride(), " must be in 0..5"));
  }
  if (!(c.state_noise() >= 0 && c.state_noise() <= 1)) {
    return absl::InvalidArgumentError(absl::StrCat("state_noise ", c.state_noise(), " must be in [0, 1]"));
  }
  if (!(c.contraction_weight() >= 0 && c.contraction_weight() <= 1e3)) {
    return absl::InvalidArgumentError(
        absl::StrCat("contraction_weight ", c.contraction_weight(), " must be in [0, 1000]"));
  }
  if (!(c.contraction_target() >= 0 && c.contraction_target() <= 10)) {
    return absl::InvalidArgumentError(
        absl::StrCat("contraction_target ", c.contraction_target(), " must be in [0, 10] (0 = default 0.9)"));
  }
  if (c.contraction_weight() > 0 && c.model().variant() != v1::RECURRENT) {
    return absl::InvalidArgumentError("contraction_weight applies to recurrent models only");
  }
  if (!c.precision().empty() && c.precision() != "fp32" && c.precision() != "bf16") {
    return absl::InvalidArgumentError(absl::StrCat("precision '", c.precision(), "' is not fp32 or bf16"));
  }
  if (c.micro_batch_size() < 0 || (c.micro_batch_size() > 0 && c.batch_size() % c.micro_batch_size() != 0)) {
    return absl::InvalidArgumentError(
        absl::StrCat("micro_batch_size ", c.micro_batch_size(), " must be 0 or divide batch_size ", c.batch_size()));
  }
  if (c.stage1_epochs() < 0 || c.stage2_epochs() < 0) return absl::InvalidArgumentError("epochs must be >= 0");
  if (c.stage1_epochs() + c.stage2_epochs() == 0) return absl::InvalidArgumentError("no epochs to train");
  if (c.stage2_epochs() > 0 && c.model().variant() != v1::RECURRENT) {
    return absl::InvalidArgumentError("stage2_epochs applies to recurrent models only");
  }
  if (c.sparse_ramp_steps() < 0) return absl::InvalidArgumentError("sparse_ramp_steps must be >= 0");
  if (c.pose_only() &&
      (c.model().setting() == v1::SUPERVISED || c.init_checkpoint().empty() || c.ground_truth_pose())) {
    return absl::InvalidArgumentError(
        "pose_only trains a pose network beside init_checkpoint's depth network: self-supervised or completion, "
        "with init_checkpoint, without ground_truth_pose");
  }
  if (c.ground_truth_pose() && c.model().setting() == v1::SUPERVISED) {
    return absl::InvalidArgumentError("ground_truth_pose applies to the self-supervised and completion settings");
  }
  if (c.completion_supervision_weight() < 0 ||
      (c.completion_supervision_weight() > 0 && c.model().setting() != v1::COMPLETION)) {
    return absl::InvalidArgumentError("completion_supervision_weight must be >= 0 and applies to completion only");
  }
  if (!(c.view_synthesis_weight() >= 0) || (c.view_synthesis_weight() > 0 && c.model().setting() != v1::SUPERVISED)) {
    return absl::InvalidArgumentError(absl::StrCat("view_synthesis_weight ", c.view_synthesis_weight(),
                                                   ": must be >= 0 and applies to supervised training only"));
  }
  if (!(c.zoom_probability() >= 0 && c.zoom_probability() <= 1)) {
    return absl::InvalidArgumentError(absl::StrCat("zoom_probability ", c.zoom_probability(), ": must be in [0, 1]"));
  }
  if (c.zoom_probability() > 0 && !(c.zoom_max() >= 1 && c.zoom_max() <= 3)) {
    return absl::InvalidArgumentError(
        absl::StrCat("zoom_max ", c.zoom_max(), ": must be in [1, 3] when zoom_probability > 0"));
  }
  if (c.zoom_probability() > 0 && c.disable_augmentation()) {
    return absl::InvalidArgumentError("zoom_probability > 0 with disable_augmentation: augmentation is off");
  }
  if (!c.supervised_loss().empty() && c.supervised_loss() != "berhu" && c.supervised_loss() != "log_l1") {
    return absl::InvalidArgumentError(
        absl::StrCat("supervised_loss '", c.supervised_loss(), "' (expected berhu or log_l1)"));
  }
  if (c.supervised_loss() == "log_l1" && c.model().setting() == v1::SELF_SUPERVISED) {
    return absl::InvalidArgumentError(
        "supervised_loss applies to supervised training (and completion_supervision_weight)");
  }
  if (c.subsequence_length() < 1) return absl::InvalidArgumentError("subsequence_length must be >= 1");
  if (!(c.learning_rate() > 0)) return absl::InvalidArgumentError("learning_rate must be > 0");
  if (c.out_dir().empty()) return absl::InvalidArgumentError("out_dir is required");
  if (c.model().setting() == v1::COMPLETION) {
    DEPTH_RETURN_IF_ERROR(SparsePattern::Parse(c.sparse_pattern()).status());
    DEPTH_RETURN_IF_ERROR(SparsePattern::Parse(c.validation_sparse_pattern()).status());
  } else if (!c.sparse_pattern().empty()) {
    return absl::InvalidArgumentError("sparse_pattern applies to the completion setting only");
  }
  if (c.device() != "cpu" && !absl::StartsWith(c.device(), "cuda")) {
    return absl::InvalidArgumentError(absl::StrCat("device '", c.device(), "' (expected cpu, cuda or cuda:N)"));
  }
  if (c.workers() < 1 || c.threads() < 0) return absl::InvalidArgumentError("workers >= 1 and threads >= 0");
  return absl::OkStatus();
}

absl::StatusOr<SourceList> OpenSources(const google::protobuf::RepeatedPtrField<v1::DataSource>& sources,
                                       const v1::ModelConfig& model) {
  SourceList out;
  std::optional<CameraIntrinsics> model_camera;  // the first source's, at the model's resolution
  for (const v1::DataSource& s : sources) {
    SourceList opened;
    if (s.has_synthetic()) {
      const v1::SyntheticData d = WithDefaults(s).synthetic();
      for (int k = 0; k < d.sequences(); ++k) {
        SyntheticOptions o;
        o.width = model.input_width();
        o.height = model.input_height();
        o.num_frames = d.frames();
        o.seed = d.seed() + static_cast<uint64_t>(k);
        o.lead_car_probability = d.lead_car_probability();
        o.lead_car_min_m = d.lead_car_min_m();
        o.lead_car_max_m = d.lead_car_max_m();
        // LiDAR only where something reads it (completion input); supervised uses dense depth.
        o.lidar = model.setting() == v1::COMPLETION;
        DEPTH_ASSIGN_OR_RETURN(auto seq, SyntheticSequence::Create(o));
        opened.push_back(std::move(seq));
      }
    } else if (s.has_video()) {
      VideoSourceOptions o;
      if (s.video().fx_norm() > 0) o.fx_norm = s.video().fx_norm();
      if (s.video().fy_norm() > 0) o.fy_norm = s.video().fy_norm();
      if (s.video().cx_norm() > 0) o.cx_norm = s.video().cx_norm();
      if (s.video().cy_norm() > 0) o.cy_norm = s.video().cy_norm();
      if (s.video().has_camera() || !s.video().camera_file().empty()) {
        v1::LensCamera lens = s.video().camera();
        if (!s.video().camera_file().empty()) {
          DEPTH_ASSIGN_OR_RETURN(lens, ReadLensCameraFile(s.video().camera_file()));
        }
        DEPTH_ASSIGN_OR_RETURN(o.lens, LensCameraFromProto(lens));
        o.has_lens = true;
        o.target_aspect = static_cast<double>(model.input_width()) / model.input_height();
        if (s.video().model_camera()) {
          if (!model_camera) {
            return absl::InvalidArgumentError(absl::StrCat(
                "video ", s.video().path(),
                ": model_camera needs an earlier source (a KITTI drive or synthetic scenes) whose camera the "
                "model trains with"));
          }
          o.model_camera = model_camera;
        }
      } else if (s.video().model_camera()) {
        return absl::InvalidArgumentError(
            absl::StrCat("video ", s.video().path(), ": model_camera needs its camera (camera or camera_file)"));
      }
      o.min_frame_difference = s.video().min_frame_difference();
      o.resize_width = model.input_width();
      o.resize_height = model.input_height();
      if (s.last_frame() > 0) o.max_frames = s.last_frame();
      DEPTH_ASSIGN_OR_RETURN(auto video, VideoSource::Open(s.video().path(), o));
      opened.push_back(std::move(video));
    } else {
      DEPTH_ASSIGN_OR_RETURN(auto drive, KittiDrive::Open(s.kitti_drive()));
      opened.push_back(std::move(drive));
    }
    if (!model_camera && !opened.empty() && !s.has_video()) {
      DEPTH_ASSIGN_OR_RETURN(const Frame first, opened.front()->LoadFrame(0));
      model_camera = first.camera.Resized(model.input_width(), model.input_height());
    }
    for (auto& source : opened) {
      if (s.first_frame() > 0 || s.last_frame() > 0) {
        DEPTH_ASSIGN_OR_RETURN(auto range, FrameRangeSource::Create(source, s.first_frame(),
                                                                    std::min(s.last_frame(), source->num_frames())));
        source = std::move(range);
      }
      for (int r = 1; r < std::max(1, s.repeat()); ++r) out.push_back(source);
      out.push_back(std::move(source));
    }
  }
  return out;
}

std::string DescribeData(const google::protobuf::RepeatedPtrField<v1::DataSource>& sources, std::string* licence) {
  std::vector<std::string> parts;
  bool kitti = false, video = false;
  for (const v1::DataSource& s : sources) {
    std::string range = (s.first_frame() > 0 || s.last_frame() > 0)
                            ? absl::StrCat(" frames [", s.first_frame(), ", ", s.last_frame(), ")")
                            : "";
    if (s.repeat() > 1) absl::StrAppend(&range, " x", s.repeat());
    if (s.has_synthetic()) {
      const v1::SyntheticData& d = s.synthetic();
      const v1::SyntheticData filled = WithDefaults(s).synthetic();
      // Say so where the scenes' lead car is not the generator's default one.
      const SyntheticOptions generator;
      const bool default_lead = filled.lead_car_probability() == static_cast<float>(generator.lead_car_probability) &&
                                filled.lead_car_min_m() == static_cast<float>(generator.lead_car_min_m) &&
                                filled.lead_car_max_m() == static_cast<float>(generator.lead_car_max_m);
      const std::string lead = default_lead ? ""
                                            : absl::StrCat(" lead car p ", filled.lead_car_probability(), " at ",
                                                           filled.lead_car_min_m(), "-", filled.lead_car_max_m(), " m");
      parts.push_back(absl::StrCat("synthetic ", d.sequences(), "x", d.frames(), " seed ", d.seed(), lead, range));
    } else if (s.has_video()) {
      parts.push_back(absl::StrCat("video ", s.video().path(), range));
      video = true;
    } else {
      parts.push_back(absl::StrCat("KITTI raw ", s.kitti_drive(), range));
      kitti = true;
    }
  }
  if (licence != nullptr) {
    *licence = kitti ? "CC BY-NC-SA 3.0 (trained on KITTI raw frames)"
                     : (video ? "as the training video's licence" : "project synthetic data (no third-party licence)");
  }
  return absl::StrJoin(parts, "; ");
}

}  // namespace depth
