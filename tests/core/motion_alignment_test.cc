// The forward motion found by aligning two frames through a predicted depth (odometry):
// on synthetic sequences whose depth and motion are exact (rendered), the prediction being the depth
// divided by a known scale, with noise.
#include "core/geometry/motion_alignment.h"

#include <gtest/gtest.h>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <functional>
#include <random>
#include <thread>
#include <vector>

#include "core/data/synthetic.h"
#include "core/geometry/metric_scale.h"
#include "tests/up_to_scale_prediction.h"

namespace depth {
namespace {

std::unique_ptr<SyntheticSequence> Scene(uint64_t seed, int frames) {
  SyntheticOptions o;
  o.seed = seed;
  o.num_frames = frames;
  o.width = 320;
  o.height = 96;
  auto s = SyntheticSequence::Create(o);
  EXPECT_TRUE(s.ok()) << s.status();
  return std::move(s).value();
}

using testing_util::UpToScalePrediction;

double TrueMotion(const Frame& earlier, const Frame& later) {
  const cv::Matx44d relative = earlier.camera_to_world->inv() * *later.camera_to_world;
  return std::sqrt(relative(0, 3) * relative(0, 3) + relative(1, 3) * relative(1, 3) + relative(2, 3) * relative(2, 3));
}

OdometryReading ReadingOf(const Frame& f) { return {f.timestamp_s, std::nullopt, f.speed_mps}; }

// Every pair of consecutive frames: the aligned motion x the scale against the true motion, and the
// scale a session tracks from it and the frames' speeds.
TEST(AlignForwardMotion, RecoversTheMotionAndTheScaleOnSyntheticSequences) {
  for (uint64_t seed : {305u, 311u}) {
    auto scene = Scene(seed, 30);
    const double truth = 7.5;
    ScaleTracker tracker;
    std::vector<double> errors;
    double seconds = 0;  // printed, not asserted: docs/PERFORMANCE.md has the cost
    std::optional<Frame> previous;
    for (int i = 0; i < scene->num_frames(); ++i) {
      auto frame = scene->LoadFrame(i);
      ASSERT_TRUE(frame.ok()) << frame.status();
      if (previous) {
        const cv::Mat predicted = UpToScalePrediction(frame->depth, truth, seed * 100 + i);
        const auto start = std::chrono::steady_clock::now();
        const std::optional<AlignedMotion> motion =
            AlignForwardMotion(predicted, previous->rgb, frame->rgb, frame->camera);
        seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
        ASSERT_TRUE(motion.has_value()) << "seed " << seed << " frame " << i;
        errors.push_back(motion->forward * truth / TrueMotion(*previous, *frame) - 1);
        const std::optional<double> travelled = TravelledBetween(ReadingOf(*previous), ReadingOf(*frame));
        ASSERT_TRUE(travelled.has_value());
        if (auto m = ScaleFromOdometry(motion->forward, *travelled)) tracker.Update(*m);
      }
      previous = std::move(*frame);
    }
    std::vector<double> abs_errors;
    for (double e : errors) abs_errors.push_back(std::abs(e));
    std::sort(abs_errors.begin(), abs_errors.end());
    const double median = abs_errors[abs_errors.size() / 2];
    std::printf(
        "seed %lu: median |motion error| %.1f %%, worst %.1f %%, tracked scale %.3f (truth %.1f); %.2f ms per pair\n",
        static_cast<unsigned long>(seed), 100 * median, 100 * abs_errors.back(), tracker.scale(), truth,
        1000 * seconds / static_cast<double>(errors.size()));
    EXPECT_LT(median, 0.05) << "seed " << seed;
    EXPECT_NEAR(tracker.scale() / truth, 1.0, 0.05) << "seed " << seed;
  }
}

// The motion is in the prediction's units: the same frames with the prediction doubled move twice as far.
TEST(AlignForwardMotion, TheMotionIsInThePredictionsUnits) {
  auto scene = Scene(305, 6);
  auto a = scene->LoadFrame(3), b = scene->LoadFrame(4);
  ASSERT_TRUE(a.ok() && b.ok());
  const cv::Mat predicted = UpToScalePrediction(b->depth, 4.0, 1);
  const auto once = AlignForwardMotion(predicted, a->rgb, b->rgb, b->camera);
  const auto twice = AlignForwardMotion(predicted * 2, a->rgb, b->rgb, b->camera);
  ASSERT_TRUE(once.has_value() && twice.has_value());
  EXPECT_NEAR(twice->forward / once->forward, 2.0, 0.04);
  EXPECT_GT(once->improvement, 0.1) << "the warp explains the frames far better than standing still";
}

// What a session keeps of its previous frame: the small grey image the alignment compares, which
// gives exactly the motion the colour frames give.
TEST(AlignForwardMotion, FramesKeptAsAlignmentImagesGiveTheSameMotion) {
  auto scene = Scene(305, 6);
  auto a = scene->LoadFrame(3), b = scene->LoadFrame(4);
  ASSERT_TRUE(a.ok() && b.ok());
  const cv::Mat predicted = UpToScalePrediction(b->depth, 4.0, 1);
  const cv::Mat small_a = AlignmentImage(a->rgb), small_b = AlignmentImage(b->rgb);
  EXPECT_EQ(small_a.type(), CV_32FC1);
  EXPECT_EQ(small_a.size(), cv::Size(160, 48));
  cv::Mat rgb_float;  // the colour frame a session would otherwise keep
  a->rgb.convertTo(rgb_float, CV_32FC3, 1.0 / 255);
  EXPECT_LT(small_a.total() * small_a.elemSize(), rgb_float.total() * rgb_float.elemSize() / 10);
  EXPECT_EQ(cv::norm(AlignmentImage(rgb_float), small_a, cv::NORM_INF), 0) << "uint8 or float [0, 1] alike";
  EXPECT_EQ(cv::norm(AlignmentImage(small_a), small_a, cv::NORM_INF), 0) << "an alignment image stays as it is";
  const auto colour = AlignForwardMotion(predicted, a->rgb, b->rgb, b->camera);
  const auto kept = AlignForwardMotion(predicted, small_a, small_b, b->camera);
  ASSERT_TRUE(colour.has_value() && kept.has_value());
  EXPECT_EQ(kept->forward, colour->forward);
  EXPECT_EQ(kept->yaw_rad, colour->yaw_rad);
  EXPECT_TRUE(AlignmentImage(cv::Mat()).empty());
}

// The candidate warps scored in parallel chunks (here one thread per chunk): the answer is the one
// the calling thread alone gives, bit for bit, however the candidates are split.
TEST(AlignForwardMotion, ScoringInParallelChunksDoesNotChangeTheAnswer) {
  auto scene = Scene(311, 8);
  auto chunked = [](int chunks) {
    MotionAlignmentOptions o;
    o.parallel_for = [chunks](int n, const std::function<void(int, int)>& body) {
      std::vector<std::thread> threads;
      for (int c = 0; c < chunks; ++c) threads.emplace_back(body, n * c / chunks, n * (c + 1) / chunks);
      for (std::thread& t : threads) t.join();
    };
    return o;
  };
  for (int i = 1; i < scene->num_frames(); ++i) {
    auto a = scene->LoadFrame(i - 1), b = scene->LoadFrame(i);
    ASSERT_TRUE(a.ok() && b.ok());
    const cv::Mat predicted = UpToScalePrediction(b->depth, 6.0, 7 + i);
    const auto serial = AlignForwardMotion(predicted, a->rgb, b->rgb, b->camera);
    ASSERT_TRUE(serial.has_value()) << "frame " << i;
    for (int chunks : {2, 3, 5}) {
      const auto parallel = AlignForwardMotion(predicted, a->rgb, b->rgb, b->camera, chunked(chunks));
      ASSERT_TRUE(parallel.has_value()) << "frame " << i << ", " << chunks << " chunks";
      EXPECT_EQ(parallel->forward, serial->forward) << "frame " << i << ", " << chunks << " chunks";
      EXPECT_EQ(parallel->yaw_rad, serial->yaw_rad) << "frame " << i << ", " << chunks << " chunks";
      EXPECT_EQ(parallel->improvement, serial->improvement) << "frame " << i << ", " << chunks << " chunks";
    }
  }
}

TEST(AlignForwardMotion, NoMeasurementWithoutVisibleMotionOrWithBadInput) {
  auto scene = Scene(305, 6);
  auto a = scene->LoadFrame(3), b = scene->LoadFrame(4);
  ASSERT_TRUE(a.ok() && b.ok());
  const cv::Mat predicted = UpToScalePrediction(b->depth, 4.0, 1);
  EXPECT_FALSE(AlignForwardMotion(predicted, b->rgb, b->rgb, b->camera).has_value()) << "standing still";
  const cv::Mat grey(b->rgb.size(), b->rgb.type(), cv::Scalar::all(128));
  EXPECT_FALSE(AlignForwardMotion(predicted, grey, grey, b->camera).has_value()) << "nothing to align";
  EXPECT_FALSE(AlignForwardMotion(cv::Mat::zeros(predicted.size(), CV_32FC1), a->rgb, b->rgb, b->camera).has_value())
      << "no depth";
  cv::Mat square;
  cv::resize(predicted, square, cv::Size(96, 96));
  EXPECT_FALSE(AlignForwardMotion(square, a->rgb, b->rgb, b->camera).has_value()) << "another aspect ratio";
  EXPECT_FALSE(AlignForwardMotion(predicted, a->rgb, cv::Mat(), b->camera).has_value());
}

}  // namespace
}  // namespace depth
