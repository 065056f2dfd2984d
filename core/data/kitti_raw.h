// KITTI raw drives: calibration, Velodyne scans, Monodepth2-convention ground truth and laser-ring
// recovery. A drive is <root>/<date>/<date>_drive_<name>_sync with image_02/data/*.png (or *.jpg) and
// (optionally) velodyne_points/data/*.bin; calibration lives one level up in <date>/.
// The synthetic generator writes the same layout plus a dense ground-truth folder, so one reader
// serves both.
#pragma once

#include <opencv2/core.hpp>

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/data/frame.h"

namespace depth {

// One Velodyne return in the sensor frame (x forward, y left, z up, metres) and its reflectance.
struct LidarPoint {
  float x = 0, y = 0, z = 0, reflectance = 0;
};

struct KittiCalibration {
  cv::Matx34d p_rect_02;                   // rectified projection of the left colour camera
  cv::Matx33d r_rect_00;                   // rectifying rotation of the reference camera
  cv::Matx44d velo_to_cam;                 // Velodyne -> reference camera
  std::optional<cv::Matx44d> imu_to_velo;  // GPS/IMU -> Velodyne, from calib_imu_to_velo.txt when present
  int width = 0, height = 0;               // S_rect_02 (rectified image size), 0 when absent

  // P_rect_02 * R_rect_00 * velo_to_cam: Velodyne point -> homogeneous pixel.
  cv::Matx34d VeloToImage() const;
  // Velodyne -> rectified camera 02 coordinates (metres, x right, y down, z forward).
  cv::Matx44d VeloToRectifiedCamera() const;
  // Velodyne -> camera 02 itself: the rectified frame moved to camera 02's optical centre (the
  // translation K^-1 P_rect_02[:, 3]), for poses.
  cv::Matx44d VeloToCamera02() const;
  // The intrinsics of P_rect_02 for a width x height image.
  CameraIntrinsics Camera(int image_width, int image_height) const;
};

// One OXTS (GPS/IMU) record of a KITTI raw drive, oxts/data/<frame>.txt: the first six of its 30
// fields (the rest are velocities, accelerations and fix quality).
struct OxtsRecord {
  double lat_deg = 0, lon_deg = 0, alt_m = 0;
  double roll_rad = 0, pitch_rad = 0, yaw_rad = 0;
  std::optional<double> forward_speed_mps;  // vf, the 9th field, when the record has it
};

// Reads one OXTS file; a missing file, fewer than six numbers or a non-number is an error naming it.
absl::StatusOr<OxtsRecord> ReadOxtsRecord(const std::string& path);

// The IMU-to-world pose of a record as the KITTI devkit defines it: a Mercator projection with scale
// cos(lat0) of the drive's first record (x east, y north, z up, metres), rotation Rz(yaw) Ry(pitch)
// Rx(roll).
cv::Matx44d OxtsImuToWorld(const OxtsRecord& record, double mercator_scale);

// Camera-02-to-world poses from a drive's OXTS records, world = camera 02 at the first record.
std::vector<cv::Matx44d> OxtsCameraPoses(const std::vector<OxtsRecord>& records, const KittiCalibration& calib);

// Parses calib_cam_to_cam.txt and calib_velo_to_cam.txt, and calib_imu_to_velo.txt when
// `imu_to_velo_path` names an existing file. Takes the keys it needs and ignores the
// rest; a missing key or a malformed line is an error naming the file and the key.
absl::StatusOr<KittiCalibration> ReadKittiCalibration(const std::string& cam_to_cam_path,
                                                      const std::string& velo_to_cam_path,
                                                      const std::string& imu_to_velo_path = "");

// Writes the two calibration files for a synthetic camera: R_rect_00 = I, P_rect_02 = K [I | 0].
absl::Status WriteKittiCalibration(const std::string& date_dir, const CameraIntrinsics& camera,
                                   const cv::Matx44d& velo_to_cam);

// Reads a .bin scan of float32 (x, y, z, reflectance) records. A missing or empty file, or one whose
// size is not a whole number of records, is an error naming the file.
absl::StatusOr<std::vector<LidarPoint>> ReadVelodyneScan(const std::string& path);
absl::Status WriteVelodyneScan(const std::string& path, const std::vector<LidarPoint>& scan);

// Recovers each point's laser ring from the order of the records. A scan runs ring by ring, each ring
// one sweep of increasing azimuth atan2(y, x) over one revolution that starts near the azimuth of the
// scan's first point. Measured from that start (modulo 360), a point's position in the revolution grows
// through a ring, even across the +-180 wrap or a cropped-away rear half, and falls back where the next
// ring begins: each fall of more than 10 degrees starts a new ring. Works on full 360-degree scans, on
// forward-cropped ones and on rings with gaps (sky); returns one ring index per point.
std::vector<int16_t> RecoverRings(const std::vector<LidarPoint>& scan);

// How a projected point's depth is measured.
enum class LidarDepth {
  kVelodyneForward,  // the Velodyne x coordinate: Monodepth2's generate_depth_map convention
  kCameraZ,          // depth along the camera's optical axis (matches rendered dense depth)
};

// Projects the scan into a width x height image (the resolution P_rect_02 is for). Keeps points with
// Velodyne x >= 0 that land inside the image. With `monodepth2_pixels`, u and v are shifted by -1 so
// that rounding reproduces Monodepth2's "round(uv) - 1" pixel; see KittiGroundTruth for the exact map.
std::vector<ProjectedPoint> ProjectScan(const std::vector<LidarPoint>& scan, const std::vector<int16_t>& rings,
                                        const KittiCalibration& calib, int width, int height, LidarDepth depth,
                                        bool monodepth2_pixels);

// Monodepth2's ground truth: pixel = round(uv) - 1 (round half to even, like numpy), inside the image,
// nearest point wins, depth = Velodyne x. CV_32FC1, 0 = missing.
cv::Mat KittiGroundTruth(const std::vector<LidarPoint>& scan, const KittiCalibration& calib, int width, int height);

struct KittiDriveOptions {
  // Drop frames whose files fail the cheap checks at open (missing image, missing, empty or
  // malformed scan) with a warning on stderr, instead of failing Open.
  bool skip_invalid_frames = false;
  // Load LiDAR points and ground truth (when the drive has scans).
  bool load_lidar = true;
};

// A drive as a SequenceSource. Frame rgb at native resolution; depth is the dense ground-truth folder
// when present (synthetic drives), otherwise Monodepth2 ground truth from the scan. camera_to_world
// comes from poses.txt (KITTI odometry format) when present, else from oxts/data/*.txt with
// calib_imu_to_velo.txt; timestamps from image_02/timestamps.txt, else 10 Hz.
class KittiDrive final : public SequenceSource {
 public:
  static absl::StatusOr<std::unique_ptr<KittiDrive>> Open(const std::string& drive_dir,
                                                          const KittiDriveOptions& options = {});

  const std::string& name() const override { return name_; }
  int num_frames() const override { return static_cast<int>(stems_.size()); }
  absl::StatusOr<Frame> LoadFrame(int index) const override;

  const KittiCalibration& calibration() const { return calib_; }
  const std::string& drive_dir() const { return drive_dir_; }
  bool has_lidar() const { return has_lidar_; }
  bool has_dense_depth() const { return has_dense_depth_; }
  std::string ImagePath(int index) const;
  std::string ScanPath(int index) const;
  // Reads just the scan of a frame.
  absl::StatusOr<std::vector<LidarPoint>> LoadScan(int index) const;

 private:
  KittiDrive() = default;
  std::string drive_dir_, name_;
  KittiDriveOptions options_;
  KittiCalibration calib_;
  std::vector<std::string> stems_;                 // file names without extension, in temporal order
  std::string image_extension_;                    // ".png", ".jpg" or ".jpeg"
  std::vector<double> timestamps_;                 // seconds from the first frame
  std::vector<std::optional<cv::Matx44d>> poses_;  // camera-to-world, from poses.txt or oxts/ when present
  std::vector<std::optional<double>> speeds_;      // OXTS forward speed when present
  bool has_lidar_ = false, has_dense_depth_ = false;
};

// All drives under a KITTI raw root (<root>/<date>/*_sync), sorted by path.
absl::StatusOr<std::vector<std::string>> FindKittiDrives(const std::string& root);

}  // namespace depth
