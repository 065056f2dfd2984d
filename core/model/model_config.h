// Defaults and validation for depth::v1::ModelConfig (proto/depth/v1/model.proto). Torch-free,
// so tools and the server can reason about a model without compiling LibTorch headers.
#pragma once

#include <optional>
#include <string>

#include "absl/status/status.h"
#include "core/data/frame.h"
#include "depth/v1/model.pb.h"

namespace depth {

// Channels of the five encoder feature levels (H/2, H/4, H/8, H/16, H/32).
inline constexpr int kEncoderChannels[5] = {64, 64, 128, 256, 512};

// Returns `config` with every zero/unspecified field set to its documented default
// (192 x 640, 512 hidden channels, 3x3 kernel, ELU, 16 sparse stem channels, 10 m sparse scale,
// depth range 0.1-100 m). Setting and variant have no default and are left alone.
v1::ModelConfig WithDefaults(v1::ModelConfig config);

// Checks a config (after WithDefaults): setting and variant given, resolution a positive multiple
// of 32, odd kernel, sane channel counts and depth range. The message names the field and value.
absl::Status ValidateModelConfig(const v1::ModelConfig& config);

// The factor a model's depth is multiplied by for a camera other than its training camera. A
// monocular metric model judges distance from apparent size: the same pixels seen through a lens of
// k times the focal length (at equal image size) are k times as far. So supervised models scale by
// the geometric mean of the fx and fy ratios (camera over training camera, both normalised by image
// size); completion models take their scale from the sparse input and self-supervised ones have
// none: 1 for them, for an unset camera (0) and for models that do not record their training camera.
double CameraDepthScale(const v1::ModelConfig& model, const v1::TrainingMetadata& trained, double fx_norm,
                        double fy_norm);

// The camera a model trained with, at width x height (its input size, usually); nullopt for a
// model file that does not record it.
std::optional<CameraIntrinsics> TrainedCamera(const v1::TrainingMetadata& trained, int width, int height);

bool IsRecurrent(const v1::ModelConfig& config);
bool TakesSparseDepth(const v1::ModelConfig& config);
// Whether networks built from `a` and `b` have the same layers and meaning, so one's weights may start
// the other: identical configs, or supervised and self-supervised ones that differ only in setting
// (one depth network; the setting changes the loss, not the layers). Completion's sparse stem differs.
bool SameDepthNetwork(const v1::ModelConfig& a, const v1::ModelConfig& b);

// Short human-readable names ("self_supervised", "recurrent", "elu").
std::string SettingName(v1::Setting setting);
std::string VariantName(v1::Variant variant);
std::string ActivationName(v1::LstmActivation activation);

// Parses the names above (case-insensitive); INVALID_ARGUMENT listing the choices otherwise.
absl::Status ParseSetting(const std::string& name, v1::Setting* out);
absl::Status ParseVariant(const std::string& name, v1::Variant* out);
absl::Status ParseActivation(const std::string& name, v1::LstmActivation* out);

}  // namespace depth
