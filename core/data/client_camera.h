// A camera as a client declares it: pinhole intrinsics normalised by the image size (fx and cx by
// its width, fy and cy by its height), so that one declaration holds at any resolution. Unlike
// core/geometry/camera.h's NormalizedIntrinsics (the training camera, KITTI's by default), all zero
// here means "not given"; this header needs no LibTorch, so the wire decoding can use it.
#pragma once

#include "absl/status/status.h"

namespace depth {

struct ClientCamera {
  float fx_norm = 0, fy_norm = 0, cx_norm = 0, cy_norm = 0;  // all 0 = not given (the model's camera)
};

// All zero, or finite intrinsics of a real camera: focal lengths in (0, 1000), principal point
// inside the image. Open messages and imported snapshots obey this one rule; the message names
// the field ("camera.fx_norm ...").
absl::Status ValidateClientCamera(const ClientCamera& camera);

}  // namespace depth
