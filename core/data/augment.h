// Monodepth2's training augmentation: with probability 0.5 a colour jitter (brightness, contrast and
// saturation factors in [0.8, 1.2], hue shift in [-0.1, 0.1] of a turn), with probability 0.5 a
// horizontal flip. One parameter set per sample (a triplet or a whole sub-sequence). The jitter is for
// the networks' inputs only; the losses see the unjittered images (flipped like the inputs).
// Optionally (off by default) a zoom about the principal point with depths divided by the zoom: the
// scale augmentation of supervised monocular depth (Eigen et al., NIPS 2014).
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
  double zoom_probability = 0, zoom_max = 1;  // zoom factor uniform in [1, zoom_max]
};

struct AugmentParams {
  bool flip = false;
  bool jitter = false;
  float brightness = 1, contrast = 1, saturation = 1, hue = 0;  // factors; hue in turns
  float zoom = 1;                                               // ZoomFrame's factor; 1 = none
  std::string ToString() const;
  bool operator==(const AugmentParams& o) const;
};

AugmentParams DrawAugmentParams(const AugmentOptions& options, uint64_t seed);

// Colour jitter of a CV_8UC3 RGB image in the order brightness, contrast, saturation, hue.
cv::Mat ApplyColorJitter(const cv::Mat& rgb, const AugmentParams& params);

// The frame seen through a lens `zoom` times longer, cropped about the principal point and resampled
// to its own size, in a world whose depths are divided by `zoom`: objects look `zoom` times larger at
// `1 / zoom` of their depth, as a nearer object would to the original camera (the road stays a road
// at the same camera height, since a pixel's height above the principal point scales as 1 / depth).
// The intrinsics become those of the longer lens (fx, fy times zoom; the principal point stays), so
// view synthesis stays exact: depth / zoom with translation / zoom warps as depth with translation.
// RGB bilinear; dense depth and the moving mask nearest; LiDAR points moved and their depths divided
// (those leaving the image dropped), the ground truth re-rasterised from them; the trajectory's
// translations divided by `zoom`; speed too. zoom must be >= 1.
Frame ZoomFrame(const Frame& frame, double zoom);

// Mirror image, ground truth, mask, LiDAR points and principal point (cx -> width - 1 - cx).
Frame FlipFrame(const Frame& frame);

}  // namespace depth
