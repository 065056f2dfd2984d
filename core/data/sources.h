// More SequenceSources: frames from a video file or image folder with given intrinsics (no ground
// truth; self-supervised training and the client), and a frame range of another source (splits).
#pragma once

#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/data/frame.h"
#include "core/data/lens_camera.h"

namespace depth {

// The .png/.jpg/.jpeg files of a folder, sorted by name (the frame order of an image-folder clip);
// NOT_FOUND when there are none.
absl::StatusOr<std::vector<std::string>> ListImageFiles(const std::string& dir);

struct VideoSourceOptions {
  // Normalised intrinsics (fx, cx by width; fy, cy by height): KITTI-like defaults.
  double fx_norm = 0.58, fy_norm = 1.92, cx_norm = 0.5, cy_norm = 0.5;
  int resize_width = 0, resize_height = 0;  // keep frames in memory at this size (0: native)
  int max_frames = 0;                       // 0 = all
  double fps = 0;                           // 0: the container's rate (10 Hz for image folders)
  // A calibrated camera instead of the intrinsics above: frames are undistorted, the hood cut off and
  // each frame cropped about the principal point to target_aspect (width / height; 0 = no crop)
  // before resizing (FrameRectifier).
  bool has_lens = false;
  LensCamera lens;
  double target_aspect = 0;
  // With a lens: the view of this camera instead of the crop (FrameRectifier::ToCamera, the model's
  // own camera, as serving and depth_eval map a client's frames): the trained focal length and field
  // of view; where it looks past the frame or into the hood the frame's `seen` mask is 0.
  std::optional<CameraIntrinsics> model_camera;
  // Skip frames whose mean absolute grey difference to the last kept one is below this (0-255).
  double min_frame_difference = 0;
};

// Decodes the whole clip into memory at open (training re-reads frames in random order).
class VideoSource final : public SequenceSource {
 public:
  static absl::StatusOr<std::unique_ptr<VideoSource>> Open(const std::string& path,
                                                           const VideoSourceOptions& options = {});
  const std::string& name() const override { return name_; }
  int num_frames() const override { return static_cast<int>(frames_.size()); }
  absl::StatusOr<Frame> LoadFrame(int index) const override;
  // Frames dropped as near-duplicates of the one before (min_frame_difference).
  int skipped_still_frames() const { return skipped_still_; }

 private:
  std::string name_;
  std::vector<cv::Mat> frames_;     // RGB
  std::vector<int> decoded_index_;  // each kept frame's index in the clip (timestamps)
  cv::Mat seen_;                    // the view's seen mask at the frames' size; empty: all seen
  int skipped_still_ = 0;
  CameraIntrinsics camera_;
  double fps_ = 10;
};

// Frames [first, last) of another source, re-indexed from 0.
class FrameRangeSource final : public SequenceSource {
 public:
  static absl::StatusOr<std::unique_ptr<FrameRangeSource>> Create(std::shared_ptr<const SequenceSource> base, int first,
                                                                  int last);
  const std::string& name() const override { return name_; }
  int num_frames() const override { return last_ - first_; }
  absl::StatusOr<Frame> LoadFrame(int index) const override;

 private:
  std::shared_ptr<const SequenceSource> base_;
  int first_ = 0, last_ = 0;
  std::string name_;
};

}  // namespace depth
