// The project's own training data: a deterministic, seeded generator of driving sequences with exact
// ground truth. A procedural street (textured road with lane markings, kerbs and sidewalks, building
// facades with windows, parked and moving cars, poles and trees, sky at infinity) seen by a camera
// 1.65 m above the road that drives forward with varying speed and gentle turns (lane drift), plus an
// HDL-64E-like LiDAR. Frames are ray-cast on demand from analytic primitives, so a sequence costs
// nothing until it is read and any frame can be rendered independently (thread-safe).
//
// World frame: x right, y down, z forward (the camera convention), road surface at y = 0.
#pragma once

#include <opencv2/core.hpp>

#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/data/frame.h"
#include "core/data/kitti_raw.h"

namespace depth {

struct SyntheticOptions {
  int width = 640, height = 192;
  int num_frames = 60;
  uint64_t seed = 1;
  double fps = 10.0;
  bool lidar = true;               // simulate the 64-beam scan (a sizeable part of the render time)
  int lidar_azimuth_steps = 1800;  // returns per ring over 360 degrees (KITTI: about 1,750)
  // Focal length relative to the KITTI-like default (fx 0.58 w, fy 1.92 h): 1.5 = a longer lens.
  double focal_scale = 1.0;
  // The car ahead in the camera's lane: chance per sequence and the range of its centre's initial
  // distance (its rear is about 2 m nearer).
  double lead_car_probability = 0.75;
  double lead_car_min_m = 12, lead_car_max_m = 25;
};

// INVALID_ARGUMENT unless 0 <= probability <= 1 and 4 <= min_m < max_m <= 200 (nearer than 4 m the
// car's rear would be at the camera; beyond 200 m is the renderer's far limit).
absl::Status CheckLeadCar(double probability, double min_m, double max_m);

// What the seed chose for a sequence (for logs and docs).
struct SyntheticSceneSummary {
  double speed_mps = 0;                                  // mean forward speed
  double drift_amplitude_m = 0, drift_wavelength_m = 0;  // lateral drift: the source of turns
  int static_objects = 0, moving_cars = 0;
};

// HDL-64E-like beam elevations in degrees, index 0 = lowest beam (-24.8), 63 = highest (+2).
const std::vector<double>& SyntheticLidarElevationsDeg();

class SyntheticSequence final : public SequenceSource {
 public:
  static absl::StatusOr<std::unique_ptr<SyntheticSequence>> Create(const SyntheticOptions& options);
  ~SyntheticSequence() override;

  const std::string& name() const override { return name_; }
  int num_frames() const override { return options_.num_frames; }
  // RGB, dense depth (camera z, metres; 0 = sky or beyond 200 m), moving mask, pose, intrinsics and the
  // LiDAR scan projected with known rings.
  absl::StatusOr<Frame> LoadFrame(int index) const override;
  // The same frame without the projected scan (for writers that need the raw scan instead).
  absl::StatusOr<Frame> LoadCameraFrame(int index) const;

  // The full 360-degree scan of frame `index` in the Velodyne frame, ring by ring (ring 0 first), each
  // ring one sweep of increasing azimuth starting just left of straight ahead; `rings` gets the beam
  // index of every point.
  std::vector<LidarPoint> RenderScan(int index, std::vector<int16_t>* rings) const;

  const SyntheticOptions& options() const { return options_; }
  const SyntheticSceneSummary& summary() const { return summary_; }
  CameraIntrinsics camera() const;
  cv::Matx44d CameraToWorld(int index) const;
  // Velodyne -> camera: the sensor 0.08 m above and 0.27 m behind the camera, axes x fwd, y left, z up.
  const KittiCalibration& calibration() const { return calib_; }

  struct Scene;  // the generated layout (synthetic.cc)

 private:
  SyntheticSequence() = default;
  absl::StatusOr<Frame> RenderFrame(int index, bool with_lidar) const;
  SyntheticOptions options_;
  std::string name_;
  SyntheticSceneSummary summary_;
  KittiCalibration calib_;
  std::unique_ptr<Scene> scene_;
};

// Writes the sequence in the KITTI raw layout under <root>/synthetic/synthetic_drive_<name>_sync:
// image_02/data/*.png, velodyne_points/data/*.bin, dense_depth/data/*.png (KITTI uint16),
// moving_mask/data/*.png, poses.txt (camera-to-world, 3x4 per line), and the calibration files in
// <root>/synthetic/. KittiDrive reads it back. `progress` is called after each frame.
absl::StatusOr<std::string> WriteSyntheticDrive(const SyntheticSequence& sequence, const std::string& root,
                                                const std::function<void(int done, int total)>& progress = {});

}  // namespace depth
