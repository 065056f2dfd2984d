#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>
#include <string>

#include "core/data/depth_fill.h"
#include "core/data/kitti_raw.h"
#include "core/data/sparse_pattern.h"
#include "tests/test_data.h"

namespace depth {
namespace {

TEST(NearestFill, EveryPixelTakesTheNearestInput) {
  cv::Mat sparse(5, 9, CV_32FC1, cv::Scalar(0));
  sparse.at<float>(2, 1) = 3.0f;
  sparse.at<float>(2, 7) = 9.0f;
  const cv::Mat out = NearestFill(sparse);
  EXPECT_FLOAT_EQ(out.at<float>(0, 0), 3.0f);
  EXPECT_FLOAT_EQ(out.at<float>(4, 3), 3.0f);
  EXPECT_FLOAT_EQ(out.at<float>(0, 8), 9.0f);
  EXPECT_FLOAT_EQ(out.at<float>(3, 6), 9.0f);
  EXPECT_EQ(cv::countNonZero(NearestFill(cv::Mat::zeros(4, 4, CV_32FC1))), 0);
}

// A road seen by a camera 1.65 m high (depth = f h / (v - cy) below the horizon) behind a near box:
// from eight scan lines the classical fill recovers the road between the lines far better than
// nearest fill, and keeps the box in front (the nearest surface wins at its edges).
TEST(ClassicalFill, RecoversARoadBetweenScanLinesAndKeepsTheNearObject) {
  const int w = 320, h = 96;
  const double f = 185.0, cy = 30.0, height = 1.65;
  cv::Mat truth(h, w, CV_32FC1);
  for (int v = 0; v < h; ++v)
    for (int u = 0; u < w; ++u) truth.at<float>(v, u) = static_cast<float>(v > cy + 2 ? f * height / (v - cy) : 80.0);
  truth(cv::Rect(140, 40, 40, 40)).setTo(6.0f);  // a car 6 m ahead
  cv::Mat sparse(h, w, CV_32FC1, cv::Scalar(0));
  for (int line = 0; line < 8; ++line) {
    const int v = 34 + 8 * line;
    for (int u = 0; u < w; u += 3) sparse.at<float>(v, u) = truth.at<float>(v, u);
  }
  const cv::Mat classical = ClassicalFill(sparse), nearest = NearestFill(sparse);
  ASSERT_EQ(cv::countNonZero(classical <= 0), 0);
  double err_classical = 0, err_nearest = 0;
  int n = 0;
  for (int v = 36; v < 90; ++v) {
    for (int u = 0; u < 120; ++u) {  // the road left of the car
      const double t = truth.at<float>(v, u);
      err_classical += std::abs(classical.at<float>(v, u) - t) / t;
      err_nearest += std::abs(nearest.at<float>(v, u) - t) / t;
      ++n;
    }
  }
  err_classical /= n;
  err_nearest /= n;
  EXPECT_LT(err_classical, 0.03);
  EXPECT_LT(err_classical, 0.5 * err_nearest) << "nearest " << err_nearest;
  EXPECT_NEAR(classical.at<float>(60, 160), 6.0f, 0.3f);  // inside the car
}

// Held-out abs_rel of ClassicalFill and NearestFill on every 10th frame of the validation drive
// (never the evaluation drive) at 320x96, for one sparse pattern.
struct FillErrors {
  double classical = 0, nearest = 0;
  int pixels = 0;
};
FillErrors FillErrorsOnTheValidationDrive(const std::string& pattern) {
  FillErrors e;
  auto drive = KittiDrive::Open(testing_data::KittiRawRoot() + "/2011_09_26/2011_09_26_drive_0009_sync");
  EXPECT_TRUE(drive.ok()) << drive.status();
  if (!drive.ok()) return e;
  const SparsePattern p = SparsePattern::Parse(pattern).value();
  for (int i = 0; i < (*drive)->num_frames(); i += 10) {
    auto native = (*drive)->LoadFrame(i);
    EXPECT_TRUE(native.ok()) << native.status();
    if (!native.ok()) return e;
    const Frame f = ResizeFrame(*native, 320, 96);
    const cv::Mat sparse = MakeSparseDepth(f, p, static_cast<uint64_t>(i)).value();
    const cv::Mat c = ClassicalFill(sparse), nn = NearestFill(sparse);
    for (int v = 0; v < f.depth.rows; ++v) {
      for (int u = 0; u < f.depth.cols; ++u) {
        const float t = f.depth.at<float>(v, u);
        if (t <= 0 || sparse.at<float>(v, u) > 0) continue;
        e.classical += std::abs(c.at<float>(v, u) - t) / t;
        e.nearest += std::abs(nn.at<float>(v, u) - t) / t;
        ++e.pixels;
      }
    }
  }
  if (e.pixels > 0) {
    e.classical /= e.pixels;
    e.nearest /= e.pixels;
  }
  std::printf("held-out abs_rel at 320x96, %s: classical %.4f, nearest %.4f (%d px)\n", pattern.c_str(), e.classical,
              e.nearest, e.pixels);
  return e;
}

// Scan lines: the classical fill beats nearest fill.
TEST(ClassicalFill, BeatsNearestFillOnTheValidationDrive) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  const FillErrors e = FillErrorsOnTheValidationDrive("lines8");
  ASSERT_GT(e.pixels, 1000);
  EXPECT_LT(e.classical, e.nearest);
}

// Scattered points: the column step of the line pipeline would make the fill far worse than nearest
// fill; they get nearest fill, median-blurred, within a few per cent of it.
TEST(ClassicalFill, ScatteredPointsAreFilledAsWellAsByNearestFill) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  for (const char* pattern : {"rand100", "rand500", "rand2000"}) {
    const FillErrors e = FillErrorsOnTheValidationDrive(pattern);
    ASSERT_GT(e.pixels, 1000) << pattern;
    EXPECT_LT(e.classical, 1.03 * e.nearest) << pattern;
  }
}

// Which pipeline a map gets: every line pattern reads as lines and every random one as scattered,
// at the network sizes, on real LiDAR of the validation drive.
TEST(ClassicalFill, TellsScanLinesFromScatteredPoints) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  auto drive = KittiDrive::Open(testing_data::KittiRawRoot() + "/2011_09_26/2011_09_26_drive_0009_sync");
  ASSERT_TRUE(drive.ok()) << drive.status();
  for (int i : {0, 25, 50}) {
    auto native = (*drive)->LoadFrame(i);
    ASSERT_TRUE(native.ok()) << native.status();
    for (const cv::Size size : {cv::Size(320, 96), cv::Size(640, 192)}) {
      const Frame f = ResizeFrame(*native, size.width, size.height);
      for (const char* pattern : {"lines4", "lines8", "lines16", "lines32", "lines64", "full"}) {
        const cv::Mat sparse = MakeSparseDepth(f, SparsePattern::Parse(pattern).value(), 1).value();
        EXPECT_TRUE(LooksLikeScanLines(sparse)) << pattern << " at " << size << ", frame " << i;
      }
      for (const char* pattern : {"rand100", "rand500", "rand1000", "rand2000"}) {
        const cv::Mat sparse = MakeSparseDepth(f, SparsePattern::Parse(pattern).value(), 1).value();
        EXPECT_FALSE(LooksLikeScanLines(sparse)) << pattern << " at " << size << ", frame " << i;
      }
    }
  }
  EXPECT_FALSE(LooksLikeScanLines(cv::Mat::zeros(4, 4, CV_32FC1)));
}

}  // namespace
}  // namespace depth
