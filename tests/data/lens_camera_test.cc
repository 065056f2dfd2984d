// Lens cameras: the rectifier's geometry (undistortion, hood, crop), calibration from the shared
// chessboards, validation, and video sources that use them.
#include "core/data/lens_camera.h"

#include <gtest/gtest.h>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <cmath>
#include <filesystem>

#include "core/data/sources.h"
#include "core/train/training_config.h"
#include "tests/test_data.h"

namespace depth {
namespace {

namespace fs = std::filesystem;

LensCamera Udacity() {  // the shared highway camera's published calibration (its README)
  LensCamera c;
  c.fx_norm = 1156.9 / 1280;
  c.fy_norm = 1152.1 / 720;
  c.cx_norm = 666.0 / 1280;
  c.cy_norm = 388.8 / 720;
  c.distortion = {-0.238, -0.085, -0.0008, -0.0001, 0.106};
  c.ignore_bottom_norm = 65.0 / 720;
  return c;
}

// Where OpenCV's model sends the pinhole point (u, v) of `camera` in the distorted frame.
cv::Point2d Distort(const LensCamera& camera, int width, int height, double u, double v) {
  const CameraIntrinsics k = camera.At(width, height);
  const double x = (u - k.cx) / k.fx, y = (v - k.cy) / k.fy, r2 = x * x + y * y;
  const auto& d = camera.distortion;
  const double radial = 1 + d[0] * r2 + d[1] * r2 * r2 + d[4] * r2 * r2 * r2;
  const double xd = x * radial + 2 * d[2] * x * y + d[3] * (r2 + 2 * x * x);
  const double yd = y * radial + d[2] * (r2 + 2 * y * y) + 2 * d[3] * x * y;
  return {xd * k.fx + k.cx, yd * k.fy + k.cy};
}

// An image whose pixels hold their own coordinates: the rectified image then shows, per output
// pixel, where in the input it was sampled (bilinear interpolation of a ramp is exact).
cv::Mat CoordinateImage(int width, int height) {
  cv::Mat image(height, width, CV_32FC2);
  for (int v = 0; v < height; ++v) {
    for (int u = 0; u < width; ++u) image.at<cv::Vec2f>(v, u) = cv::Vec2f(static_cast<float>(u), static_cast<float>(v));
  }
  return image;
}

TEST(FrameRectifier, SamplesWhereTheLensModelSendsEachPinholePixel) {
  const LensCamera camera = Udacity();
  absl::StatusOr<FrameRectifier> r = FrameRectifier::Create(camera, 1280, 720, 320.0 / 96);
  ASSERT_TRUE(r.ok()) << r.status();
  const cv::Mat sampled = r->Apply(CoordinateImage(1280, 720));
  ASSERT_EQ(sampled.cols, r->output_camera().width);
  const CameraIntrinsics k = camera.At(1280, 720), out = r->output_camera();
  for (const auto& [u, v] : std::vector<std::pair<int, int>>{{0, 0}, {640, 190}, {1279, 383}, {100, 300}, {900, 20}}) {
    // A crop: the output's pixel (u, v) is the undistorted frame's pixel shifted by the crop's corner.
    const cv::Point2d want = Distort(camera, 1280, 720, u + k.cx - out.cx, v + k.cy - out.cy);
    const cv::Vec2f got = sampled.at<cv::Vec2f>(v, u);
    EXPECT_NEAR(got[0], want.x, 0.05) << u << "," << v;
    EXPECT_NEAR(got[1], want.y, 0.05) << u << "," << v;
  }
}

TEST(FrameRectifier, CropsToTheAspectAboutThePrincipalPointAboveTheHood) {
  const LensCamera camera = Udacity();
  absl::StatusOr<FrameRectifier> r = FrameRectifier::Create(camera, 1280, 720, 320.0 / 96);
  ASSERT_TRUE(r.ok()) << r.status();
  const CameraIntrinsics& k = r->output_camera();
  EXPECT_EQ(k.width, 1280);
  EXPECT_EQ(k.height, 384);                // 1280 / (320 / 96)
  EXPECT_NEAR(k.fx, 1156.9, 1e-6);         // focal length kept: a crop, not a zoom
  EXPECT_NEAR(k.cy, k.height / 2.0, 1.0);  // centred on the principal point (room above the hood)
  const cv::Mat sampled = r->Apply(CoordinateImage(1280, 720));
  double lowest = 0;
  for (int u = 0; u < sampled.cols; ++u)
    lowest = std::max<double>(lowest, sampled.at<cv::Vec2f>(sampled.rows - 1, u)[1]);
  EXPECT_LT(lowest, 720 - 65) << "the output shows the hood";
}

TEST(FrameRectifier, TooFewRowsAboveTheHoodCropsColumnsInstead) {
  LensCamera camera;
  camera.fx_norm = 0.6;
  camera.fy_norm = 1.9;
  camera.cx_norm = 0.5;
  camera.cy_norm = 0.5;
  camera.ignore_bottom_norm = 0.2;  // 100 rows left of 125
  absl::StatusOr<FrameRectifier> r = FrameRectifier::Create(camera, 400, 125, 320.0 / 96);
  ASSERT_TRUE(r.ok()) << r.status();
  EXPECT_EQ(r->output_camera().height, 100);
  EXPECT_EQ(r->output_camera().width, 333);
  EXPECT_NEAR(r->output_camera().cx, r->output_camera().width / 2.0, 1.0);
  const cv::Mat out = r->Apply(cv::Mat(125, 400, CV_8UC3, cv::Scalar(1, 2, 3)));
  EXPECT_EQ(out.at<cv::Vec3b>(50, 50), cv::Vec3b(1, 2, 3));
}

// Forward (frame -> the model's view) then back (the model's view -> the frame's pixels) is the
// identity where the view sees the frame, at the network's resolution too; unseen pixels are NaN.
TEST(FrameRectifier, AnswersGoBackToThePixelsTheyCameFrom) {
  const LensCamera camera = Udacity();
  absl::StatusOr<FrameRectifier> r = FrameRectifier::Create(camera, 1280, 720, 320.0 / 96);
  ASSERT_TRUE(r.ok()) << r.status();
  std::vector<cv::Mat> xy;
  cv::split(r->Apply(CoordinateImage(1280, 720)), xy);  // the frame's u and v seen at each view pixel
  const cv::Size crop(r->output_camera().width, r->output_camera().height);
  const cv::Mat back = r->BackMap(cv::Size(1280, 720));
  const cv::Mat u = FrameRectifier::MapBack(xy[0], r->AnswerMapFor(back, crop));
  for (const auto& [pu, pv] : std::vector<std::pair<int, int>>{{640, 390}, {100, 250}, {1200, 500}, {700, 560}}) {
    EXPECT_NEAR(u.at<float>(pv, pu), pu, 0.5) << pu << "," << pv;
  }
  cv::Mat small;  // the same view at the network's resolution
  cv::resize(xy[1], small, cv::Size(320, 96), 0, 0, cv::INTER_AREA);
  const cv::Mat v = FrameRectifier::MapBack(small, r->AnswerMapFor(back, small.size()));
  EXPECT_NEAR(v.at<float>(390, 640), 390, 3.0);
  EXPECT_TRUE(std::isnan(u.at<float>(700, 640))) << "the hood";
  EXPECT_TRUE(std::isnan(u.at<float>(20, 640))) << "rows above the crop";
}

TEST(FrameRectifier, SparsePointsMoveWithTheirPixels) {
  const LensCamera camera = Udacity();
  absl::StatusOr<FrameRectifier> r = FrameRectifier::Create(camera, 1280, 720, 320.0 / 96);
  ASSERT_TRUE(r.ok());
  cv::Mat sparse(720, 1280, CV_32FC1, cv::Scalar(0));
  sparse.at<float>(400, 900) = 12.5f;
  sparse.at<float>(700, 640) = 3.0f;  // in the hood: dropped
  const cv::Mat moved = r->MapSparse(sparse);
  ASSERT_EQ(moved.size(), cv::Size(r->output_camera().width, r->output_camera().height));
  EXPECT_EQ(cv::countNonZero(moved), 1);
  std::vector<cv::Mat> xy;
  cv::split(r->Apply(CoordinateImage(1280, 720)), xy);
  cv::Point at;
  cv::minMaxLoc(moved, nullptr, nullptr, nullptr, &at);
  EXPECT_NEAR(xy[0].at<float>(at), 900, 1.0);
  EXPECT_NEAR(xy[1].at<float>(at), 400, 1.0);
  cv::Mat half;  // a sparse map at half the rectifier's size lands in the same place
  cv::Mat small(360, 640, CV_32FC1, cv::Scalar(0));
  small.at<float>(200, 450) = 12.5f;
  cv::Point at_half;
  cv::minMaxLoc(r->MapSparse(small), nullptr, nullptr, nullptr, &at_half);
  EXPECT_LE(std::abs(at_half.x - at.x) + std::abs(at_half.y - at.y), 3);
}

// The camera a network trained with, at its input size (KITTI's, as the shipped models').
CameraIntrinsics TrainedCamera() { return LensCamera{0.58, 1.92, 0.5, 0.5}.At(320, 96); }

// A 16:9 pinhole camera with a longer lens than the trained one: its view of the model's camera
// holds the frame in the middle, at the same angles, and pads the sides.
TEST(FrameRectifier, TheModelsCameraSeesEachRayWhereTheTrainedCameraWould) {
  LensCamera tele;
  tele.fx_norm = 1.08;  // 1382 px at 1280
  tele.fy_norm = 1.92;
  tele.cx_norm = 0.5;
  tele.cy_norm = 0.5;
  absl::StatusOr<FrameRectifier> r = FrameRectifier::ToCamera(tele, 1280, 720, TrainedCamera());
  ASSERT_TRUE(r.ok()) << r.status();
  const CameraIntrinsics& out = r->output_camera();
  // The trained camera's normalised intrinsics, at the frame's pixel scale (its focal length in pixels).
  EXPECT_NEAR(out.fx_norm(), 0.58, 0.002);
  EXPECT_NEAR(out.fy_norm(), 1.92, 0.02);
  EXPECT_NEAR(out.fx, 1.08 * 1280, 1.0);
  EXPECT_NEAR(static_cast<double>(out.width) / out.height, 320.0 / 96, 0.01);
  const cv::Mat sampled = r->Apply(CoordinateImage(1280, 720));
  const CameraIntrinsics k = tele.At(1280, 720);
  for (const auto& [u, v] :
       std::vector<std::pair<int, int>>{{out.width / 2, out.height / 2}, {900, 100}, {1500, 600}}) {
    // The ray through the output pixel, and where the frame's camera images it.
    const double x = (u - out.cx) / out.fx, y = (v - out.cy) / out.fy;
    const cv::Vec2f got = sampled.at<cv::Vec2f>(v, u);
    EXPECT_NEAR(got[0], x * k.fx + k.cx, 0.05) << u << "," << v;
    EXPECT_NEAR(got[1], y * k.fy + k.cy, 0.05) << u << "," << v;
    EXPECT_EQ(r->seen().at<uchar>(v, u), 255);
  }
  // The frame's 1280 columns cover 0.58 / 1.08 of the view's width: the rest is padding, unseen.
  EXPECT_NEAR(r->seen_fraction(), 0.58 / 1.08, 0.01);
  EXPECT_EQ(r->seen().at<uchar>(out.height / 2, 5), 0);
  EXPECT_EQ(r->seen().at<uchar>(out.height / 2, out.width - 5), 0);
  // Answers go back: a frame pixel finds the view pixel that showed it; none is unseen.
  const cv::Mat back = r->BackMap(cv::Size(1280, 720));
  std::vector<cv::Mat> xy;
  cv::split(r->Apply(CoordinateImage(1280, 720)), xy);
  cv::Mat small;
  cv::resize(xy[0], small, cv::Size(320, 96), 0, 0, cv::INTER_AREA);
  const cv::Mat u = FrameRectifier::MapBack(small, r->AnswerMapFor(back, small.size()));
  EXPECT_NEAR(u.at<float>(360, 640), 640, 4.0);
  EXPECT_NEAR(u.at<float>(100, 300), 300, 4.0);
  EXPECT_EQ(cv::countNonZero(u != u), 0) << "a frame pixel the view does not see";
}

// A wide lens with a hood: the view crops the sides and never shows the hood; the hood's pixels and
// points are unseen.
TEST(FrameRectifier, TheModelsCameraOfALensWithAHoodShowsNoHood) {
  const LensCamera camera = Udacity();
  absl::StatusOr<FrameRectifier> r = FrameRectifier::ToCamera(camera, 1280, 720, TrainedCamera());
  ASSERT_TRUE(r.ok()) << r.status();
  const cv::Mat sampled = r->Apply(CoordinateImage(1280, 720));
  double lowest = 0;
  for (int v = 0; v < sampled.rows; ++v)
    for (int u = 0; u < sampled.cols; ++u) lowest = std::max<double>(lowest, sampled.at<cv::Vec2f>(v, u)[1]);
  EXPECT_LE(lowest, 720 - 65) << "the view shows the hood";
  cv::Mat sparse(720, 1280, CV_32FC1, cv::Scalar(0));
  sparse.at<float>(300, 640) = 20.0f;
  sparse.at<float>(700, 640) = 3.0f;  // in the hood
  EXPECT_EQ(cv::countNonZero(r->MapSparse(sparse)), 1);
  const cv::Mat back = r->BackMap(cv::Size(1280, 720));
  EXPECT_LT(back.at<cv::Vec2f>(700, 640)[0], 0) << "the hood's answer is unseen";
  EXPECT_GE(back.at<cv::Vec2f>(300, 640)[0], 0);
}

TEST(FrameRectifier, TheModelsCameraRefusesANonCamera) {
  CameraIntrinsics bad = TrainedCamera();
  bad.fx = 0;
  EXPECT_EQ(FrameRectifier::ToCamera(Udacity(), 1280, 720, bad).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(FrameRectifier::ToCamera(Udacity(), 4, 720, TrainedCamera()).status().code(),
            absl::StatusCode::kInvalidArgument);
}

TEST(LensCameraFile, RejectsImplausibleCamerasNamingTheField) {
  v1::LensCamera c;
  c.set_fx_norm(0.9);
  c.set_fy_norm(1.6);
  c.set_cx_norm(0.5);
  c.set_cy_norm(0.5);
  EXPECT_TRUE(ValidateLensCamera(c).ok());
  v1::LensCamera bad = c;
  bad.set_cy_norm(1.5);
  EXPECT_NE(ValidateLensCamera(bad).message().find("cy_norm"), std::string::npos);
  bad = c;
  for (int i = 0; i < 6; ++i) bad.add_distortion(0.1);
  EXPECT_NE(ValidateLensCamera(bad).message().find("distortion"), std::string::npos);
  bad = c;
  bad.set_ignore_bottom_norm(0.7);
  EXPECT_NE(ValidateLensCamera(bad).message().find("ignore_bottom_norm"), std::string::npos);
  bad = c;
  bad.set_fx_norm(std::nan(""));
  EXPECT_FALSE(ValidateLensCamera(bad).ok());
}

TEST(LensCameraFile, WritesWhatItReads) {
  v1::LensCamera c;
  c.set_fx_norm(0.9);
  c.set_fy_norm(1.6);
  c.set_cx_norm(0.52);
  c.set_cy_norm(0.54);
  c.add_distortion(-0.2);
  c.set_ignore_bottom_norm(0.09);
  const std::string path = (fs::temp_directory_path() / "lens_camera_test.textproto").string();
  ASSERT_TRUE(WriteLensCameraFile(path, c).ok());
  absl::StatusOr<v1::LensCamera> back = ReadLensCameraFile(path);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(back->SerializeAsString(), c.SerializeAsString());
  fs::remove(path);
  EXPECT_EQ(ReadLensCameraFile(path).status().code(), absl::StatusCode::kNotFound);
}

std::string UdacityDir() { return testing_data::SharedDataDir() + "/video/udacity_highway"; }

TEST(CalibrateFromChessboards, RecoversThePublishedCalibrationOfTheSharedCamera) {
  if (!fs::exists(UdacityDir() + "/camera_cal")) GTEST_SKIP() << UdacityDir() << "/camera_cal missing";
  int found = 0, seen = 0;
  absl::StatusOr<v1::LensCamera> c = CalibrateFromChessboards(UdacityDir() + "/camera_cal", 9, 6,
                                                              [&](const std::string&, bool f) { ++seen, found += f; });
  ASSERT_TRUE(c.ok()) << c.status();
  EXPECT_EQ(seen, 20);
  EXPECT_EQ(c->boards_used(), found);
  EXPECT_GE(found, 15);
  EXPECT_NEAR(c->fx_norm() * 1280, 1156.9, 0.01 * 1156.9);
  EXPECT_NEAR(c->fy_norm() * 720, 1152.1, 0.01 * 1152.1);
  EXPECT_NEAR(c->cx_norm() * 1280, 666.0, 15);
  EXPECT_NEAR(c->cy_norm() * 720, 388.8, 15);
  EXPECT_NEAR(c->distortion(0), -0.238, 0.03);
  EXPECT_LT(c->rms_reprojection_px(), 2.0);
}

TEST(CalibrateFromChessboards, TooFewBoardsIsAClearError) {
  const fs::path dir = fs::temp_directory_path() / "lens_camera_test_blank";
  fs::create_directories(dir);
  for (int i = 0; i < 3; ++i)
    cv::imwrite((dir / ("blank" + std::to_string(i) + ".png")).string(), cv::Mat(60, 80, CV_8UC1, cv::Scalar(128)));
  absl::StatusOr<v1::LensCamera> c = CalibrateFromChessboards(dir.string(), 9, 6);
  EXPECT_EQ(c.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(c.status().message().find("0 of 3"), std::string::npos) << c.status();
  for (int i = 0; i < 3; ++i) fs::remove(dir / ("blank" + std::to_string(i) + ".png"));
  fs::remove(dir);
}

TEST(VideoSource, ACalibratedClipComesUndistortedAndInTheModelsShape) {
  const std::string clip = UdacityDir() + "/segment_a.mp4";
  if (!fs::exists(clip)) GTEST_SKIP() << clip << " missing";
  VideoSourceOptions o;
  o.has_lens = true;
  o.lens = Udacity();
  o.target_aspect = 320.0 / 96;
  o.resize_width = 320;
  o.resize_height = 96;
  o.max_frames = 10;
  absl::StatusOr<std::unique_ptr<VideoSource>> v = VideoSource::Open(clip, o);
  ASSERT_TRUE(v.ok()) << v.status();
  absl::StatusOr<Frame> f = (*v)->LoadFrame(3);
  ASSERT_TRUE(f.ok());
  EXPECT_EQ(f->rgb.cols, 320);
  EXPECT_EQ(f->rgb.rows, 96);
  EXPECT_NEAR(f->camera.fx, 1156.9 * 320 / 1280, 1e-3);  // one scale in both axes: not squashed
  EXPECT_NEAR(f->camera.fy, 1152.1 * 96 / 384, 1e-3);
}

TEST(VideoSource, SkipsFramesOfAVehicleStandingStill) {
  const fs::path dir = fs::temp_directory_path() / "lens_camera_test_still";
  fs::create_directories(dir);
  cv::Mat a(48, 64, CV_8UC3, cv::Scalar(40, 80, 120)), b = a.clone();
  cv::rectangle(b, cv::Rect(10, 10, 30, 20), cv::Scalar(250, 250, 250), cv::FILLED);
  const std::vector<cv::Mat> frames = {a, a, a, b, b, a};
  for (size_t i = 0; i < frames.size(); ++i)
    cv::imwrite((dir / ("f" + std::to_string(i) + ".png")).string(), frames[i]);
  VideoSourceOptions o;
  o.min_frame_difference = 2;
  absl::StatusOr<std::unique_ptr<VideoSource>> v = VideoSource::Open(dir.string(), o);
  ASSERT_TRUE(v.ok()) << v.status();
  EXPECT_EQ((*v)->num_frames(), 3);  // a, b, a
  EXPECT_EQ((*v)->skipped_still_frames(), 3);
  absl::StatusOr<Frame> last = (*v)->LoadFrame(2);
  ASSERT_TRUE(last.ok());
  EXPECT_NEAR(last->timestamp_s, 5 / 10.0, 1e-9);  // its own time in the clip, not its kept index
  for (size_t i = 0; i < frames.size(); ++i) fs::remove(dir / ("f" + std::to_string(i) + ".png"));
  fs::remove(dir);
}

TEST(VideoSource, ThroughTheModelsCameraAClipHasTheTrainedFocalLengthAndItsPaddingIsUnseen) {
  const std::string clip = UdacityDir() + "/segment_a.mp4";
  if (!fs::exists(clip)) GTEST_SKIP() << clip << " missing";
  VideoSourceOptions o;
  o.has_lens = true;
  o.lens = Udacity();
  o.resize_width = 320;
  o.resize_height = 96;
  o.max_frames = 3;
  CameraIntrinsics kitti;  // drive 0005's camera at the model's resolution
  kitti.width = 320;
  kitti.height = 96;
  kitti.fx = 721.5377 / 1242 * 320;
  kitti.fy = 721.5377 / 375 * 96;
  kitti.cx = 609.5593 / 1242 * 320;
  kitti.cy = 172.854 / 375 * 96;
  o.model_camera = kitti;
  absl::StatusOr<std::unique_ptr<VideoSource>> v = VideoSource::Open(clip, o);
  ASSERT_TRUE(v.ok()) << v.status();
  absl::StatusOr<Frame> f = (*v)->LoadFrame(1);
  ASSERT_TRUE(f.ok());
  ASSERT_EQ(f->rgb.size(), cv::Size(320, 96));
  EXPECT_NEAR(f->camera.fx, kitti.fx, 0.05);
  EXPECT_NEAR(f->camera.fy, kitti.fy, 0.05);
  EXPECT_NEAR(f->camera.cx, kitti.cx, 0.05);
  ASSERT_EQ(f->seen.size(), f->rgb.size());
  // KITTI's view is wider than the highway camera's (81 against 58 degrees): about a third of the
  // columns are padding, split left and right; the centre and the principal point's row are seen.
  EXPECT_EQ(f->seen.at<uchar>(48, 0), 0);
  EXPECT_EQ(f->seen.at<uchar>(48, 319), 0);
  EXPECT_EQ(f->seen.at<uchar>(40, 160), 255);
  const double seen = cv::countNonZero(f->seen) / 30720.0;
  EXPECT_GT(seen, 0.5);
  EXPECT_LT(seen, 0.75);
}

TEST(TrainingSources, AVideoThroughTheModelsCameraTakesTheFirstSourcesCamera) {
  const fs::path dir = fs::temp_directory_path() / ("lens_camera_test_model_camera_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  cv::Mat frame(180, 320, CV_8UC3);
  for (int i = 0; i < 3; ++i) {
    cv::randu(frame, cv::Scalar::all(0), cv::Scalar::all(255));
    cv::imwrite((dir / ("f" + std::to_string(i) + ".png")).string(), frame);
  }
  const std::string video = "video { path: '" + dir.string() +
                            "' camera { fx_norm: 1.2 fy_norm: 2.1 cx_norm: 0.5 cy_norm: 0.5 } model_camera: true }";
  absl::StatusOr<v1::TrainingConfig> c = ParseTrainingConfig(
      "model { input_height: 64 input_width: 96 } train { synthetic { sequences: 1 frames: 4 seed: 3 } } train { " +
      video + " }");
  ASSERT_TRUE(c.ok()) << c.status();
  absl::StatusOr<SourceList> sources = OpenSources(c->train(), c->model());
  ASSERT_TRUE(sources.ok()) << sources.status();
  ASSERT_EQ(sources->size(), 2u);
  absl::StatusOr<Frame> scene = (*sources)[0]->LoadFrame(0), clip = (*sources)[1]->LoadFrame(0);
  ASSERT_TRUE(scene.ok() && clip.ok());
  EXPECT_EQ(clip->rgb.size(), cv::Size(96, 64));
  EXPECT_NEAR(clip->camera.fx_norm(), scene->camera.fx_norm(), 1e-3);
  EXPECT_NEAR(clip->camera.fy_norm(), scene->camera.fy_norm(), 1e-3);
  // A long lens seen through a wider camera: padding at both sides.
  ASSERT_FALSE(clip->seen.empty());
  EXPECT_EQ(clip->seen.at<uchar>(32, 0), 0);
  EXPECT_EQ(clip->seen.at<uchar>(32, 48), 255);

  absl::StatusOr<v1::TrainingConfig> first =
      ParseTrainingConfig("model { input_height: 64 input_width: 96 } train { " + video + " }");
  ASSERT_TRUE(first.ok());
  absl::StatusOr<SourceList> refused = OpenSources(first->train(), first->model());
  EXPECT_EQ(refused.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(refused.status().message().find("earlier source"), std::string::npos) << refused.status();
  for (int i = 0; i < 3; ++i) fs::remove(dir / ("f" + std::to_string(i) + ".png"));
  fs::remove(dir);
}

}  // namespace
}  // namespace depth
