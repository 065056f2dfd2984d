#include "core/eval/cropped_camera_source.h"

#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>

#include "absl/strings/str_cat.h"
#include "core/eval/metrics.h"
#include "core/util/status.h"

namespace depth {

absl::StatusOr<std::unique_ptr<CroppedCameraSource>> CroppedCameraSource::Create(
    std::shared_ptr<const SequenceSource> inner, int width, int height, bool garg_crop) {
  if (width < 8 || height < 8 || width > 4096 || height > 4096) {
    return absl::InvalidArgumentError(absl::StrCat("camera size ", width, "x", height, " not in [8, 4096]"));
  }
  return std::unique_ptr<CroppedCameraSource>(new CroppedCameraSource(std::move(inner), width, height, garg_crop));
}

CroppedCameraSource::CroppedCameraSource(std::shared_ptr<const SequenceSource> inner, int width, int height,
                                         bool garg_crop)
    : inner_(std::move(inner)),
      width_(width),
      height_(height),
      garg_crop_(garg_crop),
      name_(absl::StrCat(inner_->name(), "@", width, "x", height)) {}

absl::StatusOr<Frame> CroppedCameraSource::LoadFrame(int index) const {
  DEPTH_ASSIGN_OR_RETURN(Frame f, inner_->LoadFrame(index));
  const int cols = f.rgb.cols, rows = f.rgb.rows;
  if (!f.depth.empty() && f.depth.size() != f.rgb.size()) {
    return absl::FailedPreconditionError(absl::StrCat(f.id, ": ground truth ", f.depth.cols, "x", f.depth.rows,
                                                      " is not the frame's size ", cols, "x", rows));
  }
  const double aspect = static_cast<double>(width_) / height_;
  cv::Rect crop(0, 0, cols, rows);
  if (static_cast<double>(cols) / rows > aspect) {
    crop.width = std::min(cols, static_cast<int>(std::lround(rows * aspect)));
    crop.x = std::clamp(static_cast<int>(std::lround(f.camera.cx - crop.width / 2.0)), 0, cols - crop.width);
  } else {
    crop.height = std::min(rows, static_cast<int>(std::lround(cols / aspect)));
    crop.y = std::clamp(static_cast<int>(std::lround(f.camera.cy - crop.height / 2.0)), 0, rows - crop.height);
  }
  const double sx = static_cast<double>(width_) / crop.width, sy = static_cast<double>(height_) / crop.height;
  Frame out = f;
  out.moving_mask = cv::Mat();
  cv::resize(f.rgb(crop), out.rgb, cv::Size(width_, height_), 0, 0, sx < 1 ? cv::INTER_AREA : cv::INTER_LINEAR);
  CameraIntrinsics k = f.camera;
  k.cx -= crop.x;
  k.cy -= crop.y;
  k.width = crop.width;
  k.height = crop.height;
  out.camera = k.Resized(width_, height_);
  // Each ground-truth pixel's point to the pixel its centre lands on (the nearest wins a pixel).
  if (!f.depth.empty()) {
    cv::Rect allowed(0, 0, f.depth.cols, f.depth.rows);
    if (garg_crop_) {
      const CropBounds g = GargCrop(f.depth.cols, f.depth.rows);
      allowed = cv::Rect(g.col_begin, g.row_begin, g.col_end - g.col_begin, g.row_end - g.row_begin);
    }
    out.depth = cv::Mat(height_, width_, CV_32FC1, cv::Scalar(0));
    for (int v = std::max(crop.y, allowed.y); v < std::min(crop.br().y, allowed.br().y); ++v) {
      const float* row = f.depth.ptr<float>(v);
      for (int u = std::max(crop.x, allowed.x); u < std::min(crop.br().x, allowed.br().x); ++u) {
        if (!(row[u] > 0)) continue;
        const int nu = std::clamp(static_cast<int>(std::lround((u - crop.x + 0.5) * sx - 0.5)), 0, width_ - 1);
        const int nv = std::clamp(static_cast<int>(std::lround((v - crop.y + 0.5) * sy - 0.5)), 0, height_ - 1);
        float& d = out.depth.at<float>(nv, nu);
        if (d == 0 || row[u] < d) d = row[u];
      }
    }
  }
  out.lidar.clear();
  for (ProjectedPoint p : f.lidar) {
    p.u = static_cast<float>((p.u - crop.x) * sx);
    p.v = static_cast<float>((p.v - crop.y) * sy);
    if (p.u >= -0.5f && p.v >= -0.5f && p.u < width_ - 0.5f && p.v < height_ - 0.5f) out.lidar.push_back(p);
  }
  return out;
}

}  // namespace depth
