// Online metric scale: each estimator recovers a known scale on synthetic sequences whose
// depth and motion are exact (rendered), the prediction being them divided by the scale, with noise.
#include "core/geometry/metric_scale.h"

#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <random>

#include "absl/strings/str_format.h"
#include "core/data/kitti_raw.h"
#include "core/data/sparse_pattern.h"
#include "core/data/synthetic.h"
#include "tests/test_data.h"
#include "tests/up_to_scale_prediction.h"

namespace depth {
namespace {

std::unique_ptr<SyntheticSequence> Scene(uint64_t seed, int frames = 12) {
  SyntheticOptions o;
  o.seed = seed;
  o.num_frames = frames;
  o.width = 320;
  o.height = 96;
  o.lidar = true;
  auto s = SyntheticSequence::Create(o);
  EXPECT_TRUE(s.ok()) << s.status();
  return std::move(s).value();
}

using testing_util::UpToScalePrediction;

TEST(ScaleFromSparse, RecoversTheScaleDespiteOutliersForEveryPattern) {
  auto scene = Scene(301);
  for (const char* pattern_text : {"lines8", "rand100", "rand30"}) {
    auto pattern = SparsePattern::Parse(pattern_text);
    ASSERT_TRUE(pattern.ok());
    for (int f : {2, 7}) {
      auto frame = scene->LoadFrame(f);
      ASSERT_TRUE(frame.ok());
      const double truth = 23.0;
      const cv::Mat predicted = UpToScalePrediction(frame->depth, truth, 10 + f);
      auto made = MakeSparseDepth(*frame, *pattern, 5 + f);
      ASSERT_TRUE(made.ok()) << made.status();
      cv::Mat sparse = *made;
      // A fifth of the points are wrong by x3 (reflections, points on another object).
      int n = 0;
      for (int y = 0; y < sparse.rows; ++y) {
        for (int x = 0; x < sparse.cols; ++x) {
          float& v = sparse.at<float>(y, x);
          if (v > 0 && (n++ % 5) == 0) v *= 3.0f;
        }
      }
      auto m = ScaleFromSparse(predicted, sparse);
      ASSERT_TRUE(m.has_value()) << pattern_text;
      EXPECT_EQ(m->source, ScaleSource::kSparse);
      EXPECT_NEAR(m->scale / truth, 1.0, 0.03) << pattern_text << " frame " << f;
      EXPECT_GT(m->confidence, 0.3);
      EXPECT_LT(m->confidence, 0.9) << "outliers lower the confidence";
    }
  }
}

TEST(ScaleFromSparse, TooFewPointsGiveNoMeasurement) {
  cv::Mat predicted(20, 20, CV_32FC1, cv::Scalar(2.0f)), sparse(20, 20, CV_32FC1, cv::Scalar(0.0f));
  for (int i = 0; i < 5; ++i) sparse.at<float>(i, i) = 10.0f;
  EXPECT_FALSE(ScaleFromSparse(predicted, sparse).has_value());
  EXPECT_FALSE(ScaleFromSparse(predicted, cv::Mat()).has_value());
}

TEST(ScaleFromCameraHeight, RecoversTheScaleFromTheRoadPlane) {
  auto scene = Scene(302, 30);
  for (GroundModel model : {GroundModel::kLevel, GroundModel::kFitted}) {
    GroundPlaneOptions o;
    o.model = model;
    int measured = 0;
    for (int f = 0; f < 30; f += 3) {
      auto frame = scene->LoadFrame(f);
      ASSERT_TRUE(frame.ok());
      const double truth = 0.04;  // the prediction is 25x too large
      const cv::Mat predicted = UpToScalePrediction(frame->depth, truth, 100 + f);
      auto m = ScaleFromCameraHeight(predicted, frame->camera, o);
      if (!m) continue;
      ++measured;
      EXPECT_EQ(m->source, ScaleSource::kCameraHeight);
      // The synthetic camera pitches a little and the road has a camber: within 6 %.
      EXPECT_NEAR(m->scale / truth, 1.0, 0.06) << "frame " << f << " model " << static_cast<int>(model);
    }
    EXPECT_GE(measured, 8) << "the road is visible in nearly every frame";
  }
}

// What the level model is for: a network whose road recedes too slowly (its depth grows with distance
// to the power 0.7 here, about what the self-supervised models of docs/RESULTS.md do). Right at 12 m
// (where prediction = truth), so the level road's scale stays within 15 % of 1 (its rows span 8-20 m),
// while a fitted plane tilts with the prediction and comes out far lower.
TEST(ScaleFromCameraHeight, ALevelRoadToleratesARoadThatRecedesTooSlowly) {
  auto scene = Scene(302, 6);
  auto frame = scene->LoadFrame(0);
  ASSERT_TRUE(frame.ok());
  cv::Mat compressed;
  cv::pow(frame->depth / 12.0f, 0.7, compressed);
  compressed *= 12.0f;
  GroundPlaneOptions level, fitted;
  fitted.model = GroundModel::kFitted;
  auto a = ScaleFromCameraHeight(compressed, frame->camera, level);
  ASSERT_TRUE(a.has_value());
  EXPECT_NEAR(a->scale, 1.0, 0.15);
  auto b = ScaleFromCameraHeight(compressed, frame->camera, fitted);
  std::printf("a road receding too slowly: level %.3f, fitted %s\n", a->scale,
              b ? absl::StrFormat("%.3f", b->scale).c_str() : "none");
  if (b) {
    EXPECT_GT(std::abs(std::log(b->scale)), std::abs(std::log(a->scale))) << "fitted " << b->scale;
  }
}

// Traffic: the back of a truck 8 m ahead fills the middle of the view above the row where it meets the
// road, so the rows where a level road lies 8-20 m ahead show the truck, not the road (as on the
// evaluation drive). Its pixels stand (their depth does not recede up the column) and are not road;
// the road is then found in the nearer rows. Counting the truck as road takes its distance for the
// road's and overestimates the scale (the test prints both).
TEST(ScaleFromCameraHeight, ALevelRoadIsFoundBelowTheVehicleAhead) {
  auto scene = Scene(302, 6);
  auto frame = scene->LoadFrame(0);
  ASSERT_TRUE(frame.ok());
  const double truth = 0.04;
  cv::Mat predicted = frame->depth / truth;
  const double fy = frame->camera.fy * predicted.rows / frame->camera.height;
  const double cy = frame->camera.cy * predicted.rows / frame->camera.height;
  const int contact = static_cast<int>(cy + 1.65 * fy / 8.0);  // where a level road is 8 m ahead
  const int left = predicted.cols * 15 / 100, right = predicted.cols * 85 / 100;
  predicted(cv::Range(0, contact), cv::Range(left, right)).setTo(cv::Scalar(8.0 / truth));
  GroundPlaneOptions o;
  auto m = ScaleFromCameraHeight(predicted, frame->camera, o);
  ASSERT_TRUE(m.has_value());
  EXPECT_NEAR(m->scale / truth, 1.0, 0.03);
  o.min_recession = -1e9;  // every pixel counts as road
  auto blind = ScaleFromCameraHeight(predicted, frame->camera, o);
  ASSERT_TRUE(blind.has_value());
  EXPECT_GT(blind->scale / truth, 1.08) << "the truck taken for the road";
  std::printf("the road below a truck: %.3f of the truth (every pixel as road: %.3f)\n", m->scale / truth,
              blind->scale / truth);
}

// A camera looking 6 degrees down at a flat road (depth rendered analytically, no other object):
// told its pitch, the level road recovers the scale; assuming a level camera, it does not.
TEST(ScaleFromCameraHeight, APitchedCameraIsMeasuredWithItsPitch) {
  const CameraIntrinsics k{186, 184, 160, 44, 320, 96};
  const double pitch = 6 * M_PI / 180, h = 1.65, truth = 0.04;
  cv::Mat predicted(96, 320, CV_32FC1, cv::Scalar(0.0f));
  for (int y = 0; y < predicted.rows; ++y) {
    const double below = (y + 0.5 - k.cy) / k.fy * std::cos(pitch) + std::sin(pitch);
    if (below <= 0) continue;
    predicted.row(y).setTo(cv::Scalar(std::min(h / below, 200.0) / truth));
  }
  GroundPlaneOptions o;
  o.camera_pitch_deg = 6;
  auto told = ScaleFromCameraHeight(predicted, k, o);
  ASSERT_TRUE(told.has_value());
  EXPECT_NEAR(told->scale / truth, 1.0, 0.01);
  o.camera_pitch_deg = 0;
  auto level = ScaleFromCameraHeight(predicted, k, o);
  if (level) {
    EXPECT_GT(std::abs(level->scale / truth - 1.0), 0.2) << level->scale / truth;
  }
  std::printf("a camera 6 degrees down: told %.3f, assumed level %s\n", told->scale / truth,
              level ? absl::StrFormat("%.3f", level->scale / truth).c_str() : "no road");
}

// On real data: drive 0005's projected LiDAR (metres) divided by a known factor, with KITTI's stated
// camera height of 1.65 m. This checks the estimator on a real street (camber, kerbs, cars in the
// searched rows), not a network's prediction. The road of this data lies somewhat lower than the
// stated 1.65 m below the camera, so the estimates come out a little low; the test bounds each frame
// at 12 % and the mean at 8 %.
TEST(ScaleFromCameraHeight, RecoversTheScaleOfRealLidarDepth) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  auto drive = KittiDrive::Open(testing_data::TrainingDriveDir());
  ASSERT_TRUE(drive.ok()) << drive.status();
  int measured = 0;
  double sum = 0;
  for (int f = 0; f < (*drive)->num_frames(); f += 15) {
    auto frame = (*drive)->LoadFrame(f);
    ASSERT_TRUE(frame.ok()) << frame.status();
    const double truth = 0.5;
    cv::Mat predicted = frame->depth / truth;
    GroundPlaneOptions o;
    o.stride = 1;  // LiDAR depth is sparse: every pixel that has a point
    auto m = ScaleFromCameraHeight(predicted, frame->camera, o);
    if (!m) continue;
    ++measured;
    sum += m->scale / truth - 1.0;
    EXPECT_NEAR(m->scale / truth, 1.0, 0.12) << "frame " << f;
  }
  EXPECT_GE(measured, 9);
  EXPECT_LT(std::abs(sum / std::max(1, measured)), 0.08);
  std::printf("drive 0005 LiDAR: mean scale error %.1f %% over %d frames\n", 100 * sum / std::max(1, measured),
              measured);
}

TEST(ScaleFromCameraHeight, NoRoadNoMeasurement) {
  // A wall facing the camera (constant depth): its plane is vertical, not a road, and it does not recede.
  cv::Mat wall(96, 320, CV_32FC1, cv::Scalar(5.0f));
  CameraIntrinsics k{180, 180, 160, 48, 320, 96};
  for (GroundModel model : {GroundModel::kLevel, GroundModel::kFitted}) {
    GroundPlaneOptions o;
    o.model = model;
    EXPECT_FALSE(ScaleFromCameraHeight(wall, k, o).has_value()) << static_cast<int>(model);
    o.camera_height_m = -1;
    EXPECT_FALSE(ScaleFromCameraHeight(wall, k, o).has_value()) << static_cast<int>(model);
  }
}

// The motion between frames as a pose network up to scale would see it: the camera's true translation.
double TrueMotion(const Frame& earlier, const Frame& later) {
  const cv::Matx44d relative = earlier.camera_to_world->inv() * *later.camera_to_world;
  return std::sqrt(relative(0, 3) * relative(0, 3) + relative(1, 3) * relative(1, 3) + relative(2, 3) * relative(2, 3));
}

OdometryReading ReadingOf(const Frame& f) { return {f.timestamp_s, std::nullopt, f.speed_mps}; }

// Odometry: a pose network right up to scale (the true motion / s, with 5 % noise) against the distance
// a session gets from the frames' speeds (the scene's exact ground speed, integrated between frames).
// The integrated distance matches the true motion within 1 % and the tracked scale comes back within 3 %.
TEST(ScaleFromOdometry, RecoversTheScaleFromSpeedsOnASyntheticSequence) {
  auto scene = Scene(305, 30);
  const double truth = 7.5;
  std::mt19937_64 rng(6);
  std::normal_distribution<double> noise(0.0, 0.05);
  ScaleTracker tracker;
  std::optional<Frame> previous;
  for (int i = 0; i < scene->num_frames(); ++i) {
    auto frame = scene->LoadFrame(i);
    ASSERT_TRUE(frame.ok()) << frame.status();
    ASSERT_TRUE(frame->speed_mps.has_value() && frame->camera_to_world.has_value());
    if (previous) {
      ASSERT_TRUE(CheckOdometryFollows(ReadingOf(*previous), ReadingOf(*frame)).ok());
      const std::optional<double> travelled = TravelledBetween(ReadingOf(*previous), ReadingOf(*frame));
      ASSERT_TRUE(travelled.has_value());
      const double motion = TrueMotion(*previous, *frame);
      EXPECT_NEAR(*travelled / motion, 1.0, 0.01) << "frame " << i;
      const std::optional<ScaleMeasurement> m = ScaleFromOdometry(motion / truth * std::exp(noise(rng)), *travelled);
      ASSERT_TRUE(m.has_value()) << "frame " << i << " travelled " << *travelled << " m";
      EXPECT_EQ(m->source, ScaleSource::kOdometry);
      tracker.Update(*m);
    }
    previous = std::move(*frame);
  }
  EXPECT_NEAR(tracker.scale() / truth, 1.0, 0.03);
}

// The same integration on a real drive: drive 0005's OXTS forward speeds between frames against the
// distance along its OXTS trajectory (both from the GPS/IMU, one from velocities, one from positions).
// Over the drive the two agree within a few per cent; per frame the position differences jitter far
// more, which is why sessions use speeds or an odometer, not GPS fixes.
TEST(ScaleFromOdometry, OxtsSpeedsMatchTheOxtsTrajectoryOfARealDrive) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  auto drive = KittiDrive::Open(testing_data::TrainingDriveDir());
  ASSERT_TRUE(drive.ok()) << drive.status();
  std::optional<Frame> previous;
  double by_speed = 0, by_position = 0;
  for (int f = 0; f < (*drive)->num_frames(); ++f) {
    auto frame = (*drive)->LoadFrame(f);
    ASSERT_TRUE(frame.ok()) << frame.status();
    ASSERT_TRUE(frame->speed_mps.has_value()) << "OXTS vf is read";
    if (previous) {
      const std::optional<double> travelled = TravelledBetween(ReadingOf(*previous), ReadingOf(*frame));
      ASSERT_TRUE(travelled.has_value());
      by_speed += *travelled;
      by_position += TrueMotion(*previous, *frame);
    }
    previous = std::move(*frame);
  }
  ASSERT_GT(by_position, 50) << "the car moves on this drive";
  EXPECT_NEAR(by_speed / by_position, 1.0, 0.05);
  std::printf("drive 0005: %.1f m from OXTS speeds, %.1f m along the OXTS trajectory\n", by_speed, by_position);
}

TEST(ScaleFromOdometry, NoMotionNoMeasurementAndReadingsMustMoveForward) {
  EXPECT_FALSE(ScaleFromOdometry(0.05, 0.0).has_value()) << "standing still says nothing";
  EXPECT_FALSE(ScaleFromOdometry(0.05, 0.1).has_value()) << "creeping is below min_travelled_m";
  EXPECT_FALSE(ScaleFromOdometry(0.0, 1.0).has_value()) << "the pose network saw no motion";
  EXPECT_FALSE(ScaleFromOdometry(std::nan(""), 1.0).has_value());
  const std::optional<ScaleMeasurement> m = ScaleFromOdometry(0.04, 1.0);
  ASSERT_TRUE(m.has_value());
  EXPECT_DOUBLE_EQ(m->scale, 25.0);
  EXPECT_DOUBLE_EQ(m->confidence, 1.0);
  EXPECT_DOUBLE_EQ(ScaleFromOdometry(0.04, 0.25)->confidence, 0.5) << "short hops count less";

  // The odometer wins over speeds when both frames have one; speeds need time to pass.
  const OdometryReading a{10.0, 100.0, 10.0}, b{10.1, 101.2, 12.0};
  EXPECT_NEAR(*TravelledBetween(a, b), 1.2, 1e-9);
  EXPECT_NEAR(*TravelledBetween({10.0, std::nullopt, 10.0}, {10.1, std::nullopt, 12.0}), 1.1, 1e-9);
  EXPECT_FALSE(TravelledBetween({10.0, std::nullopt, 10.0}, {10.0, std::nullopt, 12.0}).has_value());
  EXPECT_FALSE(TravelledBetween({10.0, 5.0, std::nullopt}, {10.1, std::nullopt, 3.0}).has_value());

  const absl::Status backwards = CheckOdometryFollows(b, a);
  EXPECT_EQ(backwards.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(backwards.message().find("frame.odometer_m"), std::string::npos) << backwards;
  const absl::Status stuck = CheckOdometryFollows({10.0, std::nullopt, 10.0}, {10.0, std::nullopt, 10.0});
  EXPECT_EQ(stuck.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(stuck.message().find("frame.timestamp_s"), std::string::npos) << stuck;
  EXPECT_TRUE(CheckOdometryFollows(a, b).ok());
  EXPECT_TRUE(CheckOdometryFollows({10.0, 5.0, std::nullopt}, {10.0, 5.0, std::nullopt}).ok())
      << "a standing odometer at the same time is fine";
}

TEST(ScaleTracker, SmoothsNoisyMeasurementsAndAgesWithoutThem) {
  ScaleTracker tracker(10);
  EXPECT_FALSE(tracker.has_scale());
  EXPECT_EQ(tracker.scale(), 1.0);
  std::mt19937_64 rng(4);
  std::normal_distribution<double> noise(0.0, 0.1);
  double worst_single = 0;
  for (int i = 0; i < 60; ++i) {
    const double measured = 12.0 * std::exp(noise(rng));
    worst_single = std::max(worst_single, std::abs(measured / 12.0 - 1));
    tracker.Update({ScaleSource::kCameraHeight, measured, 1.0, 100});
  }
  EXPECT_NEAR(tracker.scale() / 12.0, 1.0, 0.06);
  EXPECT_GT(worst_single, 0.15) << "single measurements are much noisier than the tracked scale";
  EXPECT_NEAR(tracker.state().confidence, 1.0, 0.01);
  EXPECT_EQ(tracker.state().source, ScaleSource::kCameraHeight);
  for (int i = 0; i < 10; ++i) tracker.Skip();
  EXPECT_LT(tracker.state().confidence, 0.4);
  EXPECT_NEAR(tracker.scale() / 12.0, 1.0, 0.06) << "skipping keeps the value";
  // A state restored (resume, import) continues where it was.
  ScaleTracker restored(10);
  restored.set_state(tracker.state());
  EXPECT_EQ(restored.scale(), tracker.scale());
  // Invalid measurements are ignored.
  tracker.Update({ScaleSource::kSparse, std::nan(""), 1.0, 10});
  tracker.Update({ScaleSource::kSparse, -3.0, 1.0, 10});
  EXPECT_NEAR(tracker.scale() / 12.0, 1.0, 0.06);
}

}  // namespace
}  // namespace depth
