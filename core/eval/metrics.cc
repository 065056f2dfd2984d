#include "core/eval/metrics.h"

#include <algorithm>
#include <cmath>

#include "absl/strings/str_cat.h"

namespace depth {
namespace {

bool SameSize(const DepthView& a, const DepthView& b) { return a.height == b.height && a.width == b.width; }

absl::Status CheckView(const DepthView& v, const char* what) {
  if (v.data == nullptr || v.height <= 0 || v.width <= 0) {
    return absl::InvalidArgumentError(absl::StrCat(what, " depth map is empty (", v.height, "x", v.width, ")"));
  }
  return absl::OkStatus();
}

}  // namespace

CropBounds GargCrop(int width, int height) {
  CropBounds b;
  b.row_begin = static_cast<int>(0.40810811 * height);
  b.row_end = static_cast<int>(0.99189189 * height);
  b.col_begin = static_cast<int>(0.03594771 * width);
  b.col_end = static_cast<int>(0.96405229 * width);
  return b;
}

namespace {

// Evaluation mask: valid ground truth inside the optional Garg crop.
std::vector<uint8_t> ValidMask(const DepthView& gt, const MetricsOptions& o) {
  std::vector<uint8_t> mask(static_cast<size_t>(gt.height) * gt.width, 0);
  int r0 = 0, r1 = gt.height, c0 = 0, c1 = gt.width;
  if (o.garg_crop) {
    const CropBounds crop = GargCrop(gt.width, gt.height);
    r0 = crop.row_begin;
    r1 = crop.row_end;
    c0 = crop.col_begin;
    c1 = crop.col_end;
  }
  for (int r = r0; r < r1; ++r) {
    for (int c = c0; c < c1; ++c) {
      const size_t i = static_cast<size_t>(r) * gt.width + c;
      const float d = gt.data[i];
      mask[i] = d > o.min_depth && d < o.max_depth;
    }
  }
  return mask;
}

double Median(std::vector<double> v) {
  const size_t mid = v.size() / 2;
  std::nth_element(v.begin(), v.begin() + mid, v.end());
  double m = v[mid];
  if (v.size() % 2 == 0) m = 0.5 * (m + *std::max_element(v.begin(), v.begin() + mid));
  return m;
}

// Median-scaling ratio over masked pixels (1 if disabled) and the scaled, clamped prediction.
absl::StatusOr<std::vector<float>> PreparePrediction(const DepthView& gt, const DepthView& pred,
                                                     const std::vector<uint8_t>& mask, const MetricsOptions& o,
                                                     double* scale) {
  const size_t n = mask.size();
  std::vector<double> gts, preds;
  for (size_t i = 0; i < n; ++i) {
    if (std::isnan(pred.data[i])) {
      return absl::InvalidArgumentError(absl::StrCat("prediction has NaN at pixel ", i));
    }
    if (!mask[i]) continue;
    gts.push_back(gt.data[i]);
    preds.push_back(pred.data[i]);
  }
  if (gts.empty()) return absl::FailedPreconditionError("no valid ground-truth pixel to evaluate");
  *scale = 1.0;
  if (o.median_scaling) {
    const double mp = Median(preds);
    if (!(mp > 0)) return absl::InvalidArgumentError("median prediction is not positive: cannot median-scale");
    *scale = Median(gts) / mp;
  }
  std::vector<float> out(n);
  for (size_t i = 0; i < n; ++i) {
    out[i] = static_cast<float>(std::clamp(pred.data[i] * *scale, o.min_depth, o.max_depth));
  }
  return out;
}

DepthMetrics MetricsOnPrepared(const DepthView& gt, const std::vector<float>& pred, const std::vector<uint8_t>& mask) {
  DepthMetrics m;
  double sq = 0, sq_log = 0;
  for (size_t i = 0; i < mask.size(); ++i) {
    if (!mask[i]) continue;
    const double g = gt.data[i], p = pred[i];
    const double thresh = std::max(g / p, p / g);
    m.a1 += thresh < 1.25;
    m.a2 += thresh < 1.25 * 1.25;
    m.a3 += thresh < 1.25 * 1.25 * 1.25;
    m.abs_rel += std::abs(g - p) / g;
    m.sq_rel += (g - p) * (g - p) / g;
    sq += (g - p) * (g - p);
    sq_log += (std::log(g) - std::log(p)) * (std::log(g) - std::log(p));
    ++m.num_pixels;
  }
  const double n = static_cast<double>(m.num_pixels);
  m.a1 /= n;
  m.a2 /= n;
  m.a3 /= n;
  m.abs_rel /= n;
  m.sq_rel /= n;
  m.rmse = std::sqrt(sq / n);
  m.rmse_log = std::sqrt(sq_log / n);
  return m;
}

ArtePair ArteOnPrepared(const float* gt_prev, const float* gt_cur, const float* pred_prev, const float* pred_cur,
                        const std::vector<uint8_t>& mask_prev, const std::vector<uint8_t>& mask_cur) {
  ArtePair out;
  double num = 0, den = 0;
  for (size_t i = 0; i < mask_cur.size(); ++i) {
    if (!mask_prev[i] || !mask_cur[i]) continue;
    const double true_change = std::abs(static_cast<double>(gt_cur[i]) - gt_prev[i]);
    const double pred_change = std::abs(static_cast<double>(pred_cur[i]) - pred_prev[i]);
    const double err = std::abs(pred_change - true_change);
    num += err;
    den += true_change + kArteEpsilon;
    out.literal += err / (true_change + kArteEpsilon);
    ++out.num_pixels;
  }
  if (out.num_pixels > 0) {
    out.arte = num / den;
    out.literal /= static_cast<double>(out.num_pixels);
  }
  return out;
}

struct PreparedFrame {
  std::vector<uint8_t> mask;  // evaluated pixels
  std::vector<float> pred;    // scaled and clamped prediction
  DepthMetrics metrics;
};

absl::StatusOr<PreparedFrame> EvaluateFrame(const DepthView& gt, const DepthView& pred, const MetricsOptions& options) {
  if (auto s = CheckView(gt, "ground-truth"); !s.ok()) return s;
  if (auto s = CheckView(pred, "predicted"); !s.ok()) return s;
  if (!SameSize(gt, pred)) {
    return absl::InvalidArgumentError(absl::StrCat("prediction is ", pred.height, "x", pred.width,
                                                   " but ground truth is ", gt.height, "x", gt.width));
  }
  PreparedFrame frame;
  frame.mask = ValidMask(gt, options);
  double scale = 1.0;
  absl::StatusOr<std::vector<float>> prepared = PreparePrediction(gt, pred, frame.mask, options, &scale);
  if (!prepared.ok()) return prepared.status();
  frame.pred = std::move(*prepared);
  frame.metrics = MetricsOnPrepared(gt, frame.pred, frame.mask);
  frame.metrics.scale = scale;
  return frame;
}

}  // namespace

absl::StatusOr<DepthMetrics> ComputeDepthMetrics(const DepthView& gt, const DepthView& pred,
                                                 const MetricsOptions& options) {
  absl::StatusOr<PreparedFrame> frame = EvaluateFrame(gt, pred, options);
  if (!frame.ok()) return frame.status();
  return frame->metrics;
}

DepthMetrics MeanMetrics(const std::vector<DepthMetrics>& per_image) {
  DepthMetrics mean;
  if (per_image.empty()) return mean;
  mean.scale = 0;
  for (const auto& m : per_image) {
    mean.abs_rel += m.abs_rel;
    mean.sq_rel += m.sq_rel;
    mean.rmse += m.rmse;
    mean.rmse_log += m.rmse_log;
    mean.a1 += m.a1;
    mean.a2 += m.a2;
    mean.a3 += m.a3;
    mean.scale += m.scale;
    mean.num_pixels += m.num_pixels;
  }
  const double n = static_cast<double>(per_image.size());
  for (double* v :
       {&mean.abs_rel, &mean.sq_rel, &mean.rmse, &mean.rmse_log, &mean.a1, &mean.a2, &mean.a3, &mean.scale}) {
    *v /= n;
  }
  return mean;
}

absl::StatusOr<ArtePair> ComputeArtePair(const DepthView& gt_prev, const DepthView& gt_cur, const DepthView& pred_prev,
                                         const DepthView& pred_cur, const MetricsOptions& options) {
  for (const DepthView* v : {&gt_prev, &gt_cur, &pred_prev, &pred_cur}) {
    if (auto s = CheckView(*v, "ARTE input"); !s.ok()) return s;
    if (!SameSize(*v, gt_cur)) return absl::InvalidArgumentError("ARTE needs four maps of the same size");
  }
  const std::vector<uint8_t> mask_prev = ValidMask(gt_prev, options), mask_cur = ValidMask(gt_cur, options);
  ArtePair pair = ArteOnPrepared(gt_prev.data, gt_cur.data, pred_prev.data, pred_cur.data, mask_prev, mask_cur);
  if (pair.num_pixels == 0) return absl::FailedPreconditionError("no pixel valid in both ground-truth maps");
  return pair;
}

absl::StatusOr<DepthMetrics> SequenceEvaluator::AddFrame(const DepthView& gt, const DepthView& pred) {
  absl::StatusOr<PreparedFrame> frame = EvaluateFrame(gt, pred, options_);
  if (!frame.ok()) return frame.status();
  if (!prev_gt_.empty() && prev_height_ == gt.height && prev_width_ == gt.width) {
    const ArtePair pair =
        ArteOnPrepared(prev_gt_.data(), gt.data, prev_pred_.data(), frame->pred.data(), prev_mask_, frame->mask);
    if (pair.num_pixels > 0) arte_pairs_.push_back(pair);
  }
  prev_gt_.assign(gt.data, gt.data + frame->mask.size());
  prev_pred_ = std::move(frame->pred);
  prev_mask_ = std::move(frame->mask);
  prev_height_ = gt.height;
  prev_width_ = gt.width;

  per_frame_.push_back(frame->metrics);
  const double previous_sum = accumulated_rmse_.empty() ? 0.0 : accumulated_rmse_.back() * (per_frame_.size() - 1);
  accumulated_rmse_.push_back((previous_sum + frame->metrics.rmse) / static_cast<double>(per_frame_.size()));
  return frame->metrics;
}

ArtePair SequenceEvaluator::MeanArte() const {
  ArtePair mean;
  if (arte_pairs_.empty()) return mean;
  for (const auto& p : arte_pairs_) {
    mean.arte += p.arte;
    mean.literal += p.literal;
    mean.num_pixels += p.num_pixels;
  }
  mean.arte /= static_cast<double>(arte_pairs_.size());
  mean.literal /= static_cast<double>(arte_pairs_.size());
  return mean;
}

}  // namespace depth
