#include "core/data/frame.h"

#include <cmath>
#include <opencv2/imgproc.hpp>

namespace depth {

CameraIntrinsics CameraIntrinsics::Resized(int new_width, int new_height) const {
  const double sx = static_cast<double>(new_width) / width, sy = static_cast<double>(new_height) / height;
  CameraIntrinsics k = *this;
  k.fx *= sx;
  k.cx *= sx;
  k.fy *= sy;
  k.cy *= sy;
  k.width = new_width;
  k.height = new_height;
  return k;
}

cv::Mat RasterizePoints(const std::vector<ProjectedPoint>& points, const CameraIntrinsics& native, int width,
                        int height, int pixel_offset) {
  cv::Mat depth(height, width, CV_32FC1, cv::Scalar(0));
  const double sx = static_cast<double>(width) / native.width, sy = static_cast<double>(height) / native.height;
  for (const ProjectedPoint& p : points) {
    // nearbyint rounds half to even, like numpy's round in Monodepth2's generate_depth_map.
    const int u = static_cast<int>(std::nearbyint(p.u * sx)) + pixel_offset;
    const int v = static_cast<int>(std::nearbyint(p.v * sy)) + pixel_offset;
    if (u < 0 || v < 0 || u >= width || v >= height || !(p.depth > 0)) continue;
    float& d = depth.at<float>(v, u);
    if (d == 0 || p.depth < d) d = p.depth;
  }
  return depth;
}

cv::Mat ResizeSeenMask(const cv::Mat& seen, cv::Size size) {
  cv::Mat out;
  cv::resize(seen, out, size, 0, 0, cv::INTER_AREA);
  cv::threshold(out, out, 254, 255, cv::THRESH_BINARY);
  return out;
}

Frame ResizeFrame(const Frame& frame, int width, int height) {
  if (frame.rgb.cols == width && frame.rgb.rows == height) return frame;
  Frame out = frame;
  out.rgb = cv::Mat();  // fresh buffers (the copy shares pixels with `frame`)
  out.depth = cv::Mat();
  out.moving_mask = cv::Mat();
  out.seen = cv::Mat();
  cv::resize(frame.rgb, out.rgb, cv::Size(width, height), 0, 0, cv::INTER_AREA);
  if (!frame.seen.empty()) out.seen = ResizeSeenMask(frame.seen, cv::Size(width, height));
  out.camera = frame.camera.Resized(width, height);
  if (!frame.moving_mask.empty()) {
    cv::resize(frame.moving_mask, out.moving_mask, cv::Size(width, height), 0, 0, cv::INTER_NEAREST);
  }
  if (!frame.depth.empty()) {
    if (frame.dense_depth || frame.lidar.empty()) {
      cv::resize(frame.depth, out.depth, cv::Size(width, height), 0, 0, cv::INTER_NEAREST);
    } else {
      out.depth = RasterizePoints(frame.lidar, frame.camera, width, height);
    }
  }
  const float sx = static_cast<float>(width) / frame.camera.width,
              sy = static_cast<float>(height) / frame.camera.height;
  for (ProjectedPoint& p : out.lidar) {
    p.u *= sx;
    p.v *= sy;
  }
  return out;
}

}  // namespace depth
