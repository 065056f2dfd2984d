// depth_data: the data tool.
//   depth_data render  --out=DIR [--count=4 --frames=60 --width=640 --height=192 --seed=1 --lidar]
//       writes synthetic sequences in the KITTI raw layout (plus dense depth and moving masks)
//   depth_data inspect --drive=DIR | --kitti_root=DIR | --synthetic_seed=N [--frames --width --height]
//       per-frame statistics: LiDAR points, ground-truth pixels, depth range, sparse-pattern sizes
//   depth_data export  --drive=DIR --out=DIR [--every=1]
//       ground truth as KITTI uint16 PNGs and colourised previews (RGB above depth, with a colour bar)
//   depth_data calibrate --chessboard=9x6 [--ignore_bottom_rows=N] [--out=camera.textproto] DIR
//       intrinsics and lens distortion from chessboard images, written as the depth.v1.LensCamera
//       text proto that video sources (camera_file) read
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/data/depth_io.h"
#include "core/data/kitti_raw.h"
#include "core/data/lens_camera.h"
#include "core/data/sparse_pattern.h"
#include "core/data/synthetic.h"

ABSL_FLAG(std::string, out, "", "Output directory (render, export)");
ABSL_FLAG(int, count, 4, "render: number of sequences (seeds seed .. seed+count-1)");
ABSL_FLAG(int, frames, 60, "render / synthetic inspect: frames per sequence");
ABSL_FLAG(int, width, 640, "render / synthetic inspect: image width");
ABSL_FLAG(int, height, 192, "render / synthetic inspect: image height");
ABSL_FLAG(uint64_t, seed, 1, "render: first seed");
ABSL_FLAG(bool, lidar, true, "render: simulate and write the 64-beam LiDAR");
ABSL_FLAG(std::string, drive, "", "inspect / export: a KITTI raw (or rendered) drive directory");
ABSL_FLAG(std::string, kitti_root, "", "inspect: every drive under this KITTI raw root");
ABSL_FLAG(int64_t, synthetic_seed, -1, "inspect: an in-memory synthetic sequence with this seed");
ABSL_FLAG(int, every, 1, "export: write every N-th frame");
ABSL_FLAG(std::string, chessboard, "9x6", "calibrate: inner corners per row x per column");
ABSL_FLAG(int, ignore_bottom_rows, 0,
          "calibrate: rows at the bottom of the calibration images that show the vehicle (a hood)");

namespace fs = std::filesystem;
using depth::Frame;

namespace {

int Fail(const absl::Status& s) {
  std::fprintf(stderr, "depth_data: %s\n", std::string(s.message()).c_str());
  return 1;
}

double Seconds(std::chrono::steady_clock::time_point since) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - since).count();
}

int Render() {
  const std::string out = absl::GetFlag(FLAGS_out);
  if (out.empty()) return Fail(absl::InvalidArgumentError("render needs --out=DIR"));
  const int count = absl::GetFlag(FLAGS_count);
  double render_s = 0;
  int frames_done = 0;
  for (int i = 0; i < count; ++i) {
    depth::SyntheticOptions o;
    o.width = absl::GetFlag(FLAGS_width);
    o.height = absl::GetFlag(FLAGS_height);
    o.num_frames = absl::GetFlag(FLAGS_frames);
    o.seed = absl::GetFlag(FLAGS_seed) + static_cast<uint64_t>(i);
    o.lidar = absl::GetFlag(FLAGS_lidar);
    auto seq = depth::SyntheticSequence::Create(o);
    if (!seq.ok()) return Fail(seq.status());
    const depth::SyntheticSceneSummary& s = (*seq)->summary();
    std::printf(
        "[%d/%d] %s: %d frames %dx%d, speed %.1f m/s, drift %.2f m over %.0f m, %d static objects, %d moving cars\n",
        i + 1, count, (*seq)->name().c_str(), o.num_frames, o.width, o.height, s.speed_mps, s.drift_amplitude_m,
        s.drift_wavelength_m, s.static_objects, s.moving_cars);
    const auto start = std::chrono::steady_clock::now();
    auto path = depth::WriteSyntheticDrive(**seq, out, [&](int done, int total) {
      if (done % 10 == 0 || done == total) {
        std::printf("\r  %d/%d frames (%.1f frames/s, including PNG encoding)", done, total, done / Seconds(start));
        std::fflush(stdout);
      }
    });
    if (!path.ok()) return Fail(path.status());
    render_s += Seconds(start);
    frames_done += o.num_frames;
    std::printf("\n  -> %s\n", path->c_str());
  }
  std::printf("wrote %d frames in %.1f s (%.1f frames/s)\n", frames_done, render_s,
              frames_done / std::max(render_s, 1e-9));
  return 0;
}

struct FrameStats {
  int lidar_points = 0, gt_pixels = 0, rings = 0, lines8 = 0, lines64 = 0, rand500 = 0;
  float min_depth = 0, median_depth = 0, max_depth = 0;
};

FrameStats Stats(const Frame& f) {
  FrameStats s;
  s.lidar_points = static_cast<int>(f.lidar.size());
  std::vector<float> values;
  if (!f.depth.empty()) {
    for (int y = 0; y < f.depth.rows; ++y)
      for (int x = 0; x < f.depth.cols; ++x)
        if (float d = f.depth.at<float>(y, x); d > 0) values.push_back(d);
  }
  s.gt_pixels = static_cast<int>(values.size());
  if (!values.empty()) {
    std::nth_element(values.begin(), values.begin() + static_cast<long>(values.size() / 2), values.end());
    s.median_depth = values[values.size() / 2];
    s.min_depth = *std::min_element(values.begin(), values.end());
    s.max_depth = *std::max_element(values.begin(), values.end());
  }
  if (!f.lidar.empty()) {
    s.rings = depth::CountRings(f.lidar);
    for (const char* name : {"lines8", "lines64"}) {
      auto sparse = depth::MakeSparseDepth(f, *depth::SparsePattern::Parse(name), 0);
      (std::string(name) == "lines8" ? s.lines8 : s.lines64) = sparse.ok() ? cv::countNonZero(*sparse) : -1;
    }
  }
  if (!f.depth.empty()) {
    auto sparse = depth::MakeSparseDepth(f, *depth::SparsePattern::Parse("rand500"), 0);
    s.rand500 = sparse.ok() ? cv::countNonZero(*sparse) : -1;
  }
  return s;
}

int InspectSource(const depth::SequenceSource& source) {
  std::printf("%s: %d frames\n", source.name().c_str(), source.num_frames());
  std::printf("  %-28s %7s %7s %5s %8s %8s %8s %7s %7s %7s\n", "frame", "lidar", "gt_px", "rings", "min_m", "med_m",
              "max_m", "lines8", "lines64", "rand500");
  double gt_sum = 0;
  int gt_min = 1 << 30, gt_max = 0, failures = 0;
  for (int i = 0; i < source.num_frames(); ++i) {
    absl::StatusOr<Frame> f = source.LoadFrame(i);
    if (!f.ok()) {
      std::printf("  frame %d: ERROR %s\n", i, std::string(f.status().message()).c_str());
      ++failures;
      continue;
    }
    const FrameStats s = Stats(*f);
    std::printf("  %-28s %7d %7d %5d %8.2f %8.2f %8.2f %7d %7d %7d\n", f->id.c_str(), s.lidar_points, s.gt_pixels,
                s.rings, s.min_depth, s.median_depth, s.max_depth, s.lines8, s.lines64, s.rand500);
    gt_sum += s.gt_pixels;
    gt_min = std::min(gt_min, s.gt_pixels);
    gt_max = std::max(gt_max, s.gt_pixels);
  }
  const int ok = source.num_frames() - failures;
  if (ok > 0) {
    std::printf("  summary: %d frames loaded, %d failed; ground-truth pixels per frame %d .. %d (mean %.0f)\n", ok,
                failures, gt_min, gt_max, gt_sum / ok);
  }
  return failures == 0 ? 0 : 1;
}

int Inspect() {
  std::vector<std::string> drives;
  if (const std::string d = absl::GetFlag(FLAGS_drive); !d.empty()) drives.push_back(d);
  if (const std::string r = absl::GetFlag(FLAGS_kitti_root); !r.empty()) {
    auto found = depth::FindKittiDrives(r);
    if (!found.ok()) return Fail(found.status());
    drives.insert(drives.end(), found->begin(), found->end());
  }
  int rc = 0;
  for (const std::string& d : drives) {
    auto drive = depth::KittiDrive::Open(d);
    if (!drive.ok()) return Fail(drive.status());
    rc |= InspectSource(**drive);
  }
  if (const int64_t seed = absl::GetFlag(FLAGS_synthetic_seed); seed >= 0) {
    depth::SyntheticOptions o;
    o.width = absl::GetFlag(FLAGS_width);
    o.height = absl::GetFlag(FLAGS_height);
    o.num_frames = absl::GetFlag(FLAGS_frames);
    o.seed = static_cast<uint64_t>(seed);
    auto seq = depth::SyntheticSequence::Create(o);
    if (!seq.ok()) return Fail(seq.status());
    rc |= InspectSource(**seq);
  }
  if (drives.empty() && absl::GetFlag(FLAGS_synthetic_seed) < 0) {
    return Fail(absl::InvalidArgumentError("inspect needs --drive, --kitti_root or --synthetic_seed"));
  }
  return rc;
}

int Export() {
  const std::string drive_dir = absl::GetFlag(FLAGS_drive), out = absl::GetFlag(FLAGS_out);
  if (drive_dir.empty() || out.empty()) return Fail(absl::InvalidArgumentError("export needs --drive and --out"));
  auto drive = depth::KittiDrive::Open(drive_dir);
  if (!drive.ok()) return Fail(drive.status());
  std::error_code ec;
  fs::create_directories(fs::path(out) / "groundtruth", ec);
  fs::create_directories(fs::path(out) / "preview", ec);
  if (ec) return Fail(absl::InternalError("cannot create " + out + ": " + ec.message()));
  const int every = std::max(1, absl::GetFlag(FLAGS_every));
  int written = 0;
  for (int i = 0; i < (*drive)->num_frames(); i += every) {
    absl::StatusOr<Frame> f = (*drive)->LoadFrame(i);
    if (!f.ok()) return Fail(f.status());
    if (f->depth.empty()) return Fail(absl::FailedPreconditionError(f->id + " has no ground truth"));
    const std::string stem = absl::StrFormat("%010d", i);
    if (auto s = depth::WriteKittiDepthPng((fs::path(out) / "groundtruth" / (stem + ".png")).string(), f->depth);
        !s.ok()) {
      return Fail(s);
    }
    // Sparse LiDAR ground truth is hard to see: dilate it for the preview only.
    cv::Mat shown = f->depth;
    if (!f->dense_depth) {
      // Max-dilation of negated depth with missing pixels at -inf: each pixel takes its nearest neighbour.
      cv::Mat negated(f->depth.size(), CV_32FC1, cv::Scalar(-1e9));
      cv::Mat(-f->depth).copyTo(negated, f->depth > 0);
      cv::dilate(negated, shown, cv::getStructuringElement(cv::MORPH_RECT, {5, 5}));
      shown = -shown;
      shown.setTo(0, shown > 1e8);
    }
    cv::Mat colour = depth::ColorizeDepth(shown), bgr,
            top(colour.rows, colour.cols, CV_8UC3, cv::Scalar(255, 255, 255));
    cv::cvtColor(f->rgb, bgr, cv::COLOR_RGB2BGR);
    bgr.copyTo(top(cv::Rect(0, 0, bgr.cols, bgr.rows)));
    cv::Mat preview;
    cv::vconcat(top, colour, preview);
    cv::imwrite((fs::path(out) / "preview" / (stem + ".png")).string(), preview);
    ++written;
    std::printf("\r  exported %d frames", written);
    std::fflush(stdout);
  }
  std::printf("\nwrote %d ground-truth PNGs to %s/groundtruth and previews to %s/preview\n", written, out.c_str(),
              out.c_str());
  return 0;
}

int Calibrate(const std::string& dir) {
  int cols = 0, rows = 0;
  if (std::sscanf(absl::GetFlag(FLAGS_chessboard).c_str(), "%dx%d", &cols, &rows) != 2) {
    return Fail(absl::InvalidArgumentError(
        absl::StrCat("--chessboard=", absl::GetFlag(FLAGS_chessboard), " is not COLSxROWS (inner corners, e.g. 9x6)")));
  }
  const auto start = std::chrono::steady_clock::now();
  absl::StatusOr<depth::v1::LensCamera> camera =
      depth::CalibrateFromChessboards(dir, cols, rows, [](const std::string& file, bool found) {
        std::printf("  %-60s %s\n", file.c_str(), found ? "board found" : "no board (skipped)");
        std::fflush(stdout);
      });
  if (!camera.ok()) return Fail(camera.status());
  const int hood = absl::GetFlag(FLAGS_ignore_bottom_rows);
  if (hood < 0 || hood >= camera->height() / 2) {
    return Fail(absl::InvalidArgumentError(
        absl::StrCat("--ignore_bottom_rows=", hood, " not in [0, ", camera->height() / 2, ")")));
  }
  camera->set_ignore_bottom_norm(static_cast<double>(hood) / camera->height());
  const double w = camera->width(), h = camera->height();
  std::printf("\n%d boards, RMS reprojection error %.3f px (%.1f s)\n", camera->boards_used(),
              camera->rms_reprojection_px(), Seconds(start));
  std::printf("fx %.1f  fy %.1f  cx %.1f  cy %.1f  (pixels of %dx%d)\n", camera->fx_norm() * w, camera->fy_norm() * h,
              camera->cx_norm() * w, camera->cy_norm() * h, camera->width(), camera->height());
  std::printf("distortion k1 %.4f  k2 %.4f  p1 %.5f  p2 %.5f  k3 %.4f\n", camera->distortion(0), camera->distortion(1),
              camera->distortion(2), camera->distortion(3), camera->distortion(4));
  const std::string out = absl::GetFlag(FLAGS_out).empty() ? "camera.textproto" : absl::GetFlag(FLAGS_out);
  if (absl::Status s = depth::WriteLensCameraFile(out, *camera); !s.ok()) return Fail(s);
  std::printf("wrote %s\n", out.c_str());
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage(
      "depth_data render|inspect|export|calibrate [flags]; see the header of tools/data_main.cc");
  std::vector<char*> args = absl::ParseCommandLine(argc, argv);
  const std::string command = args.size() >= 2 ? args[1] : "";
  if (command == "calibrate") {
    if (args.size() != 3) {
      std::fprintf(stderr, "usage: depth_data calibrate --chessboard=9x6 [--out=FILE] DIR\n");
      return 2;
    }
    return Calibrate(args[2]);
  }
  if (args.size() != 2) {
    std::fprintf(stderr, "usage: depth_data render|inspect|export|calibrate [flags] (--help for flags)\n");
    return 2;
  }
  if (command == "render") return Render();
  if (command == "inspect") return Inspect();
  if (command == "export") return Export();
  std::fprintf(stderr, "depth_data: unknown command '%s' (render, inspect, export, calibrate)\n", command.c_str());
  return 2;
}
