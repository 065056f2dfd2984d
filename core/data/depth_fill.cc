#include "core/data/depth_fill.h"

#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace depth {

cv::Mat NearestFill(const cv::Mat& sparse) {
  CV_Assert(sparse.type() == CV_32FC1);
  cv::Mat out(sparse.size(), CV_32FC1, cv::Scalar(0));
  if (cv::countNonZero(sparse > 0) == 0) return out;
  // distanceTransform labels each zero pixel with its nearest zero pixel of `empty`, i.e. the
  // nearest input pixel; each input pixel carries its own label.
  cv::Mat empty = sparse <= 0, distance, labels;
  cv::distanceTransform(empty, distance, labels, cv::DIST_L2, cv::DIST_MASK_5, cv::DIST_LABEL_PIXEL);
  std::vector<float> value_of_label(static_cast<size_t>(sparse.total()) + 1, 0.0f);
  for (int y = 0; y < sparse.rows; ++y)
    for (int x = 0; x < sparse.cols; ++x)
      if (float d = sparse.at<float>(y, x); d > 0) value_of_label[static_cast<size_t>(labels.at<int>(y, x))] = d;
  for (int y = 0; y < sparse.rows; ++y)
    for (int x = 0; x < sparse.cols; ++x)
      out.at<float>(y, x) = value_of_label[static_cast<size_t>(labels.at<int>(y, x))];
  return out;
}

namespace {

cv::Mat DiamondKernel(int size) {
  const int r = size / 2;
  cv::Mat k(size, size, CV_8UC1, cv::Scalar(0));
  for (int y = -r; y <= r; ++y)
    for (int x = -r; x <= r; ++x)
      if (std::abs(x) + std::abs(y) <= r) k.at<uchar>(y + r, x + r) = 1;
  return k;
}

// Fills each column's empty runs: between two measurements (if short enough) by linear
// interpolation in inverse depth, above the first and below the last by extension.
void FillColumns(cv::Mat& depth, int max_gap) {
  std::vector<int> rows;
  for (int x = 0; x < depth.cols; ++x) {
    rows.clear();
    for (int y = 0; y < depth.rows; ++y)
      if (depth.at<float>(y, x) > 0) rows.push_back(y);
    if (rows.empty()) continue;
    for (int y = 0; y < rows.front(); ++y) depth.at<float>(y, x) = depth.at<float>(rows.front(), x);
    for (int y = rows.back() + 1; y < depth.rows; ++y) depth.at<float>(y, x) = depth.at<float>(rows.back(), x);
    for (size_t i = 0; i + 1 < rows.size(); ++i) {
      const int a = rows[i], b = rows[i + 1];
      if (b - a - 1 <= 0 || b - a - 1 > max_gap) continue;
      const float ia = 1.0f / depth.at<float>(a, x), ib = 1.0f / depth.at<float>(b, x);
      for (int y = a + 1; y < b; ++y) {
        const float t = static_cast<float>(y - a) / static_cast<float>(b - a);
        depth.at<float>(y, x) = 1.0f / (ia + t * (ib - ia));
      }
    }
  }
}

// The line pipeline before the median blur: invert, dilate, close, fill the columns, nearest fill
// for what is left, invert back.
cv::Mat FillScanLines(const cv::Mat& sparse, const ClassicalFillOptions& options) {
  const float far = options.max_depth_m;
  // Inverted depth: larger = nearer, 0 = empty, so max-filters prefer the nearest surface.
  cv::Mat inverted(sparse.size(), CV_32FC1, cv::Scalar(0));
  for (int y = 0; y < sparse.rows; ++y)
    for (int x = 0; x < sparse.cols; ++x)
      if (float d = sparse.at<float>(y, x); d > 0) inverted.at<float>(y, x) = std::max(far - std::min(d, far), 1e-3f);
  // Ku et al.'s kernels are 5 px at KITTI's 375 rows; scale them with the image, at least 3.
  const int k = std::max(3, 2 * static_cast<int>(std::lround(2.5 * sparse.rows / 375.0)) + 1);
  cv::dilate(inverted, inverted, DiamondKernel(k));
  cv::morphologyEx(inverted, inverted, cv::MORPH_CLOSE, cv::Mat::ones(k, k, CV_8UC1));
  cv::Mat filled(sparse.size(), CV_32FC1, cv::Scalar(0));
  for (int y = 0; y < sparse.rows; ++y)
    for (int x = 0; x < sparse.cols; ++x)
      if (float v = inverted.at<float>(y, x); v > 0) filled.at<float>(y, x) = far - v;
  FillColumns(filled, static_cast<int>(options.max_interpolated_gap * sparse.rows));
  if (cv::countNonZero(filled <= 0) > 0) filled = NearestFill(filled);
  return filled;
}

}  // namespace

bool LooksLikeScanLines(const cv::Mat& sparse) {
  CV_Assert(sparse.type() == CV_32FC1);
  constexpr int kReach = 3;
  const auto measured_at = [&](int y, int x) {
    return y >= 0 && y < sparse.rows && x >= 0 && x < sparse.cols && sparse.at<float>(y, x) > 0;
  };
  int64_t measured = 0, in_row = 0, in_column = 0;
  for (int y = 0; y < sparse.rows; ++y) {
    for (int x = 0; x < sparse.cols; ++x) {
      if (sparse.at<float>(y, x) <= 0) continue;
      ++measured;
      bool row = false, column = false;
      for (int d = 1; d <= kReach; ++d) {
        row = row || measured_at(y, x - d) || measured_at(y, x + d);
        column = column || measured_at(y - d, x) || measured_at(y + d, x);
      }
      in_row += row;
      in_column += column;
    }
  }
  // Lines: most points have a neighbour along their row, and far more often than across it
  // (random points are isotropic), or nearly all do (a dense map, where either pipeline does).
  const bool mostly_in_rows = 2 * in_row > measured;
  return mostly_in_rows && (in_row > 2 * in_column || 10 * in_row > 9 * measured);
}

cv::Mat ClassicalFill(const cv::Mat& sparse, const ClassicalFillOptions& options) {
  CV_Assert(sparse.type() == CV_32FC1);
  if (cv::countNonZero(sparse > 0) == 0) return cv::Mat(sparse.size(), CV_32FC1, cv::Scalar(0));
  const bool scattered = options.nearest_for_scattered_points && !LooksLikeScanLines(sparse);
  cv::Mat filled = scattered ? NearestFill(sparse) : FillScanLines(sparse, options);
  if (options.median_blur) cv::medianBlur(filled, filled, 5);
  return filled;
}

}  // namespace depth
