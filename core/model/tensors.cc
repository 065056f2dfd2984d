#include "core/model/tensors.h"

#include <opencv2/imgproc.hpp>

#include "core/data/frame.h"

namespace depth {

torch::Tensor ImageToTensor(const cv::Mat& rgb) {
  CV_Assert(rgb.type() == CV_8UC3);
  cv::Mat contiguous = rgb.isContinuous() ? rgb : rgb.clone();
  torch::Tensor hwc = torch::from_blob(contiguous.data, {rgb.rows, rgb.cols, 3}, torch::kUInt8);
  return hwc.permute({2, 0, 1}).to(torch::kFloat32).div_(255.0f).contiguous();
}

torch::Tensor MapToTensor(const cv::Mat& map) {
  cv::Mat f;
  if (map.type() == CV_8UC1) {
    map.convertTo(f, CV_32FC1, 1.0 / 255.0);
  } else {
    CV_Assert(map.type() == CV_32FC1);
    f = map.isContinuous() ? map : map.clone();
  }
  return torch::from_blob(f.data, {1, f.rows, f.cols}, torch::kFloat32).clone();
}

cv::Mat TensorToImage(const torch::Tensor& chw) {
  torch::Tensor hwc =
      chw.detach().to(torch::kCPU).clamp(0, 1).mul(255).round().to(torch::kUInt8).permute({1, 2, 0}).contiguous();
  cv::Mat out(static_cast<int>(hwc.size(0)), static_cast<int>(hwc.size(1)), CV_8UC3);
  std::memcpy(out.data, hwc.data_ptr(), static_cast<size_t>(hwc.numel()));
  return out;
}

cv::Mat TensorToMap(const torch::Tensor& map) {
  torch::Tensor m = map.detach().to(torch::kCPU, torch::kFloat32).contiguous();
  const int h = static_cast<int>(m.size(-2)), w = static_cast<int>(m.size(-1));
  cv::Mat out(h, w, CV_32FC1);
  std::memcpy(out.data, m.data_ptr(), sizeof(float) * static_cast<size_t>(h * w));
  return out;
}

}  // namespace depth

namespace depth {

ModelInput PrepareModelInput(const cv::Mat& rgb, const cv::Mat& sparse, int width, int height) {
  ModelInput input;
  // Colour and points resized apart, as ResizeFrame resizes each: the image may already be smaller
  // than the camera whose pixels the points are in.
  cv::Mat sized = rgb;
  if (rgb.cols != width || rgb.rows != height) cv::resize(rgb, sized, cv::Size(width, height), 0, 0, cv::INTER_AREA);
  input.image = ImageToTensor(sized);
  if (sparse.empty()) return input;
  CV_Assert(sparse.type() == CV_32FC1);
  if (sparse.cols == width && sparse.rows == height) {
    input.sparse = MapToTensor(sparse);
    return input;
  }
  CameraIntrinsics native;  // only the size matters for rasterising
  native.width = sparse.cols;
  native.height = sparse.rows;
  std::vector<ProjectedPoint> points;
  for (int y = 0; y < sparse.rows; ++y) {
    const float* row = sparse.ptr<float>(y);
    for (int x = 0; x < sparse.cols; ++x)
      if (row[x] > 0) points.push_back({static_cast<float>(x), static_cast<float>(y), row[x]});
  }
  input.sparse = MapToTensor(RasterizePoints(points, native, width, height));
  return input;
}

}  // namespace depth
