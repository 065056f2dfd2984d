#include <gtest/gtest.h>
#include <torch/torch.h>

#include <opencv2/imgproc.hpp>

#include <filesystem>

#include "core/data/kitti_raw.h"
#include "core/data/sparse_pattern.h"
#include "core/data/synthetic.h"
#include "core/geometry/camera.h"
#include "core/model/tensors.h"

namespace depth {
namespace {
namespace fs = std::filesystem;

std::unique_ptr<SyntheticSequence> Make(uint64_t seed, int frames = 8, int w = 320, int h = 96) {
  SyntheticOptions o;
  o.seed = seed;
  o.num_frames = frames;
  o.width = w;
  o.height = h;
  auto s = SyntheticSequence::Create(o);
  EXPECT_TRUE(s.ok()) << s.status();
  return std::move(s).value();
}

bool SameMat(const cv::Mat& a, const cv::Mat& b) {
  return a.size() == b.size() && a.type() == b.type() && cv::norm(a, b, cv::NORM_INF) == 0;
}

TEST(Synthetic, SameSeedGivesIdenticalFramesAndOtherSeedsDiffer) {
  auto a = Make(5), b = Make(5), c = Make(6);
  for (int i : {0, 3, 7}) {
    auto fa = a->LoadFrame(i), fb = b->LoadFrame(i), fc = c->LoadFrame(i);
    ASSERT_TRUE(fa.ok() && fb.ok() && fc.ok());
    EXPECT_TRUE(SameMat(fa->rgb, fb->rgb));
    EXPECT_TRUE(SameMat(fa->depth, fb->depth));
    EXPECT_TRUE(SameMat(fa->moving_mask, fb->moving_mask));
    ASSERT_EQ(fa->lidar.size(), fb->lidar.size());
    EXPECT_FALSE(SameMat(fa->rgb, fc->rgb));
  }
  // Rendering out of order (another thread's pattern) changes nothing.
  auto again = a->LoadFrame(3);
  EXPECT_TRUE(SameMat(again->rgb, b->LoadFrame(3)->rgb));
}

TEST(Synthetic, FramesCarryGroundTruthPoseLidarAndMotion) {
  int moving_frames = 0;
  for (uint64_t seed : {1, 2, 3, 4}) {
    auto s = Make(seed);
    for (int i = 0; i < s->num_frames(); ++i) {
      auto f = s->LoadFrame(i);
      ASSERT_TRUE(f.ok());
      EXPECT_EQ(f->rgb.type(), CV_8UC3);
      EXPECT_EQ(f->rgb.cols, 320);
      EXPECT_EQ(f->depth.rows, 96);
      ASSERT_TRUE(f->camera_to_world.has_value());
      const int valid = cv::countNonZero(f->depth);
      EXPECT_GT(valid, 320 * 96 / 2) << "most pixels see geometry";
      EXPECT_LT(valid, 320 * 96) << "some sky";
      double lo, hi;
      cv::minMaxLoc(f->depth, nullptr, &hi);
      cv::minMaxLoc(f->depth, &lo, nullptr, nullptr, nullptr, f->depth > 0);
      EXPECT_GT(lo, 1.0);
      EXPECT_LE(hi, 200.0);
      // The bottom centre pixel sees the road 1.65 m below the camera: depth = fy * h / (v - cy).
      const CameraIntrinsics& k = f->camera;
      const float road = f->depth.at<float>(95, 160);
      if (f->moving_mask.at<uint8_t>(95, 160) == 0) {
        EXPECT_NEAR(road, k.fy * 1.65 / (95 - k.cy), 0.35);
      }
      EXPECT_GT(f->lidar.size(), 1000u);
      if (cv::countNonZero(f->moving_mask) > 0) ++moving_frames;
      // Texture: the image is far from flat (photometric losses need signal).
      cv::Scalar mean, stddev;
      cv::meanStdDev(f->rgb, mean, stddev);
      EXPECT_GT(stddev[0], 15);
    }
  }
  EXPECT_GT(moving_frames, 0) << "some independently moving objects are in view";
}

TEST(Synthetic, LidarPointsAgreeWithDenseDepthAndRingsAreRecoverable) {
  auto s = Make(3, 4, 640, 192);
  std::vector<int16_t> known;
  const std::vector<LidarPoint> scan = s->RenderScan(2, &known);
  ASSERT_EQ(scan.size(), known.size());
  // A full 360-degree scan: points behind the sensor too.
  size_t behind = 0;
  for (const LidarPoint& p : scan) behind += p.x < 0;
  EXPECT_GT(behind, scan.size() / 4);
  // Ring recovery from the record order matches the known beam index.
  const std::vector<int16_t> recovered = RecoverRings(scan);
  size_t agree = 0;
  for (size_t i = 0; i < scan.size(); ++i) agree += recovered[i] == known[i];
  EXPECT_GT(static_cast<double>(agree) / scan.size(), 0.9995) << agree << " of " << scan.size();

  auto f = s->LoadFrame(2);
  ASSERT_TRUE(f.ok());
  // Each projected return lies on the rendered surface: its depth matches the dense map nearby.
  int close = 0, total = 0;
  for (const ProjectedPoint& p : f->lidar) {
    const int u = static_cast<int>(std::lround(p.u)), v = static_cast<int>(std::lround(p.v));
    if (u < 1 || v < 1 || u >= 639 || v >= 191) continue;
    const float d = f->depth.at<float>(v, u);
    if (d <= 0) continue;
    ++total;
    close += std::abs(d - p.depth) < 0.05f * p.depth;
  }
  ASSERT_GT(total, 1000);
  EXPECT_GT(static_cast<double>(close) / total, 0.9);  // the rest sit on depth edges or see past occluders
  // 8-line pattern: rings visible in the image, one in eight kept.
  const int rings = CountRings(f->lidar);
  EXPECT_GE(rings, 30);
  auto lines8 = MakeSparseDepth(*f, *SparsePattern::Parse("lines8"), 0);
  ASSERT_TRUE(lines8.ok());
  std::vector<ProjectedPoint> kept;
  for (const ProjectedPoint& p : f->lidar)
    if (p.ring % 8 == 0) kept.push_back(p);
  EXPECT_GE(CountRings(kept), rings / 8);
  EXPECT_LE(CountRings(kept), rings / 8 + 1);
}

// Warping frame t+1 into t with t's true depth and the true relative pose reproduces frame t on
// pixels that are static and visible in both: generator and core/geometry agree.
TEST(Synthetic, TrueDepthAndPoseWarpNextFrameOntoCurrent) {
  for (uint64_t seed : {1, 7}) {
    auto s = Make(seed, 6, 640, 192);
    auto target = s->LoadFrame(2), source = s->LoadFrame(3);
    ASSERT_TRUE(target.ok() && source.ok());
    const CameraIntrinsics& k = target->camera;
    torch::Tensor K = torch::eye(4).unsqueeze(0);
    K[0][0][0] = k.fx;
    K[0][1][1] = k.fy;
    K[0][0][2] = k.cx;
    K[0][1][2] = k.cy;
    const cv::Matx44d rel = s->CameraToWorld(3).inv() * s->CameraToWorld(2);  // target -> source
    torch::Tensor T = torch::empty({1, 4, 4});
    for (int r = 0; r < 4; ++r)
      for (int c = 0; c < 4; ++c) T[0][r][c] = static_cast<float>(rel(r, c));
    torch::Tensor depth_t = MapToTensor(target->depth).unsqueeze(0);
    torch::Tensor img_t = ImageToTensor(target->rgb).unsqueeze(0), img_s = ImageToTensor(source->rgb).unsqueeze(0);
    torch::Tensor warped = WarpWithDepth(img_s, depth_t, K, torch::inverse(K), T);

    // Visibility: project target points into the source and compare with the source's own depth.
    torch::Tensor points = BackprojectDepth(depth_t, torch::inverse(K));
    torch::Tensor cam_s = torch::matmul(T, points)[0];  // [4, N]
    torch::Tensor z = cam_s[2];
    torch::Tensor us = k.fx * cam_s[0] / z + k.cx, vs = k.fy * cam_s[1] / z + k.cy;
    torch::Tensor depth_s = MapToTensor(source->depth).flatten();
    torch::Tensor moving_s = MapToTensor(source->moving_mask).flatten();
    torch::Tensor ui = us.round().clamp(0, 639).to(torch::kLong), vi = vs.round().clamp(0, 191).to(torch::kLong);
    torch::Tensor at = vi * 640 + ui;
    torch::Tensor valid = (depth_t.flatten() > 0) & (MapToTensor(target->moving_mask).flatten() == 0) & (us >= 1) &
                          (us <= 638) & (vs >= 1) & (vs <= 190) & (z > 0) & (depth_s.index({at}) > 0) &
                          ((depth_s.index({at}) - z).abs() < 0.02 * z) & (moving_s.index({at}) == 0);
    const double fraction = valid.to(torch::kFloat).mean().item<double>();
    EXPECT_GT(fraction, 0.4) << "seed " << seed;
    torch::Tensor err = (warped - img_t).abs().mean(1).flatten();
    const double mean_valid = err.index({valid}).mean().item<double>();
    const double mean_identity = (img_s - img_t).abs().mean(1).flatten().index({valid}).mean().item<double>();
    EXPECT_LT(mean_valid, 0.02) << "seed " << seed;
    std::printf(
        "seed %llu: %.1f%% of pixels static and visible in both; mean |warped - target| %.4f, "
        "without warping %.4f\n",
        static_cast<unsigned long long>(seed), 100 * fraction, mean_valid, mean_identity);
    EXPECT_GT(mean_identity, 3 * mean_valid) << "the camera moved: without warping the frames differ";
  }
}

TEST(Synthetic, WrittenDriveReadsBackThroughTheKittiReader) {
  const fs::path root = fs::temp_directory_path() / ("synthetic_roundtrip_" + std::to_string(::getpid()));
  fs::remove_all(root);
  auto s = Make(9, 3, 320, 96);
  int calls = 0;
  auto dir = WriteSyntheticDrive(*s, root.string(), [&](int, int) { ++calls; });
  ASSERT_TRUE(dir.ok()) << dir.status();
  EXPECT_EQ(calls, 3);
  auto drive = KittiDrive::Open(*dir);
  ASSERT_TRUE(drive.ok()) << drive.status();
  ASSERT_EQ((*drive)->num_frames(), 3);
  EXPECT_TRUE((*drive)->has_dense_depth());
  for (int i = 0; i < 3; ++i) {
    auto a = s->LoadFrame(i), b = (*drive)->LoadFrame(i);
    ASSERT_TRUE(a.ok() && b.ok()) << b.status();
    EXPECT_TRUE(SameMat(a->rgb, b->rgb));
    EXPECT_LE(cv::norm(a->depth, b->depth, cv::NORM_INF), 1.0 / 256);
    EXPECT_TRUE(SameMat(a->moving_mask, b->moving_mask));
    EXPECT_NEAR(b->camera.fx, a->camera.fx, 1e-6);
    ASSERT_TRUE(b->camera_to_world.has_value());
    EXPECT_LT(cv::norm(*b->camera_to_world - *a->camera_to_world, cv::NORM_INF), 1e-6);
    ASSERT_EQ(a->lidar.size(), b->lidar.size());
    size_t same_ring = 0;
    for (size_t j = 0; j < a->lidar.size(); ++j) {
      EXPECT_NEAR(a->lidar[j].u, b->lidar[j].u, 1e-3);
      EXPECT_NEAR(a->lidar[j].depth, b->lidar[j].depth, 1e-3);
      same_ring += a->lidar[j].ring == b->lidar[j].ring;
    }
    EXPECT_GT(static_cast<double>(same_ring) / a->lidar.size(), 0.9995);
  }
  // A second resolution cannot share the calibration folder.
  auto other = Make(10, 1, 640, 192);
  EXPECT_FALSE(WriteSyntheticDrive(*other, root.string()).ok());
  fs::remove_all(root);
}

TEST(Synthetic, RejectsBadOptions) {
  SyntheticOptions o;
  o.width = 4;
  EXPECT_FALSE(SyntheticSequence::Create(o).ok());
  o = {};
  o.num_frames = 0;
  EXPECT_FALSE(SyntheticSequence::Create(o).ok());
  auto s = Make(1, 2);
  EXPECT_FALSE(s->LoadFrame(2).ok());
  EXPECT_FALSE(s->LoadFrame(-1).ok());
}

}  // namespace
}  // namespace depth

namespace depth {
namespace {

// A 320x96 sequence without the LiDAR simulation.
SyntheticOptions CameraOnly(uint64_t seed, int frames) {
  SyntheticOptions o;
  o.width = 320;
  o.height = 96;
  o.num_frames = frames;
  o.seed = seed;
  o.lidar = false;
  return o;
}

// A longer lens (focal_scale 2) magnifies the same scene: intrinsics double, the ray through the
// principal point is the same (same depth there), and the 2x render's centre looks like the 1x
// render's centre region upsampled.
TEST(Synthetic, FocalScaleRendersTheSameSceneThroughALongerLens) {
  SyntheticOptions o = CameraOnly(5, 3);
  auto wide = SyntheticSequence::Create(o).value();
  o.focal_scale = 2.0;
  auto tele = SyntheticSequence::Create(o).value();
  const Frame a = wide->LoadFrame(1).value(), b = tele->LoadFrame(1).value();
  EXPECT_DOUBLE_EQ(b.camera.fx, 2 * a.camera.fx);
  EXPECT_DOUBLE_EQ(b.camera.fy, 2 * a.camera.fy);
  EXPECT_NEAR(b.depth.at<float>(48, 160), a.depth.at<float>(48, 160), 0.02 * a.depth.at<float>(48, 160));
  cv::Mat centre, up;
  cv::resize(a.rgb(cv::Rect(80, 24, 160, 48)), up, a.rgb.size(), 0, 0, cv::INTER_LINEAR);
  cv::Mat diff_zoom, diff_raw;
  cv::absdiff(up, b.rgb, diff_zoom);
  cv::absdiff(a.rgb, b.rgb, diff_raw);
  EXPECT_LT(cv::mean(diff_zoom)[0], 0.6 * cv::mean(diff_raw)[0]);
  EXPECT_FALSE(SyntheticSequence::Create([&] {
                 SyntheticOptions bad = o;
                 bad.focal_scale = 0;
                 return bad;
               }())
                   .ok());
}

}  // namespace
}  // namespace depth

namespace depth {
namespace {

// Frame 0's pixels in the middle half of the columns nearer than 5 m, and the nearest of them (sky, 0,
// excluded).
struct NearAhead {
  int pixels = 0;
  double nearest = 1e9;
};
NearAhead Within5mAhead(const SyntheticOptions& o) {
  const Frame f = SyntheticSequence::Create(o).value()->LoadFrame(0).value();
  const cv::Mat centre = f.depth(cv::Rect(f.depth.cols / 4, 0, f.depth.cols / 2, f.depth.rows));
  NearAhead out;
  for (int r = 0; r < centre.rows; ++r) {
    for (int c = 0; c < centre.cols; ++c) {
      const float d = centre.at<float>(r, c);
      if (d > 0 && d < 5) {
        ++out.pixels;
        out.nearest = std::min<double>(out.nearest, d);
      }
    }
  }
  return out;
}

// The lead car's range is an option. A lead car centred 6-6.5 m ahead shows its rear
// (3.6-4.6 m: half of a 3.8-4.8 m car nearer) over more than 1,000 pixels ahead, where the default
// range (12-25 m) leaves little nearer than 5 m (the road at the bottom row is about 6.5 m away).
TEST(Synthetic, ANearLeadCarFillsTheViewAhead) {
  for (uint64_t seed : {1, 2, 3, 4, 5, 6, 7, 8}) {
    SyntheticOptions o = CameraOnly(seed, 60);
    const NearAhead by_default = Within5mAhead(o);
    o.lead_car_probability = 1;
    o.lead_car_min_m = 6;
    o.lead_car_max_m = 6.5;
    const NearAhead near_car = Within5mAhead(o);
    EXPECT_GT(near_car.pixels, by_default.pixels + 1000) << "seed " << seed;
    EXPECT_GT(near_car.nearest, 3.4) << "seed " << seed;
  }
  // Probability 0: no lead car, whatever the range.
  SyntheticOptions none = CameraOnly(1, 60);
  none.lead_car_probability = 0;
  none.lead_car_min_m = 6;
  none.lead_car_max_m = 6.5;
  EXPECT_EQ(Within5mAhead(none).pixels, 0);
  SyntheticOptions bad;
  bad.lead_car_min_m = 3;
  EXPECT_FALSE(SyntheticSequence::Create(bad).ok());
  bad = {};
  bad.lead_car_max_m = bad.lead_car_min_m;
  EXPECT_FALSE(SyntheticSequence::Create(bad).ok());
  bad = {};
  bad.lead_car_probability = 1.5;
  EXPECT_FALSE(SyntheticSequence::Create(bad).ok());
}

}  // namespace
}  // namespace depth
