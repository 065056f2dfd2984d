#include "core/eval/plot.h"

#include <opencv2/imgproc.hpp>

#include <algorithm>
#include <cmath>

#include "absl/strings/str_format.h"

namespace depth {
namespace {

// A "nice" tick step (1, 2 or 5 x 10^k) giving about `target` ticks over `range`.
double TickStep(double range, int target) {
  const double raw = range / std::max(1, target);
  const double mag = std::pow(10.0, std::floor(std::log10(std::max(raw, 1e-12))));
  for (double m : {1.0, 2.0, 5.0, 10.0}) {
    if (raw <= m * mag) return m * mag;
  }
  return 10 * mag;
}

void Text(cv::Mat& img, const std::string& s, cv::Point at, double scale = 0.45, int thickness = 1) {
  cv::putText(img, s, at, cv::FONT_HERSHEY_SIMPLEX, scale, cv::Scalar(30, 30, 30), thickness, cv::LINE_AA);
}

}  // namespace

cv::Mat LinePlot(const std::vector<PlotSeries>& series, const std::string& title, const std::string& x_label,
                 const std::string& y_label, int width, int height) {
  cv::Mat img(height, width, CV_8UC3, cv::Scalar(255, 255, 255));
  const int left = 70, right = 20, top = 40, bottom = 55;
  const cv::Rect area(left, top, width - left - right, height - top - bottom);
  size_t n = 1;
  double lo = 1e300, hi = -1e300;
  for (const PlotSeries& s : series) {
    n = std::max(n, s.y.size());
    for (double v : s.y) {
      if (!std::isfinite(v)) continue;
      lo = std::min(lo, v);
      hi = std::max(hi, v);
    }
  }
  if (lo > hi) lo = 0, hi = 1;
  if (hi - lo < 1e-9) hi = lo + 1;
  const double pad = 0.05 * (hi - lo);
  lo = lo >= 0 ? std::max(0.0, lo - pad) : lo - pad;  // data below zero (errors) keeps its sign
  hi += pad;
  auto px = [&](double x) {
    return area.x + static_cast<int>(std::lround(area.width * x / std::max<double>(1, n - 1)));
  };
  auto py = [&](double y) {
    return area.y + area.height - static_cast<int>(std::lround(area.height * (y - lo) / (hi - lo)));
  };

  // Grid and ticks.
  const double ystep = TickStep(hi - lo, 6);
  for (double y = std::ceil(lo / ystep) * ystep; y <= hi + 1e-9; y += ystep) {
    cv::line(img, {area.x, py(y)}, {area.x + area.width, py(y)}, cv::Scalar(225, 225, 225), 1);
    Text(img, absl::StrFormat("%g", std::round(y / ystep) * ystep), {8, py(y) + 5});
  }
  const double xstep = TickStep(static_cast<double>(n - 1), 10);
  for (double x = 0; x <= static_cast<double>(n - 1) + 1e-9; x += xstep) {
    cv::line(img, {px(x), area.y + area.height}, {px(x), area.y + area.height + 5}, cv::Scalar(80, 80, 80), 1);
    Text(img, absl::StrFormat("%g", x), {px(x) - 8, area.y + area.height + 20});
  }
  cv::rectangle(img, area, cv::Scalar(80, 80, 80), 1);
  Text(img, title, {left, 25}, 0.6, 1);
  Text(img, x_label, {area.x + area.width / 2 - 40, height - 12});
  Text(img, y_label, {8, top - 10});

  static const cv::Scalar kColours[] = {{180, 119, 31},  {14, 127, 255}, {44, 160, 44},   {40, 39, 214},
                                        {189, 103, 148}, {75, 86, 140},  {194, 119, 227}, {127, 127, 127}};
  for (size_t k = 0; k < series.size(); ++k) {
    const cv::Scalar c = kColours[k % 8];
    const std::vector<double>& y = series[k].y;
    for (size_t i = 1; i < y.size(); ++i) {
      if (!std::isfinite(y[i - 1]) || !std::isfinite(y[i])) continue;
      cv::line(img, {px(static_cast<double>(i - 1)), py(y[i - 1])}, {px(static_cast<double>(i)), py(y[i])}, c, 2,
               cv::LINE_AA);
    }
    if (y.size() == 1) cv::circle(img, {px(0), py(y[0])}, 3, c, -1);
    const int ly = top + 20 + 20 * static_cast<int>(k);
    cv::line(img, {area.x + area.width - 230, ly - 4}, {area.x + area.width - 205, ly - 4}, c, 3);
    Text(img, series[k].label, {area.x + area.width - 200, ly});
  }
  return img;
}

}  // namespace depth
