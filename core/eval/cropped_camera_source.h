// A test drive as another camera would have filmed it: each frame cropped to the aspect of
// width x height about its principal point (every row kept, or every column), then resized to
// width x height: the same scene at another focal length and field of view. The ground truth and
// the LiDAR points move with their pixels (no point is invented or lost inside the crop). With
// garg_crop, ground truth outside the original frame's Garg crop is dropped first, so that the
// region scored is the protocol's; score the result without the crop.
#pragma once

#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "core/data/frame.h"

namespace depth {

class CroppedCameraSource final : public SequenceSource {
 public:
  // INVALID_ARGUMENT for a size under 8x8 or over 4096x4096.
  static absl::StatusOr<std::unique_ptr<CroppedCameraSource>> Create(std::shared_ptr<const SequenceSource> inner,
                                                                     int width, int height, bool garg_crop);
  const std::string& name() const override { return name_; }
  int num_frames() const override { return inner_->num_frames(); }
  absl::StatusOr<Frame> LoadFrame(int index) const override;

 private:
  CroppedCameraSource(std::shared_ptr<const SequenceSource> inner, int width, int height, bool garg_crop);

  std::shared_ptr<const SequenceSource> inner_;
  int width_, height_;
  bool garg_crop_;
  std::string name_;
};

}  // namespace depth
