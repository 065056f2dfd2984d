// Metric depth over gRPC: the client camera, and the online scale of self-supervised sessions from
// sparse depth, odometry and the camera height.
// In-process depth server on port 0, a real gRPC client and a real (small, freshly initialised)
// network.
#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <condition_variable>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <mutex>
#include <sstream>
#include <thread>

#include "absl/strings/str_format.h"
#include "client/depth_stream.h"
#include "core/data/lens_camera.h"
#include "core/data/synthetic.h"
#include "core/model/checkpoint.h"
#include "core/model/model_config.h"
#include "core/model/tensors.h"
#include "core/serving/batcher.h"
#include "core/serving/frame_codec.h"
#include "core/serving/session.h"
#include "core/util/crc32.h"
#include "core/util/hmac.h"
#include "depth/v1/depth_service.grpc.pb.h"
#include "depth/v1/session_state.pb.h"
#include "server/server_runtime.h"
#include "tests/server/server_fixture.h"
#include "tests/serving_test_util.h"
#include "tests/test_data.h"

namespace depth {
namespace {
namespace fs = std::filesystem;

// SessionOptions.camera is used: a supervised (metric, monocular) model answering for a camera with
// twice the training focal length in x and 1.5 times in y sees the frame through its own camera (the
// frame resampled to the trained focal length, padded to the trained field of view), exactly as it
// answers that view sent without a camera, mapped back onto the frame's pixels; the model's own
// camera changes nothing.
TEST_F(ServerTest, ClientCameraIsSeenThroughTheModelsOwnCamera) {
  const fs::path models = *dir_ / "models_camera";
  fs::create_directories(models);
  WriteModel(models, "selfsup", v1::SELF_SUPERVISED, "v1");  // the fixture's default model
  WriteModel(models, "supervised", v1::SUPERVISED, "s1");
  v1::ServerConfig config;
  config.set_model_dir(models.string());
  StartServer(config);
  cv::Mat rgb = cv::imdecode(std::vector<uchar>((*frames_)[0].begin(), (*frames_)[0].end()), cv::IMREAD_COLOR);
  cv::resize(rgb, rgb, cv::Size(96, 64), 0, 0, cv::INTER_AREA);  // the model's aspect
  auto png_of = [](const cv::Mat& image) {
    std::vector<uchar> png;
    cv::imencode(".png", image, png);
    return std::string(png.begin(), png.end());
  };
  auto depth_for = [&](const std::string& png, float fx, float fy) {
    v1::StreamRequest open = Open("supervised");
    if (fx > 0) {
      auto* cam = open.mutable_open()->mutable_options()->mutable_camera();
      cam->set_fx_norm(fx);
      cam->set_fy_norm(fy);
      cam->set_cx_norm(0.5f);
      cam->set_cy_norm(0.5f);
    }
    grpc::ClientContext ctx;
    v1::SessionInfo info;
    auto s = OpenStream(&ctx, &info, open);
    EXPECT_TRUE(s->Write(FrameRequest(0, png)));
    v1::StreamResponse r;
    EXPECT_TRUE(s->Read(&r));
    s->WritesDone();
    EXPECT_TRUE(s->Finish().ok());
    return Floats(r.depth());
  };
  const std::vector<float> own = depth_for(png_of(rgb), 0, 0);
  const std::vector<float> same = depth_for(png_of(rgb), 0.58f, 1.92f);
  const std::vector<float> longer = depth_for(png_of(rgb), 1.16f, 2.88f);
  ASSERT_EQ(own.size(), longer.size());
  EXPECT_LT(MaxDiff(own, same), 1e-5);
  // The view the server builds, built here and sent without a camera.
  const LensCamera lens{1.16, 2.88, 0.5, 0.5};
  const CameraIntrinsics trained = LensCamera{0.58, 1.92, 0.5, 0.5}.At(96, 64);
  absl::StatusOr<FrameRectifier> view = FrameRectifier::ToCamera(lens, 96, 64, trained);
  ASSERT_TRUE(view.ok()) << view.status();
  cv::Mat canonical;
  cv::resize(view->Apply(rgb), canonical, cv::Size(96, 64), 0, 0, cv::INTER_AREA);
  const std::vector<float> seen = depth_for(png_of(canonical), 0, 0);
  const cv::Mat back = FrameRectifier::MapBack(cv::Mat(64, 96, CV_32FC1, const_cast<float*>(seen.data())).clone(),
                                               view->AnswerMapFor(view->BackMap(cv::Size(96, 64)), {96, 64}));
  double worst = 0;
  for (size_t i = 0; i < longer.size(); ++i) {
    ASSERT_TRUE(std::isfinite(longer[i])) << "a longer lens's frame lies inside the model's view: all seen";
    worst = std::max<double>(worst, std::abs(longer[i] - back.at<float>(static_cast<int>(i))));
  }
  EXPECT_LT(worst, 1e-5);
  EXPECT_GT(MaxDiff(own, longer), 1e-3) << "the longer lens was not seen differently";
}

// A self-supervised session that sends sparse depth answers metric depth and says how;
// without evidence the answer says NONE and metric false.
TEST_F(ServerTest, SelfSupervisedSessionsGetAMetricScaleFromSparseDepth) {
  StartServer(v1::ServerConfig());
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info, Open(""));
  ASSERT_FALSE(info.metric()) << "a self-supervised model";
  v1::StreamResponse r;
  ASSERT_TRUE(s->Write(FrameRequest(0, (*frames_)[0])));
  ASSERT_TRUE(s->Read(&r));
  EXPECT_EQ(r.depth().scale().source(), v1::SCALE_SOURCE_NONE) << "no sparse depth, no camera height";
  EXPECT_FALSE(r.depth().metric());
  v1::StreamRequest frame = FrameRequest(1, (*frames_)[1]);
  for (int i = 0; i < 60; ++i) {
    auto* p = frame.mutable_frame()->mutable_sparse()->mutable_points()->add_points();
    p->set_u(static_cast<float>(5 + (i * 17) % 80));
    p->set_v(static_cast<float>(30 + (i * 7) % 30));
    p->set_depth_m(9.0f);
  }
  ASSERT_TRUE(s->Write(frame));
  ASSERT_TRUE(s->Read(&r));
  EXPECT_EQ(r.depth().scale().source(), v1::SCALE_SPARSE);
  EXPECT_TRUE(r.depth().metric());
  // One frame of agreeing points: confidence grows by about a tenth per such frame (tracker memory 10).
  EXPECT_GT(r.depth().scale().confidence(), 0.05);
  EXPECT_LE(r.depth().scale().confidence(), 0.1);
  EXPECT_GT(r.depth().scale().value(), 0);
  s->WritesDone();
  EXPECT_TRUE(s->Finish().ok());
}

// Odometry: self-supervised models say they take it (ModelInfo.odometry), metric ones do not;
// a session sending its odometer with consecutive frames of a synthetic drive gets SCALE_ODOMETRY from
// the second frame on (the motion found by aligning the frames), and an odometer that goes backwards is
// INVALID_ARGUMENT naming the field.
TEST_F(ServerTest, SelfSupervisedSessionsGetAMetricScaleFromOdometry) {
  const fs::path models = *dir_ / "models_odometry";
  fs::create_directories(models);
  WriteModel(models, "selfsup", v1::SELF_SUPERVISED, "o1");
  WriteModel(models, "sup", v1::SUPERVISED, "s1");
  v1::ServerConfig config;
  config.set_model_dir(models.string());
  StartServer(config);
  for (const char* name : {"selfsup", "sup"}) {
    grpc::ClientContext ctx;
    v1::GetModelInfoRequest req;
    req.set_model(name);
    v1::ModelInfo info;
    ASSERT_TRUE(stub_->GetModelInfo(&ctx, req, &info).ok());
    EXPECT_EQ(info.odometry(), std::string(name) == "selfsup") << name;
  }
  const auto with_odometer = [](int64_t index, double odometer) {
    v1::StreamRequest r = FrameRequest(index, (*frames_)[static_cast<size_t>(index)]);
    r.mutable_frame()->set_odometer_m(odometer);
    r.mutable_frame()->set_timestamp_s(0.1 * static_cast<double>(index));
    return r;
  };
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info, Open(""));
  v1::StreamResponse r;
  ASSERT_TRUE(s->Write(with_odometer(0, 50.0)));
  ASSERT_TRUE(s->Read(&r));
  EXPECT_EQ(r.depth().scale().source(), v1::SCALE_SOURCE_NONE) << "one frame: no motion yet";
  EXPECT_FALSE(r.depth().metric());
  ASSERT_TRUE(s->Write(with_odometer(1, 51.2)));
  ASSERT_TRUE(s->Read(&r));
  EXPECT_EQ(r.depth().scale().source(), v1::SCALE_ODOMETRY);
  EXPECT_TRUE(r.depth().metric());
  EXPECT_GT(r.depth().scale().value(), 0);
  EXPECT_GT(r.depth().scale().confidence(), 0.05);
  ExpectStreamError(s.get(), &ctx, with_odometer(2, 51.0), grpc::StatusCode::INVALID_ARGUMENT,
                    "frame.odometer_m 51 goes backwards");
  server_.reset();
}

// The camera-height scale end to end: the shipped self-supervised model on real frames of
// the KITTI camera, 1.65 m above the road. The level road is found in most frames (depth_eval: all
// 78 of this drive's); from the first of them on, answers are metric from SCALE_CAMERA_HEIGHT with a
// plausible scale, before it they say no source and not metric.
TEST_F(ServerTest, ACameraHeightSessionOnRealFramesGetsAScaleFromTheRoad) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  const fs::path models = *dir_ / "models_shipped";
  fs::create_directories(models);
  fs::copy_file(fs::path(DEPTH_SOURCE_DIR) / "deploy" / "models" / "selfsup-recurrent.ckpt", models / "selfsup.ckpt");
  v1::ServerConfig config;
  config.set_model_dir(models.string());
  StartServer(config);
  v1::StreamRequest open = Open("");
  open.mutable_open()->mutable_options()->set_camera_height_m(1.65);
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info, open);
  int from_road = 0;
  for (int i = 0; i < 8; ++i) {
    const std::string path = testing_data::SharedDriveDir() + "/image_02/data/" + absl::StrFormat("%010d.png", i);
    std::ifstream in(path, std::ios::binary);
    const std::string png((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
    ASSERT_FALSE(png.empty()) << "cannot read " << path;
    ASSERT_TRUE(s->Write(FrameRequest(i, png)));
    v1::StreamResponse r;
    ASSERT_TRUE(s->Read(&r));
    const v1::MetricScale& scale = r.depth().scale();
    if (scale.source() == v1::SCALE_CAMERA_HEIGHT) {
      ++from_road;
      EXPECT_TRUE(r.depth().metric()) << "frame " << i;
      EXPECT_GT(scale.value(), 0.1) << "frame " << i;
      EXPECT_LT(scale.value(), 100.0) << "frame " << i;
      EXPECT_GT(scale.confidence(), 0.0) << "frame " << i;
    } else {
      EXPECT_EQ(scale.source(), v1::SCALE_SOURCE_NONE) << "frame " << i;
      EXPECT_EQ(from_road, 0) << "frame " << i << ": the road's scale, once found, stays";
      EXPECT_FALSE(r.depth().metric()) << "frame " << i;
    }
  }
  EXPECT_GE(from_road, 4) << "the road in fewer than half of 8 real frames";
  s->WritesDone();
  EXPECT_TRUE(s->Finish().ok());
}

}  // namespace
}  // namespace depth
