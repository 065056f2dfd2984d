// Sessions with a camera: frames reach the network through the model's own camera (undistorted,
// resampled to the focal length it trained with, cropped or padded to its field of view, the hood
// never shown) and answers come back on the frame's pixels, NaN where the network saw nothing.
#include <gtest/gtest.h>

#include <cmath>

#include "tests/server/server_fixture.h"

namespace depth {
namespace {

// A 16:9 frame (the tiny model's input is 96x64, aspect 1.5).
std::string WideFrame() {
  cv::Mat rgb(216, 384, CV_8UC3);
  cv::randu(rgb, cv::Scalar::all(0), cv::Scalar::all(255));
  cv::GaussianBlur(rgb, rgb, cv::Size(9, 9), 3);
  return Png(rgb);
}

class CanonicalCameraTest : public ServerTest {
 protected:
  // One frame on a session of its own; its float32 answer.
  std::vector<float> StreamOneFrame(const v1::StreamRequest& open, const std::string& png, v1::StreamResponse* out) {
    grpc::ClientContext ctx;
    auto s = stub_->StreamDepth(&ctx);
    EXPECT_TRUE(s->Write(open));
    v1::StreamResponse r;
    EXPECT_TRUE(s->Read(&r));
    v1::StreamRequest frame;
    frame.mutable_frame()->set_frame_index(0);
    frame.mutable_frame()->mutable_image()->set_png(png);
    EXPECT_TRUE(s->Write(frame));
    EXPECT_TRUE(s->Read(out));
    s->WritesDone();
    EXPECT_TRUE(s->Finish().ok());
    std::vector<float> v(out->depth().data().size() / 4);
    std::memcpy(v.data(), out->depth().data().data(), v.size() * 4);
    return v;
  }
};

TEST_F(CanonicalCameraTest, ACameraSessionSeesItsFrameUnsquashedAndIsAnsweredOnTheFramesPixels) {
  StartServer();
  const std::string png = WideFrame();
  v1::StreamRequest plain = Open();
  v1::StreamResponse squashed;
  const std::vector<float> all = StreamOneFrame(plain, png, &squashed);
  ASSERT_EQ(squashed.depth().width(), 384);
  for (float d : all) ASSERT_TRUE(std::isfinite(d)) << "without a camera every pixel is answered";

  v1::StreamRequest open = Open();
  v1::CameraIntrinsics* c = open.mutable_open()->mutable_options()->mutable_camera();
  c->set_fx_norm(0.9f);
  c->set_fy_norm(1.6f);
  c->set_cx_norm(0.5f);
  c->set_cy_norm(0.5f);
  c->add_distortion(-0.2f);
  c->set_ignore_bottom_norm(0.1f);  // 21.6 rows of hood
  v1::StreamResponse answer;
  const std::vector<float> depth = StreamOneFrame(open, png, &answer);
  ASSERT_EQ(answer.depth().width(), 384);
  ASSERT_EQ(answer.depth().height(), 216);
  auto at = [&](int u, int v) { return depth[static_cast<size_t>(v) * 384 + u]; };
  // The model trained with KITTI's camera (fx_norm 0.58, fy_norm 1.92 at its 96x64 input): at this
  // lens's focal length its view is wider than the frame (every column seen, padded beyond them) and
  // narrower in height (the top rows unseen), and it never looks into the hood.
  EXPECT_TRUE(std::isnan(at(192, 210))) << "the hood";
  EXPECT_TRUE(std::isnan(at(192, 2))) << "a row above the model's field of view";
  EXPECT_TRUE(std::isfinite(at(5, 100))) << "a column inside the model's wider view";
  EXPECT_TRUE(std::isfinite(at(378, 100))) << "a column inside the model's wider view";
  EXPECT_TRUE(std::isfinite(at(192, 100))) << "the centre";
  int seen = 0;
  for (float d : depth) seen += std::isfinite(d) ? 1 : 0;
  const double fraction = static_cast<double>(seen) / depth.size();
  EXPECT_GT(fraction, 0.7);
  EXPECT_LT(fraction, 0.9);
}

TEST_F(CanonicalCameraTest, ACameraWithLensButNoIntrinsicsIsRefusedNamingTheField) {
  StartServer();
  v1::StreamRequest open = Open();
  open.mutable_open()->mutable_options()->mutable_camera()->add_distortion(-0.2f);
  grpc::ClientContext ctx;
  auto s = stub_->StreamDepth(&ctx);
  ExpectStreamError(s.get(), &ctx, open, grpc::StatusCode::INVALID_ARGUMENT, "need the intrinsics");
}

}  // namespace
}  // namespace depth
