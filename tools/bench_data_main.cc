// depth_bench_data: throughput of the data path, the numbers docs/PERFORMANCE.md records.
//   synthetic generator: frames/s rendering at --width x --height on one core, with and without LiDAR
//   KITTI reader: frames/s reading the shared drive (PNG decode, scan, ground truth)
//   batch loader: training samples/s for stage 1 (frame + neighbours, augmentation) with 1..N workers
#include <chrono>
#include <cstdio>
#include <memory>
#include <string>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "core/data/kitti_raw.h"
#include "core/data/synthetic.h"
#include "core/model/torch_threads.h"
#include "core/train/batch_loader.h"
#include "core/util/threads.h"

ABSL_FLAG(int, width, 640, "synthetic render width");
ABSL_FLAG(int, height, 192, "synthetic render height");
ABSL_FLAG(int, frames, 60, "frames per measurement");
ABSL_FLAG(std::string, kitti_drive, "../shared/data/kitti_raw/2011_09_26/2011_09_26_drive_sfnd_sync",
          "KITTI drive for the reader benchmark (skipped when missing)");
ABSL_FLAG(int, loader_width, 320, "batch loader network width");
ABSL_FLAG(int, loader_height, 96, "batch loader network height");
ABSL_FLAG(int, batch, 4, "batch loader batch size");
ABSL_FLAG(int, max_workers, 2, "batch loader: measure 1 .. this many workers");

namespace {
using Clock = std::chrono::steady_clock;
double Since(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }
}  // namespace

int main(int argc, char** argv) {
  absl::ParseCommandLine(argc, argv);
  depth::ConfigureTorchThreads(1);
  const int frames = absl::GetFlag(FLAGS_frames);
  for (bool lidar : {false, true}) {
    depth::SyntheticOptions o;
    o.width = absl::GetFlag(FLAGS_width);
    o.height = absl::GetFlag(FLAGS_height);
    o.num_frames = frames;
    o.lidar = lidar;
    double total = 0;
    for (uint64_t seed : {1, 2, 3}) {
      o.seed = seed;
      auto seq = depth::SyntheticSequence::Create(o).value();
      const auto start = Clock::now();
      for (int i = 0; i < frames; ++i) {
        if (!seq->LoadFrame(i).ok()) return 1;
      }
      total += Since(start);
    }
    std::printf("synthetic %dx%d %s LiDAR: %.1f frames/s on one core (%d frames, 3 seeds)\n", o.width, o.height,
                lidar ? "with   " : "without", 3 * frames / total, 3 * frames);
  }
  if (auto drive = depth::KittiDrive::Open(absl::GetFlag(FLAGS_kitti_drive)); drive.ok()) {
    const auto start = Clock::now();
    int n = 0;
    for (int i = 0; i < (*drive)->num_frames(); ++i, ++n) {
      if (!(*drive)->LoadFrame(i).ok()) return 1;
    }
    std::printf("KITTI reader 1242x375 (image + scan + ground truth + rings): %.1f frames/s on one core\n",
                n / Since(start));
  } else {
    std::printf("KITTI reader: skipped (%s)\n", std::string(drive.status().message()).c_str());
  }
  for (int workers = 1; workers <= absl::GetFlag(FLAGS_max_workers); ++workers) {
    depth::LoaderOptions lo;
    lo.width = absl::GetFlag(FLAGS_loader_width);
    lo.height = absl::GetFlag(FLAGS_loader_height);
    lo.workers = workers;
    depth::BatchLoader::Sources sources;
    std::vector<int> lengths;
    for (uint64_t seed : {11, 12, 13, 14}) {
      depth::SyntheticOptions o;
      o.width = lo.width;
      o.height = lo.height;
      o.num_frames = 32;
      o.seed = seed;
      sources.push_back(
          std::shared_ptr<const depth::SequenceSource>(depth::SyntheticSequence::Create(o).value().release()));
      lengths.push_back(32);
    }
    std::vector<depth::BatchSpec> plan = depth::Stage1Batches(lengths, absl::GetFlag(FLAGS_batch), lo, 0);
    auto loader = depth::BatchLoader::Start(sources, plan, lo).value();
    const auto start = Clock::now();
    int batches = 0;
    for (;; ++batches) {
      auto b = loader->Next();
      if (!b.ok()) return 1;
      if (!b->has_value()) break;
    }
    const double s = Since(start);
    std::printf(
        "batch loader stage 1, synthetic %dx%d, batch %d with neighbours, %d worker(s): %.1f samples/s (%d batches)\n",
        lo.width, lo.height, absl::GetFlag(FLAGS_batch), workers, batches * absl::GetFlag(FLAGS_batch) / s, batches);
  }
  return 0;
}
