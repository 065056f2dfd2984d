// A camera as a client declares it: pinhole intrinsics normalised by the image size (fx and cx by
// its width, fy and cy by its height), so that one declaration holds at any resolution. Unlike
// core/geometry/camera.h's NormalizedIntrinsics (the training camera, KITTI's by default), all zero
// here means "not given"; this header needs no LibTorch, so the wire decoding can use it.
#pragma once

#include <array>

#include "absl/status/status.h"

namespace depth {

struct ClientCamera {
  float fx_norm = 0, fy_norm = 0, cx_norm = 0, cy_norm = 0;  // all 0 = not given (the model's camera)
  std::array<float, 5> distortion{};                         // OpenCV's k1, k2, p1, p2, k3
  float ignore_bottom_norm = 0;                              // rows of a hood, as a fraction of the height

  bool given() const { return fx_norm > 0; }
};

// All zero, or finite intrinsics of a real camera: focal lengths in (0, 1000), principal point
// inside the image; distortion coefficients finite in (-10, 10) and a hood fraction in [0, 0.5),
// given only with intrinsics. Open messages and imported snapshots obey this one rule; the message names
// the field ("camera.fx_norm ...").
absl::Status ValidateClientCamera(const ClientCamera& camera);

}  // namespace depth
