// Line plots as images (OpenCV drawing): the accumulated-average-RMSE figure of depth_eval.
#pragma once

#include <opencv2/core.hpp>

#include <string>
#include <vector>

namespace depth {

struct PlotSeries {
  std::string label;
  std::vector<double> y;  // x = index
};

// A white-background plot with axes, ticks, labels and a legend. CV_8UC3 BGR.
cv::Mat LinePlot(const std::vector<PlotSeries>& series, const std::string& title, const std::string& x_label,
                 const std::string& y_label, int width = 900, int height = 500);

}  // namespace depth
