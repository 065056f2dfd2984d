#include "core/data/kitti_raw.h"

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <sstream>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"
#include "core/data/depth_io.h"
#include "core/util/status.h"

namespace depth {
namespace fs = std::filesystem;
namespace {

using KeyValues = std::map<std::string, std::string, std::less<>>;

absl::StatusOr<KeyValues> ReadKeyValueFile(const std::string& path) {
  std::ifstream in(path);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot open calibration file ", path));
  KeyValues kv;
  std::string line;
  while (std::getline(in, line)) {
    const size_t colon = line.find(':');
    if (colon == std::string::npos) continue;  // blank or foreign lines carry no key
    kv[std::string(absl::StripAsciiWhitespace(line.substr(0, colon)))] =
        std::string(absl::StripAsciiWhitespace(line.substr(colon + 1)));
  }
  return kv;
}

absl::StatusOr<std::vector<double>> ParseNumbers(const KeyValues& kv, const std::string& key, size_t count,
                                                 const std::string& path) {
  auto it = kv.find(key);
  if (it == kv.end()) return absl::InvalidArgumentError(absl::StrCat(path, ": missing key '", key, "'"));
  std::vector<double> values;
  for (absl::string_view token : absl::StrSplit(it->second, ' ', absl::SkipWhitespace())) {
    double v = 0;
    if (!absl::SimpleAtod(token, &v) || !std::isfinite(v)) {
      return absl::InvalidArgumentError(absl::StrCat(path, ": key '", key, "' has a malformed number '", token, "'"));
    }
    values.push_back(v);
  }
  if (values.size() != count) {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": key '", key, "' has ", values.size(), " values, expected ", count));
  }
  return values;
}

// The rigid transform [R | T] of a calibration file's "R" (9 values, row-major) and "T" (3) keys.
absl::StatusOr<cv::Matx44d> ParseRigid(const KeyValues& kv, const std::string& path) {
  DEPTH_ASSIGN_OR_RETURN(const std::vector<double> r, ParseNumbers(kv, "R", 9, path));
  DEPTH_ASSIGN_OR_RETURN(const std::vector<double> t, ParseNumbers(kv, "T", 3, path));
  cv::Matx44d m = cv::Matx44d::eye();
  for (int i = 0; i < 9; ++i) m(i / 3, i % 3) = r[i];
  for (int i = 0; i < 3; ++i) m(i, 3) = t[i];
  return m;
}

// Within a ring the azimuth moves forward by fractions of a degree (plus noise well below 1 degree); a
// fall of more than this marks the start of the next ring.
constexpr double kRingRestartDeg = 10.0;

// Azimuth in degrees, in (-180, 180].
double AzimuthDeg(const LidarPoint& p) { return std::atan2(p.y, p.x) * 180.0 / M_PI; }

std::string FormatRow(const double* v, int n) {
  std::string s;
  for (int i = 0; i < n; ++i) absl::StrAppend(&s, i ? " " : "", absl::StrFormat("%.12e", v[i]));
  return s;
}

}  // namespace

cv::Matx44d KittiCalibration::VeloToRectifiedCamera() const {
  cv::Matx44d rect = cv::Matx44d::eye();
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) rect(r, c) = r_rect_00(r, c);
  return rect * velo_to_cam;
}

cv::Matx44d KittiCalibration::VeloToCamera02() const {
  // P_rect_02 = K [I | t]: t = K^-1 p4 with K upper triangular.
  const double fx = p_rect_02(0, 0), s = p_rect_02(0, 1), cx = p_rect_02(0, 2);
  const double fy = p_rect_02(1, 1), cy = p_rect_02(1, 2);
  const double tz = p_rect_02(2, 3);
  const double ty = (p_rect_02(1, 3) - cy * tz) / fy;
  const double tx = (p_rect_02(0, 3) - s * ty - cx * tz) / fx;
  cv::Matx44d shift = cv::Matx44d::eye();
  shift(0, 3) = tx;
  shift(1, 3) = ty;
  shift(2, 3) = tz;
  return shift * VeloToRectifiedCamera();
}

absl::StatusOr<OxtsRecord> ReadOxtsRecord(const std::string& path) {
  std::ifstream in(path);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot open OXTS file ", path));
  std::string line;
  std::getline(in, line);
  std::vector<double> v;
  for (absl::string_view token : absl::StrSplit(line, ' ', absl::SkipWhitespace())) {
    double x = 0;
    if (!absl::SimpleAtod(token, &x) || !std::isfinite(x)) {
      return absl::InvalidArgumentError(absl::StrCat(path, ": malformed number '", token, "'"));
    }
    v.push_back(x);
    if (v.size() == 9) break;
  }
  if (v.size() < 6) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": ", v.size(), " numbers, expected the 30 OXTS fields"));
  }
  if (std::abs(v[0]) > 90 || std::abs(v[1]) > 180) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": latitude/longitude out of range"));
  }
  OxtsRecord r{v[0], v[1], v[2], v[3], v[4], v[5], std::nullopt};
  if (v.size() >= 9) r.forward_speed_mps = v[8];
  return r;
}

cv::Matx44d OxtsImuToWorld(const OxtsRecord& r, double mercator_scale) {
  constexpr double kEarthRadiusM = 6378137.0;
  const double tx = mercator_scale * r.lon_deg * M_PI * kEarthRadiusM / 180.0;
  const double ty = mercator_scale * kEarthRadiusM * std::log(std::tan((90.0 + r.lat_deg) * M_PI / 360.0));
  const double cr = std::cos(r.roll_rad), sr = std::sin(r.roll_rad);
  const double cp = std::cos(r.pitch_rad), sp = std::sin(r.pitch_rad);
  const double cy = std::cos(r.yaw_rad), sy = std::sin(r.yaw_rad);
  const cv::Matx33d rx(1, 0, 0, 0, cr, -sr, 0, sr, cr);
  const cv::Matx33d ry(cp, 0, sp, 0, 1, 0, -sp, 0, cp);
  const cv::Matx33d rz(cy, -sy, 0, sy, cy, 0, 0, 0, 1);
  const cv::Matx33d rot = rz * ry * rx;
  cv::Matx44d m = cv::Matx44d::eye();
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) m(i, j) = rot(i, j);
  m(0, 3) = tx;
  m(1, 3) = ty;
  m(2, 3) = r.alt_m;
  return m;
}

std::vector<cv::Matx44d> OxtsCameraPoses(const std::vector<OxtsRecord>& records, const KittiCalibration& calib) {
  std::vector<cv::Matx44d> poses;
  if (records.empty()) return poses;
  const double scale = std::cos(records.front().lat_deg * M_PI / 180.0);
  const cv::Matx44d imu_to_cam = calib.VeloToCamera02() * calib.imu_to_velo.value_or(cv::Matx44d::eye());
  const cv::Matx44d cam_to_imu = imu_to_cam.inv();
  // World = camera 02 at the first record: cam_i -> imu_i -> oxts world -> imu_0 -> cam_0.
  const cv::Matx44d oxts_to_cam0 = imu_to_cam * OxtsImuToWorld(records.front(), scale).inv();
  for (const OxtsRecord& r : records) poses.push_back(oxts_to_cam0 * OxtsImuToWorld(r, scale) * cam_to_imu);
  return poses;
}

cv::Matx34d KittiCalibration::VeloToImage() const { return p_rect_02 * VeloToRectifiedCamera(); }

CameraIntrinsics KittiCalibration::Camera(int image_width, int image_height) const {
  CameraIntrinsics k;
  k.fx = p_rect_02(0, 0);
  k.fy = p_rect_02(1, 1);
  k.cx = p_rect_02(0, 2);
  k.cy = p_rect_02(1, 2);
  k.width = width > 0 ? width : image_width;
  k.height = height > 0 ? height : image_height;
  return (k.width == image_width && k.height == image_height) ? k : k.Resized(image_width, image_height);
}

absl::StatusOr<KittiCalibration> ReadKittiCalibration(const std::string& cam_to_cam_path,
                                                      const std::string& velo_to_cam_path,
                                                      const std::string& imu_to_velo_path) {
  DEPTH_ASSIGN_OR_RETURN(const KeyValues cam, ReadKeyValueFile(cam_to_cam_path));
  DEPTH_ASSIGN_OR_RETURN(const KeyValues velo, ReadKeyValueFile(velo_to_cam_path));
  KittiCalibration calib;
  DEPTH_ASSIGN_OR_RETURN(const std::vector<double> p, ParseNumbers(cam, "P_rect_02", 12, cam_to_cam_path));
  DEPTH_ASSIGN_OR_RETURN(const std::vector<double> r, ParseNumbers(cam, "R_rect_00", 9, cam_to_cam_path));
  for (int i = 0; i < 12; ++i) calib.p_rect_02(i / 4, i % 4) = p[i];
  for (int i = 0; i < 9; ++i) calib.r_rect_00(i / 3, i % 3) = r[i];
  DEPTH_ASSIGN_OR_RETURN(calib.velo_to_cam, ParseRigid(velo, velo_to_cam_path));
  if (!(calib.p_rect_02(0, 0) > 0 && calib.p_rect_02(1, 1) > 0)) {
    return absl::InvalidArgumentError(absl::StrCat(cam_to_cam_path, ": P_rect_02 has non-positive focal lengths"));
  }
  if (cam.count("S_rect_02")) {
    DEPTH_ASSIGN_OR_RETURN(const std::vector<double> s, ParseNumbers(cam, "S_rect_02", 2, cam_to_cam_path));
    calib.width = static_cast<int>(std::lround(s[0]));
    calib.height = static_cast<int>(std::lround(s[1]));
  }
  if (!imu_to_velo_path.empty() && fs::exists(imu_to_velo_path)) {
    DEPTH_ASSIGN_OR_RETURN(const KeyValues imu, ReadKeyValueFile(imu_to_velo_path));
    DEPTH_ASSIGN_OR_RETURN(calib.imu_to_velo, ParseRigid(imu, imu_to_velo_path));
  }
  return calib;
}

absl::Status WriteKittiCalibration(const std::string& date_dir, const CameraIntrinsics& k,
                                   const cv::Matx44d& velo_to_cam) {
  std::error_code ec;
  fs::create_directories(date_dir, ec);
  const double identity[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  const double p[12] = {k.fx, 0, k.cx, 0, 0, k.fy, k.cy, 0, 0, 0, 1, 0};
  const double size[2] = {static_cast<double>(k.width), static_cast<double>(k.height)};
  {
    std::ofstream out(date_dir + "/calib_cam_to_cam.txt");
    out << "calib_time: synthetic (recurrent-depth generator)\n"
        << "S_rect_02: " << FormatRow(size, 2) << "\n"
        << "R_rect_00: " << FormatRow(identity, 9) << "\n"
        << "P_rect_02: " << FormatRow(p, 12) << "\n";
    if (!out) return absl::InternalError(absl::StrCat("cannot write ", date_dir, "/calib_cam_to_cam.txt"));
  }
  double r[9], t[3];
  for (int i = 0; i < 9; ++i) r[i] = velo_to_cam(i / 3, i % 3);
  for (int i = 0; i < 3; ++i) t[i] = velo_to_cam(i, 3);
  std::ofstream out(date_dir + "/calib_velo_to_cam.txt");
  out << "calib_time: synthetic (recurrent-depth generator)\n"
      << "R: " << FormatRow(r, 9) << "\nT: " << FormatRow(t, 3) << "\n";
  if (!out) return absl::InternalError(absl::StrCat("cannot write ", date_dir, "/calib_velo_to_cam.txt"));
  return absl::OkStatus();
}

absl::StatusOr<std::vector<LidarPoint>> ReadVelodyneScan(const std::string& path) {
  std::error_code ec;
  const auto size = fs::file_size(path, ec);
  if (ec) return absl::NotFoundError(absl::StrCat("cannot read Velodyne scan ", path, ": ", ec.message()));
  if (size == 0) return absl::DataLossError(absl::StrCat("Velodyne scan ", path, " is empty"));
  if (size % sizeof(LidarPoint) != 0) {
    return absl::DataLossError(absl::StrCat("Velodyne scan ", path, " has ", size,
                                            " bytes, not a whole number of 16-byte (x, y, z, reflectance) records"));
  }
  std::vector<LidarPoint> scan(size / sizeof(LidarPoint));
  std::ifstream in(path, std::ios::binary);
  if (!in.read(reinterpret_cast<char*>(scan.data()), static_cast<std::streamsize>(size))) {
    return absl::DataLossError(absl::StrCat("short read from Velodyne scan ", path));
  }
  return scan;
}

absl::Status WriteVelodyneScan(const std::string& path, const std::vector<LidarPoint>& scan) {
  std::ofstream out(path, std::ios::binary);
  out.write(reinterpret_cast<const char*>(scan.data()), static_cast<std::streamsize>(scan.size() * sizeof(LidarPoint)));
  if (!out) return absl::InternalError(absl::StrCat("cannot write Velodyne scan ", path));
  return absl::OkStatus();
}

std::vector<int16_t> RecoverRings(const std::vector<LidarPoint>& scan) {
  std::vector<int16_t> rings(scan.size(), 0);
  if (scan.empty()) return rings;
  // Position within the revolution, measured from where the scan starts: it grows through a ring
  // (the +-180 wrap and a cropped rear half only skip ahead) and falls back where the next ring begins.
  const double start = AzimuthDeg(scan[0]);
  // A ring's first return sits at the start azimuth up to rounding: count a hair below it as 0, not 360.
  constexpr double kSlack = 0.05;
  auto position = [start](double az) { return std::fmod(az - start + kSlack + 720.0, 360.0) - kSlack; };
  int ring = 0;
  double previous = 0;
  for (size_t i = 0; i < scan.size(); ++i) {
    const double a = position(AzimuthDeg(scan[i]));
    if (a < previous - kRingRestartDeg) ++ring;
    previous = a;
    rings[i] = static_cast<int16_t>(std::min(ring, 32767));
  }
  return rings;
}

std::vector<ProjectedPoint> ProjectScan(const std::vector<LidarPoint>& scan, const std::vector<int16_t>& rings,
                                        const KittiCalibration& calib, int width, int height, LidarDepth depth,
                                        bool monodepth2_pixels) {
  const cv::Matx34d p = calib.VeloToImage();
  const cv::Matx44d to_cam = calib.VeloToRectifiedCamera();
  std::vector<ProjectedPoint> out;
  out.reserve(scan.size() / 4);
  const double shift = monodepth2_pixels ? 1.0 : 0.0;
  for (size_t i = 0; i < scan.size(); ++i) {
    const LidarPoint& pt = scan[i];
    if (!(pt.x >= 0)) continue;
    const cv::Vec4d x(pt.x, pt.y, pt.z, 1.0);
    const cv::Vec3d uvw = p * x;
    if (!(uvw[2] > 0)) continue;
    const double u = uvw[0] / uvw[2] - shift, v = uvw[1] / uvw[2] - shift;
    // Keep what rounds into the image (the ground-truth rule), not only what lies strictly inside.
    if (u < -0.5 || v < -0.5 || u >= width - 0.5 || v >= height - 0.5) continue;
    ProjectedPoint q;
    q.u = static_cast<float>(u);
    q.v = static_cast<float>(v);
    q.depth = depth == LidarDepth::kVelodyneForward ? pt.x : static_cast<float>((to_cam * x)[2]);
    q.ring = i < rings.size() ? rings[i] : -1;
    out.push_back(q);
  }
  return out;
}

cv::Mat KittiGroundTruth(const std::vector<LidarPoint>& scan, const KittiCalibration& calib, int width, int height) {
  const cv::Matx34d p = calib.VeloToImage();
  cv::Mat depth(height, width, CV_32FC1, cv::Scalar(0));
  for (const LidarPoint& pt : scan) {
    if (!(pt.x >= 0)) continue;
    const cv::Vec3d uvw = p * cv::Vec4d(pt.x, pt.y, pt.z, 1.0);
    const double uf = uvw[0] / uvw[2], vf = uvw[1] / uvw[2];
    // A point near the camera plane projects far outside any image; converting that to int is
    // undefined behaviour (UBSan reports it: scripts/sanitize.sh).
    if (!(std::abs(uf) < 1e6 && std::abs(vf) < 1e6)) continue;
    const int u = static_cast<int>(std::nearbyint(uf)) - 1;
    const int v = static_cast<int>(std::nearbyint(vf)) - 1;
    if (u < 0 || v < 0 || u >= width || v >= height) continue;
    float& d = depth.at<float>(v, u);
    if (d == 0 || pt.x < d) d = pt.x;
  }
  return depth;
}

namespace {

std::vector<std::string> SortedStems(const fs::path& dir, const std::string& extension) {
  std::vector<std::string> stems;
  std::error_code ec;
  for (const auto& entry : fs::directory_iterator(dir, ec)) {
    if (entry.is_regular_file() && entry.path().extension() == extension) stems.push_back(entry.path().stem().string());
  }
  std::sort(stems.begin(), stems.end());
  return stems;
}

// KITTI timestamps: "2011-09-26 13:02:25.964389445"; seconds since midnight is enough for differences.
std::optional<double> ParseTimestamp(const std::string& line) {
  const size_t space = line.find(' ');
  if (space == std::string::npos) return std::nullopt;
  int h = 0, m = 0;
  double s = 0;
  if (std::sscanf(line.c_str() + space + 1, "%d:%d:%lf", &h, &m, &s) != 3) return std::nullopt;
  return h * 3600.0 + m * 60.0 + s;
}

}  // namespace

absl::StatusOr<std::unique_ptr<KittiDrive>> KittiDrive::Open(const std::string& drive_dir,
                                                             const KittiDriveOptions& options) {
  const fs::path dir(drive_dir);
  const fs::path image_dir = dir / "image_02" / "data";
  if (!fs::is_directory(image_dir)) {
    return absl::NotFoundError(absl::StrCat(drive_dir, " is not a KITTI raw drive: no image_02/data folder"));
  }
  std::unique_ptr<KittiDrive> drive(new KittiDrive());
  drive->drive_dir_ = drive_dir;
  drive->name_ = dir.filename().string();
  if (drive->name_.empty()) drive->name_ = dir.parent_path().filename().string();
  drive->options_ = options;
  const fs::path date_dir = fs::absolute(dir).lexically_normal().parent_path();
  DEPTH_ASSIGN_OR_RETURN(drive->calib_, ReadKittiCalibration((date_dir / "calib_cam_to_cam.txt").string(),
                                                             (date_dir / "calib_velo_to_cam.txt").string(),
                                                             (date_dir / "calib_imu_to_velo.txt").string()));
  drive->has_lidar_ = options.load_lidar && fs::is_directory(dir / "velodyne_points" / "data");
  drive->has_dense_depth_ = fs::is_directory(dir / "dense_depth" / "data");

  // PNG (the KITTI originals) or JPEG (Monodepth2's convention for KITTI); one kind per drive.
  std::vector<std::string> stems;
  for (const char* extension : {".png", ".jpg", ".jpeg"}) {
    std::vector<std::string> found = SortedStems(image_dir, extension);
    if (found.empty()) continue;
    if (!stems.empty()) {
      return absl::InvalidArgumentError(
          absl::StrCat(image_dir.string(), " mixes ", drive->image_extension_, " and ", extension, " images"));
    }
    stems = std::move(found);
    drive->image_extension_ = extension;
  }
  if (stems.empty()) return absl::NotFoundError(absl::StrCat(image_dir.string(), " holds no PNG or JPEG images"));

  // Optional timestamps (one line per image, same order).
  std::vector<double> stamps;
  if (std::ifstream ts(dir / "image_02" / "timestamps.txt"); ts) {
    std::string line;
    while (std::getline(ts, line)) {
      if (auto t = ParseTimestamp(line)) stamps.push_back(*t);
    }
    if (stamps.size() != stems.size()) stamps.clear();  // inconsistent: fall back to 10 Hz
  }
  // Optional trajectory (KITTI odometry format: camera-to-world 3x4 per line, one per image).
  std::vector<std::optional<cv::Matx44d>> poses(stems.size());
  if (std::ifstream pf(dir / "poses.txt"); pf) {
    std::string line;
    for (size_t i = 0; i < stems.size() && std::getline(pf, line); ++i) {
      std::istringstream row(line);
      cv::Matx44d m = cv::Matx44d::eye();
      bool ok = true;
      for (int k = 0; k < 12 && ok; ++k) ok = static_cast<bool>(row >> m(k / 4, k % 4));
      if (!ok) return absl::InvalidArgumentError(absl::StrCat(drive_dir, "/poses.txt: malformed line ", i + 1));
      poses[i] = m;
    }
  }
  const bool use_oxts = !fs::exists(dir / "poses.txt") && fs::is_directory(dir / "oxts" / "data");
  if (use_oxts && !drive->calib_.imu_to_velo) {
    const std::string problem =
        absl::StrCat(drive_dir, " has oxts/ but ", (date_dir / "calib_imu_to_velo.txt").string(),
                     " is missing: the camera cannot be placed on the IMU trajectory");
    if (!options.skip_invalid_frames) return absl::NotFoundError(problem);
    std::cerr << "warning: " << problem << "; frames have no poses\n";
  }
  std::vector<OxtsRecord> kept_oxts;  // of the frames kept, in order

  for (size_t i = 0; i < stems.size(); ++i) {
    std::string problem;
    if (drive->has_lidar_) {
      const fs::path scan = dir / "velodyne_points" / "data" / (stems[i] + ".bin");
      std::error_code ec;
      const auto size = fs::file_size(scan, ec);
      if (ec)
        problem = absl::StrCat("missing Velodyne scan ", scan.string());
      else if (size == 0)
        problem = absl::StrCat("Velodyne scan ", scan.string(), " is empty");
      else if (size % sizeof(LidarPoint) != 0)
        problem = absl::StrCat("Velodyne scan ", scan.string(), " has ", size,
                               " bytes, not a whole number of 16-byte records");
    }
    std::optional<OxtsRecord> oxts;
    if (use_oxts && drive->calib_.imu_to_velo && problem.empty()) {
      absl::StatusOr<OxtsRecord> record = ReadOxtsRecord((dir / "oxts" / "data" / (stems[i] + ".txt")).string());
      if (record.ok())
        oxts = *record;
      else
        problem = std::string(record.status().message());
    }
    if (drive->has_dense_depth_ && !fs::exists(dir / "dense_depth" / "data" / (stems[i] + ".png"))) {
      problem = absl::StrCat("missing dense depth ", (dir / "dense_depth" / "data" / (stems[i] + ".png")).string());
    }
    if (!problem.empty()) {
      if (!options.skip_invalid_frames) return absl::DataLossError(problem);
      std::cerr << "warning: skipping frame " << stems[i] << " of " << drive->name_ << ": " << problem << "\n";
      continue;
    }
    drive->stems_.push_back(stems[i]);
    drive->timestamps_.push_back(stamps.empty() ? 0.1 * static_cast<double>(i) : stamps[i] - stamps[0]);
    drive->poses_.push_back(poses[i]);
    drive->speeds_.push_back(oxts ? oxts->forward_speed_mps : std::nullopt);
    if (oxts) kept_oxts.push_back(*oxts);
  }
  if (drive->stems_.empty()) return absl::DataLossError(absl::StrCat(drive_dir, ": no usable frames"));
  if (!kept_oxts.empty()) {
    const std::vector<cv::Matx44d> camera_poses = OxtsCameraPoses(kept_oxts, drive->calib_);
    for (size_t i = 0; i < camera_poses.size(); ++i) drive->poses_[i] = camera_poses[i];
  }
  return drive;
}

std::string KittiDrive::ImagePath(int index) const {
  return absl::StrCat(drive_dir_, "/image_02/data/", stems_.at(static_cast<size_t>(index)), image_extension_);
}

std::string KittiDrive::ScanPath(int index) const {
  return absl::StrCat(drive_dir_, "/velodyne_points/data/", stems_.at(static_cast<size_t>(index)), ".bin");
}

absl::StatusOr<std::vector<LidarPoint>> KittiDrive::LoadScan(int index) const {
  if (index < 0 || index >= num_frames()) return absl::OutOfRangeError(absl::StrCat("frame ", index, " out of range"));
  if (!has_lidar_) return absl::FailedPreconditionError(absl::StrCat(name_, " has no Velodyne scans"));
  return ReadVelodyneScan(ScanPath(index));
}

absl::StatusOr<Frame> KittiDrive::LoadFrame(int index) const {
  if (index < 0 || index >= num_frames()) {
    return absl::OutOfRangeError(absl::StrCat(name_, ": frame ", index, " out of range [0, ", num_frames(), ")"));
  }
  const std::string image_path = ImagePath(index);
  cv::Mat bgr = cv::imread(image_path, cv::IMREAD_COLOR);
  if (bgr.empty()) return absl::DataLossError(absl::StrCat("cannot read image ", image_path));
  if (calib_.width > 0 && (bgr.cols != calib_.width || bgr.rows != calib_.height)) {
    return absl::InvalidArgumentError(absl::StrCat("image ", image_path, " is ", bgr.cols, "x", bgr.rows,
                                                   " but the calibration's S_rect_02 is ", calib_.width, "x",
                                                   calib_.height));
  }
  Frame frame;
  frame.id = absl::StrCat(name_, "/", stems_[static_cast<size_t>(index)]);
  frame.index = index;
  frame.timestamp_s = timestamps_[static_cast<size_t>(index)];
  cv::cvtColor(bgr, frame.rgb, cv::COLOR_BGR2RGB);
  frame.camera = calib_.Camera(bgr.cols, bgr.rows);
  frame.camera_to_world = poses_[static_cast<size_t>(index)];
  frame.speed_mps = speeds_[static_cast<size_t>(index)];
  if (has_dense_depth_) {
    DEPTH_ASSIGN_OR_RETURN(frame.depth, ReadKittiDepthPng(absl::StrCat(drive_dir_, "/dense_depth/data/",
                                                                       stems_[static_cast<size_t>(index)], ".png")));
    frame.dense_depth = true;
    const std::string mask_path =
        absl::StrCat(drive_dir_, "/moving_mask/data/", stems_[static_cast<size_t>(index)], ".png");
    if (fs::exists(mask_path)) frame.moving_mask = cv::imread(mask_path, cv::IMREAD_GRAYSCALE);
  }
  if (has_lidar_) {
    DEPTH_ASSIGN_OR_RETURN(const std::vector<LidarPoint> scan, ReadVelodyneScan(ScanPath(index)));
    const std::vector<int16_t> rings = RecoverRings(scan);
    // Real drives: Monodepth2's convention; synthetic drives: consistent with the dense depth.
    frame.lidar = ProjectScan(scan, rings, calib_, frame.camera.width, frame.camera.height,
                              has_dense_depth_ ? LidarDepth::kCameraZ : LidarDepth::kVelodyneForward,
                              /*monodepth2_pixels=*/!has_dense_depth_);
    if (!has_dense_depth_) frame.depth = KittiGroundTruth(scan, calib_, frame.camera.width, frame.camera.height);
  }
  return frame;
}

absl::StatusOr<std::vector<std::string>> FindKittiDrives(const std::string& root) {
  std::error_code ec;
  if (!fs::is_directory(root, ec)) return absl::NotFoundError(absl::StrCat("KITTI root ", root, " is not a directory"));
  std::vector<std::string> drives;
  for (const auto& date : fs::directory_iterator(root, ec)) {
    if (!date.is_directory()) continue;
    for (const auto& d : fs::directory_iterator(date.path(), ec)) {
      if (d.is_directory() && fs::is_directory(d.path() / "image_02" / "data")) drives.push_back(d.path().string());
    }
  }
  std::sort(drives.begin(), drives.end());
  if (drives.empty()) return absl::NotFoundError(absl::StrCat("no KITTI drives (<date>/*/image_02/data) under ", root));
  return drives;
}

}  // namespace depth
