// Depth evaluation: the seven KITTI metrics per image (then averaged over images), the paper's
// temporal-consistency error ARTE, and the accumulated average RMSE over a sequence. Torch-free:
// works on plain float maps so any tool can use it cheaply.
#pragma once

#include <cstdint>
#include <vector>

#include "absl/status/statusor.h"

namespace depth {

// A row-major height x width depth map in metres (not owned). In ground truth, values outside
// (min_depth, max_depth) - typically 0 - are missing.
struct DepthView {
  const float* data = nullptr;
  int height = 0;
  int width = 0;
};

struct MetricsOptions {
  double min_depth = 1e-3;  // ground truth valid in (min, max); predictions clamped to [min, max]
  double max_depth = 80.0;
  bool median_scaling = false;  // per-image median(gt) / median(pred) (self-supervised protocol)
  bool garg_crop = false;       // Garg/Eigen crop: rows 40.8-99.2 %, columns 3.6-96.4 %
};

// The rows and columns [begin, end) of a width x height map that the Garg/Eigen crop keeps.
struct CropBounds {
  int row_begin = 0, row_end = 0, col_begin = 0, col_end = 0;
};
CropBounds GargCrop(int width, int height);

struct DepthMetrics {
  double abs_rel = 0, sq_rel = 0, rmse = 0, rmse_log = 0;
  double a1 = 0, a2 = 0, a3 = 0;  // fraction with max(gt/pred, pred/gt) < 1.25, 1.25^2, 1.25^3
  int64_t num_pixels = 0;         // evaluated pixels (summed when averaged)
  double scale = 1.0;             // median-scaling ratio applied (mean when averaged)
};

// Metrics for one image. gt and pred must have the same size (upsample the prediction first).
// Errors: size mismatch, NaN in the prediction, no valid ground-truth pixel.
absl::StatusOr<DepthMetrics> ComputeDepthMetrics(const DepthView& gt, const DepthView& pred,
                                                 const MetricsOptions& options);

// Mean of per-image metrics (the KITTI protocol averages per image, not per pixel).
DepthMetrics MeanMetrics(const std::vector<DepthMetrics>& per_image);

// ARTE of one consecutive pair under the project's convention (docs/EVALUATION.md): on pixels
// valid in both ground truths,
//   arte    = sum | |P_i - P_{i-1}| - |D_i - D_{i-1}| | / sum (|D_i - D_{i-1}| + eps)
//   literal = mean of | |P_i - P_{i-1}| - |D_i - D_{i-1}| | / (|D_i - D_{i-1}| + eps)
struct ArtePair {
  double arte = 0;
  double literal = 0;
  int64_t num_pixels = 0;
};
inline constexpr double kArteEpsilon = 0.001;

// pred maps are used as given (apply scaling and clamping first: see SequenceEvaluator).
absl::StatusOr<ArtePair> ComputeArtePair(const DepthView& gt_prev, const DepthView& gt_cur, const DepthView& pred_prev,
                                         const DepthView& pred_cur, const MetricsOptions& options);

// Evaluates a sequence frame by frame, in order: per-frame metrics, ARTE over consecutive
// frames, and the accumulated average RMSE (mean RMSE of all frames so far, the paper's Fig. 4).
class SequenceEvaluator {
 public:
  explicit SequenceEvaluator(MetricsOptions options) : options_(options) {}

  // Adds the next frame. The prediction is median-scaled (if configured) and clamped before use.
  absl::StatusOr<DepthMetrics> AddFrame(const DepthView& gt, const DepthView& pred);

  const std::vector<DepthMetrics>& per_frame() const { return per_frame_; }
  const std::vector<ArtePair>& arte_pairs() const { return arte_pairs_; }
  const std::vector<double>& accumulated_rmse() const { return accumulated_rmse_; }
  DepthMetrics Mean() const { return MeanMetrics(per_frame_); }
  // Mean over pairs (both conventions); zero pairs gives zeros.
  ArtePair MeanArte() const;

 private:
  MetricsOptions options_;
  std::vector<DepthMetrics> per_frame_;
  std::vector<ArtePair> arte_pairs_;
  std::vector<double> accumulated_rmse_;
  std::vector<float> prev_gt_, prev_pred_;  // previous frame, prediction already scaled
  std::vector<uint8_t> prev_mask_;
  int prev_height_ = 0, prev_width_ = 0;
};

}  // namespace depth
