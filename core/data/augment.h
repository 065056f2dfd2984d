// Monodepth2's training augmentation: with probability 0.5 a colour jitter (brightness, contrast and
// saturation factors in [0.8, 1.2], hue shift in [-0.1, 0.1] of a turn), with probability 0.5 a
// horizontal flip. One parameter set per sample (a triplet or a whole sub-sequence). The jitter is for
// the networks' inputs only; the losses see the unjittered images (flipped like the inputs).
#pragma once

#include <opencv2/core.hpp>

#include <cstdint>
#include <string>

#include "core/data/frame.h"

namespace depth {

struct AugmentOptions {
  bool enabled = true;
  double jitter_probability = 0.5, flip_probability = 0.5;
  double brightness = 0.2, contrast = 0.2, saturation = 0.2, hue = 0.1;
};

struct AugmentParams {
  bool flip = false;
  bool jitter = false;
  float brightness = 1, contrast = 1, saturation = 1, hue = 0;  // factors; hue in turns
  std::string ToString() const;
  bool operator==(const AugmentParams& o) const;
};

AugmentParams DrawAugmentParams(const AugmentOptions& options, uint64_t seed);

// Colour jitter of a CV_8UC3 RGB image in the order brightness, contrast, saturation, hue.
cv::Mat ApplyColorJitter(const cv::Mat& rgb, const AugmentParams& params);

// Mirror image, ground truth, mask, LiDAR points and principal point (cx -> width - 1 - cx).
Frame FlipFrame(const Frame& frame);

}  // namespace depth
