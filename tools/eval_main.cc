// depth_eval: scores checkpoints over whole sequences in order (recurrent state carried from the first
// frame) on KITTI raw drives (LiDAR ground truth, Garg crop) and synthetic sequences (dense truth).
//   depth_eval --checkpoints=a.ckpt,b.ckpt --labels=image,recurrent
//              --kitti_drive=../shared/data/kitti_raw/2011_09_26/2011_09_26_drive_sfnd_sync --out_dir=out/eval
// Prints the seven KITTI metrics and ARTE per model (plus baselines), writes per-frame CSVs, an
// accumulated-average-RMSE plot over frames (accumulated_rmse.png) and colourised previews.
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_split.h"
#include "core/data/depth_io.h"
#include "core/data/kitti_raw.h"
#include "core/data/synthetic.h"
#include "core/eval/cropped_camera_source.h"
#include "core/eval/evaluator.h"
#include "core/eval/plot.h"
#include "core/model/checkpoint.h"
#include "core/model/inference_precision.h"
#include "core/model/model_config.h"
#include "core/model/torch_threads.h"
#include "core/util/threads.h"

ABSL_FLAG(std::string, checkpoints, "", "Comma-separated checkpoints to evaluate");
ABSL_FLAG(std::string, labels, "", "Comma-separated labels (default: file names)");
ABSL_FLAG(std::string, kitti_drive, "", "A KITTI raw drive (LiDAR ground truth)");
ABSL_FLAG(std::string, synthetic_seeds, "", "Comma-separated seeds of synthetic test sequences");
ABSL_FLAG(int, synthetic_frames, 60, "Frames per synthetic test sequence");
ABSL_FLAG(std::string, frames, "", "Frame range a:b (b exclusive) of every sequence; default all");
ABSL_FLAG(std::string, sparse, "", "Sparse pattern for completion models (default: the one they trained with: lines8)");
ABSL_FLAG(std::string, median_scaling, "auto", "auto (self-supervised only) | on | off | both");
ABSL_FLAG(std::string, garg_crop, "auto", "auto (KITTI only) | on | off");
ABSL_FLAG(bool, baselines, true,
          "Also score the median-depth baseline (and nearest and classical fills for completion)");
ABSL_FLAG(std::string, out_dir, "", "Write per-frame CSVs, accumulated_rmse.png and previews here");
ABSL_FLAG(int, preview_every, 10, "Write a preview every N frames (0 = none)");
ABSL_FLAG(std::string, export_depth, "", "Write predicted depth as KITTI uint16 PNGs under DIR/<label>/");
ABSL_FLAG(std::string, device, "cpu", "cpu | cuda | cuda:N");
ABSL_FLAG(int, threads, 0, "LibTorch intra-op threads (0 = all cores)");
ABSL_FLAG(std::string, precision, "fp32", "Inference precision, as the server runs it: fp32 | bf16 | int8");
ABSL_FLAG(uint64_t, seed, 0, "Seed for rand-N sparse inputs");
ABSL_FLAG(double, synthetic_focal_scale, 1.0, "Render the synthetic test sequences with this focal length factor");
ABSL_FLAG(
    std::string, online_scale, "",
    "Self-supervised models: also evaluate with the scale estimated online instead of by ground truth, one "
    "row per source: camera_height, sparse (on --scale_sparse points), odometry (the frames' speeds, KITTI OXTS or "
    "synthetic exact, against the motion found by aligning consecutive frames through the prediction), "
    "odometry_pose (the same with the checkpoint's pose network's translation); comma-separated");
ABSL_FLAG(std::string, scale_sparse, "rand100", "Sparse pattern the online 'sparse' scale source measures on");
ABSL_FLAG(double, camera_height_m, 1.65, "Camera height above the road for the online 'camera_height' source");
ABSL_FLAG(double, camera_pitch_deg, 0,
          "The camera's optical axis below the horizon (degrees) for the 'camera_height' source's level road");
ABSL_FLAG(std::string, ground_model, "level",
          "The 'camera_height' source's road: level (normal = the camera's down axis, as sessions use) | fitted "
          "(RANSAC over the normal too)");
ABSL_FLAG(std::string, view, "squash",
          "How a frame reaches the network: squash (resized to its input, as a session without a camera) | "
          "canonical (through the model's own camera: resampled to the focal length it trained with, cropped or "
          "padded to its field of view, as a session with a camera; ground truth it does not see is not scored)");
ABSL_FLAG(std::string, camera_crop, "",
          "WxH: score the drive as another camera would have filmed it: each frame cropped to WxH's aspect about "
          "its principal point and resized to WxH (another focal length and field of view; ground truth and LiDAR "
          "points move with their pixels, the Garg crop is applied in the original frame first)");
ABSL_FLAG(bool, rescale_to_camera, false,
          "Scale each prediction for the test frame's camera as the server does for a session camera");

ABSL_FLAG(std::string, adapt, "off",
          "Online adaptation as an adapting session runs it: off | on | both (each model frozen and adapted)");
ABSL_FLAG(int, adapt_every_n_frames, 5, "Adaptation: a step after every n-th frame");
ABSL_FLAG(int, adapt_window_frames, 3, "Adaptation: a step learns from the last this-many frames");
ABSL_FLAG(int, adapt_levels, 2, "Adaptation: the decoder's finest levels that adapt (5: all)");
ABSL_FLAG(int, adapt_lag_frames, 5, "Adaptation: a step's weights answer from its newest frame + this");
ABSL_FLAG(double, adapt_learning_rate, 3e-5, "Adaptation: Adam's learning rate");
ABSL_FLAG(double, adapt_anchor_weight, 1.0, "Adaptation: pull towards the shared weights");
ABSL_FLAG(double, adapt_sparse_weight, 0.1, "Adaptation: berHu on held-out sparse points beside view synthesis");
ABSL_FLAG(std::string, adapt_pose_checkpoint, "",
          "Adaptation: take the pose network from this checkpoint (default: the model's own)");
ABSL_FLAG(std::string, adapt_warmup_drive, "",
          "Adaptation: first stream this KITTI drive (unscored), then score the test drive with what was learned");

namespace fs = std::filesystem;

namespace {

int Fail(const absl::Status& s) {
  std::fprintf(stderr, "depth_eval: %s\n", std::string(s.message()).c_str());
  return 1;
}

struct Model {
  std::string label, path;
  std::unique_ptr<depth::Predictor> predictor;
  depth::DepthPredictor* adapting = nullptr;              // the predictor, when it adapts online (--adapt)
  depth::PoseNet pose{nullptr};                           // when the checkpoint holds one (--online_scale=odometry)
  std::optional<depth::CameraIntrinsics> trained_camera;  // at the input size, when the checkpoint names it
  depth::v1::Setting setting = depth::v1::SELF_SUPERVISED;
  bool baseline = false;
};

struct Test {
  std::shared_ptr<const depth::SequenceSource> source;
  bool kitti = false;
  bool garg_cropped = false;  // the source applied the Garg crop already
};

void PrintHeader() {
  std::printf("%-36s %-9s %7s %7s %7s %7s %6s %6s %6s %7s %9s %6s\n", "model", "pixels", "abs_rel", "sq_rel", "rmse",
              "rmse_lg", "a1", "a2", "a3", "ARTE", "ARTE_lit", "frames");
}

void PrintRow(const std::string& label, const std::string& which, const depth::DepthMetrics& m,
              const depth::ArtePair* arte, size_t frames) {
  std::printf("%-36s %-9s %7.4f %7.4f %7.3f %7.4f %6.3f %6.3f %6.3f %7s %9s %6zu\n", label.c_str(), which.c_str(),
              m.abs_rel, m.sq_rel, m.rmse, m.rmse_log, m.a1, m.a2, m.a3,
              arte ? absl::StrFormat("%.4f", arte->arte).c_str() : "-",
              arte ? absl::StrFormat("%.3f", arte->literal).c_str() : "-", frames);
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage(
      "depth_eval --checkpoints=A[,B..] (--kitti_drive=DIR | --synthetic_seeds=S,..) [--out_dir=DIR]");
  absl::ParseCommandLine(argc, argv);
  depth::ConfigureTorchThreads(absl::GetFlag(FLAGS_threads));
  absl::StatusOr<depth::InferencePrecision> precision = depth::ParseInferencePrecision(absl::GetFlag(FLAGS_precision));
  if (!precision.ok()) return Fail(precision.status());
  if (absl::Status usable = depth::CheckPrecisionSupported(*precision); !usable.ok()) return Fail(usable);
  torch::Device device(torch::kCPU);
  try {
    device = torch::Device(absl::GetFlag(FLAGS_device));
  } catch (const std::exception& e) {
    return Fail(absl::InvalidArgumentError(e.what()));
  }

  const std::string view = absl::GetFlag(FLAGS_view);
  if (view != "squash" && view != "canonical") {
    return Fail(absl::InvalidArgumentError(absl::StrCat("--view=", view, ": squash | canonical")));
  }
  int crop_width = 0, crop_height = 0;
  if (const std::string c = absl::GetFlag(FLAGS_camera_crop); !c.empty()) {
    std::vector<std::string> wh = absl::StrSplit(c, 'x');
    if (wh.size() != 2 || !absl::SimpleAtoi(wh[0], &crop_width) || !absl::SimpleAtoi(wh[1], &crop_height)) {
      return Fail(absl::InvalidArgumentError(absl::StrCat("--camera_crop=", c, " must be WxH, e.g. 1280x720")));
    }
  }

  // Test sequences.
  std::vector<Test> tests;
  if (const std::string d = absl::GetFlag(FLAGS_kitti_drive); !d.empty()) {
    auto drive = depth::KittiDrive::Open(d);
    if (!drive.ok()) return Fail(drive.status());
    std::shared_ptr<const depth::SequenceSource> source = std::move(drive).value();
    if (crop_width > 0) {
      const std::string gc = absl::GetFlag(FLAGS_garg_crop);
      auto cropped = depth::CroppedCameraSource::Create(source, crop_width, crop_height, gc == "on" || gc == "auto");
      if (!cropped.ok()) return Fail(cropped.status());
      source = std::move(cropped).value();
    }
    // A cropped drive's Garg crop was applied in its original frames.
    tests.push_back({std::move(source), true, crop_width > 0});
  }
  std::vector<std::string> seed_list;
  if (!absl::GetFlag(FLAGS_synthetic_seeds).empty())
    seed_list = absl::StrSplit(absl::GetFlag(FLAGS_synthetic_seeds), ',');
  std::vector<std::pair<int, int>> pending_synthetic;  // created once the model resolution is known
  if (tests.empty() && seed_list.empty())
    return Fail(absl::InvalidArgumentError("give --kitti_drive and/or --synthetic_seeds"));

  // Models.
  std::vector<std::string> paths = absl::StrSplit(absl::GetFlag(FLAGS_checkpoints), ',', absl::SkipEmpty());
  std::vector<std::string> labels = absl::StrSplit(absl::GetFlag(FLAGS_labels), ',', absl::SkipEmpty());
  if (paths.empty()) return Fail(absl::InvalidArgumentError("--checkpoints is required"));
  std::vector<Model> models;
  int width = 0, height = 0;
  bool any_completion = false;
  std::string trained_pattern = "lines8";
  const std::string adapt = absl::GetFlag(FLAGS_adapt);
  if (adapt != "off" && adapt != "on" && adapt != "both") {
    return Fail(absl::InvalidArgumentError(absl::StrCat("--adapt=", adapt, ": off | on | both")));
  }
  depth::AdaptationOptions adaptation;
  adaptation.every_n_frames = absl::GetFlag(FLAGS_adapt_every_n_frames);
  adaptation.lag_frames = absl::GetFlag(FLAGS_adapt_lag_frames);
  adaptation.window_frames = absl::GetFlag(FLAGS_adapt_window_frames);
  adaptation.adapted_levels = absl::GetFlag(FLAGS_adapt_levels);
  adaptation.learning_rate = absl::GetFlag(FLAGS_adapt_learning_rate);
  adaptation.anchor_weight = absl::GetFlag(FLAGS_adapt_anchor_weight);
  adaptation.sparse_weight = absl::GetFlag(FLAGS_adapt_sparse_weight);
  if (adapt != "off") {
    if (absl::Status valid = depth::ValidateAdaptationOptions(adaptation); !valid.ok()) return Fail(valid);
  }
  std::shared_ptr<const depth::SequenceSource> warmup;
  if (const std::string d = absl::GetFlag(FLAGS_adapt_warmup_drive); !d.empty()) {
    auto drive = depth::KittiDrive::Open(d);
    if (!drive.ok()) return Fail(drive.status());
    warmup = std::move(drive).value();
  }
  // Each checkpoint frozen (unless --adapt=on), then adapted (unless --adapt=off).
  std::vector<std::pair<size_t, bool>> runs;
  for (size_t i = 0; i < paths.size(); ++i) {
    if (adapt != "on") runs.push_back({i, false});
    if (adapt != "off") runs.push_back({i, true});
  }
  for (const auto& [i, adapted] : runs) {
    auto ck = depth::LoadCheckpoint(paths[i], device);
    if (!ck.ok()) return Fail(ck.status());
    Model m;
    m.path = paths[i];
    m.label = i < labels.size() ? labels[i] : fs::path(paths[i]).stem().string();
    if (adapted) m.label += " adapted";
    m.setting = ck->header.model().setting();
    width = ck->header.model().input_width();
    height = ck->header.model().input_height();
    any_completion |= m.setting == depth::v1::COMPLETION;
    m.pose = ck->pose;
    m.trained_camera = depth::TrainedCamera(ck->header.training(), width, height);
    if (!m.trained_camera && view == "canonical") {
      return Fail(absl::FailedPreconditionError(
          absl::StrCat("--view=canonical: ", paths[i], " does not name the camera it trained with")));
    }
    auto predictor = std::make_unique<depth::DepthPredictor>(ck->net, device);
    if (adapted) {
      // A pose network of its own: SetPrecision prepares it for this precision.
      const std::string pose_path =
          absl::GetFlag(FLAGS_adapt_pose_checkpoint).empty() ? paths[i] : absl::GetFlag(FLAGS_adapt_pose_checkpoint);
      auto with_pose = depth::LoadCheckpoint(pose_path, device);
      if (!with_pose.ok()) return Fail(with_pose.status());
      depth::PoseNet pose = with_pose->pose;
      if (absl::Status on = predictor->EnableAdaptation(pose, adaptation, warmup != nullptr); !on.ok()) return Fail(on);
      m.adapting = predictor.get();
    }
    predictor->SetPrecision(*precision);
    if (absl::GetFlag(FLAGS_rescale_to_camera)) predictor->RescaleToFrameCamera(ck->header.training());
    m.predictor = std::move(predictor);
    std::printf("%s: %s (%s, %s, %dx%d, step %lld, data: %s; licence: %s)\n", m.label.c_str(), paths[i].c_str(),
                depth::SettingName(m.setting).c_str(), depth::VariantName(ck->header.model().variant()).c_str(), width,
                height, static_cast<long long>(ck->header.training().step()), ck->header.training().dataset().c_str(),
                ck->header.training().data_licence().c_str());
    models.push_back(std::move(m));
  }
  if (absl::GetFlag(FLAGS_baselines)) {
    Model b;
    b.label = "baseline: median depth";
    b.setting = depth::v1::SUPERVISED;
    b.baseline = true;
    b.predictor = std::make_unique<depth::MedianDepthBaseline>(width, height);
    models.push_back(std::move(b));
    if (any_completion) {
      using Method = depth::FillBaseline::Method;
      for (const auto& [label, method] : {std::pair{"baseline: nearest fill", Method::kNearest},
                                          std::pair{"baseline: classical fill (Ku et al.)", Method::kClassical}}) {
        Model fill;
        fill.label = label;
        fill.setting = depth::v1::COMPLETION;
        fill.baseline = true;
        fill.predictor = std::make_unique<depth::FillBaseline>(method, width, height);
        models.push_back(std::move(fill));
      }
    }
  }
  for (const std::string& s : seed_list) {
    uint64_t seed = 0;
    if (!absl::SimpleAtoi(s, &seed)) return Fail(absl::InvalidArgumentError("bad seed '" + s + "'"));
    depth::SyntheticOptions o;
    o.seed = seed;
    o.num_frames = absl::GetFlag(FLAGS_synthetic_frames);
    o.width = width;
    o.height = height;
    o.lidar = any_completion;
    o.focal_scale = absl::GetFlag(FLAGS_synthetic_focal_scale);
    auto seq = depth::SyntheticSequence::Create(o);
    if (!seq.ok()) return Fail(seq.status());
    tests.push_back({std::shared_ptr<const depth::SequenceSource>(std::move(seq).value()), false});
  }

  depth::EvalOptions base;
  if (const std::string r = absl::GetFlag(FLAGS_frames); !r.empty()) {
    std::vector<std::string> ab = absl::StrSplit(r, ':');
    if (ab.size() != 2 || !absl::SimpleAtoi(ab[0], &base.first_frame) || !absl::SimpleAtoi(ab[1], &base.last_frame)) {
      return Fail(absl::InvalidArgumentError("--frames must be a:b"));
    }
  }
  base.seed = absl::GetFlag(FLAGS_seed);
  const std::string pattern_text = absl::GetFlag(FLAGS_sparse).empty() ? trained_pattern : absl::GetFlag(FLAGS_sparse);
  auto pattern = depth::SparsePattern::Parse(pattern_text);
  if (!pattern.ok()) return Fail(pattern.status());

  struct OnlineSource {
    depth::ScaleSource source;
    bool pose_network = false;  // odometry: the pose network's translation instead of the alignment's motion
  };
  std::vector<OnlineSource> online_sources;
  for (absl::string_view name : absl::StrSplit(absl::GetFlag(FLAGS_online_scale), ',', absl::SkipEmpty())) {
    if (name == "camera_height") {
      online_sources.push_back({depth::ScaleSource::kCameraHeight});
    } else if (name == "sparse") {
      online_sources.push_back({depth::ScaleSource::kSparse});
    } else if (name == "odometry") {
      online_sources.push_back({depth::ScaleSource::kOdometry});
    } else if (name == "odometry_pose") {
      online_sources.push_back({depth::ScaleSource::kOdometry, true});
      for (const Model& m : models) {
        if (m.setting == depth::v1::SELF_SUPERVISED && !m.baseline && m.pose.is_empty()) {
          return Fail(absl::InvalidArgumentError(absl::StrCat("--online_scale=odometry_pose: ", m.path,
                                                              " holds no pose network (export with --with_pose)")));
        }
      }
    } else {
      return Fail(absl::InvalidArgumentError(absl::StrCat("--online_scale: unknown source '", name,
                                                          "' (camera_height, sparse, odometry, odometry_pose)")));
    }
  }
  if (!(absl::GetFlag(FLAGS_camera_height_m) > 0)) {
    return Fail(absl::InvalidArgumentError("--camera_height_m must be positive"));
  }
  if (!(std::abs(absl::GetFlag(FLAGS_camera_pitch_deg)) <= depth::kMaxCameraPitchDeg)) {
    return Fail(absl::InvalidArgumentError(absl::StrCat("--camera_pitch_deg must be in [-", depth::kMaxCameraPitchDeg,
                                                        ", ", depth::kMaxCameraPitchDeg, "]")));
  }
  const std::string ground_model = absl::GetFlag(FLAGS_ground_model);
  if (ground_model != "level" && ground_model != "fitted") {
    return Fail(absl::InvalidArgumentError(absl::StrCat("--ground_model=", ground_model, ": level | fitted")));
  }
  auto scale_pattern = depth::SparsePattern::Parse(absl::GetFlag(FLAGS_scale_sparse));
  if (!scale_pattern.ok()) return Fail(scale_pattern.status());

  const std::string out_dir = absl::GetFlag(FLAGS_out_dir), export_dir = absl::GetFlag(FLAGS_export_depth);
  if (!out_dir.empty()) fs::create_directories(fs::path(out_dir) / "previews");
  const std::string ms = absl::GetFlag(FLAGS_median_scaling);

  // --view=canonical: each model's own camera (a baseline takes the first model's).
  auto view_camera = [&](const Model& m) -> std::optional<depth::CameraIntrinsics> {
    if (view != "canonical") return std::nullopt;
    return m.trained_camera ? m.trained_camera : models[0].trained_camera;
  };
  for (const Test& test : tests) {
    std::printf("\n== %s (%s ground truth, %d frames%s%s) ==\n", test.source->name().c_str(),
                test.kitti ? "LiDAR" : "dense synthetic", test.source->num_frames(),
                any_completion ? ", sparse input " : "", any_completion ? pattern->ToString().c_str() : "");
    std::printf("ARTE: the project's convention (docs/EVALUATION.md); ARTE_lit: the literal per-pixel mean.\n");
    PrintHeader();
    const std::string gc = absl::GetFlag(FLAGS_garg_crop);
    const bool garg_crop = !test.garg_cropped && (gc == "on" || (gc == "auto" && test.kitti));
    std::vector<depth::PlotSeries> curves, frame_curves, scale_errors;
    for (Model& m : models) {
      std::vector<double> oracle_scales;  // per-frame median-GT scale of this model (the paper's protocol)
      std::vector<bool> scalings;
      const bool self_sup = m.setting == depth::v1::SELF_SUPERVISED;
      if (ms == "both")
        scalings = {true, false};
      else if (ms == "on")
        scalings = {true};
      else if (ms == "off")
        scalings = {false};
      else
        scalings = {self_sup};
      if (m.baseline) scalings = {false};  // the median baseline is already at ground-truth scale
      for (bool scaling : scalings) {
        depth::EvalOptions eo = base;
        eo.metrics.median_scaling = scaling;
        eo.metrics.garg_crop = garg_crop;
        eo.model_camera = view_camera(m);
        if (m.setting == depth::v1::COMPLETION) eo.sparse = *pattern;
        const std::string label =
            m.label + (scalings.size() > 1 || scaling ? (scaling ? " (median)" : " (no scaling)") : "");
        std::ofstream csv;
        if (!out_dir.empty()) {
          std::string file = label;
          for (char& c : file)
            if (!std::isalnum(static_cast<unsigned char>(c))) c = '_';
          csv.open(fs::path(out_dir) / (test.source->name() + "__" + file + ".csv"));
          csv << "frame,index,abs_rel,sq_rel,rmse,rmse_log,a1,a2,a3,scale,arte,arte_literal,accumulated_rmse,held_out_"
                 "rmse,seconds\n";
        }
        if (m.adapting != nullptr) {
          m.adapting->ResetAdaptation();
          if (warmup != nullptr) {
            depth::EvalOptions warm = eo;
            warm.first_frame = warm.last_frame = 0;
            auto warmed = depth::EvaluateSequence(*m.predictor, *warmup, warm);
            if (!warmed.ok()) return Fail(warmed.status());
            std::printf("%-36s adapted on %s first (%zu frames, abs_rel there %.4f)\n", label.c_str(),
                        warmup->name().c_str(), warmed->frames.size(), warmed->mean.abs_rel);
          }
        }
        depth::PlotSeries frame_curve{label, {}};
        int frame_count = 0;
        auto report = depth::EvaluateSequence(
            *m.predictor, *test.source, eo,
            [&](const depth::FrameResult& r, const depth::Frame& native, const cv::Mat& answer) {
              ++frame_count;
              frame_curve.y.push_back(r.metrics.abs_rel);
              cv::Mat pred = answer.clone();  // 0 where the model's view saw nothing: "no depth" in KITTI PNGs
              pred.setTo(0, answer != answer);
              if (scaling) oracle_scales.push_back(r.metrics.scale);
              if (csv.is_open()) {
                csv << absl::StrFormat("%s,%d,%.5f,%.5f,%.4f,%.5f,%.4f,%.4f,%.4f,%.4f,%s,%s,%.4f,%s,%.4f\n", r.id,
                                       r.index, r.metrics.abs_rel, r.metrics.sq_rel, r.metrics.rmse, r.metrics.rmse_log,
                                       r.metrics.a1, r.metrics.a2, r.metrics.a3, r.metrics.scale,
                                       r.arte ? absl::StrFormat("%.5f", r.arte->arte) : "",
                                       r.arte ? absl::StrFormat("%.4f", r.arte->literal) : "", r.accumulated_rmse,
                                       r.held_out ? absl::StrFormat("%.4f", r.held_out->rmse) : "", r.seconds);
              }
              const std::string stem = absl::StrFormat("%010d", r.index);
              if (!export_dir.empty() && !m.baseline) {
                fs::create_directories(fs::path(export_dir) / m.label);
                cv::Mat scaled = pred * r.metrics.scale;
                (void)depth::WriteKittiDepthPng((fs::path(export_dir) / m.label / (stem + ".png")).string(),
                                                scaling ? scaled : pred);
              }
              const int every = absl::GetFlag(FLAGS_preview_every);
              if (!out_dir.empty() && every > 0 && r.index % every == 0 && !m.baseline) {
                cv::Mat shown = scaling ? cv::Mat(pred * r.metrics.scale) : pred;
                cv::Mat bgr, colour = depth::ColorizeDepth(shown),
                             top(colour.rows, colour.cols, CV_8UC3, cv::Scalar::all(255));
                cv::cvtColor(native.rgb, bgr, cv::COLOR_RGB2BGR);
                bgr.copyTo(top(cv::Rect(0, 0, bgr.cols, bgr.rows)));
                cv::Mat preview;
                cv::vconcat(top, colour, preview);
                std::string file = m.label;
                for (char& c : file)
                  if (!std::isalnum(static_cast<unsigned char>(c))) c = '_';
                cv::imwrite(
                    (fs::path(out_dir) / "previews" / (test.source->name() + "__" + file + "__" + stem + ".png"))
                        .string(),
                    preview);
              }
              std::fprintf(stderr, "\r  %s: frame %d", label.c_str(), frame_count);
            });
        std::fprintf(stderr, "\r%80s\r", "");
        if (!report.ok()) return Fail(report.status());
        PrintRow(label, "all", report->mean, &report->arte, report->frames.size());
        if (eo.model_camera) {
          std::printf("%-36s the model's view saw %.1f %% of the ground truth\n", label.c_str(),
                      100.0 * report->seen_fraction);
        }
        if (report->mean_held_out) PrintRow(label, "held-out", *report->mean_held_out, nullptr, report->frames.size());
        if (m.adapting != nullptr && m.adapting->adapter() != nullptr) {
          const depth::OnlineAdapter& a = *m.adapting->adapter();
          std::printf("%-36s %lld adaptation steps, last loss %.4f, %.1f MB held\n", label.c_str(),
                      static_cast<long long>(a.steps()), a.last_loss(), a.Bytes() / 1e6);
        }
        curves.push_back({label, report->accumulated_rmse});
        frame_curves.push_back(std::move(frame_curve));
      }
      if (m.setting != depth::v1::SELF_SUPERVISED || m.baseline) continue;
      for (const OnlineSource& online_source : online_sources) {
        const depth::ScaleSource source = online_source.source;
        const std::string source_name =
            depth::ScaleSourceName(source) + (online_source.pose_network ? " (pose network)" : "");
        depth::GroundPlaneOptions plane;
        plane.camera_height_m = absl::GetFlag(FLAGS_camera_height_m);
        plane.camera_pitch_deg = absl::GetFlag(FLAGS_camera_pitch_deg);
        plane.model = ground_model == "level" ? depth::GroundModel::kLevel : depth::GroundModel::kFitted;
        depth::OnlineScaledPredictor online(*m.predictor, source, plane, 10,
                                            online_source.pose_network ? m.pose : depth::PoseNet(nullptr));
        depth::EvalOptions eo = base;
        eo.metrics.garg_crop = garg_crop;
        eo.model_camera = view_camera(m);
        if (source == depth::ScaleSource::kSparse) eo.sparse = *scale_pattern;
        const std::string label =
            absl::StrCat(m.label, " (online ", source_name,
                         source == depth::ScaleSource::kSparse ? " " + scale_pattern->ToString() : "", ")");
        auto report = depth::EvaluateSequence(online, *test.source, eo);
        if (!report.ok()) return Fail(report.status());
        PrintRow(label, "all", report->mean, &report->arte, report->frames.size());
        curves.push_back({label, report->accumulated_rmse});
        // Against the per-frame median-GT scale of the median-scaled run above, when there was one.
        if (oracle_scales.size() == online.applied_scales().size()) {
          depth::PlotSeries errors{absl::StrCat(m.label, ": ", source_name), {}};
          double sum = 0;
          int measured = 0;
          for (size_t i = 0; i < oracle_scales.size(); ++i) {
            errors.y.push_back(100.0 * (online.applied_scales()[i] / oracle_scales[i] - 1.0));
            sum += std::abs(errors.y.back());
            measured += std::isfinite(online.measured_scales()[i]) ? 1 : 0;
          }
          std::printf("%-36s scale against median GT: mean |error| %.1f %%, measured on %d of %zu frames\n",
                      label.c_str(), sum / static_cast<double>(oracle_scales.size()), measured, oracle_scales.size());
          scale_errors.push_back(std::move(errors));
        }
      }
    }
    if (!out_dir.empty() && !scale_errors.empty()) {
      cv::Mat plot = depth::LinePlot(scale_errors, "Online scale against per-frame median GT: " + test.source->name(),
                                     "frame", "scale error (%)");
      const std::string path = (fs::path(out_dir) / (test.source->name() + "__scale_error.png")).string();
      cv::imwrite(path, plot);
      std::printf("wrote %s\n", path.c_str());
    }
    if (!out_dir.empty()) {
      cv::Mat plot = depth::LinePlot(curves, "Accumulated average RMSE: " + test.source->name(), "frame", "RMSE (m)");
      const std::string path = (fs::path(out_dir) / (test.source->name() + "__accumulated_rmse.png")).string();
      cv::imwrite(path, plot);
      cv::Mat per_frame =
          depth::LinePlot(frame_curves, "Per-frame abs_rel: " + test.source->name(), "frame", "abs_rel");
      const std::string frames_path = (fs::path(out_dir) / (test.source->name() + "__abs_rel.png")).string();
      cv::imwrite(frames_path, per_frame);
      std::printf("wrote %s, %s and per-frame CSVs to %s\n", path.c_str(), frames_path.c_str(), out_dir.c_str());
    }
  }
  return 0;
}
