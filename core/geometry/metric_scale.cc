#include "core/geometry/metric_scale.h"

#include <algorithm>
#include <cmath>
#include <random>
#include <vector>

#include "absl/strings/str_cat.h"

namespace depth {
namespace {

double Median(std::vector<double> v) {
  const size_t mid = v.size() / 2;
  std::nth_element(v.begin(), v.begin() + static_cast<long>(mid), v.end());
  return v[mid];
}

struct Plane {
  cv::Vec3d n;   // unit normal
  double d = 0;  // n . p + d = 0
};

std::optional<Plane> PlaneThrough(const cv::Vec3d& a, const cv::Vec3d& b, const cv::Vec3d& c) {
  cv::Vec3d n = (b - a).cross(c - a);
  const double len = cv::norm(n);
  if (len < 1e-12) return std::nullopt;
  n /= len;
  return Plane{n, -n.dot(a)};
}

// Least-squares plane through points (the normal is the covariance's smallest eigenvector).
std::optional<Plane> FitPlane(const std::vector<cv::Vec3d>& points) {
  if (points.size() < 3) return std::nullopt;
  cv::Vec3d mean(0, 0, 0);
  for (const auto& p : points) mean += p;
  mean /= static_cast<double>(points.size());
  cv::Matx33d cov = cv::Matx33d::zeros();
  for (const auto& p : points) {
    const cv::Vec3d q = p - mean;
    cov += q * q.t();
  }
  cv::Mat values, vectors;
  cv::eigen(cv::Mat(cov), values, vectors);  // descending eigenvalues
  cv::Vec3d n(vectors.at<double>(2, 0), vectors.at<double>(2, 1), vectors.at<double>(2, 2));
  return Plane{n, -n.dot(mean)};
}

}  // namespace

std::string ScaleSourceName(ScaleSource source) {
  switch (source) {
    case ScaleSource::kSparse:
      return "sparse";
    case ScaleSource::kCameraHeight:
      return "camera_height";
    case ScaleSource::kOdometry:
      return "odometry";
    case ScaleSource::kNone:
      break;
  }
  return "none";
}

std::optional<ScaleMeasurement> ScaleFromSparse(const cv::Mat& predicted, const cv::Mat& sparse,
                                                const SparseScaleOptions& o) {
  if (predicted.empty() || sparse.empty() || predicted.size() != sparse.size() || predicted.type() != CV_32FC1 ||
      sparse.type() != CV_32FC1) {
    return std::nullopt;
  }
  std::vector<double> log_ratios;
  for (int y = 0; y < sparse.rows; ++y) {
    const float* s = sparse.ptr<float>(y);
    const float* p = predicted.ptr<float>(y);
    for (int x = 0; x < sparse.cols; ++x) {
      if (!(s[x] > o.min_depth_m && s[x] < o.max_depth_m) || !(p[x] > 0) || !std::isfinite(p[x])) continue;
      log_ratios.push_back(std::log(static_cast<double>(s[x]) / p[x]));
    }
  }
  if (static_cast<int>(log_ratios.size()) < o.min_points) return std::nullopt;
  // Median and MAD in log space (a ratio twice too large and one half too small are equally far).
  const double median = Median(log_ratios);
  std::vector<double> deviations;
  deviations.reserve(log_ratios.size());
  for (double r : log_ratios) deviations.push_back(std::abs(r - median));
  const double mad = std::max(1.4826 * Median(deviations), 1e-3);
  std::vector<double> inliers;
  for (double r : log_ratios) {
    if (std::abs(r - median) <= o.outlier_mads * mad) inliers.push_back(r);
  }
  if (static_cast<int>(inliers.size()) < o.min_points) return std::nullopt;
  ScaleMeasurement m;
  m.source = ScaleSource::kSparse;
  m.scale = std::exp(Median(inliers));
  m.support = static_cast<int>(inliers.size());
  // Agreement, discounted when there are only a few dozen points.
  m.confidence = static_cast<double>(inliers.size()) / static_cast<double>(log_ratios.size()) *
                 std::min(1.0, static_cast<double>(inliers.size()) / 50.0);
  return m;
}

namespace {

// Intrinsics at the prediction's resolution (the camera's may describe another).
struct PixelCamera {
  double fx, fy, cx, cy;
};

PixelCamera AtResolution(const CameraIntrinsics& k, const cv::Mat& predicted) {
  const double sx = k.width > 0 ? static_cast<double>(predicted.cols) / k.width : 1.0;
  const double sy = k.height > 0 ? static_cast<double>(predicted.rows) / k.height : 1.0;
  return {k.fx * sx, k.fy * sy, k.cx * sx, k.cy * sy};
}

// The pixels of the rows where the road lies up to far_m ahead (side margins trimmed) that look like
// road: their depth recedes up the column as a road's does (an obstacle's stays constant). Each gives
// log(height / the pixel's height below the camera in network units); those of the rows near_m..far_m
// ahead (the preferred ones) and those nearer apart.
struct RoadPixels {
  std::vector<double> in_band, nearer;
  int searched_in_band = 0, searched_nearer = 0;  // pixels with a depth in those rows
};

RoadPixels CollectRoadPixels(const cv::Mat& predicted, const PixelCamera& c, const GroundPlaneOptions& o) {
  const double h = o.camera_height_m;
  const double min_log_recession = o.min_recession * std::log(o.recession_step);
  // A ray at image row y' = (y - cy) / fy meets a road h below the camera at depth h / below(y'), with
  // below = y' cos(pitch) + sin(pitch): the component of the ray along the road's normal.
  const double pitch = o.camera_pitch_deg * M_PI / 180.0, cos_p = std::cos(pitch), sin_p = std::sin(pitch);
  const int margin = static_cast<int>(predicted.cols * o.side_margin);
  const int stride = std::max(1, o.stride);
  RoadPixels road;
  for (int y = 0; y < predicted.rows; y += stride) {
    const double below = (y + 0.5 - c.cy) / c.fy * cos_p + sin_p;
    if (!(below > 0) || h / below > o.far_m) continue;
    const bool in_band = h / below >= o.near_m;
    std::vector<double>& out = in_band ? road.in_band : road.nearer;
    // The row whose ray meets the road recession_step times farther away.
    const double up_ray = (below / o.recession_step - sin_p) / cos_p;
    const int up = static_cast<int>(std::lround(c.cy + up_ray * c.fy - 0.5));
    if (up < 0 || up >= y) continue;
    const float* p = predicted.ptr<float>(y);
    const float* q = predicted.ptr<float>(up);
    for (int x = margin; x < predicted.cols - margin; x += stride) {
      const double z = p[x], z_up = q[x];
      if (!(z > 0) || !std::isfinite(z)) continue;
      ++(in_band ? road.searched_in_band : road.searched_nearer);
      if (!(z_up > 0) || !std::isfinite(z_up) || std::log(z_up / z) < min_log_recession) continue;
      out.push_back(std::log(h / (z * below)));
    }
  }
  return road;
}

std::optional<ScaleMeasurement> ScaleFromLevelRoad(const cv::Mat& predicted, const PixelCamera& c,
                                                   const GroundPlaneOptions& o) {
  constexpr size_t kMinPixels = 30;
  RoadPixels road = CollectRoadPixels(predicted, c, o);
  int searched = road.searched_in_band;
  if (road.in_band.size() < kMinPixels ||
      static_cast<double>(road.in_band.size()) < o.min_road_share * road.searched_in_band) {
    // Traffic hides the road in those rows: the nearer rows count as well, down to the image's bottom.
    road.in_band.insert(road.in_band.end(), road.nearer.begin(), road.nearer.end());
    searched += road.searched_nearer;
  }
  std::vector<double>& log_scales = road.in_band;
  if (log_scales.size() < kMinPixels) return std::nullopt;
  // The consensus: the window of width 2 x tolerance (in log scale) holding the most pixels.
  std::sort(log_scales.begin(), log_scales.end());
  const double width = 2 * std::log1p(o.level_tolerance);
  size_t best_begin = 0, best_count = 0;
  for (size_t begin = 0, end = 0; begin < log_scales.size(); ++begin) {
    while (end < log_scales.size() && log_scales[end] <= log_scales[begin] + width) ++end;
    if (end - begin > best_count) {
      best_count = end - begin;
      best_begin = begin;
    }
  }
  if (static_cast<double>(best_count) < o.level_min_inlier_fraction * static_cast<double>(log_scales.size())) {
    return std::nullopt;
  }
  ScaleMeasurement m;
  m.source = ScaleSource::kCameraHeight;
  m.scale = std::exp(log_scales[best_begin + best_count / 2]);  // the inliers' median (they are sorted)
  m.support = static_cast<int>(best_count);
  // As the fitted plane's: a road filling 60 % of the searched pixels is full confidence.
  m.confidence = std::min(1.0, static_cast<double>(best_count) / searched / 0.6);
  return m;
}

std::optional<ScaleMeasurement> ScaleFromFittedPlane(const cv::Mat& predicted, const PixelCamera& c,
                                                     const GroundPlaneOptions& o) {
  const double fx = c.fx, fy = c.fy, cx = c.cx, cy = c.cy;
  std::vector<cv::Vec3d> points;
  const int first_row = static_cast<int>(predicted.rows * (1.0 - o.lower_fraction));
  const int margin = static_cast<int>(predicted.cols * o.side_margin);
  const int stride = std::max(1, o.stride);
  for (int y = first_row; y < predicted.rows; y += stride) {
    const float* p = predicted.ptr<float>(y);
    for (int x = margin; x < predicted.cols - margin; x += stride) {
      const double z = p[x];
      if (!(z > 0) || !std::isfinite(z)) continue;
      points.emplace_back((x + 0.5 - cx) / fx * z, (y + 0.5 - cy) / fy * z, z);
    }
  }
  if (points.size() < 30) return std::nullopt;
  const double cos_tilt = std::cos(o.max_tilt_deg * M_PI / 180.0);
  std::mt19937_64 rng(o.seed);
  std::uniform_int_distribution<size_t> pick(0, points.size() - 1);
  auto count_inliers = [&](const Plane& plane, std::vector<cv::Vec3d>* inliers) {
    const double tolerance = o.inlier_relative * std::abs(plane.d);
    int count = 0;
    for (const auto& p : points) {
      if (std::abs(plane.n.dot(p) + plane.d) < tolerance) {
        ++count;
        if (inliers) inliers->push_back(p);
      }
    }
    return count;
  };
  std::optional<Plane> best;
  int best_count = 0;
  for (int i = 0; i < o.iterations; ++i) {
    // One draw per statement: the order of a call's arguments is unspecified (GCC and clang differ).
    const size_t a = pick(rng), b = pick(rng), c = pick(rng);
    auto plane = PlaneThrough(points[a], points[b], points[c]);
    if (!plane) continue;
    if (plane->n[1] < 0) plane = Plane{-plane->n, -plane->d};  // normal pointing down (+y), towards the road
    // The road is below the camera (d < 0 with a downward normal: n . 0 + d is the camera's signed
    // distance, negative on the side opposite the normal) and roughly level.
    if (plane->n[1] < cos_tilt || plane->d >= 0) continue;
    const int count = count_inliers(*plane, nullptr);
    if (count > best_count) {
      best_count = count;
      best = plane;
    }
  }
  if (!best) return std::nullopt;
  const double fraction = static_cast<double>(best_count) / static_cast<double>(points.size());
  if (fraction < o.min_inlier_fraction) return std::nullopt;
  std::vector<cv::Vec3d> inliers;
  count_inliers(*best, &inliers);
  std::optional<Plane> refined = FitPlane(inliers);
  if (refined && refined->n[1] < 0) refined = Plane{-refined->n, -refined->d};
  const Plane& plane = refined && refined->n[1] >= cos_tilt && refined->d < 0 ? *refined : *best;
  ScaleMeasurement m;
  m.source = ScaleSource::kCameraHeight;
  m.scale = o.camera_height_m / std::abs(plane.d);
  m.support = static_cast<int>(inliers.size());
  m.confidence = std::min(1.0, fraction / 0.6);  // a road filling 60 % of the searched pixels is full confidence
  return m;
}

}  // namespace

std::optional<ScaleMeasurement> ScaleFromCameraHeight(const cv::Mat& predicted, const CameraIntrinsics& k,
                                                      const GroundPlaneOptions& o) {
  if (predicted.empty() || predicted.type() != CV_32FC1 || !(k.fx > 0) || !(k.fy > 0) || !(o.camera_height_m > 0)) {
    return std::nullopt;
  }
  const PixelCamera c = AtResolution(k, predicted);
  return o.model == GroundModel::kLevel ? ScaleFromLevelRoad(predicted, c, o) : ScaleFromFittedPlane(predicted, c, o);
}

absl::Status CheckOdometryFollows(const OdometryReading& earlier, const OdometryReading& later) {
  if (earlier.odometer_m && later.odometer_m && *later.odometer_m < *earlier.odometer_m) {
    return absl::InvalidArgumentError(absl::StrCat(
        "frame.odometer_m ", *later.odometer_m, " goes backwards (the previous frame's: ", *earlier.odometer_m, ")"));
  }
  const bool by_speed = !(earlier.odometer_m && later.odometer_m) && earlier.speed_mps && later.speed_mps;
  if (by_speed && !(later.timestamp_s > earlier.timestamp_s)) {
    return absl::InvalidArgumentError(absl::StrCat("frame.timestamp_s ", later.timestamp_s,
                                                   " does not advance (the previous frame's: ", earlier.timestamp_s,
                                                   "); frame.speed_mps needs increasing timestamps"));
  }
  return absl::OkStatus();
}

std::optional<double> TravelledBetween(const OdometryReading& earlier, const OdometryReading& later) {
  if (earlier.odometer_m && later.odometer_m) return *later.odometer_m - *earlier.odometer_m;
  if (earlier.speed_mps && later.speed_mps && later.timestamp_s > earlier.timestamp_s) {
    return 0.5 * (*earlier.speed_mps + *later.speed_mps) * (later.timestamp_s - earlier.timestamp_s);
  }
  return std::nullopt;
}

std::optional<ScaleMeasurement> ScaleFromOdometry(double predicted_translation, double travelled_m,
                                                  const OdometryScaleOptions& o) {
  if (!std::isfinite(predicted_translation) || !std::isfinite(travelled_m)) return std::nullopt;
  if (travelled_m < o.min_travelled_m || predicted_translation < o.min_predicted_motion) return std::nullopt;
  ScaleMeasurement m;
  m.source = ScaleSource::kOdometry;
  m.scale = travelled_m / predicted_translation;
  m.confidence = std::min(1.0, travelled_m / o.full_confidence_m);
  m.support = 1;
  return m;
}

std::optional<ScaleMeasurement> MeasureScale(const cv::Mat& predicted, const cv::Mat& sparse,
                                             const CameraIntrinsics* camera, const GroundPlaneOptions& plane,
                                             const std::optional<ScaleMeasurement>& odometry) {
  std::optional<ScaleMeasurement> m;
  if (!sparse.empty()) m = ScaleFromSparse(predicted, sparse);
  if (!m && odometry) m = odometry;
  if (!m && camera != nullptr) m = ScaleFromCameraHeight(predicted, *camera, plane);
  return m;
}

void ScaleTracker::Update(const ScaleMeasurement& m) {
  if (!(m.scale > 0) || !std::isfinite(m.scale) || !(m.confidence > 0)) {
    Skip();
    return;
  }
  const double decay = 1.0 - 1.0 / std::max(1.0, memory_);
  const double old = decay * state_.weight;
  const double weight = old + m.confidence;
  state_.log_scale = (old * state_.log_scale + m.confidence * std::log(m.scale)) / weight;
  state_.weight = weight;
  state_.source = m.source;
  state_.confidence = std::min(1.0, weight / std::max(1.0, memory_));
  ++state_.measurements;
}

void ScaleTracker::Skip() {
  const double decay = 1.0 - 1.0 / std::max(1.0, memory_);
  state_.weight *= decay;
  state_.confidence = std::min(1.0, state_.weight / std::max(1.0, memory_));
}

double ScaleTracker::scale() const { return has_scale() ? std::exp(state_.log_scale) : 1.0; }

}  // namespace depth
