#include <gtest/gtest.h>
#include <torch/torch.h>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <set>

#include "core/data/depth_io.h"
#include "core/data/kitti_raw.h"
#include "core/data/sparse_pattern.h"
#include "core/geometry/camera.h"
#include "core/model/tensors.h"
#include "tests/test_data.h"

namespace depth {
namespace {
namespace fs = std::filesystem;
using testing_data::SharedDriveDir;

class SharedDrive : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    if (!fs::exists(SharedDriveDir())) return;  // each test skips (SetUp)
    auto d = KittiDrive::Open(SharedDriveDir());
    ASSERT_TRUE(d.ok()) << d.status();
    drive_ = std::move(d).value().release();
  }
  static void TearDownTestSuite() { delete drive_; }
  void SetUp() override { DEPTH_SKIP_WITHOUT_SHARED_DATA(); }
  static KittiDrive* drive_;
};
KittiDrive* SharedDrive::drive_ = nullptr;

TEST_F(SharedDrive, CalibrationMatchesPublishedValues) {
  const KittiCalibration& c = drive_->calibration();
  EXPECT_DOUBLE_EQ(c.p_rect_02(0, 0), 721.5377);
  EXPECT_DOUBLE_EQ(c.p_rect_02(1, 2), 172.854);
  EXPECT_DOUBLE_EQ(c.p_rect_02(0, 3), 44.85728);
  EXPECT_DOUBLE_EQ(c.velo_to_cam(2, 3), -0.2717806);
  EXPECT_EQ(c.width, 1242);
  EXPECT_EQ(c.height, 375);
}

TEST_F(SharedDrive, EveryFrameLoadsWithPlausibleGroundTruth) {
  ASSERT_EQ(drive_->num_frames(), 78);
  for (int i = 0; i < drive_->num_frames(); ++i) {
    absl::StatusOr<Frame> f = drive_->LoadFrame(i);
    ASSERT_TRUE(f.ok()) << f.status();
    EXPECT_EQ(f->rgb.cols, 1242);
    EXPECT_EQ(f->rgb.rows, 375);
    EXPECT_NEAR(f->timestamp_s, 0.1 * i, 1e-9);
    const int gt = cv::countNonZero(f->depth);
    // Protocol: roughly 14,600 to 17,400 ground-truth pixels per frame, fewest in truncated scan 77.
    EXPECT_GT(gt, 14000) << f->id;
    EXPECT_LT(gt, 18000) << f->id;
    double lo = 0, hi = 0;
    cv::minMaxLoc(f->depth, nullptr, &hi);
    cv::Mat valid = f->depth > 0;
    cv::minMaxLoc(f->depth, &lo, nullptr, nullptr, nullptr, valid);
    EXPECT_GT(lo, 1.0) << f->id;    // nothing closer than the car's bonnet
    EXPECT_GT(hi, 20.0) << f->id;   // a city street reaches well beyond 20 m
    EXPECT_LT(hi, 120.0) << f->id;  // HDL-64E range
    // Every projected point rounds to a ground-truth pixel holding it or a nearer point (up to a
    // handful whose float-stored position sits on a rounding boundary).
    int checked = 0, off = 0;
    for (const ProjectedPoint& p : f->lidar) {
      const int u = static_cast<int>(std::nearbyint(p.u)), v = static_cast<int>(std::nearbyint(p.v));
      if (u < 0 || v < 0 || u >= 1242 || v >= 375) continue;
      const float d = f->depth.at<float>(v, u);
      if (!(d > 0 && d <= p.depth + 1e-6)) ++off;
      ++checked;
    }
    EXPECT_GT(checked, gt);  // several points per pixel in places
    EXPECT_LT(off, 10) << f->id;
  }
}

TEST_F(SharedDrive, RingsRecoveredOnCompleteAndTruncatedScans) {
  for (int i : {0, 40, 76}) {
    auto scan = drive_->LoadScan(i);
    ASSERT_TRUE(scan.ok());
    const std::vector<int16_t> rings = RecoverRings(*scan);
    EXPECT_EQ(*std::max_element(rings.begin(), rings.end()), 63) << "scan " << i;
    EXPECT_TRUE(std::is_sorted(rings.begin(), rings.end())) << "records run ring by ring";
  }
  auto truncated = drive_->LoadScan(77);
  ASSERT_TRUE(truncated.ok());
  EXPECT_EQ(truncated->size(), 37176u);
  const std::vector<int16_t> rings = RecoverRings(*truncated);
  EXPECT_EQ(*std::max_element(rings.begin(), rings.end()) + 1, 39);  // "about 39 of the 64 rings"
}

TEST_F(SharedDrive, LinePatternsKeepTheExpectedRings) {
  absl::StatusOr<Frame> f = drive_->LoadFrame(10);
  ASSERT_TRUE(f.ok());
  // The camera sees the upper rings only: the lowest HDL-64E beams hit the road below the image.
  const int in_image = CountRings(f->lidar);
  EXPECT_GE(in_image, 40);
  EXPECT_LE(in_image, 50);
  auto lines8 = MakeSparseDepth(*f, *SparsePattern::Parse("lines8"), 0);
  auto lines64 = MakeSparseDepth(*f, *SparsePattern::Parse("lines64"), 0);
  ASSERT_TRUE(lines8.ok() && lines64.ok());
  // lines64 re-rasterises every point: the ground truth itself (Monodepth2 pixels at native size),
  // up to float rounding-boundary pixels.
  EXPECT_LT(cv::countNonZero(*lines64 != f->depth), 10);
  const int n8 = cv::countNonZero(*lines8), n64 = cv::countNonZero(*lines64);
  EXPECT_GT(n8, n64 / 10);
  EXPECT_LT(n8, n64 / 6);
  // Over the whole scan the 8-line pattern keeps rings 0, 8, ..., 56; in the image, those among the
  // visible rings 0 .. in_image-1.
  auto scan = drive_->LoadScan(10);
  ASSERT_TRUE(scan.ok());
  std::set<int> kept_in_scan;
  for (int16_t r : RecoverRings(*scan)) {
    if (r % 8 == 0) kept_in_scan.insert(r);
  }
  EXPECT_EQ(kept_in_scan.size(), 8u);
  std::vector<ProjectedPoint> kept;
  for (const ProjectedPoint& p : f->lidar) {
    if (p.ring % 8 == 0) kept.push_back(p);
  }
  EXPECT_EQ(CountRings(kept), (in_image + 7) / 8);

  absl::StatusOr<Frame> last = drive_->LoadFrame(77);
  ASSERT_TRUE(last.ok());
  std::vector<ProjectedPoint> kept77;
  for (const ProjectedPoint& p : last->lidar) {
    if (p.ring % 8 == 0) kept77.push_back(p);
  }
  EXPECT_EQ(CountRings(kept77), 5);  // rings 0..38 present: 0, 8, 16, 24, 32

  auto rand500 = MakeSparseDepth(*f, *SparsePattern::Parse("rand500"), 7);
  ASSERT_TRUE(rand500.ok());
  EXPECT_EQ(cv::countNonZero(*rand500), 500);
  EXPECT_EQ(cv::countNonZero((*rand500 != f->depth) & (*rand500 > 0)), 0);  // drawn from ground truth
}

TEST(SparsePattern, ParsesAndRejects) {
  EXPECT_EQ(SparsePattern::Parse("rand500")->count, 500);
  EXPECT_EQ(SparsePattern::Parse("lines16")->kind, SparsePattern::Kind::kLines);
  EXPECT_EQ(SparsePattern::Parse("full")->kind, SparsePattern::Kind::kFull);
  EXPECT_FALSE(SparsePattern::Parse("lines7").ok());
  EXPECT_FALSE(SparsePattern::Parse("rand").ok());
  EXPECT_FALSE(SparsePattern::Parse("dense").ok());
}

// A scratch copy of the shared drive's calibration and two frames, to break in different ways.
class BrokenDrive : public ::testing::Test {
 protected:
  void SetUp() override {
    DEPTH_SKIP_WITHOUT_SHARED_DATA();  // its files are copies of the shared drive's
    root_ = fs::temp_directory_path() / ("broken_drive_" + std::to_string(::getpid()) + "_" +
                                         ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::remove_all(root_);
    drive_ = root_ / "2011_09_26" / "2011_09_26_drive_x_sync";
    fs::create_directories(drive_ / "image_02" / "data");
    fs::create_directories(drive_ / "velodyne_points" / "data");
    const fs::path src = SharedDriveDir();
    for (const char* f : {"calib_cam_to_cam.txt", "calib_velo_to_cam.txt"}) {
      fs::copy_file(src.parent_path() / f, root_ / "2011_09_26" / f);
    }
    for (const char* stem : {"0000000000", "0000000001"}) {
      fs::copy_file(src / "image_02" / "data" / (std::string(stem) + ".png"),
                    drive_ / "image_02" / "data" / (std::string(stem) + ".png"));
      fs::copy_file(src / "velodyne_points" / "data" / (std::string(stem) + ".bin"),
                    drive_ / "velodyne_points" / "data" / (std::string(stem) + ".bin"));
    }
  }
  void TearDown() override {
    if (!root_.empty()) fs::remove_all(root_);
  }
  fs::path root_, drive_;
};

TEST_F(BrokenDrive, EmptyScanFailsNamingTheFileOrIsSkipped) {
  std::ofstream(drive_ / "velodyne_points" / "data" / "0000000001.bin", std::ios::trunc).close();
  auto d = KittiDrive::Open(drive_.string());
  ASSERT_FALSE(d.ok());
  EXPECT_NE(d.status().message().find("0000000001.bin"), std::string::npos) << d.status();
  KittiDriveOptions skip;
  skip.skip_invalid_frames = true;
  d = KittiDrive::Open(drive_.string(), skip);
  ASSERT_TRUE(d.ok()) << d.status();
  EXPECT_EQ((*d)->num_frames(), 1);
}

TEST_F(BrokenDrive, MissingAndRaggedScansFail) {
  fs::resize_file(drive_ / "velodyne_points" / "data" / "0000000000.bin", 16 * 1000 + 5);
  auto d = KittiDrive::Open(drive_.string());
  ASSERT_FALSE(d.ok());
  EXPECT_NE(d.status().message().find("0000000000.bin"), std::string::npos);
  EXPECT_FALSE(ReadVelodyneScan((drive_ / "velodyne_points" / "data" / "0000000000.bin").string()).ok());
  fs::remove(drive_ / "velodyne_points" / "data" / "0000000000.bin");
  d = KittiDrive::Open(drive_.string());
  ASSERT_FALSE(d.ok());
  EXPECT_NE(d.status().message().find("missing Velodyne scan"), std::string::npos) << d.status();
}

TEST_F(BrokenDrive, WrongSizeImageFailsNamingTheFile) {
  cv::Mat small(100, 200, CV_8UC3, cv::Scalar(1, 2, 3));
  cv::imwrite((drive_ / "image_02" / "data" / "0000000001.png").string(), small);
  auto d = KittiDrive::Open(drive_.string());
  ASSERT_TRUE(d.ok());
  EXPECT_TRUE((*d)->LoadFrame(0).ok());
  absl::StatusOr<Frame> f = (*d)->LoadFrame(1);
  ASSERT_FALSE(f.ok());
  EXPECT_NE(f.status().message().find("0000000001.png"), std::string::npos) << f.status();
  EXPECT_NE(f.status().message().find("200x100"), std::string::npos) << f.status();
  EXPECT_FALSE((*d)->LoadFrame(2).ok());
  EXPECT_FALSE((*d)->LoadFrame(-1).ok());
}

TEST_F(BrokenDrive, JpegFramesReadLikeTheirPngs) {
  std::vector<cv::Mat> png;
  for (const char* stem : {"0000000000", "0000000001"}) {
    const fs::path p = drive_ / "image_02" / "data" / (std::string(stem) + ".png");
    png.push_back(cv::imread(p.string(), cv::IMREAD_COLOR));
    ASSERT_TRUE(cv::imwrite((drive_ / "image_02" / "data" / (std::string(stem) + ".jpg")).string(), png.back(),
                            {cv::IMWRITE_JPEG_QUALITY, 92}));
    fs::remove(p);
  }
  auto d = KittiDrive::Open(drive_.string());
  ASSERT_TRUE(d.ok()) << d.status();
  ASSERT_EQ((*d)->num_frames(), 2);
  EXPECT_NE((*d)->ImagePath(1).find("0000000001.jpg"), std::string::npos);
  for (int i = 0; i < 2; ++i) {
    absl::StatusOr<Frame> f = (*d)->LoadFrame(i);
    ASSERT_TRUE(f.ok()) << f.status();
    cv::Mat rgb;
    cv::cvtColor(png[static_cast<size_t>(i)], rgb, cv::COLOR_BGR2RGB);
    // JPEG quality 92 stays within a few grey levels of the original on average.
    EXPECT_LT(cv::norm(f->rgb, rgb, cv::NORM_L1) / static_cast<double>(rgb.total() * 3), 5.0);
    EXPECT_GT(cv::countNonZero(f->depth), 14000);
  }
  // One kind per drive: a PNG beside the JPEGs is an error naming both.
  cv::imwrite((drive_ / "image_02" / "data" / "0000000002.png").string(), png[0]);
  d = KittiDrive::Open(drive_.string());
  ASSERT_FALSE(d.ok());
  EXPECT_NE(d.status().message().find("mixes .png and .jpg"), std::string::npos) << d.status();
}

TEST(TrainingDrive, SharedJpegDriveLoadsWithOxtsPosesAndGroundTruth) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  auto d = KittiDrive::Open(testing_data::TrainingDriveDir());
  ASSERT_TRUE(d.ok()) << d.status();
  ASSERT_EQ((*d)->num_frames(), 154);
  for (int i : {0, 77, 153}) {
    absl::StatusOr<Frame> f = (*d)->LoadFrame(i);
    ASSERT_TRUE(f.ok()) << f.status();
    EXPECT_EQ(f->rgb.cols, 1242);
    EXPECT_EQ(f->rgb.rows, 375);
    ASSERT_TRUE(f->camera_to_world.has_value());
    EXPECT_GT(cv::countNonZero(f->depth), 10000) << f->id;
  }
  // The car drives forward: camera 02 moves along its optical axis (+z) over the drive.
  const cv::Matx44d last = *(*d)->LoadFrame(153)->camera_to_world;
  EXPECT_GT(last(2, 3), 20.0);
}

TEST_F(BrokenDrive, MalformedCalibrationLineFailsNamingFileAndKey) {
  std::ofstream(root_ / "2011_09_26" / "calib_velo_to_cam.txt", std::ios::trunc) << "R: 1 0 0 0 1 0 0 0 x\nT: 0 0 0\n";
  auto d = KittiDrive::Open(drive_.string());
  ASSERT_FALSE(d.ok());
  EXPECT_NE(d.status().message().find("calib_velo_to_cam.txt"), std::string::npos) << d.status();
  EXPECT_NE(d.status().message().find("'R'"), std::string::npos) << d.status();
  std::ofstream(root_ / "2011_09_26" / "calib_velo_to_cam.txt", std::ios::trunc) << "R: 1 0 0 0 1 0 0 0 1\n";
  d = KittiDrive::Open(drive_.string());
  ASSERT_FALSE(d.ok());
  EXPECT_NE(d.status().message().find("missing key 'T'"), std::string::npos) << d.status();
}

// OXTS fixture: the shared drive ships no oxts/, so the test writes records for a known motion
// (IMU/Velodyne calibration: the published 2011_09_26 values).
class OxtsDrive : public BrokenDrive {
 protected:
  void SetUp() override {
    BrokenDrive::SetUp();
    if (IsSkipped()) return;
    std::ofstream(root_ / "2011_09_26" / "calib_imu_to_velo.txt")
        << "calib_time: 25-May-2012 16:47:16\n"
        << "R: 9.999976e-01 7.553071e-04 -2.035826e-03 -7.854027e-04 9.998898e-01 -1.482298e-02 "
           "2.024406e-03 1.482454e-02 9.998881e-01\n"
        << "T: -8.086759e-01 3.195559e-01 -7.997231e-01\n";
    fs::create_directories(drive_ / "oxts" / "data");
  }
  // Writes a record with the 30 fields of the format (the 24 after the pose are irrelevant here).
  void WriteOxts(const char* stem, double lat, double lon, double alt, double yaw) {
    std::ofstream out(drive_ / "oxts" / "data" / (std::string(stem) + ".txt"));
    out.precision(15);
    out << lat << " " << lon << " " << alt << " 0 0 " << yaw;
    for (int i = 6; i < 30; ++i) out << " 0";
    out << "\n";
  }
  static constexpr double kLat = 49.011, kLon = 8.4237;
  // Degrees of longitude that are `metres` east at kLat (Mercator with scale cos(lat0)).
  static double EastDeg(double metres) { return metres * 180.0 / (M_PI * 6378137.0 * std::cos(kLat * M_PI / 180.0)); }
};

TEST_F(OxtsDrive, DrivingForwardMovesTheCameraAlongItsOpticalAxis) {
  WriteOxts("0000000000", kLat, kLon, 110.0, 0.0);                 // heading east
  WriteOxts("0000000001", kLat, kLon + EastDeg(1.0), 110.0, 0.0);  // 1 m further east
  auto d = KittiDrive::Open(drive_.string());
  ASSERT_TRUE(d.ok()) << d.status();
  absl::StatusOr<Frame> f0 = (*d)->LoadFrame(0), f1 = (*d)->LoadFrame(1);
  ASSERT_TRUE(f0.ok() && f1.ok());
  ASSERT_TRUE(f0->camera_to_world && f1->camera_to_world);
  const cv::Matx44d p0 = *f0->camera_to_world, p1 = *f1->camera_to_world;
  EXPECT_LT(cv::norm(p0 - cv::Matx44d::eye()), 1e-9);  // world = camera 02 at the first frame
  // Camera: x right, y down, z forward. The mounting is within a degree of level, so 1 m forward
  // along the IMU's x axis is ~(0, 0, 1) in camera coordinates.
  EXPECT_NEAR(p1(0, 3), 0.0, 0.03);
  EXPECT_NEAR(p1(1, 3), 0.0, 0.03);
  EXPECT_NEAR(p1(2, 3), 1.0, 0.01);
  for (int i = 0; i < 3; ++i) EXPECT_NEAR(p1(i, i), 1.0, 1e-6);  // no rotation
}

TEST_F(OxtsDrive, TurningLeftRotatesTheCameraAboutItsVerticalAxis) {
  WriteOxts("0000000000", kLat, kLon, 110.0, 0.0);
  WriteOxts("0000000001", kLat, kLon, 110.0, M_PI / 2);  // now heading north: turned left in place
  auto d = KittiDrive::Open(drive_.string());
  ASSERT_TRUE(d.ok()) << d.status();
  absl::StatusOr<Frame> f1 = (*d)->LoadFrame(1);
  ASSERT_TRUE(f1.ok() && f1->camera_to_world);
  const cv::Matx44d p = *f1->camera_to_world;
  // The camera's forward axis now points to the first frame's left (-x); its down axis stays down.
  EXPECT_NEAR(p(0, 2), -1.0, 0.03);
  EXPECT_NEAR(p(1, 1), 1.0, 0.03);
  // The IMU turned in place, so the camera swung about it: the IMU's origin (fixed in camera
  // coordinates by the calibration, about 1.1 m behind the camera) is where it was.
  const KittiCalibration& calib = (*d)->calibration();
  ASSERT_TRUE(calib.imu_to_velo.has_value());
  const cv::Vec4d imu_in_camera = calib.VeloToCamera02() * (*calib.imu_to_velo) * cv::Vec4d(0, 0, 0, 1);
  EXPECT_GT(cv::norm(cv::Vec3d(imu_in_camera[0], imu_in_camera[1], imu_in_camera[2])), 0.9);
  const cv::Vec4d imu_now = p * imu_in_camera;
  for (int i = 0; i < 3; ++i) EXPECT_NEAR(imu_now[i], imu_in_camera[i], 1e-6);
  EXPECT_GT(std::hypot(p(0, 3), p(2, 3)), 1.0);  // so the camera itself moved
}

TEST_F(OxtsDrive, BadRecordsAndMissingCalibrationFailNamingTheFile) {
  WriteOxts("0000000000", kLat, kLon, 110.0, 0.0);
  std::ofstream(drive_ / "oxts" / "data" / "0000000001.txt") << "49.0 8.4 nan-ish 0 0\n";
  auto d = KittiDrive::Open(drive_.string());
  ASSERT_FALSE(d.ok());
  EXPECT_NE(d.status().message().find("0000000001.txt"), std::string::npos) << d.status();
  KittiDriveOptions skip;
  skip.skip_invalid_frames = true;
  d = KittiDrive::Open(drive_.string(), skip);
  ASSERT_TRUE(d.ok()) << d.status();
  EXPECT_EQ((*d)->num_frames(), 1);
  fs::remove(drive_ / "oxts" / "data" / "0000000001.txt");
  d = KittiDrive::Open(drive_.string());
  ASSERT_FALSE(d.ok());
  EXPECT_NE(d.status().message().find("cannot open OXTS file"), std::string::npos) << d.status();
  WriteOxts("0000000001", kLat, kLon, 110.0, 0.0);
  fs::remove(root_ / "2011_09_26" / "calib_imu_to_velo.txt");
  d = KittiDrive::Open(drive_.string());
  ASSERT_FALSE(d.ok());
  EXPECT_NE(d.status().message().find("calib_imu_to_velo.txt"), std::string::npos) << d.status();
}

TEST(DepthPng, RoundTripsToKittiPrecision) {
  cv::Mat depth(4, 5, CV_32FC1, cv::Scalar(0));
  depth.at<float>(0, 0) = 1.5f;
  depth.at<float>(1, 2) = 80.123f;
  depth.at<float>(3, 4) = 0.002f;  // below 1/256: still valid, stored as the smallest code
  const std::string path = (fs::temp_directory_path() / "depth_png_roundtrip.png").string();
  ASSERT_TRUE(WriteKittiDepthPng(path, depth).ok());
  cv::Mat raw = cv::imread(path, cv::IMREAD_ANYDEPTH);
  ASSERT_EQ(raw.type(), CV_16UC1);
  EXPECT_EQ(raw.at<uint16_t>(0, 0), 384);
  auto back = ReadKittiDepthPng(path);
  ASSERT_TRUE(back.ok());
  EXPECT_FLOAT_EQ(back->at<float>(0, 0), 1.5f);
  EXPECT_NEAR(back->at<float>(1, 2), 80.123f, 1.0f / 512);
  EXPECT_GT(back->at<float>(3, 4), 0);
  EXPECT_EQ(back->at<float>(2, 2), 0);
  cv::imwrite(path, cv::Mat(4, 5, CV_8UC3, cv::Scalar(0)));
  EXPECT_FALSE(ReadKittiDepthPng(path).ok());
  fs::remove(path);
  EXPECT_FALSE(ReadKittiDepthPng(path).ok());
}

}  // namespace
}  // namespace depth

namespace depth {
namespace {

// The OXTS poses of the real training drive agree with its images: warping frame t+1 onto frame t
// with the LiDAR depth and the OXTS motion (target -> source) reproduces frame t at the LiDAR pixels
// better than not warping and than the reversed motion.
TEST(TrainingDrive, OxtsMotionWarpsTheNextFrameOntoTheCurrentOne) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  auto d = KittiDrive::Open(testing_data::TrainingDriveDir());
  ASSERT_TRUE(d.ok()) << d.status();
  for (int t : {30, 100}) {
    const Frame target = (*d)->LoadFrame(t).value(), source = (*d)->LoadFrame(t + 1).value();
    ASSERT_TRUE(target.camera_to_world && source.camera_to_world);
    const cv::Matx44d motion = source.camera_to_world->inv() * *target.camera_to_world;
    torch::Tensor K = torch::eye(4).unsqueeze(0);
    K[0][0][0] = target.camera.fx;
    K[0][1][1] = target.camera.fy;
    K[0][0][2] = target.camera.cx;
    K[0][1][2] = target.camera.cy;
    torch::Tensor T = torch::empty({1, 4, 4});
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < 4; ++c) T[0][r][c] = static_cast<float>(motion(r, c));
    const torch::Tensor depth = MapToTensor(target.depth).unsqueeze(0);
    const torch::Tensor img_t = ImageToTensor(target.rgb).unsqueeze(0), img_s = ImageToTensor(source.rgb).unsqueeze(0);
    const torch::Tensor inv_K = torch::inverse(K);
    const torch::Tensor grid = ProjectToGrid(BackprojectDepth(depth, inv_K), K, T, target.rgb.rows, target.rgb.cols);
    const torch::Tensor mask = depth.gt(0).logical_and(grid.abs().le(0.98).all(3).unsqueeze(1)).to(torch::kFloat32);
    auto error = [&](const torch::Tensor& motion_t) {
      const torch::Tensor warped = WarpWithDepth(img_s, depth, K, inv_K, motion_t);
      return ((warped - img_t).abs().mean(1, true) * mask).sum().item<double>() / mask.sum().item<double>();
    };
    const double with_pose = error(T), identity = error(torch::eye(4).unsqueeze(0)),
                 reversed = error(torch::inverse(T));
    std::printf("frame %d: translation %.2f m; photometric error with OXTS motion %.4f, identity %.4f, reversed %.4f\n",
                t, cv::norm(cv::Vec3d(motion(0, 3), motion(1, 3), motion(2, 3))), with_pose, identity, reversed);
    EXPECT_LT(with_pose, 0.8 * identity) << "frame " << t;
    EXPECT_LT(with_pose, 0.8 * reversed) << "frame " << t;
  }
}

}  // namespace
}  // namespace depth
