#include <gtest/gtest.h>

#include <cmath>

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

// On real frames of the validation drive (never the evaluation drive), 8 lines at the network
// resolution: the classical fill beats nearest fill on the held-out ground truth.
TEST(ClassicalFill, BeatsNearestFillOnTheValidationDrive) {
  auto drive = KittiDrive::Open(testing_data::KittiRawRoot() + "/2011_09_26/2011_09_26_drive_0009_sync");
  ASSERT_TRUE(drive.ok()) << drive.status();
  const SparsePattern lines8 = SparsePattern::Parse("lines8").value();
  double classical = 0, nearest = 0;
  int n = 0;
  for (int i = 0; i < (*drive)->num_frames(); i += 10) {
    auto native = (*drive)->LoadFrame(i);
    ASSERT_TRUE(native.ok()) << native.status();
    const Frame f = ResizeFrame(*native, 320, 96);
    const cv::Mat sparse = MakeSparseDepth(f, lines8, 0).value();
    const cv::Mat c = ClassicalFill(sparse), nn = NearestFill(sparse);
    for (int v = 0; v < f.depth.rows; ++v) {
      for (int u = 0; u < f.depth.cols; ++u) {
        const float t = f.depth.at<float>(v, u);
        if (t <= 0 || sparse.at<float>(v, u) > 0) continue;
        classical += std::abs(c.at<float>(v, u) - t) / t;
        nearest += std::abs(nn.at<float>(v, u) - t) / t;
        ++n;
      }
    }
  }
  ASSERT_GT(n, 1000);
  classical /= n;
  nearest /= n;
  std::printf("held-out abs_rel at 320x96, lines8: classical %.4f, nearest %.4f (%d px)\n", classical, nearest, n);
  EXPECT_LT(classical, nearest);
}

}  // namespace
}  // namespace depth
