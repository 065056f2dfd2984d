#include "core/data/lens_camera.h"

#include <google/protobuf/text_format.h>

#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <fstream>
#include <limits>

#include "absl/strings/str_cat.h"
#include "core/data/sources.h"
#include "core/util/files.h"

namespace depth {

bool LensCamera::distorted() const {
  return std::any_of(distortion.begin(), distortion.end(), [](double d) { return d != 0; });
}

CameraIntrinsics LensCamera::At(int width, int height) const {
  CameraIntrinsics k;
  k.width = width;
  k.height = height;
  k.fx = fx_norm * width;
  k.cx = cx_norm * width;
  k.fy = fy_norm * height;
  k.cy = cy_norm * height;
  return k;
}

absl::Status ValidateLensCamera(const v1::LensCamera& c) {
  auto in = [](double v, double lo, double hi) { return std::isfinite(v) && v > lo && v < hi; };
  if (!in(c.fx_norm(), 0, 10))
    return absl::InvalidArgumentError(absl::StrCat("camera.fx_norm ", c.fx_norm(), " not in (0, 10)"));
  if (!in(c.fy_norm(), 0, 10))
    return absl::InvalidArgumentError(absl::StrCat("camera.fy_norm ", c.fy_norm(), " not in (0, 10)"));
  if (!in(c.cx_norm(), 0, 1))
    return absl::InvalidArgumentError(absl::StrCat("camera.cx_norm ", c.cx_norm(), " not in (0, 1)"));
  if (!in(c.cy_norm(), 0, 1))
    return absl::InvalidArgumentError(absl::StrCat("camera.cy_norm ", c.cy_norm(), " not in (0, 1)"));
  if (c.distortion_size() > 5) {
    return absl::InvalidArgumentError(
        absl::StrCat("camera.distortion has ", c.distortion_size(), " coefficients; at most 5 (k1, k2, p1, p2, k3)"));
  }
  for (int i = 0; i < c.distortion_size(); ++i) {
    if (!in(c.distortion(i), -10, 10)) {
      return absl::InvalidArgumentError(
          absl::StrCat("camera.distortion[", i, "] ", c.distortion(i), " not in (-10, 10)"));
    }
  }
  if (!(std::isfinite(c.ignore_bottom_norm()) && c.ignore_bottom_norm() >= 0 && c.ignore_bottom_norm() < 0.5)) {
    return absl::InvalidArgumentError(
        absl::StrCat("camera.ignore_bottom_norm ", c.ignore_bottom_norm(), " not in [0, 0.5)"));
  }
  return absl::OkStatus();
}

absl::StatusOr<LensCamera> LensCameraFromProto(const v1::LensCamera& c) {
  if (absl::Status s = ValidateLensCamera(c); !s.ok()) return s;
  LensCamera out;
  out.fx_norm = c.fx_norm();
  out.fy_norm = c.fy_norm();
  out.cx_norm = c.cx_norm();
  out.cy_norm = c.cy_norm();
  for (int i = 0; i < c.distortion_size(); ++i) out.distortion[static_cast<size_t>(i)] = c.distortion(i);
  out.ignore_bottom_norm = c.ignore_bottom_norm();
  return out;
}

LensCamera LensCameraOf(const ClientCamera& c) {
  LensCamera lens;
  lens.fx_norm = c.fx_norm;
  lens.fy_norm = c.fy_norm;
  lens.cx_norm = c.cx_norm;
  lens.cy_norm = c.cy_norm;
  for (size_t i = 0; i < lens.distortion.size(); ++i) lens.distortion[i] = c.distortion[i];
  lens.ignore_bottom_norm = c.ignore_bottom_norm;
  return lens;
}

absl::StatusOr<v1::LensCamera> ReadLensCameraFile(const std::string& path) {
  absl::StatusOr<std::string> text = ReadFile(path);
  if (!text.ok()) return text.status();
  v1::LensCamera camera;
  if (!google::protobuf::TextFormat::ParseFromString(*text, &camera)) {
    return absl::InvalidArgumentError(absl::StrCat(path, " is not a depth.v1.LensCamera text proto"));
  }
  if (absl::Status s = ValidateLensCamera(camera); !s.ok()) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", s.message()));
  }
  return camera;
}

absl::Status WriteLensCameraFile(const std::string& path, const v1::LensCamera& camera) {
  std::string text;
  if (!google::protobuf::TextFormat::PrintToString(camera, &text)) return absl::InternalError("cannot print camera");
  std::ofstream out(path);
  out << "# depth.v1.LensCamera (proto/depth/v1/camera.proto)\n" << text;
  out.close();
  if (!out) return absl::InternalError(absl::StrCat("cannot write ", path));
  return absl::OkStatus();
}

absl::StatusOr<v1::LensCamera> CalibrateFromChessboards(
    const std::string& dir, int inner_cols, int inner_rows,
    const std::function<void(const std::string& file, bool found)>& progress) {
  if (inner_cols < 2 || inner_rows < 2) {
    return absl::InvalidArgumentError(
        absl::StrCat("chessboard ", inner_cols, "x", inner_rows, ": need >= 2x2 inner corners"));
  }
  absl::StatusOr<std::vector<std::string>> files = ListImageFiles(dir);
  if (!files.ok()) return files.status();
  const cv::Size pattern(inner_cols, inner_rows);
  std::vector<cv::Point3f> board;
  for (int r = 0; r < inner_rows; ++r) {
    for (int c = 0; c < inner_cols; ++c) board.emplace_back(static_cast<float>(c), static_cast<float>(r), 0.f);
  }
  std::vector<std::vector<cv::Point3f>> object_points;
  std::vector<std::vector<cv::Point2f>> image_points;
  cv::Size size;
  for (const std::string& f : *files) {
    const cv::Mat grey = cv::imread(f, cv::IMREAD_GRAYSCALE);
    if (grey.empty()) return absl::DataLossError(absl::StrCat("cannot decode image ", f));
    if (size.empty()) size = grey.size();
    // Some tools save a frame a pixel larger (1281x721): the extra row and column are dropped.
    const int dw = grey.cols - size.width, dh = grey.rows - size.height;
    if (dw < 0 || dh < 0 || dw > 2 || dh > 2) {
      return absl::InvalidArgumentError(absl::StrCat(f, " is ", grey.cols, "x", grey.rows, ", unlike the first (",
                                                     size.width, "x", size.height, ")"));
    }
    const cv::Mat board_image = grey(cv::Rect(0, 0, size.width, size.height));
    std::vector<cv::Point2f> corners;
    const bool found = cv::findChessboardCorners(board_image, pattern, corners,
                                                 cv::CALIB_CB_ADAPTIVE_THRESH | cv::CALIB_CB_NORMALIZE_IMAGE);
    if (found) {
      cv::cornerSubPix(board_image, corners, cv::Size(11, 11), cv::Size(-1, -1),
                       cv::TermCriteria(cv::TermCriteria::EPS + cv::TermCriteria::COUNT, 30, 1e-3));
      image_points.push_back(corners);
      object_points.push_back(board);
    }
    if (progress) progress(f, found);
  }
  if (image_points.size() < 3) {
    return absl::FailedPreconditionError(absl::StrCat("found a ", inner_cols, "x", inner_rows, " chessboard in ",
                                                      image_points.size(), " of ", files->size(), " images of ", dir,
                                                      "; calibration needs at least 3"));
  }
  cv::Mat K, D;
  std::vector<cv::Mat> rvecs, tvecs;
  const double rms = cv::calibrateCamera(object_points, image_points, size, K, D, rvecs, tvecs);
  v1::LensCamera camera;
  camera.set_fx_norm(K.at<double>(0, 0) / size.width);
  camera.set_fy_norm(K.at<double>(1, 1) / size.height);
  camera.set_cx_norm(K.at<double>(0, 2) / size.width);
  camera.set_cy_norm(K.at<double>(1, 2) / size.height);
  for (int i = 0; i < 5; ++i) camera.add_distortion(D.at<double>(0, i));
  camera.set_width(size.width);
  camera.set_height(size.height);
  camera.set_rms_reprojection_px(rms);
  camera.set_boards_used(static_cast<int>(image_points.size()));
  if (absl::Status s = ValidateLensCamera(camera); !s.ok()) {
    return absl::InternalError(absl::StrCat("calibration gave an implausible camera: ", s.message()));
  }
  return camera;
}

absl::StatusOr<FrameRectifier> FrameRectifier::Create(const LensCamera& camera, int width, int height,
                                                      double target_aspect) {
  if (width < 8 || height < 8)
    return absl::InvalidArgumentError(absl::StrCat("frame ", width, "x", height, " too small"));
  if (!(target_aspect >= 0 && std::isfinite(target_aspect))) {
    return absl::InvalidArgumentError(absl::StrCat("target aspect ", target_aspect, " must be >= 0"));
  }
  const CameraIntrinsics k = camera.At(width, height);
  const cv::Matx33d K(k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1);
  cv::Mat full_y;  // the source row of every undistorted pixel, to find the hood's first row
  if (camera.distorted()) {
    const cv::Mat D(1, 5, CV_64F, const_cast<double*>(camera.distortion.data()));
    cv::Mat full_x;
    cv::initUndistortRectifyMap(K, D, cv::noArray(), K, cv::Size(width, height), CV_32FC1, full_x, full_y);
  }
  // The hood: the first undistorted row (from the top) any of whose pixels comes from a hood row.
  const double hood_row = (1.0 - camera.ignore_bottom_norm) * height;
  int bottom = height;
  if (camera.ignore_bottom_norm > 0) {
    if (full_y.empty()) bottom = static_cast<int>(std::ceil(hood_row));
    for (int v = 0; v < full_y.rows && bottom == height; ++v) {
      const float* y = full_y.ptr<float>(v);
      for (int u = 0; u < width; ++u) {
        if (y[u] >= hood_row) {
          bottom = v;
          break;
        }
      }
    }
  }
  cv::Rect crop(0, 0, width, bottom);
  if (target_aspect > 0) {
    const int rows = static_cast<int>(std::lround(width / target_aspect));
    if (rows <= bottom) {  // keep every column, the rows about the principal point
      const int top = std::clamp(static_cast<int>(std::lround(k.cy - rows / 2.0)), 0, bottom - rows);
      crop = cv::Rect(0, top, width, rows);
    } else {  // too few rows: keep them all, the columns about the principal point
      const int cols = static_cast<int>(std::lround(bottom * target_aspect));
      const int left = std::clamp(static_cast<int>(std::lround(k.cx - cols / 2.0)), 0, width - cols);
      crop = cv::Rect(left, 0, cols, bottom);
    }
  }
  if (crop.width < 8 || crop.height < 8) {
    return absl::InvalidArgumentError(
        absl::StrCat("the camera leaves a ", crop.width, "x", crop.height, " picture after its hood and crop"));
  }
  CameraIntrinsics output = k;
  output.cx -= crop.x;
  output.cy -= crop.y;
  output.width = crop.width;
  output.height = crop.height;
  return Build(camera, width, height, output);
}

absl::StatusOr<FrameRectifier> FrameRectifier::ToCamera(const LensCamera& camera, int width, int height,
                                                        const CameraIntrinsics& target) {
  if (width < 8 || height < 8)
    return absl::InvalidArgumentError(absl::StrCat("frame ", width, "x", height, " too small"));
  if (!(target.fx > 0 && target.fy > 0 && target.width >= 8 && target.height >= 8 && std::isfinite(target.cx) &&
        std::isfinite(target.cy))) {
    return absl::InvalidArgumentError(absl::StrCat("target camera fx ", target.fx, " fy ", target.fy, " at ",
                                                   target.width, "x", target.height, " is not a camera"));
  }
  const CameraIntrinsics k = camera.At(width, height);
  // The view at the frame's own pixel scale: the remap neither magnifies nor thins the frame out,
  // and the network's resize then averages (INTER_AREA). A long lens (a view many times the frame)
  // is bounded at four times the frame's area.
  double scale = k.fx / target.fx;
  scale = std::min(scale, std::sqrt(4.0 * width * height / (static_cast<double>(target.width) * target.height)));
  const int w = std::max(8, static_cast<int>(std::lround(target.width * scale)));
  const int h = std::max(8, static_cast<int>(std::lround(target.height * scale)));
  return Build(camera, width, height, target.Resized(w, h));
}

absl::StatusOr<FrameRectifier> FrameRectifier::Build(const LensCamera& camera, int width, int height,
                                                     const CameraIntrinsics& output) {
  FrameRectifier r;
  r.width_ = width;
  r.height_ = height;
  r.camera_ = camera;
  r.output_ = output;
  const CameraIntrinsics k = camera.At(width, height);
  const cv::Size size(output.width, output.height);
  if (camera.distorted()) {
    const cv::Matx33d K(k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1);
    const cv::Matx33d O(output.fx, 0, output.cx, 0, output.fy, output.cy, 0, 0, 1);
    const cv::Mat D(1, 5, CV_64F, const_cast<double*>(camera.distortion.data()));
    cv::initUndistortRectifyMap(K, D, cv::noArray(), O, size, CV_32FC1, r.map_x_, r.map_y_);
  } else {
    r.map_x_.create(size, CV_32FC1);
    r.map_y_.create(size, CV_32FC1);
    for (int v = 0; v < size.height; ++v) {
      float* x = r.map_x_.ptr<float>(v);
      float* y = r.map_y_.ptr<float>(v);
      const float sy = static_cast<float>((v - output.cy) * k.fy / output.fy + k.cy);
      for (int u = 0; u < size.width; ++u) {
        x[u] = static_cast<float>((u - output.cx) * k.fx / output.fx + k.cx);
        y[u] = sy;
      }
    }
  }
  // Where the view looks past the frame's edge or into the hood it shows the nearest frame pixel
  // above the hood (a padding the answer marks unseen), never the hood itself.
  const float last_row =
      static_cast<float>(std::min<double>(height - 1, (1.0 - camera.ignore_bottom_norm) * height - 1));
  r.seen_.create(size, CV_8UC1);
  for (int v = 0; v < size.height; ++v) {
    const float* x = r.map_x_.ptr<float>(v);
    float* y = r.map_y_.ptr<float>(v);
    uchar* seen = r.seen_.ptr<uchar>(v);
    for (int u = 0; u < size.width; ++u) {
      const bool inside = x[u] >= -0.5f && x[u] <= width - 0.5f && y[u] >= -0.5f && y[u] <= last_row + 0.5f;
      seen[u] = inside ? 255 : 0;
      if (y[u] > last_row) y[u] = last_row;
    }
  }
  return r;
}

cv::Mat FrameRectifier::Apply(const cv::Mat& image) const {
  CV_Assert(image.cols == width_ && image.rows == height_);
  cv::Mat out;
  cv::remap(image, out, map_x_, map_y_, cv::INTER_LINEAR, cv::BORDER_REPLICATE);
  return out;
}

Frame FrameRectifier::View(const Frame& frame) const {
  Frame out;
  out.id = frame.id;
  out.index = frame.index;
  out.timestamp_s = frame.timestamp_s;
  out.camera_to_world = frame.camera_to_world;
  out.speed_mps = frame.speed_mps;
  out.dense_depth = frame.dense_depth;
  cv::Mat rgb = frame.rgb;
  if (rgb.size() != input_size()) cv::resize(frame.rgb, rgb, input_size(), 0, 0, cv::INTER_AREA);
  out.rgb = Apply(rgb);
  if (!frame.depth.empty()) out.depth = MapSparse(frame.depth);
  out.lidar = MapPoints(frame.lidar, frame.camera);
  out.camera = output_;
  return out;
}

double FrameRectifier::seen_fraction() const {
  return static_cast<double>(cv::countNonZero(seen_)) / static_cast<double>(seen_.total());
}

std::vector<cv::Point2f> FrameRectifier::ToOutput(const std::vector<cv::Point2f>& pixels) const {
  std::vector<cv::Point2f> out = pixels;
  const CameraIntrinsics k = camera_.At(width_, height_);
  if (camera_.distorted() && !pixels.empty()) {
    const cv::Matx33d K(k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1);
    const cv::Matx33d O(output_.fx, 0, output_.cx, 0, output_.fy, output_.cy, 0, 0, 1);
    const cv::Mat D(1, 5, CV_64F, const_cast<double*>(camera_.distortion.data()));
    cv::undistortPoints(pixels, out, K, D, cv::noArray(), O);
    return out;
  }
  for (cv::Point2f& p : out) {
    p.x = static_cast<float>((p.x - k.cx) * output_.fx / k.fx + output_.cx);
    p.y = static_cast<float>((p.y - k.cy) * output_.fy / k.fy + output_.cy);
  }
  return out;
}

bool FrameRectifier::Sees(const cv::Point2f& input, const cv::Point2f& output) const {
  if (input.y >= (1.0 - camera_.ignore_bottom_norm) * height_) return false;  // the hood
  if (!(output.x >= -0.5f && output.y >= -0.5f && output.x <= output_.width - 0.5f &&
        output.y <= output_.height - 0.5f)) {
    return false;
  }
  const int u = std::clamp(static_cast<int>(std::lround(output.x)), 0, output_.width - 1);
  const int v = std::clamp(static_cast<int>(std::lround(output.y)), 0, output_.height - 1);
  return seen_.at<uchar>(v, u) != 0;
}

std::vector<ProjectedPoint> FrameRectifier::MapPoints(const std::vector<ProjectedPoint>& points,
                                                      const CameraIntrinsics& native) const {
  const double sx = static_cast<double>(width_) / native.width, sy = static_cast<double>(height_) / native.height;
  std::vector<cv::Point2f> pixels;
  pixels.reserve(points.size());
  for (const ProjectedPoint& p : points) {
    pixels.emplace_back(static_cast<float>((p.u + 0.5) * sx - 0.5), static_cast<float>((p.v + 0.5) * sy - 0.5));
  }
  const std::vector<cv::Point2f> moved = ToOutput(pixels);
  std::vector<ProjectedPoint> out;
  out.reserve(points.size());
  for (size_t i = 0; i < points.size(); ++i) {
    if (!Sees(pixels[i], moved[i])) continue;
    ProjectedPoint p = points[i];
    p.u = moved[i].x;
    p.v = moved[i].y;
    out.push_back(p);
  }
  return out;
}

cv::Mat FrameRectifier::MapSparse(const cv::Mat& sparse) const {
  CV_Assert(sparse.type() == CV_32FC1);
  // The sparse map may be at the frame's full size while this rectifier is for a reduced decode.
  CameraIntrinsics native;
  native.width = sparse.cols;
  native.height = sparse.rows;
  std::vector<ProjectedPoint> points;
  for (int v = 0; v < sparse.rows; ++v) {
    const float* row = sparse.ptr<float>(v);
    for (int u = 0; u < sparse.cols; ++u) {
      if (row[u] > 0) points.push_back({static_cast<float>(u), static_cast<float>(v), row[u]});
    }
  }
  cv::Mat out(output_.height, output_.width, CV_32FC1, cv::Scalar(0));
  for (const ProjectedPoint& p : MapPoints(points, native)) {
    const int u = std::clamp(static_cast<int>(std::lround(p.u)), 0, out.cols - 1);
    const int v = std::clamp(static_cast<int>(std::lround(p.v)), 0, out.rows - 1);
    float& d = out.at<float>(v, u);
    if (d == 0 || p.depth < d) d = p.depth;
  }
  return out;
}

cv::Mat FrameRectifier::BackMap(cv::Size size) const {
  const double sx = static_cast<double>(width_) / size.width, sy = static_cast<double>(height_) / size.height;
  std::vector<cv::Point2f> pixels;
  pixels.reserve(static_cast<size_t>(size.area()));
  for (int v = 0; v < size.height; ++v) {
    for (int u = 0; u < size.width; ++u) {
      pixels.emplace_back(static_cast<float>((u + 0.5) * sx - 0.5), static_cast<float>((v + 0.5) * sy - 0.5));
    }
  }
  const std::vector<cv::Point2f> moved = ToOutput(pixels);
  cv::Mat map(size, CV_32FC2);
  for (int v = 0; v < size.height; ++v) {
    for (int u = 0; u < size.width; ++u) {
      const size_t i = static_cast<size_t>(v) * size.width + u;
      map.at<cv::Vec2f>(v, u) = Sees(pixels[i], moved[i]) ? cv::Vec2f(moved[i].x, moved[i].y) : cv::Vec2f(-1, -1);
    }
  }
  return map;
}

FrameRectifier::AnswerMap FrameRectifier::AnswerMapFor(const cv::Mat& back_map, cv::Size depth_size) const {
  CV_Assert(back_map.type() == CV_32FC2);
  const float sx = static_cast<float>(depth_size.width) / output_.width;
  const float sy = static_cast<float>(depth_size.height) / output_.height;
  AnswerMap m;
  m.depth_size = depth_size;
  m.sample.create(back_map.size(), CV_32FC2);
  m.unseen.create(back_map.size(), CV_8UC1);
  for (int v = 0; v < back_map.rows; ++v) {
    const cv::Vec2f* in = back_map.ptr<cv::Vec2f>(v);
    cv::Vec2f* out = m.sample.ptr<cv::Vec2f>(v);
    uchar* unseen = m.unseen.ptr<uchar>(v);
    for (int u = 0; u < back_map.cols; ++u) {
      unseen[u] = in[u][0] < 0 ? 255 : 0;
      out[u] = in[u][0] < 0 ? cv::Vec2f(0, 0) : cv::Vec2f((in[u][0] + 0.5f) * sx - 0.5f, (in[u][1] + 0.5f) * sy - 0.5f);
    }
  }
  return m;
}

cv::Mat FrameRectifier::MapBack(const cv::Mat& depth, const AnswerMap& map) {
  CV_Assert(depth.type() == CV_32FC1 && depth.size() == map.depth_size);
  cv::Mat result;
  cv::remap(depth, result, map.sample, cv::noArray(), cv::INTER_LINEAR, cv::BORDER_REPLICATE);
  result.setTo(std::numeric_limits<float>::quiet_NaN(), map.unseen);
  return result;
}

}  // namespace depth
