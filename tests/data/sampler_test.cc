#include <gtest/gtest.h>
#include <torch/torch.h>

#include <chrono>
#include <set>

#include "core/data/augment.h"
#include "core/data/sampler.h"
#include "core/data/synthetic.h"
#include "core/geometry/camera.h"
#include "core/model/tensors.h"
#include "core/train/batch_loader.h"

namespace depth {
namespace {

TEST(Stage1, EveryFrameWithBothNeighboursOncePerEpochShuffled) {
  const std::vector<int> lengths = {10, 3, 25};
  const std::vector<FrameRef> e0 = Stage1Epoch(lengths, true, 7, 0);
  ASSERT_EQ(e0.size(), 8u + 1u + 23u);
  std::set<std::pair<int, int>> seen;
  for (const FrameRef& r : e0) {
    EXPECT_GE(r.frame, 1);
    EXPECT_LE(r.frame, lengths[static_cast<size_t>(r.sequence)] - 2);
    seen.insert({r.sequence, r.frame});
  }
  EXPECT_EQ(seen.size(), e0.size());
  const std::vector<FrameRef> again = Stage1Epoch(lengths, true, 7, 0), e1 = Stage1Epoch(lengths, true, 7, 1);
  bool same_order = true, all_same = true;
  for (size_t i = 0; i < e0.size(); ++i) {
    same_order &= e0[i].sequence == again[i].sequence && e0[i].frame == again[i].frame;
    all_same &= e0[i].sequence == e1[i].sequence && e0[i].frame == e1[i].frame;
  }
  EXPECT_TRUE(same_order) << "deterministic";
  EXPECT_FALSE(all_same) << "reshuffled each epoch";
  EXPECT_EQ(Stage1Epoch(lengths, false, 7, 0).size(), 38u);
}

TEST(Stage2, OrderedNonOverlappingSubsequencesCoveringTheData) {
  const std::vector<int> lengths = {95, 40, 62, 31, 200};  // varying lengths
  Stage2Options o;
  o.length = 30;
  o.batch_size = 2;
  std::set<int> offsets_seen;
  for (int epoch = 0; epoch < 6; ++epoch) {
    absl::StatusOr<Stage2Epoch> plan = PlanStage2Epoch(lengths, o, 3, epoch);
    ASSERT_TRUE(plan.ok()) << plan.status();
    // usable frames 93, 38, 60, 29, 198 -> 3 + 1 + 2 + 0 + 6 = 12 sub-sequences, 6 groups of 2.
    ASSERT_EQ(plan->groups.size(), 6u);
    EXPECT_EQ(plan->dropped_subsequences, 0);
    std::vector<std::vector<int>> covered(lengths.size());
    for (const auto& group : plan->groups) {
      ASSERT_EQ(group.size(), 2u);
      for (const SubSequence& s : group) {
        EXPECT_EQ(s.length, 30);
        EXPECT_GE(s.start, 1);
        EXPECT_LE(s.start + s.length, lengths[static_cast<size_t>(s.sequence)] - 1);  // t+1 exists for the last
        for (int f = s.start; f < s.start + s.length; ++f) covered[static_cast<size_t>(s.sequence)].push_back(f);
        if (s.sequence == 0) offsets_seen.insert((s.start - 1) % 30);
      }
    }
    for (size_t q = 0; q < lengths.size(); ++q) {
      std::set<int> unique(covered[q].begin(), covered[q].end());
      EXPECT_EQ(unique.size(), covered[q].size()) << "non-overlapping";
      const int usable = lengths[q] - 2;
      EXPECT_EQ(static_cast<int>(covered[q].size()), usable - usable % 30) << "covers all but the remainder";
    }
    // Batches step each lane forward one frame at a time, in order.
    LoaderOptions lo;
    const std::vector<BatchSpec> batches = Stage2Batches(*plan, lo, epoch);
    ASSERT_EQ(batches.size(), 6u * 30u);
    for (size_t b = 0; b < batches.size(); ++b) {
      EXPECT_EQ(batches[b].step, static_cast<int>(b % 30));
      EXPECT_EQ(batches[b].sequence_start, b % 30 == 0);
      if (b % 30 != 0) {
        for (size_t lane = 0; lane < 2; ++lane) {
          EXPECT_EQ(batches[b].items[lane].ref.sequence, batches[b - 1].items[lane].ref.sequence);
          EXPECT_EQ(batches[b].items[lane].ref.frame, batches[b - 1].items[lane].ref.frame + 1);
          // One augmentation per sub-sequence.
          EXPECT_TRUE(batches[b].items[lane].augment == batches[b - 1].items[lane].augment);
        }
      }
    }
  }
  EXPECT_GT(offsets_seen.size(), 1u) << "the remainder moves between epochs";
  o.batch_size = 13;
  EXPECT_FALSE(PlanStage2Epoch(lengths, o, 3, 0).ok()) << "too few sub-sequences for the batch";
}

TEST(Augment, ParametersFollowMonodepth2Ranges) {
  AugmentOptions o;
  int jitter = 0, flip = 0;
  for (uint64_t s = 0; s < 2000; ++s) {
    const AugmentParams p = DrawAugmentParams(o, s);
    jitter += p.jitter;
    flip += p.flip;
    if (p.jitter) {
      EXPECT_GE(p.brightness, 0.8f);
      EXPECT_LE(p.brightness, 1.2f);
      EXPECT_GE(p.hue, -0.1f);
      EXPECT_LE(p.hue, 0.1f);
    } else {
      EXPECT_EQ(p.brightness, 1.0f);
    }
  }
  EXPECT_NEAR(jitter / 2000.0, 0.5, 0.05);
  EXPECT_NEAR(flip / 2000.0, 0.5, 0.05);
  AugmentParams p;
  p.jitter = true;
  p.brightness = 1.2f;
  cv::Mat grey(4, 4, CV_8UC3, cv::Scalar(100, 100, 100));
  EXPECT_EQ(ApplyColorJitter(grey, p).at<cv::Vec3b>(0, 0), cv::Vec3b(120, 120, 120));
  p.brightness = 1;
  p.hue = 0.5f;  // half a turn: pure red -> cyan
  cv::Mat red(2, 2, CV_8UC3, cv::Scalar(200, 0, 0));
  const cv::Vec3b cyan = ApplyColorJitter(red, p).at<cv::Vec3b>(0, 0);
  EXPECT_LE(cyan[0], 1);
  EXPECT_NEAR(cyan[1], 200, 1);
  EXPECT_NEAR(cyan[2], 200, 1);
}

// Scale augmentation: drawn on its own stream (the other draws are the same with and without it), the
// factor in [1, zoom_max] with the given probability.
TEST(Augment, ZoomIsDrawnInItsRangeWithoutChangingTheOtherDraws) {
  AugmentOptions plain, zoomed;
  zoomed.zoom_probability = 0.5;
  zoomed.zoom_max = 1.8;
  int n_zoomed = 0;
  for (uint64_t s = 0; s < 2000; ++s) {
    AugmentParams a = DrawAugmentParams(plain, s), b = DrawAugmentParams(zoomed, s);
    EXPECT_EQ(a.zoom, 1.0f);
    if (b.zoom != 1) {
      ++n_zoomed;
      EXPECT_GE(b.zoom, 1.0f);
      EXPECT_LT(b.zoom, 1.8f);
    }
    b.zoom = 1;
    EXPECT_EQ(a, b) << a.ToString() << " vs " << b.ToString();
  }
  EXPECT_NEAR(n_zoomed / 2000.0, 0.5, 0.05);
}

// A zoomed frame: every ground-truth pixel p moves to zoom * (p - c) + c with its depth divided by
// zoom, the focal lengths grow by zoom, the principal point stays, points leaving the image go.
TEST(Augment, ZoomFrameMovesPixelsAwayFromThePrincipalPointAndBringsThemNearer) {
  SyntheticOptions o;
  o.seed = 3;
  o.num_frames = 1;
  o.width = 320;
  o.height = 96;
  const Frame f = SyntheticSequence::Create(o).value()->LoadFrame(0).value();
  const double z = 1.5;
  const Frame g = ZoomFrame(f, z);
  EXPECT_DOUBLE_EQ(g.camera.fx, z * f.camera.fx);
  EXPECT_DOUBLE_EQ(g.camera.fy, z * f.camera.fy);
  EXPECT_DOUBLE_EQ(g.camera.cx, f.camera.cx);
  EXPECT_DOUBLE_EQ(g.camera.cy, f.camera.cy);
  ASSERT_EQ(g.rgb.size(), f.rgb.size());
  ASSERT_EQ(g.depth.size(), f.depth.size());
  int checked = 0, agree = 0;
  for (int v = 0; v < g.depth.rows; v += 7) {
    for (int u = 0; u < g.depth.cols; u += 7) {
      // Output pixel (u, v) samples input (c + (p - c) / z); nearest, so compare where the input is
      // smooth (its 3x3 neighbourhood within 1 %).
      const int su = static_cast<int>(std::lround(f.camera.cx + (u - f.camera.cx) / z));
      const int sv = static_cast<int>(std::lround(f.camera.cy + (v - f.camera.cy) / z));
      if (su < 1 || sv < 1 || su >= f.depth.cols - 1 || sv >= f.depth.rows - 1) continue;
      double lo = 1e9, hi = 0;
      for (int dv = -1; dv <= 1; ++dv)
        for (int du = -1; du <= 1; ++du) {
          lo = std::min(lo, static_cast<double>(f.depth.at<float>(sv + dv, su + du)));
          hi = std::max(hi, static_cast<double>(f.depth.at<float>(sv + dv, su + du)));
        }
      if (lo <= 0 || hi > 1.01 * lo) continue;
      ++checked;
      agree += std::abs(g.depth.at<float>(v, u) - f.depth.at<float>(sv, su) / z) < 0.01 * lo;
    }
  }
  EXPECT_GT(checked, 100);
  EXPECT_GE(agree, checked - checked / 50) << agree << " of " << checked;
  EXPECT_LT(g.lidar.size(), f.lidar.size()) << "the border's points leave the image";
  // The moved LiDAR points lie on the moved dense depth (median ratio; nearest resampling moves
  // silhouettes by a pixel, so single points may not).
  auto point_over_depth = [](const Frame& frame) {
    const cv::Mat r = RasterizePoints(frame.lidar, frame.camera, frame.depth.cols, frame.depth.rows);
    std::vector<float> ratios;
    for (int v = 0; v < r.rows; ++v)
      for (int u = 0; u < r.cols; ++u)
        if (r.at<float>(v, u) > 0 && frame.depth.at<float>(v, u) > 0)
          ratios.push_back(r.at<float>(v, u) / frame.depth.at<float>(v, u));
    if (ratios.empty()) return 0.0f;
    std::nth_element(ratios.begin(), ratios.begin() + static_cast<long>(ratios.size() / 2), ratios.end());
    return ratios[ratios.size() / 2];
  };
  EXPECT_NEAR(point_over_depth(f), 1.0f, 0.01f);
  EXPECT_NEAR(point_over_depth(g), 1.0f, 0.01f);
  ASSERT_TRUE(g.camera_to_world && f.camera_to_world);
  EXPECT_NEAR((*g.camera_to_world)(0, 3), (*f.camera_to_world)(0, 3) / z, 1e-9);
  EXPECT_NEAR((*g.camera_to_world)(2, 3), (*f.camera_to_world)(2, 3) / z, 1e-9);
  EXPECT_EQ(ZoomFrame(f, 1).depth.data, f.depth.data) << "zoom 1 is the frame itself";
}

class LoaderTest : public ::testing::Test {
 protected:
  void SetUp() override {
    for (uint64_t seed : {1, 2}) {
      SyntheticOptions o;
      o.seed = seed;
      o.num_frames = 12;
      o.width = 320;
      o.height = 96;
      sources_.push_back(std::shared_ptr<const SequenceSource>(SyntheticSequence::Create(o).value().release()));
    }
  }
  // 320x96, one worker, no augmentation: batches that can be compared with the frames themselves.
  static LoaderOptions PlainOptions() {
    LoaderOptions lo;
    lo.width = 320;
    lo.height = 96;
    lo.workers = 1;
    lo.augment.enabled = false;
    return lo;
  }
  BatchLoader::Sources sources_;
};

TEST_F(LoaderTest, BatchesArriveInPlanOrderWithShapesAndOneAugmentationPerSample) {
  LoaderOptions lo;
  lo.width = 320;
  lo.height = 96;
  lo.sparse = SparsePattern::Parse("lines8").value();
  lo.workers = 2;
  Stage2Options so;
  so.length = 4;
  so.batch_size = 2;
  auto plan = PlanStage2Epoch({12, 12}, so, 1, 0);
  ASSERT_TRUE(plan.ok());
  std::vector<BatchSpec> specs = Stage2Batches(*plan, lo, 0);
  // Force a flipped, jittered lane to check the augmentation contract.
  for (BatchSpec& s : specs) {
    s.items[0].augment.flip = true;
    s.items[0].augment.jitter = true;
    s.items[0].augment.brightness = 1.15f;
  }
  auto loader = BatchLoader::Start(sources_, specs, lo);
  ASSERT_TRUE(loader.ok()) << loader.status();
  size_t n = 0;
  for (;; ++n) {
    auto b = (*loader)->Next();
    ASSERT_TRUE(b.ok()) << b.status();
    if (!b->has_value()) break;
    const Batch& batch = **b;
    ASSERT_LT(n, specs.size());
    EXPECT_EQ(batch.image.sizes(), (std::vector<int64_t>{2, 3, 96, 320}));
    EXPECT_EQ(batch.prev.sizes(), batch.image.sizes());
    EXPECT_EQ(batch.sparse.sizes(), (std::vector<int64_t>{2, 1, 96, 320}));
    EXPECT_EQ(batch.K.sizes(), (std::vector<int64_t>{2, 4, 4}));
    EXPECT_EQ(batch.step, specs[n].step);
    const FrameRef ref = specs[n].items[1].ref;
    EXPECT_EQ(batch.ids[1], sources_[static_cast<size_t>(ref.sequence)]->LoadFrame(ref.frame)->id);
    // Lane 1: no jitter -> the input is the loss image. Lane 0: jittered input, clean flipped target.
    if (!specs[n].items[1].augment.jitter) {
      EXPECT_TRUE(torch::equal(batch.image[1], batch.target[1]));
    }
    EXPECT_FALSE(torch::allclose(batch.image[0], batch.target[0]));
    const FrameRef r0 = specs[n].items[0].ref;
    auto raw = sources_[static_cast<size_t>(r0.sequence)]->LoadFrame(r0.frame);
    EXPECT_TRUE(torch::equal(batch.target[0], ImageToTensor(raw->rgb).flip({2})));
    EXPECT_TRUE(torch::equal(batch.depth[0], MapToTensor(raw->depth).flip({2})));
    EXPECT_NEAR(batch.K[0][0][2].item<float>(), 319 - raw->camera.cx, 1e-4);
    EXPECT_GT(batch.sparse[0].gt(0).sum().item<int64_t>(), 100);
    // Sparse input lies on ground truth (LiDAR returns grazing a silhouette may land on a sky pixel).
    EXPECT_LE(batch.sparse[0].gt(0).logical_and(batch.depth[0].eq(0)).sum().item<int64_t>(),
              batch.sparse[0].gt(0).sum().item<int64_t>() / 200);
  }
  EXPECT_EQ(n, specs.size());
}

// The known relative poses (ground_truth_pose diagnostics): warping each neighbour into the target
// with the true depth and target_to_prev / target_to_next reproduces the target on static pixels
// seen by both cameras far better than warping with the reversed motion, and a flipped sample
// (mirrored images, mirrored motion) and a zoomed one (longer lens, depths and translations divided
// by the zoom) warp as well as the plain one: the zoom keeps view synthesis exact.
TEST_F(LoaderTest, KnownPosesWarpNeighboursOntoTheTargetAlsoWhenFlippedOrZoomed) {
  const LoaderOptions lo = PlainOptions();
  BatchSpec spec;
  for (int lane = 0; lane < 3; ++lane) {
    BatchItem item;
    item.ref = {0, 5};
    item.augment.flip = lane == 1;
    item.augment.zoom = lane == 2 ? 1.4f : 1.0f;
    spec.items.push_back(item);
  }
  auto loader = BatchLoader::Start(sources_, {spec}, lo);
  ASSERT_TRUE(loader.ok()) << loader.status();
  auto b = (*loader)->Next();
  ASSERT_TRUE(b.ok() && b->has_value()) << b.status();
  const Batch& batch = **b;
  ASSERT_TRUE(batch.target_to_prev.defined());
  ASSERT_EQ(batch.target_to_next.sizes(), (std::vector<int64_t>{3, 4, 4}));
  EXPECT_NEAR(batch.K[2][0][0].item<float>(), 1.4f * batch.K[0][0][0].item<float>(), 1e-3);
  EXPECT_NEAR(batch.target_to_next[2][2][3].item<float>(), batch.target_to_next[0][2][3].item<float>() / 1.4f, 1e-5);
  const torch::Tensor inv_K = torch::inverse(batch.K);
  const torch::Tensor points = BackprojectDepth(batch.depth, inv_K);
  for (const auto& [source, motion] :
       {std::pair{batch.prev_target, batch.target_to_prev}, std::pair{batch.next_target, batch.target_to_next}}) {
    const torch::Tensor grid = ProjectToGrid(points, batch.K, motion, 96, 320);  // [B, H, W, 2]
    const torch::Tensor seen = grid.abs().le(0.98).all(3).unsqueeze(1);
    const torch::Tensor valid = batch.depth.gt(0).logical_and(batch.moving.eq(0)).logical_and(seen).to(torch::kFloat32);
    const torch::Tensor neighbour = source;  // C++17 lambdas cannot capture a structured binding (clang)
    auto error = [&](const torch::Tensor& T, int64_t lane) {
      const torch::Tensor warped = WarpWithDepth(neighbour, batch.depth, batch.K, inv_K, T);
      const torch::Tensor m = valid[lane];
      return ((warped[lane] - batch.target[lane]).abs().mean(0, true) * m).sum().item<double>() /
             m.sum().item<double>();
    };
    const double plain = error(motion, 0), flipped = error(motion, 1), zoomed = error(motion, 2);
    const double reversed = error(torch::inverse(motion), 0), zoomed_reversed = error(torch::inverse(motion), 2);
    EXPECT_GT(valid[0].sum().item<double>(), 0.3 * 96 * 320);
    EXPECT_LT(plain, 0.5 * reversed) << "plain " << plain << " reversed " << reversed;
    EXPECT_NEAR(flipped, plain, 0.1 * plain);
    EXPECT_LT(zoomed, 0.5 * zoomed_reversed) << "zoomed " << zoomed << " reversed " << zoomed_reversed;
    EXPECT_LT(zoomed, 1.5 * plain) << "zoomed " << zoomed << " plain " << plain;
  }
}

// max_frame_stride: stage-1 samples take their neighbours k frames away, k in 1..max drawn
// per sample and clamped to the sequence, and the loader delivers exactly those frames.
TEST_F(LoaderTest, FrameStrideTakesNeighboursSeveralFramesAway) {
  LoaderOptions lo = PlainOptions();
  lo.max_frame_stride = 3;
  const std::vector<BatchSpec> specs = Stage1Batches({12, 12}, 4, lo, 0);
  std::set<int> strides;
  for (const BatchSpec& spec : specs) {
    for (const BatchItem& item : spec.items) {
      strides.insert(item.stride);
      EXPECT_GE(item.ref.frame - item.stride, 0);
      EXPECT_LT(item.ref.frame + item.stride, 12);
    }
  }
  EXPECT_EQ(strides, (std::set<int>{1, 2, 3}));
  auto loader = BatchLoader::Start(sources_, {specs.front()}, lo);
  ASSERT_TRUE(loader.ok()) << loader.status();
  auto b = (*loader)->Next();
  ASSERT_TRUE(b.ok() && b->has_value()) << b.status();
  for (size_t i = 0; i < specs.front().items.size(); ++i) {
    const BatchItem& item = specs.front().items[i];
    const SequenceSource& source = *sources_[static_cast<size_t>(item.ref.sequence)];
    const int64_t lane = static_cast<int64_t>(i);
    EXPECT_TRUE(torch::equal((**b).prev[lane], ImageToTensor(source.LoadFrame(item.ref.frame - item.stride)->rgb)));
    EXPECT_TRUE(torch::equal((**b).next[lane], ImageToTensor(source.LoadFrame(item.ref.frame + item.stride)->rgb)));
  }
  lo.max_frame_stride = 1;
  for (const BatchSpec& spec : Stage1Batches({12, 12}, 4, lo, 0))
    for (const BatchItem& item : spec.items) EXPECT_EQ(item.stride, 1) << "the default is Monodepth2's t-1, t+1";
}

TEST_F(LoaderTest, LoadErrorsReachTheConsumer) {
  LoaderOptions lo;
  BatchSpec bad;
  bad.items.push_back({{0, 11}, {}, 0});  // frame 11 has no t+1
  auto loader = BatchLoader::Start(sources_, {bad}, lo);
  ASSERT_TRUE(loader.ok());
  auto b = (*loader)->Next();
  EXPECT_FALSE(b.ok());
  BatchSpec wrong;
  wrong.items.push_back({{5, 1}, {}, 0});
  EXPECT_FALSE(BatchLoader::Start(sources_, {wrong}, lo).ok());
  lo.width = 100;
  EXPECT_FALSE(BatchLoader::Start(sources_, {}, lo).ok());
}

}  // namespace
}  // namespace depth
