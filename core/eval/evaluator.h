// Runs a depth network over whole sequences in order (recurrent state carried from the first frame)
// and scores it against ground truth with core/eval/metrics: per-frame KITTI metrics, ARTE, the
// accumulated average RMSE, and for completion the held-out pixels (ground truth the sparse input
// did not contain). Predictions are bilinearly upsampled to the ground-truth resolution.
#pragma once

#include <torch/torch.h>
#include <opencv2/core.hpp>

#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/adapt/online_adapter.h"
#include "core/data/frame.h"
#include "core/data/sparse_pattern.h"
#include "core/eval/metrics.h"
#include "core/geometry/metric_scale.h"
#include "core/model/depth_net.h"
#include "core/model/inference_precision.h"
#include "core/model/pose_net.h"
#include "depth/v1/model.pb.h"

namespace depth {

// What EvaluateSequence runs: Reset() at a sequence start, then Predict() frame by frame with the
// frame at the predictor's resolution. A network, or a baseline.
class Predictor {
 public:
  virtual ~Predictor() = default;
  virtual void Reset() {}
  // sparse: CV_32FC1 metres at the same resolution (completion), else empty. Returns depth, CV_32FC1.
  virtual absl::StatusOr<cv::Mat> Predict(const Frame& frame, const cv::Mat& sparse) = 0;
  virtual int width() const = 0;
  virtual int height() const = 0;
  virtual bool needs_sparse() const { return false; }
};

// A DepthNet, its recurrent state carried from frame to frame.
class DepthPredictor final : public Predictor {
 public:
  DepthPredictor(DepthNet net, torch::Device device);
  void Reset() override;
  absl::StatusOr<cv::Mat> Predict(const Frame& frame, const cv::Mat& sparse) override;
  int width() const override { return net_->config().input_width(); }
  int height() const override { return net_->config().input_height(); }
  bool needs_sparse() const override { return net_->config().setting() == v1::COMPLETION; }
  DepthNet& net() { return net_; }
  // Multiply each prediction by CameraDepthScale for the frame's camera against `trained` (what a
  // session with the client's camera gets from the server).
  void RescaleToFrameCamera(const v1::TrainingMetadata& trained) { trained_camera_ = trained; }
  // Run as the server does at `precision` (core/model/inference_precision.h); default fp32.
  void SetPrecision(InferencePrecision precision);
  // Adapt online as an adapting session does (core/adapt/online_adapter.h): each frame is answered
  // from the weights before it was used, then learned from. Call before SetPrecision (the decoder's
  // float32 weights are copied here). `pose`: the pose network, float32 (null: completion models
  // only); SetPrecision prepares it as the network, so pass one nothing else uses.
  // Reset drops what was learned unless keep_on_reset (a stream that goes on across sequences).
  absl::Status EnableAdaptation(PoseNet pose, const AdaptationOptions& options, bool keep_on_reset = false);
  const OnlineAdapter* adapter() const { return adapter_.get(); }
  // Drops what was learned, keep_on_reset or not: the next frame starts a fresh adaptation.
  void ResetAdaptation() { adapter_.reset(); }

 private:
  DepthNet net_;
  torch::Device device_;
  LstmState state_;
  std::optional<v1::TrainingMetadata> trained_camera_;
  InferencePrecision precision_ = InferencePrecision::kFloat32;
  struct Adaptation {
    PoseNet pose;
    AdaptationOptions options;
    bool keep_on_reset = false;
    std::shared_ptr<const DecoderWeights> initial;
  };
  std::optional<Adaptation> adaptation_;
  std::unique_ptr<OnlineAdapter> adapter_;  // built at the first frame, in the final precision
};

// Baseline: a constant depth, the frame's median ground truth (an oracle for scale, not for shape).
class MedianDepthBaseline final : public Predictor {
 public:
  MedianDepthBaseline(int width, int height) : width_(width), height_(height) {}
  absl::StatusOr<cv::Mat> Predict(const Frame& frame, const cv::Mat& sparse) override;
  int width() const override { return width_; }
  int height() const override { return height_; }

 private:
  int width_, height_;
};

// Baselines for completion: a classical dense fill of the sparse input (core/data/depth_fill.h).
class FillBaseline final : public Predictor {
 public:
  enum class Method { kNearest, kClassical };
  FillBaseline(Method method, int width, int height) : method_(method), width_(width), height_(height) {}
  absl::StatusOr<cv::Mat> Predict(const Frame& frame, const cv::Mat& sparse) override;
  int width() const override { return width_; }
  int height() const override { return height_; }
  bool needs_sparse() const override { return true; }

 private:
  Method method_;
  int width_, height_;
};

// A self-supervised network scaled online (core/geometry/metric_scale.h) instead of by ground truth:
// each prediction is multiplied by the tracked scale after this frame's measurement, as a session
// would answer. Records the scale of every frame.
class OnlineScaledPredictor final : public Predictor {
 public:
  // kSparse measures on the evaluation's sparse input; kCameraHeight on the prediction and the
  // frame's camera; kOdometry between consecutive frames against the frames' speeds (Frame.speed_mps
  // and timestamps), as a session sent them: the motion by aligning the frames through the prediction
  // (core/geometry/motion_alignment.h), or, when `pose` is given, the pose network's translation.
  OnlineScaledPredictor(Predictor& inner, ScaleSource source, GroundPlaneOptions plane = {}, double memory = 10,
                        PoseNet pose = nullptr);
  void Reset() override;
  absl::StatusOr<cv::Mat> Predict(const Frame& frame, const cv::Mat& sparse) override;
  int width() const override { return inner_.width(); }
  int height() const override { return inner_.height(); }
  bool needs_sparse() const override { return source_ == ScaleSource::kSparse; }
  // Per frame: the scale applied, and this frame's own measurement (NaN where none was found).
  const std::vector<double>& applied_scales() const { return applied_; }
  const std::vector<double>& measured_scales() const { return measured_; }

 private:
  Predictor& inner_;
  ScaleSource source_;
  GroundPlaneOptions plane_;
  double memory_;
  PoseNet pose_;
  torch::Device device_{torch::kCPU};
  ScaleTracker tracker_;
  struct PreviousFrame {
    torch::Tensor image;  // the network input (pose network)
    cv::Mat aligned;      // the frame as the alignment compares it (AlignmentImage)
    OdometryReading reading;
  };
  std::optional<PreviousFrame> previous_;  // kOdometry: the last frame with a speed
  std::vector<double> applied_, measured_;
  std::optional<ScaleMeasurement> MeasureOdometry(const Frame& frame, const cv::Mat& depth);
};

struct EvalOptions {
  MetricsOptions metrics;               // median scaling on for self-supervised models
  std::optional<SparsePattern> sparse;  // completion input (required for completion models)
  uint64_t seed = 0;                    // for rand-N inputs
  int first_frame = 0, last_frame = 0;  // [first, last); last 0 = to the end
  // Set: each frame reaches the predictor through the model's own camera (FrameRectifier::ToCamera
  // to this camera, the one the model trained with, at the predictor's input size), as it reaches a
  // serving session with a camera, and the answer comes back onto the frame's pixels; ground truth the
  // view does not see is not scored (FrameResult::seen_fraction). Unset: the frame is resized to
  // the input (squashed where its aspect differs), as for a session without a camera.
  std::optional<CameraIntrinsics> model_camera;
};

struct FrameResult {
  std::string id;
  int index = 0;
  DepthMetrics metrics;
  std::optional<DepthMetrics> held_out;  // completion: on ground truth not in the input
  std::optional<ArtePair> arte;          // with the previous frame
  double accumulated_rmse = 0;
  double seconds = 0;          // inference time
  double seen_fraction = 1.0;  // of the ground-truth pixels, those the model's view saw (and scored)
};

struct SequenceReport {
  std::string name;
  std::vector<FrameResult> frames;
  DepthMetrics mean;
  std::optional<DepthMetrics> mean_held_out;
  ArtePair arte;
  std::vector<double> accumulated_rmse;
  double seen_fraction = 1.0;  // mean over frames
};

// Called after each frame with the result, the native frame and the prediction at its resolution
// (NaN where the model's view did not see the frame).
using FrameCallback = std::function<void(const FrameResult&, const Frame&, const cv::Mat& prediction)>;

absl::StatusOr<SequenceReport> EvaluateSequence(Predictor& predictor, const SequenceSource& source,
                                                const EvalOptions& options, const FrameCallback& callback = {});

// The frame's ground truth restricted to pixels the sparse input did not cover: for lines patterns the
// ground truth of the dropped rings; for rand-N and full, ground truth minus the input pixels.
cv::Mat HeldOutGroundTruth(const Frame& native, const SparsePattern& pattern, const cv::Mat& sparse_at_native);

}  // namespace depth
