#include "core/model/model_config.h"

#include <cmath>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"

namespace depth {

v1::ModelConfig WithDefaults(v1::ModelConfig c) {
  if (c.input_height() == 0) c.set_input_height(192);
  if (c.input_width() == 0) c.set_input_width(640);
  if (c.lstm_hidden_channels() == 0) c.set_lstm_hidden_channels(512);
  if (c.lstm_kernel_size() == 0) c.set_lstm_kernel_size(3);
  if (c.lstm_activation() == v1::LSTM_ACTIVATION_UNSPECIFIED) c.set_lstm_activation(v1::LSTM_ELU);
  if (c.sparse_stem_channels() == 0) c.set_sparse_stem_channels(16);
  if (c.sparse_depth_scale_m() == 0.0f) c.set_sparse_depth_scale_m(10.0f);
  if (c.min_depth_m() == 0.0f) c.set_min_depth_m(0.1f);
  if (c.max_depth_m() == 0.0f) c.set_max_depth_m(100.0f);
  return c;
}

absl::Status ValidateModelConfig(const v1::ModelConfig& c) {
  if (c.setting() == v1::SETTING_UNSPECIFIED || !v1::Setting_IsValid(c.setting())) {
    return absl::InvalidArgumentError(
        absl::StrCat("model.setting must be SUPERVISED, SELF_SUPERVISED or COMPLETION, got ", c.setting()));
  }
  if (c.variant() == v1::VARIANT_UNSPECIFIED || !v1::Variant_IsValid(c.variant())) {
    return absl::InvalidArgumentError(
        absl::StrCat("model.variant must be IMAGE_BASED or RECURRENT, got ", c.variant()));
  }
  if (c.input_height() <= 0 || c.input_height() % 32 != 0 || c.input_width() <= 0 || c.input_width() % 32 != 0) {
    return absl::InvalidArgumentError(absl::StrCat("model input resolution must be positive multiples of 32, got ",
                                                   c.input_height(), "x", c.input_width()));
  }
  if (c.input_height() > 4096 || c.input_width() > 4096) {
    return absl::InvalidArgumentError(
        absl::StrCat("model input resolution at most 4096x4096, got ", c.input_height(), "x", c.input_width()));
  }
  if (c.lstm_hidden_channels() < 1 || c.lstm_hidden_channels() > 4096) {
    return absl::InvalidArgumentError(
        absl::StrCat("model.lstm_hidden_channels must be in [1, 4096], got ", c.lstm_hidden_channels()));
  }
  if (c.lstm_kernel_size() < 1 || c.lstm_kernel_size() % 2 == 0 || c.lstm_kernel_size() > 9) {
    return absl::InvalidArgumentError(
        absl::StrCat("model.lstm_kernel_size must be odd and in [1, 9], got ", c.lstm_kernel_size()));
  }
  if (!v1::LstmActivation_IsValid(c.lstm_activation())) {
    return absl::InvalidArgumentError(absl::StrCat("model.lstm_activation unknown: ", c.lstm_activation()));
  }
  if (c.sparse_stem_channels() < 1 || c.sparse_stem_channels() >= 64) {
    return absl::InvalidArgumentError(
        absl::StrCat("model.sparse_stem_channels must be in [1, 63], got ", c.sparse_stem_channels()));
  }
  if (!(c.sparse_depth_scale_m() > 0.0f)) {
    return absl::InvalidArgumentError(
        absl::StrCat("model.sparse_depth_scale_m must be > 0, got ", c.sparse_depth_scale_m()));
  }
  if (!(c.fill_correction_scale() >= 0.0f) || c.fill_correction_scale() > 100.0f) {
    return absl::InvalidArgumentError(
        absl::StrCat("model.fill_correction_scale must be in [0, 100], got ", c.fill_correction_scale()));
  }
  if (!(c.min_depth_m() > 0.0f) || !(c.max_depth_m() > c.min_depth_m())) {
    return absl::InvalidArgumentError(absl::StrCat("model depth range must satisfy 0 < min < max, got [",
                                                   c.min_depth_m(), ", ", c.max_depth_m(), "]"));
  }
  return absl::OkStatus();
}

std::optional<CameraIntrinsics> TrainedCamera(const v1::TrainingMetadata& trained, int width, int height) {
  if (!(trained.fx_norm() > 0 && trained.fy_norm() > 0)) return std::nullopt;
  CameraIntrinsics k;
  k.width = width;
  k.height = height;
  k.fx = trained.fx_norm() * width;
  k.fy = trained.fy_norm() * height;
  k.cx = trained.cx_norm() * width;
  k.cy = trained.cy_norm() * height;
  return k;
}

double CameraDepthScale(const v1::ModelConfig& model, const v1::TrainingMetadata& trained, double fx_norm,
                        double fy_norm) {
  if (model.setting() != v1::SUPERVISED) return 1.0;
  if (fx_norm <= 0 || fy_norm <= 0 || trained.fx_norm() <= 0 || trained.fy_norm() <= 0) return 1.0;
  return std::sqrt((fx_norm / trained.fx_norm()) * (fy_norm / trained.fy_norm()));
}

bool IsRecurrent(const v1::ModelConfig& c) { return c.variant() == v1::RECURRENT; }
bool TakesSparseDepth(const v1::ModelConfig& c) { return c.setting() == v1::COMPLETION; }

bool SameDepthNetwork(const v1::ModelConfig& a, const v1::ModelConfig& b) {
  if (TakesSparseDepth(a) != TakesSparseDepth(b)) return false;
  v1::ModelConfig a_layers = a, b_layers = b;
  if (!TakesSparseDepth(a)) {
    a_layers.clear_setting();
    b_layers.clear_setting();
  }
  return a_layers.SerializeAsString() == b_layers.SerializeAsString();
}

std::string SettingName(v1::Setting s) {
  switch (s) {
    case v1::SUPERVISED:
      return "supervised";
    case v1::SELF_SUPERVISED:
      return "self_supervised";
    case v1::COMPLETION:
      return "completion";
    default:
      return "unspecified";
  }
}

std::string VariantName(v1::Variant v) {
  switch (v) {
    case v1::IMAGE_BASED:
      return "image_based";
    case v1::RECURRENT:
      return "recurrent";
    default:
      return "unspecified";
  }
}

std::string ActivationName(v1::LstmActivation a) {
  switch (a) {
    case v1::LSTM_NONE:
      return "none";
    case v1::LSTM_TANH:
      return "tanh";
    case v1::LSTM_RELU:
      return "relu";
    case v1::LSTM_ELU:
      return "elu";
    default:
      return "unspecified";
  }
}

absl::Status ParseSetting(const std::string& name, v1::Setting* out) {
  const std::string n = absl::AsciiStrToLower(name);
  if (n == "supervised")
    *out = v1::SUPERVISED;
  else if (n == "self_supervised" || n == "selfsup")
    *out = v1::SELF_SUPERVISED;
  else if (n == "completion")
    *out = v1::COMPLETION;
  else
    return absl::InvalidArgumentError(
        absl::StrCat("unknown setting '", name, "' (supervised, self_supervised, completion)"));
  return absl::OkStatus();
}

absl::Status ParseVariant(const std::string& name, v1::Variant* out) {
  const std::string n = absl::AsciiStrToLower(name);
  if (n == "image_based" || n == "image")
    *out = v1::IMAGE_BASED;
  else if (n == "recurrent")
    *out = v1::RECURRENT;
  else
    return absl::InvalidArgumentError(absl::StrCat("unknown variant '", name, "' (image_based, recurrent)"));
  return absl::OkStatus();
}

absl::Status ParseActivation(const std::string& name, v1::LstmActivation* out) {
  const std::string n = absl::AsciiStrToLower(name);
  if (n == "none")
    *out = v1::LSTM_NONE;
  else if (n == "tanh")
    *out = v1::LSTM_TANH;
  else if (n == "relu")
    *out = v1::LSTM_RELU;
  else if (n == "elu")
    *out = v1::LSTM_ELU;
  else
    return absl::InvalidArgumentError(absl::StrCat("unknown LSTM activation '", name, "' (none, tanh, relu, elu)"));
  return absl::OkStatus();
}

}  // namespace depth
