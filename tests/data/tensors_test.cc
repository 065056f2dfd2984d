// core/model/tensors.h PrepareModelInput: the one model-input path of training, evaluation and
// serving resizes sparse depth as training does (nearest point wins, RasterizePoints rounding).
#include "core/model/tensors.h"

#include <gtest/gtest.h>

#include <opencv2/imgproc.hpp>

#include "core/data/frame.h"

namespace depth {
namespace {

TEST(PrepareModelInput, SparseDepthIsReRasterisedAsTrainingDoes) {
  cv::Mat rgb(40, 80, CV_8UC3, cv::Scalar(10, 20, 30));
  cv::Mat sparse(40, 80, CV_32FC1, cv::Scalar(0));
  sparse.at<float>(10, 21) = 7.0f;  // both land on network pixel (row 5, col 10): round(10.5) = 10, half to even
  sparse.at<float>(10, 20) = 5.0f;
  sparse.at<float>(39, 79) = 30.0f;
  const ModelInput input = PrepareModelInput(rgb, sparse, 40, 20);
  ASSERT_EQ(input.image.sizes(), (std::vector<int64_t>{3, 20, 40}));
  ASSERT_EQ(input.sparse.sizes(), (std::vector<int64_t>{1, 20, 40}));
  EXPECT_NEAR(input.image[0][0][0].item<float>(), 10 / 255.0f, 1e-6);
  EXPECT_FLOAT_EQ(input.sparse[0][5][10].item<float>(), 5.0f) << "the nearest point wins";
  EXPECT_EQ(input.sparse.gt(0).sum().item<int64_t>(), 1) << "the corner point rounds off the image (40 -> col 40)";

  // Exactly what training's ResizeFrame gives for the same points.
  Frame frame;
  frame.rgb = rgb;
  frame.camera.width = 80;
  frame.camera.height = 40;
  frame.lidar = {{21, 10, 7.0f}, {20, 10, 5.0f}, {79, 39, 30.0f}};
  frame.depth = sparse;
  const Frame resized = ResizeFrame(frame, 40, 20);
  EXPECT_TRUE(torch::equal(input.sparse, MapToTensor(resized.depth)));
  EXPECT_TRUE(torch::equal(input.image, ImageToTensor(resized.rgb)));

  const ModelInput camera_only = PrepareModelInput(rgb, cv::Mat(), 40, 20);
  EXPECT_FALSE(camera_only.sparse.defined());
}

// A JPEG decoded at half size (core/serving/frame_codec.h) comes with sparse depth at the camera's full
// size: the points are rasterised from their own size, the colour resized from the smaller image.
TEST(PrepareModelInput, AnImageSmallerThanItsSparseDepthGivesTheSameSparseInput) {
  cv::Mat rgb(40, 80, CV_8UC3);
  cv::randu(rgb, 0, 255);
  cv::Mat sparse(40, 80, CV_32FC1, cv::Scalar(0));
  sparse.at<float>(10, 21) = 7.0f;
  sparse.at<float>(10, 20) = 5.0f;
  sparse.at<float>(30, 61) = 12.0f;
  cv::Mat half;
  cv::resize(rgb, half, cv::Size(40, 20), 0, 0, cv::INTER_AREA);
  const ModelInput whole = PrepareModelInput(rgb, sparse, 20, 10);
  const ModelInput reduced = PrepareModelInput(half, sparse, 20, 10);
  EXPECT_TRUE(torch::equal(reduced.sparse, whole.sparse));
  EXPECT_EQ(reduced.sparse.gt(0).sum().item<int64_t>(), 2);
  cv::Mat expected;
  cv::resize(half, expected, cv::Size(20, 10), 0, 0, cv::INTER_AREA);
  EXPECT_TRUE(torch::equal(reduced.image, ImageToTensor(expected)));
  const ModelInput at_network_size = PrepareModelInput(half, sparse, 40, 20);
  EXPECT_TRUE(torch::equal(at_network_size.image, ImageToTensor(half))) << "no resize at the network's size";
  EXPECT_EQ(at_network_size.sparse.gt(0).sum().item<int64_t>(), 2) << "(10, 20) and (10, 21) meet at (5, 10)";
}

}  // namespace
}  // namespace depth
