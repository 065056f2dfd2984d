// What every data source yields: one camera frame with its ground truth, LiDAR points, camera
// and pose. Torch-free (OpenCV matrices), so readers, generators and the CLI stay cheap to build;
// core/train/batch_loader.h turns frames into tensors.
#pragma once

#include <opencv2/core.hpp>

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"

namespace depth {

// Pinhole intrinsics in pixels, for an image of width x height. Pixel (u, v) has its centre at
// integer coordinates (u, v), the convention of core/geometry.
struct CameraIntrinsics {
  double fx = 0, fy = 0, cx = 0, cy = 0;
  int width = 0, height = 0;

  // The same camera for an image resized to width x height.
  CameraIntrinsics Resized(int new_width, int new_height) const;
  // Normalised by image size (fx, cx by width; fy, cy by height), as the model stores them.
  double fx_norm() const { return fx / width; }
  double fy_norm() const { return fy / height; }
  double cx_norm() const { return cx / width; }
  double cy_norm() const { return cy / height; }
};

// A LiDAR return projected into the camera: continuous pixel position at the frame's native
// resolution, depth along the camera's optical axis, and the laser ring it came from.
struct ProjectedPoint {
  float u = 0, v = 0;
  float depth = 0;
  int16_t ring = -1;  // -1 when unknown
};

struct Frame {
  std::string id;  // "<sequence>/<index>", unique within a data set
  int index = 0;   // position in its sequence
  double timestamp_s = 0;
  cv::Mat rgb;                        // CV_8UC3, RGB order
  cv::Mat depth;                      // CV_32FC1 ground truth in metres, 0 = missing; may be empty
  bool dense_depth = false;           // true for rendered (synthetic) ground truth
  cv::Mat moving_mask;                // CV_8UC1, 255 on independently moving objects (synthetic only)
  cv::Mat seen;                       // CV_8UC1, 0 where the view shows padding, not the scene; empty: all seen
  std::vector<ProjectedPoint> lidar;  // points in front of the camera, inside the image
  CameraIntrinsics camera;
  std::optional<cv::Matx44d> camera_to_world;  // when the source knows the trajectory
  std::optional<double> speed_mps;             // ground speed at capture (KITTI: OXTS vf; synthetic: exact)
};

// A sequence of frames in temporal order. LoadFrame must be safe to call from several threads.
class SequenceSource {
 public:
  virtual ~SequenceSource() = default;
  virtual const std::string& name() const = 0;
  virtual int num_frames() const = 0;
  virtual absl::StatusOr<Frame> LoadFrame(int index) const = 0;
};

// Rasterises projected points into a depth map of width x height pixels (points given at
// `native` resolution are scaled); the nearest point wins where several land on one pixel.
// Pixel = round(u * sx) + pixel_offset (Monodepth2's ground truth uses offset -1 at native size).
cv::Mat RasterizePoints(const std::vector<ProjectedPoint>& points, const CameraIntrinsics& native, int width,
                        int height, int pixel_offset = 0);

// A seen mask (Frame::seen) at another size: a pixel is seen only where everything it covers was.
cv::Mat ResizeSeenMask(const cv::Mat& seen, cv::Size size);

// The frame at another resolution: RGB area-resampled, intrinsics scaled, dense depth and the
// moving mask nearest-resampled, a pixel seen only where all it covers was seen, LiDAR ground truth re-rasterised from
// the points, points scaled.
Frame ResizeFrame(const Frame& frame, int width, int height);

}  // namespace depth
