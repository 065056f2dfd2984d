// Online metric scale for self-supervised depth: a monocular network predicts depth up to
// an unknown factor s (metres = s x prediction). Without ground truth, s is measured per frame from
//   - sparse depth the client sends (any pattern): a robust median of metric / predicted ratios;
//   - the camera's height above the road: the road plane (level, or fitted by RANSAC) under the
//     back-projected prediction lies at distance d from the camera, so s = height / d;
//   - odometry: the pose network (trained with the depth network, so in the same unknown units)
//     moves the camera by |t| between two frames while the vehicle travelled D metres: s = D / |t|;
// and smoothed over time by ScaleTracker, which a session carries in its state. Torch-free.
#pragma once

#include <opencv2/core.hpp>

#include <cstdint>
#include <optional>
#include <string>

#include "absl/status/status.h"
#include "core/data/frame.h"

namespace depth {

// The numbers are the wire's (depth.v1.ScaleSource).
enum class ScaleSource { kNone = 0, kSparse = 1, kCameraHeight = 2, kOdometry = 3 };
std::string ScaleSourceName(ScaleSource source);

// One frame's measurement of s.
struct ScaleMeasurement {
  ScaleSource source = ScaleSource::kNone;
  double scale = 1.0;
  double confidence = 0.0;  // 0..1: share of the evidence that agreed (inliers)
  int support = 0;          // points or pixels that agreed
};

struct SparseScaleOptions {
  int min_points = 8;         // fewer valid points: no measurement
  double outlier_mads = 3.0;  // ratios further than this many (normalised) MADs from the median are rejected
  double min_depth_m = 0.5;   // metric points outside (min, max) are ignored
  double max_depth_m = 80.0;
};

// `predicted`: CV_32FC1 depth up to scale; `sparse`: CV_32FC1 metres at the same size, 0 = none.
// nullopt when too few usable points.
std::optional<ScaleMeasurement> ScaleFromSparse(const cv::Mat& predicted, const cv::Mat& sparse,
                                                const SparseScaleOptions& options = {});

// How the road's orientation is found.
enum class GroundModel {
  // The road's normal is the camera's down axis (a camera mounted level, as KITTI's and most
  // vehicles'), or that axis tilted by a known pitch: each road pixel alone says s = height / (its
  // height below the camera in network units), and the road is the largest set of pixels that
  // agree. Needs only the predicted road's distance right where
  // it is searched, not its slope: self-supervised networks here predict a road that recedes too
  // slowly, which tilts a fitted plane (docs/RESULTS.md, "camera height with a level road").
  kLevel,
  // RANSAC over the plane's normal too: any mount, but needs a predicted road of the right shape.
  kFitted,
};

// The camera pitches accepted from clients, snapshots and flags (degrees, either way).
inline constexpr double kMaxCameraPitchDeg = 30;

struct GroundPlaneOptions {
  double camera_height_m = 1.65;  // KITTI's camera above the road
  // kLevel: the optical axis this many degrees below the horizon (positive: looking down; a camera
  // mounted level: 0). The road's normal is then the camera's down axis tilted by this angle.
  double camera_pitch_deg = 0;
  GroundModel model = GroundModel::kLevel;
  double side_margin = 0.1;  // columns trimmed at each side
  int stride = 2;            // pixel subsampling
  // kLevel: the rows where a level road lies between near_m and far_m ahead (chosen on drives 0009 and
  // 0005); where traffic hides it there (fewer than min_road_share of their pixels look like road), the
  // rows down to the image's bottom as well.
  double near_m = 8, far_m = 20;
  double min_road_share = 0.15;
  // A pixel looks like road when its depth recedes up the column: the pixel whose ray meets a level road
  // recession_step times farther is at least recession_step^min_recession times deeper (a level road:
  // exponent 1; an obstacle, a wall: 0).
  double recession_step = 1.25;
  double min_recession = 0.3;
  double level_tolerance = 0.10;           // road pixels whose scale is within this factor of the consensus agree
  double level_min_inlier_fraction = 0.2;  // fewer of the road pixels agree: no measurement
  // kFitted
  double lower_fraction = 0.45;   // rows of the lower part of the image searched for the road
  int iterations = 150;           // RANSAC hypotheses
  double inlier_relative = 0.05;  // |distance to plane| < this x camera-to-plane distance
  double max_tilt_deg = 20;       // plane normal within this angle of the camera's down axis (+y)
  double min_inlier_fraction = 0.3;
  uint64_t seed = 1;  // RANSAC sampling (deterministic per frame)
};

// `predicted`: CV_32FC1 depth up to scale; `camera`: its intrinsics at that resolution (y down).
// nullopt when no road-like plane is found (too few inliers, or tilted).
std::optional<ScaleMeasurement> ScaleFromCameraHeight(const cv::Mat& predicted, const CameraIntrinsics& camera,
                                                      const GroundPlaneOptions& options = {});

// What a vehicle knows of its own motion at a frame's capture (the wire's Frame.odometer_m, speed_mps).
struct OdometryReading {
  double timestamp_s = 0;
  std::optional<double> odometer_m;  // distance travelled so far
  std::optional<double> speed_mps;   // ground speed
};

// INVALID_ARGUMENT naming the field when `later` cannot follow `earlier`: the odometer went backwards,
// or a speed comes with a timestamp that does not advance.
absl::Status CheckOdometryFollows(const OdometryReading& earlier, const OdometryReading& later);

// Metres travelled between two readings: the odometer difference when both have one, else the mean of
// their speeds times the time between them; nullopt when neither is known.
std::optional<double> TravelledBetween(const OdometryReading& earlier, const OdometryReading& later);

struct OdometryScaleOptions {
  double min_travelled_m = 0.2;        // slower (standing, creeping): the motion says nothing reliable
  double full_confidence_m = 0.5;      // confidence grows linearly up to this distance
  double min_predicted_motion = 1e-6;  // network units; less: the pose network saw no motion
};

// `predicted_translation`: |t| of the pose network between the two frames (network units);
// `travelled_m`: the distance the vehicle travelled between them. nullopt when either is too small.
std::optional<ScaleMeasurement> ScaleFromOdometry(double predicted_translation, double travelled_m,
                                                  const OdometryScaleOptions& options = {});

// One frame's measurement from the evidence there is, as a session takes it: sparse depth when
// given (and enough of it), else `odometry` (the frame's ScaleFromOdometry) when given, else the
// road plane when `camera` is given (with plane.camera_height_m). nullopt when none yields one.
std::optional<ScaleMeasurement> MeasureScale(const cv::Mat& predicted, const cv::Mat& sparse,
                                             const CameraIntrinsics* camera, const GroundPlaneOptions& plane = {},
                                             const std::optional<ScaleMeasurement>& odometry = std::nullopt);

// Smooths measurements over time in log space, each weighted by its confidence: a session's scale.
class ScaleTracker {
 public:
  struct State {
    double log_scale = 0;
    double weight = 0;  // confidence accumulated (decays), 0 = never measured
    ScaleSource source = ScaleSource::kNone;
    double confidence = 0;  // of the last accepted measurement
    int64_t measurements = 0;
  };
  // `memory`: how many frames of full-confidence measurements the estimate averages over.
  explicit ScaleTracker(double memory = 10) : memory_(memory) {}
  void Update(const ScaleMeasurement& m);
  // A frame without a measurement: the estimate ages (its confidence decays).
  void Skip();
  bool has_scale() const { return state_.weight > 0; }
  double scale() const;
  const State& state() const { return state_; }
  void set_state(const State& s) { state_ = s; }

 private:
  double memory_;
  State state_;
};

}  // namespace depth
