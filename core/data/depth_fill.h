// Classical dense fills of a sparse depth map (CPU, no learning): the baselines completion models
// must beat, and the prior the completion network corrects (core/model/depth_net.h).
#pragma once

#include <opencv2/core.hpp>

namespace depth {

// Each empty pixel takes the depth of the nearest input pixel (Euclidean distance).
cv::Mat NearestFill(const cv::Mat& sparse);

struct ClassicalFillOptions {
  // Depths are inverted as max_depth - d for the morphology, so that dilation lets the nearest
  // surface win where several meet (Ku et al. 2018).
  float max_depth_m = 100.0f;
  // Columns: empty runs up to this fraction of the image height between two measured pixels are
  // interpolated linearly in inverse depth (scan lines leave horizontal gaps); longer ones, and the
  // part above the highest and below the lowest measurement, take the nearest measurement.
  double max_interpolated_gap = 0.25;
  bool median_blur = true;
  // Scattered points (not LooksLikeScanLines): nearest fill, then the median blur. Off: the line
  // pipeline for every input (the prior of completion models whose config does not ask for this).
  bool nearest_for_scattered_points = true;
};

// Whether the measured pixels lie along scan lines (most have another one in their row at most three
// columns away, and far more often than in their column) rather than scattered (random points).
bool LooksLikeScanLines(const cv::Mat& sparse);

// The morphological fill of Ku, Harakeh and Waslander, "In Defense of Classical Image Processing:
// Fast Depth Completion on the CPU" (CRV 2018), adapted to any resolution and to LiDAR line patterns:
// invert, dilate with a diamond kernel, close small holes, fill each column between its
// measurements, fill what is left from the nearest measurement, median blur, invert back.
// Scattered points (not LooksLikeScanLines) get nearest fill and the median blur instead
// (nearest_for_scattered_points): the column step would stretch a column's one or two points over
// the whole column.
// sparse: CV_32FC1 metres, 0 = missing. Returns a CV_32FC1 map with every pixel > 0, or an all-zero
// map when the input has no valid pixel.
cv::Mat ClassicalFill(const cv::Mat& sparse, const ClassicalFillOptions& options = {});

}  // namespace depth
