#include "core/data/client_camera.h"

#include <algorithm>
#include <cmath>
#include <utility>

#include "absl/strings/str_cat.h"

namespace depth {

absl::Status ValidateClientCamera(const ClientCamera& c) {
  const bool lens = c.ignore_bottom_norm != 0 ||
                    std::any_of(c.distortion.begin(), c.distortion.end(), [](float d) { return d != 0; });
  if (c.fx_norm == 0 && c.fy_norm == 0 && c.cx_norm == 0 && c.cy_norm == 0) {
    if (lens) return absl::InvalidArgumentError("camera.distortion and camera.ignore_bottom_norm need the intrinsics");
    return absl::OkStatus();
  }
  for (size_t i = 0; i < c.distortion.size(); ++i) {
    if (!(std::abs(c.distortion[i]) < 10)) {
      return absl::InvalidArgumentError(
          absl::StrCat("camera.distortion[", i, "] ", c.distortion[i], " must be in (-10, 10)"));
    }
  }
  if (!(c.ignore_bottom_norm >= 0 && c.ignore_bottom_norm < 0.5f)) {
    return absl::InvalidArgumentError(
        absl::StrCat("camera.ignore_bottom_norm ", c.ignore_bottom_norm, " must be in [0, 0.5)"));
  }
  const std::pair<const char*, float> fields[] = {
      {"fx_norm", c.fx_norm}, {"fy_norm", c.fy_norm}, {"cx_norm", c.cx_norm}, {"cy_norm", c.cy_norm}};
  for (const auto& [name, value] : fields) {
    if (!std::isfinite(value)) return absl::InvalidArgumentError(absl::StrCat("camera.", name, " is not finite"));
  }
  // Normalised focal lengths of real cameras are O(0.1..10); beyond 1000 the image is a pinhole of a pixel.
  if (!(c.fx_norm > 0 && c.fx_norm < 1000)) {
    return absl::InvalidArgumentError(absl::StrCat("camera.fx_norm ", c.fx_norm, " must be in (0, 1000)"));
  }
  if (!(c.fy_norm > 0 && c.fy_norm < 1000)) {
    return absl::InvalidArgumentError(absl::StrCat("camera.fy_norm ", c.fy_norm, " must be in (0, 1000)"));
  }
  if (!(c.cx_norm > 0 && c.cx_norm < 1)) {
    return absl::InvalidArgumentError(
        absl::StrCat("camera.cx_norm ", c.cx_norm, " puts the principal point outside the image (0, 1)"));
  }
  if (!(c.cy_norm > 0 && c.cy_norm < 1)) {
    return absl::InvalidArgumentError(
        absl::StrCat("camera.cy_norm ", c.cy_norm, " puts the principal point outside the image (0, 1)"));
  }
  return absl::OkStatus();
}

}  // namespace depth
