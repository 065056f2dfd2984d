// A real camera with a lens (OpenCV's distortion model) and a hood at the bottom of its frames, and
// the mapping of its frames into a pinhole camera of a given aspect ratio: undistort, cut off the
// hood, crop about the principal point. The trainer's video sources use it, so that a network sees
// the shape of frame it is served, not a squashed one. Torch-free.
#pragma once

#include <opencv2/core.hpp>

#include <array>
#include <functional>
#include <string>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "core/data/client_camera.h"
#include "core/data/frame.h"
#include "depth/v1/camera.pb.h"

namespace depth {

struct LensCamera {
  double fx_norm = 0, fy_norm = 0, cx_norm = 0, cy_norm = 0;  // by width (fx, cx) and height (fy, cy)
  std::array<double, 5> distortion{};                         // k1, k2, p1, p2, k3
  double ignore_bottom_norm = 0;                              // hood: this fraction of the rows

  bool distorted() const;
  // The pinhole part in pixels of a width x height image.
  CameraIntrinsics At(int width, int height) const;
};

// The lens of a camera as a client declares it.
LensCamera LensCameraOf(const ClientCamera& camera);

// Finite focal lengths in (0, 10), principal point inside the image, |distortion| < 10, at most 5
// coefficients, hood fraction in [0, 0.5). The message names the field.
absl::Status ValidateLensCamera(const v1::LensCamera& camera);
absl::StatusOr<LensCamera> LensCameraFromProto(const v1::LensCamera& camera);

// The text proto `depth_data calibrate` writes.
absl::StatusOr<v1::LensCamera> ReadLensCameraFile(const std::string& path);
absl::Status WriteLensCameraFile(const std::string& path, const v1::LensCamera& camera);

// Calibrates from the chessboard images of a folder (OpenCV's findChessboardCorners with subpixel
// refinement, then calibrateCamera with k1, k2, p1, p2, k3): `inner_cols` x `inner_rows` inner
// corners. Every image must have the first one's size (up to 2 pixels more, cropped off); boards
// not found are skipped (at least 3 must be found). `progress` (may be empty) hears each file and whether its board was
// found.
absl::StatusOr<v1::LensCamera> CalibrateFromChessboards(
    const std::string& dir, int inner_cols, int inner_rows,
    const std::function<void(const std::string& file, bool found)>& progress = {});

// Maps width x height frames of `camera` into the pinhole camera output_camera(): one remap per
// frame (undistortion, hood and the view's geometry precomputed).
class FrameRectifier {
 public:
  // A crop: the frame undistorted at its own focal length, the hood cut off, cropped about the
  // principal point to target_aspect (output width / height; 0: every row above the hood and every
  // column). A trainer's video source without model_camera: the clip's shape, its own camera.
  static absl::StatusOr<FrameRectifier> Create(const LensCamera& camera, int width, int height, double target_aspect);
  // The model's own camera ("canonical camera"): the view `target` (a pinhole camera at the
  // network's input size, the one it trained with) would see, at the frame's pixel scale (a view
  // of target's aspect whose focal length in pixels is the frame's). Where the view looks beyond the
  // frame or into the hood it is padded with the nearest pixel and marked unseen (seen()).
  static absl::StatusOr<FrameRectifier> ToCamera(const LensCamera& camera, int width, int height,
                                                 const CameraIntrinsics& target);

  cv::Mat Apply(const cv::Mat& image) const;
  // A whole frame of the input camera (any resolution) as the output sees it: colour remapped,
  // ground truth and LiDAR points moved point by point, the output's camera; no moving mask.
  Frame View(const Frame& frame) const;
  // CV_8UC1 at the output's size: 255 where the output shows the frame, 0 on padding.
  const cv::Mat& seen() const { return seen_; }
  double seen_fraction() const;
  // A sparse depth map of the input's camera, at any size (CV_32F metres, 0 = no point), moved point by point into
  // the output's pixels (the nearest point wins a pixel); points in the hood or outside the view are dropped.
  cv::Mat MapSparse(const cv::Mat& sparse) const;
  // Points given in the pixels of `native` (the input camera at any resolution) in the output's
  // pixels; those the view does not see are dropped.
  std::vector<ProjectedPoint> MapPoints(const std::vector<ProjectedPoint>& points,
                                        const CameraIntrinsics& native) const;
  // For each pixel of an answer of `size` in the input camera's pixels (the frame, resized to
  // `size`), where it lies in the output (CV_32FC2, output pixels; -1, -1 where the output does not
  // see it: the hood, rows or columns outside the view). Computed once per session and size.
  cv::Mat BackMap(cv::Size size) const;
  // A BackMap turned into where to sample a depth map of the output's view at `depth_size` (the
  // network's resolution): built once per session, so that MapBack is one remap per answer.
  struct AnswerMap {
    cv::Size depth_size;
    cv::Mat sample;  // CV_32FC2, pixels of the depth map
    cv::Mat unseen;  // CV_8UC1, 255 where the view does not see the answer's pixel
  };
  AnswerMap AnswerMapFor(const cv::Mat& back_map, cv::Size depth_size) const;
  // `depth` (the map's depth_size) on the answer's pixels: NaN where unseen.
  static cv::Mat MapBack(const cv::Mat& depth, const AnswerMap& map);
  const CameraIntrinsics& output_camera() const { return output_; }
  cv::Size input_size() const { return {width_, height_}; }

 private:
  static absl::StatusOr<FrameRectifier> Build(const LensCamera& camera, int width, int height,
                                              const CameraIntrinsics& output);
  // Output pixel coordinates of input pixels (undistorted, then into the output's pinhole).
  std::vector<cv::Point2f> ToOutput(const std::vector<cv::Point2f>& pixels) const;
  // Whether the output sees the input pixel `input`, which ToOutput sent to `output`.
  bool Sees(const cv::Point2f& input, const cv::Point2f& output) const;

  int width_ = 0, height_ = 0;
  LensCamera camera_;
  cv::Mat map_x_, map_y_;  // output pixel -> input pixel (CV_32F), output-sized
  cv::Mat seen_;           // CV_8UC1, output-sized
  CameraIntrinsics output_;
};

}  // namespace depth
