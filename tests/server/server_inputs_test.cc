// Bad inputs over gRPC: every frame and option error named, oversized messages, JPEG frames decoded at
// the scale the model needs.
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

// The PNG with its IHDR width and height replaced (the CRC no longer matches: a decoder that ran
// would fail differently; the server must refuse from the header alone).
std::string WithDeclaredSize(std::string png, uint32_t width, uint32_t height) {
  for (int i = 0; i < 4; ++i) {
    png[static_cast<size_t>(16 + i)] = static_cast<char>((width >> (24 - 8 * i)) & 0xFF);
    png[static_cast<size_t>(20 + i)] = static_cast<char>((height >> (24 - 8 * i)) & 0xFF);
  }
  return png;
}

// A real small JPEG whose SOF segment is patched to declare width x height.
std::string JpegDeclaring(uint16_t width, uint16_t height) {
  cv::Mat img(16, 16, CV_8UC3, cv::Scalar(40, 80, 120));
  std::vector<uchar> out;
  cv::imencode(".jpg", img, out);
  for (size_t i = 2; i + 9 < out.size(); ++i) {
    if (out[i] == 0xFF && out[i + 1] == 0xC0) {
      out[i + 5] = static_cast<uchar>(height >> 8);
      out[i + 6] = static_cast<uchar>(height & 0xFF);
      out[i + 7] = static_cast<uchar>(width >> 8);
      out[i + 8] = static_cast<uchar>(width & 0xFF);
      break;
    }
  }
  return std::string(out.begin(), out.end());
}

TEST_F(ServerTest, BadInputsGiveClearErrorsAndTheSessionStaysUsable) {
  StartServer();
  struct Case {
    std::function<v1::StreamRequest()> make;
    grpc::StatusCode code;
    std::string text;
  };
  cv::Mat small(32, 48, CV_8UC3, cv::Scalar(10, 20, 30));
  const std::vector<Case> cases = {
      {[] {
         auto r = FrameRequest(1, "");
         r.mutable_frame()->mutable_image()->set_jpeg("not a jpeg");
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "cannot decode"},
      {[&] { return FrameRequest(1, Png(small)); }, grpc::StatusCode::INVALID_ARGUMENT,
       "this session's frames are 192x64"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         auto* p = r.mutable_frame()->mutable_sparse()->mutable_points()->add_points();
         p->set_u(3);
         p->set_v(3);
         p->set_depth_m(std::nanf(""));
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "must be finite"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         auto* p = r.mutable_frame()->mutable_sparse()->mutable_points()->add_points();
         p->set_u(500);
         p->set_v(3);
         p->set_depth_m(5);
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "outside"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         cv::Mat u16(10, 10, CV_16UC1, cv::Scalar(256));
         std::vector<uchar> png;
         cv::imencode(".png", u16, png);
         r.mutable_frame()->mutable_sparse()->set_kitti_png(std::string(png.begin(), png.end()));
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "sparse depth map is 10x10"},
      {[] { return FrameRequest(0, (*frames_)[0]); }, grpc::StatusCode::INVALID_ARGUMENT, "goes backwards"},
      // Overflow: INT64_MAX has no next index (it used to be accepted and wrap the expected index).
      {[] { return FrameRequest(std::numeric_limits<int64_t>::max(), (*frames_)[1]); },
       grpc::StatusCode::INVALID_ARGUMENT, "frame_index 9223372036854775807 outside"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         auto* p = r.mutable_frame()->mutable_sparse()->mutable_points()->add_points();
         p->set_u(1e30f);
         p->set_v(1e30f);
         p->set_depth_m(5);
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "lies outside"},
      // Decompression bombs: the header declares 20000x20000, refused before any pixel is decoded.
      {[] { return FrameRequest(1, WithDeclaredSize((*frames_)[1], 20000, 20000)); },
       grpc::StatusCode::INVALID_ARGUMENT, "declares 20000x20000"},
      {[] {
         auto r = FrameRequest(1, "");
         r.mutable_frame()->mutable_image()->set_jpeg(JpegDeclaring(20000, 20000));
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "declares 20000x20000"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         cv::Mat u16(10, 10, CV_16UC1, cv::Scalar(256));
         std::vector<uchar> png;
         cv::imencode(".png", u16, png);
         r.mutable_frame()->mutable_sparse()->set_kitti_png(
             WithDeclaredSize(std::string(png.begin(), png.end()), 20000, 20000));
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "sparse depth map is 20000x20000"},
      {[] { return Open(); }, grpc::StatusCode::FAILED_PRECONDITION, "second open"},
      // Odometry: every model checks the values, whether or not it uses them.
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         r.mutable_frame()->set_speed_mps(std::nan(""));
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "frame.speed_mps nan"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         r.mutable_frame()->set_speed_mps(200);
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "frame.speed_mps 200 must be in [0, 150]"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         r.mutable_frame()->set_odometer_m(-3);
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "frame.odometer_m -3"},
      {[] {
         auto r = FrameRequest(1, (*frames_)[1]);
         r.mutable_frame()->set_speed_mps(10);
         r.mutable_frame()->set_timestamp_s(std::numeric_limits<double>::infinity());
         return r;
       },
       grpc::StatusCode::INVALID_ARGUMENT, "frame.timestamp_s inf"},
  };
  for (const Case& c : cases) {
    grpc::ClientContext ctx;
    v1::SessionInfo info;
    auto s = OpenStream(&ctx, &info);
    Send(s.get(), 0, 1);
    ExpectStreamError(s.get(), &ctx, c.make(), c.code, c.text);
    // The session survives: resume it and continue.
    grpc::ClientContext ctx2;
    v1::StreamRequest resume;
    resume.mutable_resume()->set_session_id(info.session_id());
    resume.mutable_resume()->set_resume_token(info.resume_token());
    v1::SessionInfo resumed;
    auto s2 = OpenStream(&ctx2, &resumed, resume);
    Send(s2.get(), 1, 2);
    s2->WritesDone();
    EXPECT_TRUE(s2->Finish().ok()) << c.text;
  }
  {  // a frame before the session is opened
    grpc::ClientContext ctx;
    auto s = stub_->StreamDepth(&ctx);
    ExpectStreamError(s.get(), &ctx, FrameRequest(0, (*frames_)[0]), grpc::StatusCode::FAILED_PRECONDITION,
                      "before the session");
  }
  {  // unknown session
    grpc::ClientContext ctx;
    auto s = stub_->StreamDepth(&ctx);
    v1::StreamRequest resume;
    resume.mutable_resume()->set_session_id("0123456789abcdef0123456789abcdef");
    ExpectStreamError(s.get(), &ctx, resume, grpc::StatusCode::NOT_FOUND, "unknown session");
  }
  {  // unknown model
    grpc::ClientContext ctx;
    auto s = stub_->StreamDepth(&ctx);
    ExpectStreamError(s.get(), &ctx, Open("nope"), grpc::StatusCode::NOT_FOUND, "unknown model");
  }
  {  // a completion model without sparse input
    grpc::ClientContext ctx;
    v1::SessionInfo info;
    auto s = OpenStream(&ctx, &info, Open("completion"));
    EXPECT_TRUE(info.metric());
    ExpectStreamError(s.get(), &ctx, FrameRequest(0, (*frames_)[0]), grpc::StatusCode::INVALID_ARGUMENT,
                      "needs sparse depth");
  }
}

// Every field of the open message is checked before a session exists, for streams and for
// CreateSession; an output size that used to make the encoder throw on a worker thread (and abort
// the process) is refused, and the server keeps serving.
TEST_F(ServerTest, InvalidSessionOptionsAreRefusedBeforeTheSessionExists) {
  StartServer();
  struct Case {
    std::function<void(v1::SessionOptions*)> edit;
    std::string text;
  };
  // Intrinsics with the given fx, fy, cx (cy centred).
  auto camera = [](float fx, float fy, float cx) {
    return [=](v1::SessionOptions* o) {
      o->mutable_camera()->set_fx_norm(fx);
      o->mutable_camera()->set_fy_norm(fy);
      o->mutable_camera()->set_cx_norm(cx);
      o->mutable_camera()->set_cy_norm(0.5f);
    };
  };
  const std::vector<Case> cases = {
      {[](v1::SessionOptions* o) { o->set_output_width(1000000000); }, "options.output_width 1000000000"},
      {[](v1::SessionOptions* o) { o->set_output_height(-3); }, "options.output_height -3"},
      {[](v1::SessionOptions* o) { o->set_queue_policy(static_cast<v1::QueuePolicy>(9)); }, "options.queue_policy 9"},
      {[](v1::SessionOptions* o) { o->set_format(static_cast<v1::DepthFormat>(99)); }, "options.format 99"},
      {camera(std::nanf(""), 1.9f, 0.5f), "options.camera.fx_norm is not finite"},
      {camera(0.58f, 0.0f, 0.5f), "options.camera.fy_norm 0"},
      {camera(-0.58f, 1.9f, 0.5f), "options.camera.fx_norm -0.58"},
      {camera(0.58f, 1.9f, 1.5f), "options.camera.cx_norm 1.5 puts the principal point outside"},
      {[](v1::SessionOptions* o) { o->set_camera_height_m(-1.65); }, "options.camera_height_m -1.65"},
      {[](v1::SessionOptions* o) { o->set_camera_height_m(std::nan("")); }, "options.camera_height_m nan"},
      {[](v1::SessionOptions* o) { o->set_camera_pitch_deg(45); }, "options.camera_pitch_deg 45 must be in [-30, 30]"},
      {[](v1::SessionOptions* o) { o->set_camera_pitch_deg(std::nan("")); }, "options.camera_pitch_deg nan"},
  };
  for (const Case& c : cases) {
    v1::StreamRequest open = Open();
    c.edit(open.mutable_open()->mutable_options());
    grpc::ClientContext ctx;
    auto s = stub_->StreamDepth(&ctx);
    ExpectStreamError(s.get(), &ctx, open, grpc::StatusCode::INVALID_ARGUMENT, c.text);
    grpc::ClientContext unary;
    v1::CreateSessionRequest create;
    *create.mutable_options() = open.open().options();
    v1::SessionInfo info;
    grpc::Status st = stub_->CreateSession(&unary, create, &info);
    EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << c.text;
    EXPECT_NE(st.error_message().find(c.text), std::string::npos) << st.error_message();
  }
  {  // Predict with an unknown format is refused before inference.
    grpc::ClientContext ctx;
    v1::PredictRequest req;
    *req.mutable_frame() = FrameRequest(0, (*frames_)[0]).frame();
    req.set_format(static_cast<v1::DepthFormat>(42));
    v1::DepthFrame out;
    grpc::Status st = stub_->Predict(&ctx, req, &out);
    EXPECT_EQ(st.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
    EXPECT_NE(st.error_message().find("format 42"), std::string::npos) << st.error_message();
  }
  // The largest allowed output size works, and the server still serves a plain stream.
  v1::StreamRequest open = Open();
  open.mutable_open()->mutable_options()->set_output_width(4096);
  open.mutable_open()->mutable_options()->set_output_height(8);
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info, open);
  ASSERT_TRUE(s->Write(FrameRequest(0, (*frames_)[0])));
  v1::StreamResponse r;
  ASSERT_TRUE(s->Read(&r));
  EXPECT_EQ(r.depth().width(), 4096);
  EXPECT_EQ(r.depth().height(), 8);
  s->WritesDone();
  EXPECT_TRUE(s->Finish().ok());
}

TEST_F(ServerTest, OversizedMessageIsRefused) {
  v1::ServerConfig c;
  c.set_max_message_bytes(20000);
  StartServer(c);
  grpc::ClientContext ctx;
  v1::SessionInfo info;
  auto s = OpenStream(&ctx, &info);
  v1::StreamRequest big = FrameRequest(0, std::string(50000, 'x'));
  s->Write(big);
  v1::StreamResponse r;
  while (s->Read(&r)) {
  }
  EXPECT_EQ(s->Finish().error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
}

// A JPEG four times the model's 96x64 input decodes at 1/4 (core/serving/frame_codec.h) unless the
// config asks for whole decoding; either way the answer has the frame's own size and nearly the
// same depth.
TEST_F(ServerTest, AJpegFourTimesTheModelInputDecodesReducedAndIsAnsweredAtItsOwnSize) {
  SyntheticOptions o;
  o.width = 384;
  o.height = 256;
  o.num_frames = 1;
  o.seed = 4;
  cv::Mat bgr;
  cv::cvtColor(SyntheticSequence::Create(o).value()->LoadFrame(0)->rgb, bgr, cv::COLOR_RGB2BGR);
  std::vector<uchar> jpeg;
  ASSERT_TRUE(cv::imencode(".jpg", bgr, jpeg, {cv::IMWRITE_JPEG_QUALITY, 95}));
  const auto answer = [&](bool full_size) {
    v1::ServerConfig c;
    c.set_full_size_jpeg_decode(full_size);
    StartServer(c);
    grpc::ClientContext ctx;
    v1::SessionInfo info;
    auto s = OpenStream(&ctx, &info);
    v1::StreamRequest r;
    r.mutable_frame()->set_frame_index(0);
    r.mutable_frame()->mutable_image()->set_jpeg(std::string(jpeg.begin(), jpeg.end()));
    EXPECT_TRUE(s->Write(r));
    v1::StreamResponse response;
    EXPECT_TRUE(s->Read(&response));
    EXPECT_EQ(response.depth().width(), 384);
    EXPECT_EQ(response.depth().height(), 256);
    s->WritesDone();
    EXPECT_TRUE(s->Finish().ok());
    server_.reset();
    return Floats(response.depth());
  };
  const std::vector<float> reduced = answer(false), whole = answer(true);
  ASSERT_EQ(reduced.size(), 384u * 256u);
  ASSERT_EQ(whole.size(), reduced.size());
  std::vector<double> relative;
  for (size_t i = 0; i < whole.size(); ++i) relative.push_back(std::abs(reduced[i] - whole[i]) / whole[i]);
  std::sort(relative.begin(), relative.end());
  EXPECT_GT(relative.back(), 0.0) << "the option decides how the frame is decoded";
  EXPECT_LT(relative[relative.size() / 2], 0.02) << "median relative difference";
}

// JPEG frames decode through libjpeg straight to RGB at the reduced scale: the pixels OpenCV's
// reduced decode gives (the same library underneath), grey JPEGs as RGB, and a truncated or
// corrupted file is an answer (libjpeg's fill or INVALID_ARGUMENT), never a crash.
TEST(FrameCodec, JpegFramesDecodeToOpenCvsPixelsAndBadOnesAreAnAnswer) {
  cv::Mat bgr(270, 480, CV_8UC3);
  cv::randu(bgr, cv::Scalar::all(0), cv::Scalar::all(255));
  cv::GaussianBlur(bgr, bgr, cv::Size(7, 7), 2);
  std::vector<uchar> bytes;
  ASSERT_TRUE(cv::imencode(".jpg", bgr, bytes, {cv::IMWRITE_JPEG_QUALITY, 95}));
  v1::Image jpeg;
  jpeg.set_jpeg(std::string(bytes.begin(), bytes.end()));
  const depth::CodecLimits limits;
  absl::StatusOr<depth::DecodedImage> reduced = depth::DecodeImage(jpeg, limits, cv::Size(120, 60));
  ASSERT_TRUE(reduced.ok()) << reduced.status();
  ASSERT_EQ(reduced->rgb.size(), cv::Size(120, 68));  // a quarter, rounded up
  EXPECT_EQ(reduced->width, 480);
  cv::Mat want;
  cv::cvtColor(cv::imdecode(bytes, cv::IMREAD_REDUCED_COLOR_4), want, cv::COLOR_BGR2RGB);
  EXPECT_EQ(cv::norm(reduced->rgb, want, cv::NORM_INF), 0);

  cv::Mat grey;
  cv::cvtColor(bgr, grey, cv::COLOR_BGR2GRAY);
  std::vector<uchar> grey_bytes;
  ASSERT_TRUE(cv::imencode(".jpg", grey, grey_bytes));
  jpeg.set_jpeg(std::string(grey_bytes.begin(), grey_bytes.end()));
  absl::StatusOr<depth::DecodedImage> from_grey = depth::DecodeImage(jpeg, limits);
  ASSERT_TRUE(from_grey.ok()) << from_grey.status();
  EXPECT_EQ(from_grey->rgb.type(), CV_8UC3);
  EXPECT_EQ(from_grey->rgb.size(), cv::Size(480, 270));

  for (const size_t keep : {bytes.size() / 2, size_t{400}}) {
    jpeg.set_jpeg(std::string(bytes.begin(), bytes.begin() + static_cast<std::ptrdiff_t>(keep)));
    absl::StatusOr<depth::DecodedImage> truncated = depth::DecodeImage(jpeg, limits, cv::Size(120, 60));
    if (truncated.ok()) {
      EXPECT_EQ(truncated->rgb.size(), cv::Size(120, 68));
    } else {
      EXPECT_EQ(truncated.status().code(), absl::StatusCode::kInvalidArgument);
    }
  }
  std::string scrambled(bytes.begin(), bytes.end());
  for (size_t i = 700; i < scrambled.size(); i += 37) scrambled[i] = static_cast<char>(scrambled[i] ^ 0x5A);
  jpeg.set_jpeg(scrambled);
  absl::StatusOr<depth::DecodedImage> corrupted = depth::DecodeImage(jpeg, limits);
  EXPECT_TRUE(corrupted.ok() || corrupted.status().code() == absl::StatusCode::kInvalidArgument) << corrupted.status();
}

TEST(FrameCodec, JpegReductionIsTheSmallestScaleThatStillCoversTheNetworkInput) {
  EXPECT_EQ(depth::JpegReduction(1242, 375, cv::Size(320, 96)), 2);  // 311 columns at 1/4 would not do
  EXPECT_EQ(depth::JpegReduction(1242, 375, cv::Size(640, 192)), 1);
  EXPECT_EQ(depth::JpegReduction(639, 192, cv::Size(320, 96)), 2) << "libjpeg rounds up: 320 columns";
  EXPECT_EQ(depth::JpegReduction(637, 192, cv::Size(320, 96)), 1);
  EXPECT_EQ(depth::JpegReduction(2560, 768, cv::Size(320, 96)), 8);
  EXPECT_EQ(depth::JpegReduction(2560, 768, cv::Size()), 1) << "no network size: the whole image";
}

// A real KITTI JPEG frame (1242x375) for the shipped 320x96 input decodes at half size: the model
// sees nearly the same input, and the answer keeps the frame's own size.
TEST(FrameCodec, AJpegTwiceTheNetworkInputDecodesAtHalfSizeAndKeepsItsOwnSize) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  std::ifstream file(testing_data::TrainingDriveDir() + "/image_02/data/0000000000.jpg", std::ios::binary);
  ASSERT_TRUE(file) << "needs the shared KITTI drive 0005";
  v1::Image jpeg;
  jpeg.set_jpeg(std::string(std::istreambuf_iterator<char>(file), {}));
  const depth::CodecLimits limits;
  auto whole = depth::DecodeImage(jpeg, limits);
  auto reduced = depth::DecodeImage(jpeg, limits, cv::Size(320, 96));
  ASSERT_TRUE(whole.ok() && reduced.ok()) << whole.status() << reduced.status();
  EXPECT_EQ(whole->rgb.size(), cv::Size(1242, 375));
  EXPECT_EQ(reduced->rgb.size(), cv::Size(621, 188));
  EXPECT_EQ(cv::Size(reduced->width, reduced->height), cv::Size(1242, 375));
  const torch::Tensor a = PrepareModelInput(whole->rgb, cv::Mat(), 320, 96).image;
  const torch::Tensor b = PrepareModelInput(reduced->rgb, cv::Mat(), 320, 96).image;
  const double mean_diff = (a - b).abs().mean().item<double>() * 255;
  EXPECT_LT(mean_diff, 3.0) << "grey levels (measured 2.2)";
  EXPECT_GT(mean_diff, 0.0) << "the reduced decode is a different (DCT-domain) filter";
  std::vector<uchar> png;
  ASSERT_TRUE(cv::imencode(".png", whole->rgb, png));
  v1::Image as_png;
  as_png.set_png(std::string(png.begin(), png.end()));
  auto png_decoded = depth::DecodeImage(as_png, limits, cv::Size(320, 96));
  ASSERT_TRUE(png_decoded.ok()) << png_decoded.status();
  EXPECT_EQ(png_decoded->rgb.size(), cv::Size(1242, 375)) << "a PNG does not scale while decoding";
}

}  // namespace
}  // namespace depth
