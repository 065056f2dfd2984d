#include "core/data/client_camera.h"

#include <cmath>
#include <utility>

#include "absl/strings/str_cat.h"

namespace depth {

absl::Status ValidateClientCamera(const ClientCamera& c) {
  if (c.fx_norm == 0 && c.fy_norm == 0 && c.cx_norm == 0 && c.cy_norm == 0) return absl::OkStatus();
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
