// Scoring a drive as another camera would have filmed it (CroppedCameraSource), and the model's
// own camera in the evaluation (EvalOptions::model_camera): the re-rendered validation drive scores
// as the original does through the model's camera, and worse squashed.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>
#include <cstdio>
#include <memory>

#include "core/data/kitti_raw.h"
#include "core/eval/cropped_camera_source.h"
#include "core/eval/evaluator.h"
#include "core/model/checkpoint.h"
#include "core/model/model_config.h"
#include "tests/test_data.h"

namespace depth {
namespace {

// One 100x40 frame: a gradient, three ground-truth pixels and two LiDAR points.
class OneFrame final : public SequenceSource {
 public:
  const std::string& name() const override { return name_; }
  int num_frames() const override { return 1; }
  absl::StatusOr<Frame> LoadFrame(int) const override {
    Frame f;
    f.id = "one/0";
    f.rgb = cv::Mat(40, 100, CV_8UC3);
    for (int u = 0; u < 100; ++u) f.rgb.col(u).setTo(cv::Scalar(u, 0, 0));
    f.depth = cv::Mat(40, 100, CV_32FC1, cv::Scalar(0));
    f.depth.at<float>(20, 50) = 10;  // at the principal point
    f.depth.at<float>(30, 60) = 20;
    f.depth.at<float>(30, 5) = 30;  // outside the 16:9 crop
    f.depth.at<float>(2, 50) = 40;  // above the Garg crop
    f.lidar = {{50, 20, 10, 3}, {5, 30, 30, 4}};
    f.camera = {50, 50, 50, 20, 100, 40};
    return f;
  }

 private:
  std::string name_ = "one";
};

TEST(CroppedCameraSource, MovesPixelsPointsAndTheCameraTogether) {
  auto source = CroppedCameraSource::Create(std::make_shared<OneFrame>(), 64, 36, /*garg_crop=*/false);
  ASSERT_TRUE(source.ok()) << source.status();
  EXPECT_EQ((*source)->name(), "one@64x36");
  const Frame f = (*source)->LoadFrame(0).value();
  // 16:9 of 40 rows is 71 columns about cx = 50: columns 15..85, then 64 / 71 = 0.901 times.
  const double s = 64.0 / 71;
  EXPECT_EQ(f.rgb.size(), cv::Size(64, 36));
  EXPECT_NEAR(f.camera.fx, 50 * s, 1e-9);
  EXPECT_NEAR(f.camera.fy, 50 * 36.0 / 40, 1e-9);
  EXPECT_NEAR(f.camera.cx, (50 - 15) * s, 1e-9);
  EXPECT_NEAR(f.rgb.at<cv::Vec3b>(18, 32)[0], 15 + 32 / s, 1.5);  // the gradient's column, cropped and resized
  EXPECT_EQ(cv::countNonZero(f.depth), 3);                        // the pixel left of the crop is gone
  EXPECT_EQ(f.depth.at<float>(static_cast<int>(std::lround(20.5 * 0.9 - 0.5)),
                              static_cast<int>(std::lround((50 - 14 + 0.5) * s - 0.5))),
            10.0f);
  ASSERT_EQ(f.lidar.size(), 1u);
  EXPECT_NEAR(f.lidar[0].u, (50 - 15) * s, 1e-4);
  EXPECT_EQ(f.lidar[0].ring, 3);
  auto garg = CroppedCameraSource::Create(std::make_shared<OneFrame>(), 64, 36, /*garg_crop=*/true);
  EXPECT_EQ(cv::countNonZero((*garg)->LoadFrame(0)->depth), 2) << "ground truth above the Garg crop stays out";
  EXPECT_EQ(CroppedCameraSource::Create(std::make_shared<OneFrame>(), 4, 36, false).status().code(),
            absl::StatusCode::kInvalidArgument);
}

// The validation drive and the shipped supervised model (metric, no scaling): the same frames as a
// 16:9 camera with a 1.92x longer focal length (1280x720, fx 1384 px).
TEST(ModelCamera, AnotherCamerasViewOfTheValidationDriveScoresAsTheOriginal) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  const std::string drive_dir = testing_data::KittiRawRoot() + "/2011_09_26/2011_09_26_drive_0009_sync";
  auto drive = KittiDrive::Open(drive_dir);
  ASSERT_TRUE(drive.ok()) << drive.status();
  std::shared_ptr<const SequenceSource> original = std::move(drive).value();
  std::shared_ptr<const SequenceSource> other =
      CroppedCameraSource::Create(original, 1280, 720, /*garg_crop=*/true).value();
  auto ck = LoadCheckpoint(std::string(DEPTH_SOURCE_DIR) + "/deploy/models/supervised-recurrent.ckpt", torch::kCPU);
  ASSERT_TRUE(ck.ok()) << ck.status();
  DepthPredictor predictor(ck->net, torch::kCPU);
  const std::optional<CameraIntrinsics> trained =
      TrainedCamera(ck->header.training(), predictor.width(), predictor.height());
  ASSERT_TRUE(trained) << "the shipped model names its camera";

  auto score = [&](const SequenceSource& source, bool canonical, bool garg_crop) {
    EvalOptions o;
    o.metrics.garg_crop = garg_crop;
    if (canonical) o.model_camera = *trained;
    absl::StatusOr<SequenceReport> r = EvaluateSequence(predictor, source, o);
    EXPECT_TRUE(r.ok()) << r.status();
    return r.ok() ? *r : SequenceReport{};
  };
  const SequenceReport base = score(*original, false, true);
  const SequenceReport base_canonical = score(*original, true, true);
  const SequenceReport viewed = score(*other, true, false);
  const SequenceReport squashed = score(*other, false, false);
  // The same pixels at the original focal length (the 16:9 crop, not resized): what the view lost.
  std::shared_ptr<const SequenceSource> same_focal =
      CroppedCameraSource::Create(original, 667, 375, /*garg_crop=*/true).value();
  const SequenceReport cropped = score(*same_focal, true, false);
  std::printf(
      "0009 abs_rel / rmse: original %.4f / %.3f, original through the model's camera %.4f / %.3f, "
      "1280x720 camera through it %.4f / %.3f (%.1f %% of the ground truth seen), squashed %.4f / %.3f; the 16:9 "
      "crop at the original focal length through it %.4f / %.3f\n",
      base.mean.abs_rel, base.mean.rmse, base_canonical.mean.abs_rel, base_canonical.mean.rmse, viewed.mean.abs_rel,
      viewed.mean.rmse, 100 * viewed.seen_fraction, squashed.mean.abs_rel, squashed.mean.rmse, cropped.mean.abs_rel,
      cropped.mean.rmse);
  // KITTI frames are the trained camera: through the model's camera they score as resized.
  EXPECT_NEAR(base_canonical.mean.abs_rel, base.mean.abs_rel, 0.01 * base.mean.abs_rel);
  // The other camera within 10 % of the original, and better than its squashed frames.
  EXPECT_LE(viewed.mean.abs_rel, 1.1 * base.mean.abs_rel);
  EXPECT_LE(viewed.mean.rmse, 1.1 * base.mean.rmse);
  EXPECT_GT(viewed.seen_fraction, 0.99);
  EXPECT_NEAR(viewed.mean.abs_rel, cropped.mean.abs_rel, 0.02 * cropped.mean.abs_rel) << "the resampling costs";
  EXPECT_LT(viewed.mean.abs_rel, squashed.mean.abs_rel);
  EXPECT_LT(viewed.mean.rmse, squashed.mean.rmse);
}

}  // namespace
}  // namespace depth
