#include "core/eval/evaluator.h"

#include <opencv2/imgproc.hpp>

#include <chrono>
#include <cmath>

#include "absl/strings/str_cat.h"
#include "core/data/depth_fill.h"
#include "core/data/lens_camera.h"
#include "core/geometry/motion_alignment.h"
#include "core/model/model_config.h"
#include "core/model/tensors.h"
#include "core/model/torch_threads.h"
#include "core/util/status.h"
#include "core/util/threads.h"

namespace depth {

DepthPredictor::DepthPredictor(DepthNet net, torch::Device device) : net_(std::move(net)), device_(device) {
  net_->to(device_);
  net_->eval();
}

void DepthPredictor::SetPrecision(InferencePrecision precision) {
  precision_ = precision;
  PrepareModule(*net_, precision);
  if (adaptation_ && !adaptation_->pose.is_empty()) PrepareModule(*adaptation_->pose, precision);
}

absl::Status DepthPredictor::EnableAdaptation(PoseNet pose, const AdaptationOptions& options, bool keep_on_reset) {
  DEPTH_RETURN_IF_ERROR(ValidateAdaptationOptions(options));
  if (net_->ComputeDtype() != torch::kFloat32) {
    return absl::FailedPreconditionError("EnableAdaptation before SetPrecision: it needs the float32 decoder");
  }
  if (!pose.is_empty()) pose->to(device_);
  adaptation_ = Adaptation{std::move(pose), options, keep_on_reset,
                           std::make_shared<const DecoderWeights>(CopyDecoderWeights(*net_))};
  adapter_.reset();
  return absl::OkStatus();
}

void DepthPredictor::Reset() {
  state_ = {};
  if (adaptation_ && !adaptation_->keep_on_reset) adapter_.reset();
}

absl::StatusOr<cv::Mat> DepthPredictor::Predict(const Frame& frame, const cv::Mat& sparse) {
  const v1::ModelConfig& config = net_->config();
  if (frame.rgb.cols != config.input_width() || frame.rgb.rows != config.input_height()) {
    return absl::InvalidArgumentError(absl::StrCat("frame is ", frame.rgb.cols, "x", frame.rgb.rows,
                                                   ", the model takes ", config.input_width(), "x",
                                                   config.input_height()));
  }
  if (config.setting() == v1::COMPLETION && sparse.empty()) {
    return absl::InvalidArgumentError("a completion model needs sparse depth");
  }
  if (adaptation_ && adapter_ == nullptr) {
    DEPTH_ASSIGN_OR_RETURN(adapter_, OnlineAdapter::Create(net_, adaptation_->initial, adaptation_->pose, precision_,
                                                           adaptation_->options));
  }
  OnlineAdapter::Answering adapted;
  if (adapter_ != nullptr) {
    const int64_t index = adapter_->next_index();
    while (!adapter_->ReadyFor(index)) DEPTH_RETURN_IF_ERROR(adapter_->RunStep());
    DEPTH_ASSIGN_OR_RETURN(adapted, adapter_->DecoderFor(index));
  }
  cv::Mat out;
  AdaptationFrame seen;
  DEPTH_RETURN_IF_ERROR(CallGuarded("depth inference", [&] {
    torch::NoGradGuard no_grad;
    const ModelInput input = PrepareModelInput(frame.rgb, sparse, frame.rgb.cols, frame.rgb.rows);
    torch::Tensor image = PrepareInput(input.image.unsqueeze(0).to(device_), precision_);
    torch::Tensor sparse_t = input.sparse.defined() ? input.sparse.unsqueeze(0).to(device_) : torch::Tensor();
    const LstmState before = net_->StateOrInitial(state_);
    EncodedFrame encoded = net_->Encode(image, sparse_t, before);
    const std::vector<torch::Tensor> disparities = net_->Decode(encoded, adapted.decoder.get());
    state_ = encoded.state;
    out = TensorToMap(net_->ToDepth(disparities[0])[0].to(torch::kFloat32));
    if (adapter_ != nullptr) {
      seen = AdaptationFrame{0, input.image.unsqueeze(0).to(device_, torch::kFloat32), sparse_t, before, frame.camera};
    }
  }));
  // Learned from only after its own answer: the step's weights answer later frames.
  if (adapter_ != nullptr && adapter_->Observe(std::move(seen), adapted.generation)) {
    DEPTH_RETURN_IF_ERROR(adapter_->RunStep());
  }
  if (trained_camera_) {
    out *= CameraDepthScale(config, *trained_camera_, frame.camera.fx_norm(), frame.camera.fy_norm());
  }
  return out;
}

cv::Mat HeldOutGroundTruth(const Frame& native, const SparsePattern& pattern, const cv::Mat& sparse_at_native) {
  cv::Mat held = native.depth.clone();
  if (pattern.kind == SparsePattern::Kind::kLines && !native.lidar.empty()) {
    // Pixels reached by a kept ring are in the input; the rest of the ground truth is held out.
    const int stride = kLidarRings / pattern.count;
    std::vector<ProjectedPoint> kept;
    for (const ProjectedPoint& p : native.lidar)
      if (p.ring % stride == 0) kept.push_back(p);
    cv::Mat covered = RasterizePoints(kept, native.camera, native.depth.cols, native.depth.rows);
    held.setTo(0, covered > 0);
  } else {
    held.setTo(0, sparse_at_native > 0);
  }
  return held;
}

absl::StatusOr<cv::Mat> MedianDepthBaseline::Predict(const Frame& frame, const cv::Mat&) {
  std::vector<float> valid;
  for (int y = 0; y < frame.depth.rows; ++y)
    for (int x = 0; x < frame.depth.cols; ++x)
      if (float d = frame.depth.at<float>(y, x); d > 0) valid.push_back(d);
  if (valid.empty()) return absl::FailedPreconditionError(absl::StrCat(frame.id, ": no ground truth for the median"));
  std::nth_element(valid.begin(), valid.begin() + static_cast<long>(valid.size() / 2), valid.end());
  return cv::Mat(frame.rgb.rows, frame.rgb.cols, CV_32FC1, cv::Scalar(valid[valid.size() / 2]));
}

absl::StatusOr<cv::Mat> FillBaseline::Predict(const Frame& frame, const cv::Mat& sparse) {
  if (sparse.empty() || cv::countNonZero(sparse) == 0) {
    return absl::FailedPreconditionError(absl::StrCat(frame.id, ": no sparse input to fill from"));
  }
  return method_ == Method::kNearest ? NearestFill(sparse) : ClassicalFill(sparse);
}

OnlineScaledPredictor::OnlineScaledPredictor(Predictor& inner, ScaleSource source, GroundPlaneOptions plane,
                                             double memory, PoseNet pose)
    : inner_(inner), source_(source), plane_(plane), memory_(memory), pose_(std::move(pose)), tracker_(memory) {
  if (!pose_.is_empty()) {
    pose_->eval();
    if (const auto params = pose_->parameters(); !params.empty()) device_ = params.front().device();
  }
}

void OnlineScaledPredictor::Reset() {
  inner_.Reset();
  tracker_ = ScaleTracker(memory_);
  previous_.reset();
  applied_.clear();
  measured_.clear();
}

std::optional<ScaleMeasurement> OnlineScaledPredictor::MeasureOdometry(const Frame& frame, const cv::Mat& depth) {
  if (!frame.speed_mps) return std::nullopt;
  const OdometryReading reading{frame.timestamp_s, std::nullopt, frame.speed_mps};
  torch::NoGradGuard no_grad;
  // The pose network reads the network input (PrepareModelInput); the alignment reads the frame itself.
  const torch::Tensor image = pose_.is_empty()
                                  ? torch::Tensor()
                                  : PrepareModelInput(frame.rgb, cv::Mat(), frame.rgb.cols, frame.rgb.rows).image;
  // As a session does: the frame made grey and small once, compared now and kept for the next one.
  const cv::Mat aligned = pose_.is_empty() ? AlignmentImage(frame.rgb) : cv::Mat();
  std::optional<ScaleMeasurement> m;
  MotionAlignmentOptions alignment;  // as sessions do: the candidates on LibTorch's threads
  alignment.parallel_for = ParallelForOnTorchThreads;
  if (previous_) {
    if (const std::optional<double> travelled = TravelledBetween(previous_->reading, reading)) {
      if (!pose_.is_empty()) {
        const double motion =
            pose_->TranslationNorm(previous_->image.unsqueeze(0).to(device_), image.unsqueeze(0).to(device_))
                .item<double>();
        m = ScaleFromOdometry(motion, *travelled);
      } else if (const std::optional<AlignedMotion> motion =
                     AlignForwardMotion(depth, previous_->aligned, aligned, frame.camera, alignment)) {
        m = ScaleFromOdometry(motion->forward, *travelled);
      }
    }
  }
  previous_ = PreviousFrame{image, aligned, reading};
  return m;
}

absl::StatusOr<cv::Mat> OnlineScaledPredictor::Predict(const Frame& frame, const cv::Mat& sparse) {
  DEPTH_ASSIGN_OR_RETURN(cv::Mat depth, inner_.Predict(frame, inner_.needs_sparse() ? sparse : cv::Mat()));
  // One source at a time, measured as a session measures it.
  std::optional<ScaleMeasurement> m;
  if (source_ == ScaleSource::kSparse) {
    m = MeasureScale(depth, sparse, nullptr);
  } else if (source_ == ScaleSource::kOdometry) {
    m = MeasureOdometry(frame, depth);
  } else {
    m = MeasureScale(depth, cv::Mat(), &frame.camera, plane_);
  }
  if (m) {
    tracker_.Update(*m);
  } else {
    tracker_.Skip();
  }
  measured_.push_back(m ? m->scale : std::nan(""));
  applied_.push_back(tracker_.scale());
  return cv::Mat(depth * tracker_.scale());
}

absl::StatusOr<SequenceReport> EvaluateSequence(Predictor& predictor, const SequenceSource& source,
                                                const EvalOptions& options, const FrameCallback& callback) {
  const int last = options.last_frame > 0 ? std::min(options.last_frame, source.num_frames()) : source.num_frames();
  if (options.first_frame < 0 || options.first_frame >= last) {
    return absl::InvalidArgumentError(
        absl::StrCat("frame range [", options.first_frame, ", ", last, ") is empty for ", source.name()));
  }
  if (predictor.needs_sparse() && !options.sparse) {
    return absl::InvalidArgumentError("evaluating a completion model needs a sparse pattern");
  }
  SequenceEvaluator all(options.metrics);
  SequenceEvaluator held(options.metrics);
  SequenceReport report;
  report.name = source.name();
  predictor.Reset();
  std::optional<FrameRectifier> view;  // the model's own camera, for the drive's frame size
  FrameRectifier::AnswerMap answer_map;
  const cv::Size input_size(predictor.width(), predictor.height());
  double seen_sum = 0;
  for (int i = options.first_frame; i < last; ++i) {
    DEPTH_ASSIGN_OR_RETURN(Frame native, source.LoadFrame(i));
    if (native.depth.empty()) return absl::FailedPreconditionError(absl::StrCat(native.id, " has no ground truth"));
    if (options.model_camera && (!view || view->input_size() != native.rgb.size())) {
      LensCamera lens;  // a test frame's camera: a pinhole
      lens.fx_norm = native.camera.fx_norm();
      lens.fy_norm = native.camera.fy_norm();
      lens.cx_norm = native.camera.cx_norm();
      lens.cy_norm = native.camera.cy_norm();
      DEPTH_ASSIGN_OR_RETURN(
          view, FrameRectifier::ToCamera(lens, native.rgb.cols, native.rgb.rows,
                                         options.model_camera->Resized(input_size.width, input_size.height)));
      answer_map = view->AnswerMapFor(view->BackMap(native.depth.size()), input_size);
    }
    const Frame input = ResizeFrame(view ? view->View(native) : native, input_size.width, input_size.height);
    cv::Mat sparse;
    if (options.sparse) {
      DEPTH_ASSIGN_OR_RETURN(sparse, MakeSparseDepth(input, *options.sparse, options.seed + static_cast<uint64_t>(i)));
    }
    const auto start = std::chrono::steady_clock::now();
    DEPTH_ASSIGN_OR_RETURN(cv::Mat depth, predictor.Predict(input, sparse));
    FrameResult r;
    r.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    cv::Mat prediction, gt_map = native.depth, scored;
    if (view) {
      prediction = FrameRectifier::MapBack(depth, answer_map);
      // Only what the view saw is scored; the rest of the answer is NaN, as a session's.
      gt_map = native.depth.clone();
      gt_map.setTo(0, answer_map.unseen);
      r.seen_fraction =
          static_cast<double>(cv::countNonZero(gt_map > 0)) / std::max(1, cv::countNonZero(native.depth > 0));
      scored = prediction.clone();
      scored.setTo(1.0f, answer_map.unseen);
    } else {
      cv::resize(depth, prediction, native.depth.size(), 0, 0, cv::INTER_LINEAR);
      scored = prediction;
    }
    seen_sum += r.seen_fraction;
    r.id = native.id;
    r.index = i;
    const DepthView gt{gt_map.ptr<float>(), gt_map.rows, gt_map.cols};
    const DepthView pred{scored.ptr<float>(), scored.rows, scored.cols};
    DEPTH_ASSIGN_OR_RETURN(r.metrics, all.AddFrame(gt, pred));
    if (!all.arte_pairs().empty() && i > options.first_frame) r.arte = all.arte_pairs().back();
    r.accumulated_rmse = all.accumulated_rmse().back();
    if (options.sparse) {
      cv::Mat sparse_native;
      if (view) {
        cv::remap(sparse, sparse_native, answer_map.sample, cv::noArray(), cv::INTER_NEAREST);
        sparse_native.setTo(0, answer_map.unseen);
      } else {
        cv::resize(sparse, sparse_native, native.depth.size(), 0, 0, cv::INTER_NEAREST);
      }
      cv::Mat held_gt = HeldOutGroundTruth(native, *options.sparse, sparse_native);
      if (view) held_gt.setTo(0, answer_map.unseen);
      if (cv::countNonZero(held_gt) > 0) {
        DEPTH_ASSIGN_OR_RETURN(DepthMetrics h, held.AddFrame({held_gt.ptr<float>(), held_gt.rows, held_gt.cols}, pred));
        r.held_out = h;
      }
    }
    report.frames.push_back(r);
    if (callback) callback(r, native, prediction);
  }
  report.seen_fraction = seen_sum / static_cast<double>(report.frames.size());
  report.mean = all.Mean();
  if (!held.per_frame().empty()) report.mean_held_out = held.Mean();
  report.arte = all.MeanArte();
  report.accumulated_rmse = all.accumulated_rmse();
  return report;
}

}  // namespace depth
