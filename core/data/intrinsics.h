// A camera as a client declares it: pinhole intrinsics normalised by the image size (fx and cx by
// its width, fy and cy by its height), so that one declaration holds at any resolution.
#pragma once

#include "absl/status/status.h"

namespace depth {

struct NormalizedIntrinsics {
  float fx_norm = 0, fy_norm = 0, cx_norm = 0, cy_norm = 0;  // all 0 = not given (the model's camera)
};

// All zero, or finite intrinsics of a real camera: focal lengths in (0, 1000), principal point
// inside the image. Open messages and imported snapshots obey this one rule; the message names
// the field ("camera.fx_norm ...").
absl::Status ValidateNormalizedIntrinsics(const NormalizedIntrinsics& camera);

}  // namespace depth
