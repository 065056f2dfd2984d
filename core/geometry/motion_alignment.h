// The camera's forward motion between two frames in the units of a predicted depth map, measured by
// aligning the frames through that depth (direct, photometric alignment): the earlier frame is warped
// into the later one for candidate motions, and the motion whose warp matches best is taken. Odometry
// (metric_scale.h) sets s = metres travelled / this motion. Why not the pose network's translation: on
// frames it did not train on it follows the vehicle's motion poorly (docs/RESULTS.md, "Odometry by
// alignment"), while the depth network, which this uses, generalises much better. Torch-free.
#pragma once

#include <opencv2/core.hpp>

#include <functional>
#include <optional>

#include "core/data/frame.h"

namespace depth {

struct MotionAlignmentOptions {
  int width = 160;  // frames and depth are aligned at this width (height in proportion): flow of a few pixels
  // Forward motion searched, as a fraction of the median predicted depth (a car at 10 Hz moves 0-4 m
  // among things 5-30 m away), on a log grid of `coarse_steps`, then refined around the best.
  double min_motion = 1e-3, max_motion = 0.5;
  int coarse_steps = 19;
  double max_yaw_rad = 0.02;  // heading change searched between the frames (a turn of ~11 deg/s at 10 Hz)
  int refinements = 3;
  // No measurement when the best warp lowers the photometric error of not moving at all by less than
  // this fraction: a standing car, a textureless view, or depth that fits no motion.
  double min_improvement = 0.02;
  // Scores the candidate warps, which are independent, in parallel: runs body(begin, end) over
  // disjoint chunks that cover [0, n) and returns when all are done (a server passes its LibTorch
  // thread pool, whose threads would otherwise spin idle between forward passes). Unset: in order on
  // the calling thread. The answer does not depend on it: the best candidate is taken in a fixed order.
  std::function<void(int n, const std::function<void(int begin, int end)>& body)> parallel_for;
};

struct AlignedMotion {
  double forward = 0;      // along the optical axis, in the depth's units
  double yaw_rad = 0;      // rotation about the camera's down axis
  double improvement = 0;  // 1 - (error of the best warp) / (error of not moving)
};

// A frame as the alignment compares it: grey CV_32FC1 in [0, 1] at `options.width` (height in
// proportion), from CV_8UC3 or CV_32FC3 in [0, 1] (any channel order) or an image this already made.
// A session keeps its previous frame this way (30 KB at 160x48 instead of 368 KB of 320x96 colour).
cv::Mat AlignmentImage(const cv::Mat& frame, const MotionAlignmentOptions& options = {});

// `later_depth`: CV_32FC1 depth of the later frame up to scale; `earlier`, `later`: the two frames, of
// one size (as above, or from AlignmentImage: the same result, without converting them again);
// `camera`: intrinsics of any of them (normalised by its own size). nullopt when the sizes disagree
// in aspect, the depth has no valid pixel, or no motion explains the frames (see min_improvement).
std::optional<AlignedMotion> AlignForwardMotion(const cv::Mat& later_depth, const cv::Mat& earlier,
                                                const cv::Mat& later, const CameraIntrinsics& camera,
                                                const MotionAlignmentOptions& options = {});

}  // namespace depth
