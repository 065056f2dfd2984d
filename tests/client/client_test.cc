// The client library and CLI against an in-process server with small fresh networks.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "client/depth_stream.h"
#include "core/data/synthetic.h"
#include "core/model/checkpoint.h"
#include "core/model/model_config.h"
#include "server/server_runtime.h"
#include "tests/serving_test_util.h"
#include "tests/test_data.h"

namespace depth {
namespace {
namespace fs = std::filesystem;

void WriteModel(const fs::path& dir, const std::string& name, v1::Setting setting) {
  testing_util::WriteTinyModel(dir, name, setting, name + "-test", 5);
}

// The lines of a stream's frames.csv (header first).
std::vector<std::string> CsvRows(const fs::path& path) {
  std::ifstream csv(path);
  std::vector<std::string> rows;
  for (std::string l; std::getline(csv, l);) rows.push_back(l);
  return rows;
}

// The first n frames of a 192x64 synthetic clip as BGR images.
std::vector<cv::Mat> SyntheticBgrFrames(int n) {
  SyntheticOptions so;
  so.width = 192;
  so.height = 64;
  so.num_frames = n;
  auto seq = SyntheticSequence::Create(so).value();
  std::vector<cv::Mat> out;
  for (int i = 0; i < n; ++i) {
    cv::Mat bgr;
    cv::cvtColor(seq->LoadFrame(i)->rgb, bgr, cv::COLOR_RGB2BGR);
    out.push_back(bgr);
  }
  return out;
}

class ClientTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() / ("client_test_" + std::to_string(::getpid()) + "_" +
                                        ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_ / "models");
    WriteModel(dir_ / "models", "selfsup", v1::SELF_SUPERVISED);
    WriteModel(dir_ / "models", "completion", v1::COMPLETION);
  }
  void TearDown() override {
    server_.reset();
    fs::remove_all(dir_);
  }
  void Start(int port = 0) {
    v1::ServerConfig c;
    c.set_listen("127.0.0.1:" + std::to_string(port));
    c.set_model_dir((dir_ / "models").string());
    c.set_default_model("selfsup");
    c.set_state_dir((dir_ / "state").string());
    auto s = server::DepthServer::Start(c);
    ASSERT_TRUE(s.ok()) << s.status();
    server_ = std::move(s).value();
  }
  int Run(const std::string& args, std::string* output) {
    const std::string log = (dir_ / "cli.txt").string();
    const int rc = std::system((std::string(DEPTH_CLIENT_BINARY) + " " + args + " > " + log + " 2>&1").c_str());
    std::ifstream in(log);
    std::stringstream s;
    s << in.rdbuf();
    *output = s.str();
    return WEXITSTATUS(rc);
  }
  std::string Target() const { return "127.0.0.1:" + std::to_string(server_->port()); }

  fs::path dir_;
  std::unique_ptr<server::DepthServer> server_;
};

TEST_F(ClientTest, StreamsTheDashcamClipToPngsAndAVideo) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  Start();
  std::string out;
  const fs::path o = dir_ / "dashcam";
  ASSERT_EQ(Run("stream --server=" + Target() + " --input=" + testing_data::SharedDataDir() +
                    "/video/solidWhiteRight.mp4 --max_frames=24 --out=" + o.string(),
                &out),
            0)
      << out;
  EXPECT_NE(out.find("24 frames"), std::string::npos) << out;
  EXPECT_NE(out.find("p95"), std::string::npos);
  int pngs = 0;
  for (const auto& e : fs::directory_iterator(o / "depth")) pngs += e.path().extension() == ".png";
  EXPECT_EQ(pngs, 24);
  cv::VideoCapture video((o / "depth_video.avi").string());
  ASSERT_TRUE(video.isOpened());
  int frames = 0;
  cv::Mat f, last;
  while (video.read(f)) {
    ++frames;
    last = f.clone();
  }
  f = last;
  EXPECT_EQ(frames, 24);
  EXPECT_EQ(f.cols, 960 + 960 + std::max(60, 960 / 12)) << "input | depth | colour bar";
  const int lines = static_cast<int>(CsvRows(o / "frames.csv").size());
  EXPECT_EQ(lines, 25);
}

TEST_F(ClientTest, KittiDriveWithLinePatternSendsSparseDepthToACompletionModel) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  Start();
  std::string out;
  // A completion model refuses frames without sparse depth, so success means it was sent.
  ASSERT_EQ(Run("stream --server=" + Target() + " --model=completion --input=" + testing_data::SharedDriveDir() +
                    " --sparse=lines:64 --max_frames=3 --out=" + (dir_ / "kitti").string(),
                &out),
            0)
      << out;
  EXPECT_NE(out.find("metric depth"), std::string::npos) << out;
  ASSERT_NE(Run("stream --server=" + Target() + " --model=completion --input=" + testing_data::SharedDriveDir() +
                    " --max_frames=2 --out=" + (dir_ / "kitti2").string(),
                &out),
            0);
  EXPECT_NE(out.find("needs sparse depth"), std::string::npos) << out;
}

// --odometry sends a KITTI drive's OXTS speeds and timestamps; the shipped self-supervised
// model then answers metric depth from the second frame on (the motion between frames found by
// aligning them through its depth), and frames.csv says so.
TEST_F(ClientTest, KittiDriveWithOdometryGetsMetricDepthFromTheAlignedMotion) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  fs::copy_file(fs::path(DEPTH_SOURCE_DIR) / "deploy" / "models" / "selfsup-recurrent.ckpt",
                dir_ / "models" / "odometry.ckpt");
  Start();
  std::string out;
  ASSERT_EQ(Run("stream --server=" + Target() + " --model=odometry --odometry --input=" +
                    testing_data::TrainingDriveDir() + " --max_frames=3 --out=" + (dir_ / "odometry").string(),
                &out),
            0)
      << out;
  const std::vector<std::string> rows = CsvRows(dir_ / "odometry" / "frames.csv");
  ASSERT_EQ(rows.size(), 4u);
  EXPECT_NE(rows[0].find("metric,scale_source,scale"), std::string::npos) << rows[0];
  EXPECT_NE(rows[1].find(",0,SCALE_SOURCE_NONE,"), std::string::npos) << "one frame: no motion yet: " << rows[1];
  EXPECT_NE(rows[2].find(",1,SCALE_ODOMETRY,"), std::string::npos) << rows[2];
  EXPECT_NE(rows[3].find(",1,SCALE_ODOMETRY,"), std::string::npos) << rows[3];
  // The evaluation drive has no oxts/: a clear error, not a silent relative stream.
  EXPECT_EQ(Run("stream --server=" + Target() + " --model=odometry --odometry --input=" +
                    testing_data::SharedDriveDir() + " --max_frames=2 --out=" + (dir_ / "no_oxts").string(),
                &out),
            1);
  EXPECT_NE(out.find("has no OXTS speed"), std::string::npos) << out;
}

// --speed_mps: a constant speed sent with the frames of any input (here a plain folder of drive 0005's
// frames, which moves at 3-6 m/s) gets metric depth from the aligned motion; a negative speed is the
// server's INVALID_ARGUMENT naming the field, and --odometry with it is a usage error.
TEST_F(ClientTest, AConstantSpeedGetsMetricDepthForAnyInput) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  fs::copy_file(fs::path(DEPTH_SOURCE_DIR) / "deploy" / "models" / "selfsup-recurrent.ckpt",
                dir_ / "models" / "speed.ckpt");
  Start();
  const std::string folder = testing_data::TrainingDriveDir() + "/image_02/data";
  std::string out;
  ASSERT_EQ(Run("stream --server=" + Target() + " --model=speed --speed_mps=5 --input=" + folder +
                    " --max_frames=3 --out=" + (dir_ / "speed").string(),
                &out),
            0)
      << out;
  const std::vector<std::string> rows = CsvRows(dir_ / "speed" / "frames.csv");
  ASSERT_EQ(rows.size(), 4u);
  EXPECT_NE(rows[1].find(",0,SCALE_SOURCE_NONE,"), std::string::npos) << "one frame: no motion yet: " << rows[1];
  EXPECT_NE(rows[2].find(",1,SCALE_ODOMETRY,"), std::string::npos) << rows[2];
  EXPECT_NE(rows[3].find(",1,SCALE_ODOMETRY,"), std::string::npos) << rows[3];
  EXPECT_EQ(Run("stream --server=" + Target() + " --model=speed --speed_mps=-2 --input=" + folder +
                    " --max_frames=1 --out=" + (dir_ / "negative").string(),
                &out),
            1);
  EXPECT_NE(out.find("frame.speed_mps -2"), std::string::npos) << out;
  EXPECT_EQ(Run("stream --server=" + Target() + " --model=speed --speed_mps=5 --odometry --input=" +
                    testing_data::TrainingDriveDir() + " --max_frames=1 --out=" + (dir_ / "both").string(),
                &out),
            2);
  EXPECT_NE(out.find("exclude each other"), std::string::npos) << out;
}

// --camera_height_m: the shipped self-supervised model on real KITTI frames answers metric depth
// scaled from the road (SCALE_CAMERA_HEIGHT in frames.csv); an unusable height is the server's
// INVALID_ARGUMENT naming the field, printed by the CLI.
TEST_F(ClientTest, CameraHeightGetsMetricDepthFromTheRoad) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  fs::copy_file(fs::path(DEPTH_SOURCE_DIR) / "deploy" / "models" / "selfsup-recurrent.ckpt",
                dir_ / "models" / "shipped.ckpt");
  Start();
  std::string out;
  ASSERT_EQ(Run("stream --server=" + Target() + " --model=shipped --camera_height_m=1.65 --input=" +
                    testing_data::SharedDriveDir() + " --max_frames=3 --out=" + (dir_ / "road").string(),
                &out),
            0)
      << out;
  const std::vector<std::string> rows = CsvRows(dir_ / "road" / "frames.csv");
  ASSERT_EQ(rows.size(), 4u);
  int from_road = 0;
  for (size_t i = 1; i < rows.size(); ++i) from_road += rows[i].find(",1,SCALE_CAMERA_HEIGHT,") != std::string::npos;
  EXPECT_GE(from_road, 1) << rows[1] << "\n" << rows[2] << "\n" << rows[3];
  EXPECT_EQ(Run("stream --server=" + Target() + " --model=shipped --camera_height_m=-1 --input=" +
                    testing_data::SharedDriveDir() + " --max_frames=1 --out=" + (dir_ / "bad").string(),
                &out),
            1);
  EXPECT_NE(out.find("options.camera_height_m -1"), std::string::npos) << out;
}

TEST_F(ClientTest, ServerRestartMidStreamIsResumedWithNoFrameLost) {
  const std::vector<cv::Mat> images = SyntheticBgrFrames(6);
  std::vector<v1::Frame> frames;
  for (int i = 0; i < 6; ++i) {
    std::vector<uchar> png;
    cv::imencode(".png", images[static_cast<size_t>(i)], png);
    v1::Frame f;
    f.set_frame_index(i);
    f.mutable_image()->set_png(std::string(png.begin(), png.end()));
    frames.push_back(f);
  }
  Start();
  const int port = server_->port();
  client::ConnectionOptions co;
  co.target = Target();
  auto channel = client::MakeChannel(co).value();
  std::vector<std::string> reference;
  {
    client::DepthStream s(channel, co);
    ASSERT_TRUE(s.Open({}).ok());
    for (const auto& f : frames) reference.push_back(s.Send(f).value().data());
    ASSERT_TRUE(s.Close().ok());
  }
  client::DepthStream s(channel, co);
  ASSERT_TRUE(s.Open({}).ok());
  std::vector<std::string> got;
  for (int i = 0; i < 3; ++i) got.push_back(s.Send(frames[static_cast<size_t>(i)]).value().data());
  // Restart: drain (snapshot) and start again on the same port while the client is mid-stream.
  ASSERT_EQ(server_->Drain(absl::Milliseconds(300)).value(), 1);
  server_.reset();
  std::thread restart([&] {
    std::this_thread::sleep_for(std::chrono::milliseconds(300));
    Start(port);
  });
  for (int i = 3; i < 6; ++i) {
    auto d = s.Send(frames[static_cast<size_t>(i)]);
    ASSERT_TRUE(d.ok()) << d.status();
    EXPECT_EQ(d->frame_index(), i);
    got.push_back(d->data());
  }
  restart.join();
  EXPECT_GE(s.reconnects(), 1);
  // Move the session to "another replica" (here: export, close, import) and keep going.
  auto blob = s.Export();
  ASSERT_TRUE(blob.ok()) << blob.status();
  ASSERT_TRUE(s.Close(true).ok());
  auto imported = s.Import(*blob);
  ASSERT_TRUE(imported.ok()) << imported.status();
  EXPECT_EQ(imported->next_frame_index(), 6);
  auto more = s.SendImage(6, images[0]);
  ASSERT_TRUE(more.ok()) << more.status();
  EXPECT_EQ(more->frame_index(), 6);
  ASSERT_EQ(got.size(), reference.size());
  for (size_t i = 0; i < got.size(); ++i)
    EXPECT_EQ(got[i], reference[i]) << "frame " << i << " identical to an unbroken stream";
  EXPECT_TRUE(s.Close().ok());
}

// A server away for 20 s (drained, then started again on its port): the client keeps trying for
// its reconnect timeout (default 60 s) and resumes; with a timeout shorter than the outage it gives
// up in about that time, naming the session.
TEST_F(ClientTest, AClientOutlastsATwentySecondOutageAndGivesUpAtItsTimeout) {
  const std::vector<cv::Mat> frames = SyntheticBgrFrames(3);
  Start();
  const int port = server_->port();
  client::ConnectionOptions co;
  co.target = Target();
  auto channel = client::MakeChannel(co).value();
  client::DepthStream s(channel, co);
  ASSERT_TRUE(s.Open({}).ok());
  ASSERT_TRUE(s.SendImage(0, frames[0]).ok());
  ASSERT_EQ(server_->Drain(absl::Milliseconds(300)).value(), 1);
  server_.reset();
  std::thread restart([&] {
    std::this_thread::sleep_for(std::chrono::seconds(20));
    Start(port);
  });
  const auto start = std::chrono::steady_clock::now();
  auto d = s.SendImage(1, frames[1]);
  restart.join();
  ASSERT_TRUE(d.ok()) << d.status();
  EXPECT_EQ(d->frame_index(), 1);
  EXPECT_GE(std::chrono::steady_clock::now() - start, std::chrono::seconds(19));
  EXPECT_EQ(s.session().next_frame_index(), 1) << "the session's state came back";

  ASSERT_TRUE(s.Close().ok());

  client::ConnectionOptions impatient = co;
  impatient.reconnect_timeout = std::chrono::seconds(3);
  client::DepthStream brief(channel, impatient);
  ASSERT_TRUE(brief.Open({}).ok());
  ASSERT_TRUE(brief.SendImage(0, frames[0]).ok());
  ASSERT_EQ(server_->Drain(absl::Milliseconds(300)).value(), 1);
  server_.reset();  // and not started again
  const auto given = std::chrono::steady_clock::now();
  auto lost = brief.SendImage(1, frames[1]);
  const double waited = std::chrono::duration<double>(std::chrono::steady_clock::now() - given).count();
  ASSERT_FALSE(lost.ok());
  EXPECT_EQ(lost.status().code(), absl::StatusCode::kUnavailable) << lost.status();
  EXPECT_NE(lost.status().message().find("within 3 s"), std::string::npos) << lost.status();
  EXPECT_GE(waited, 2.9);
  EXPECT_LT(waited, 8.0);
}

// A server killed without a drain (no snapshot; here: shut down and started again with no state)
// loses the session: the client opens a fresh one with the same options, says so, and every frame
// is still answered once, in order; with continue_on_lost_session off it fails naming the session.
TEST_F(ClientTest, SessionLostWithTheServerContinuesOnAFreshSession) {
  const std::vector<cv::Mat> frames = SyntheticBgrFrames(4);
  for (bool carry_on : {true, false}) {
    Start();
    const int port = server_->port();
    client::ConnectionOptions co;
    co.target = Target();
    co.continue_on_lost_session = carry_on;
    auto channel = client::MakeChannel(co).value();
    client::DepthStream s(channel, co);
    ASSERT_TRUE(s.Open({}).ok());
    const std::string first_id = s.session().session_id();
    for (int i = 0; i < 2; ++i) ASSERT_TRUE(s.SendImage(i, frames[static_cast<size_t>(i)]).ok());
    server_.reset();  // no Drain: nothing is snapshotted, as after SIGKILL
    Start(port);
    for (int i = 2; i < 4; ++i) {
      auto d = s.SendImage(i, frames[static_cast<size_t>(i)]);
      if (!carry_on) {
        ASSERT_FALSE(d.ok());
        EXPECT_EQ(d.status().code(), absl::StatusCode::kNotFound) << d.status();
        break;
      }
      ASSERT_TRUE(d.ok()) << d.status();
      EXPECT_EQ(d->frame_index(), i);
    }
    if (carry_on) {
      EXPECT_EQ(s.lost_sessions(), 1);
      EXPECT_NE(s.session().session_id(), first_id);
      EXPECT_NE(s.lost_session_note().find("fresh session"), std::string::npos) << s.lost_session_note();
      EXPECT_EQ(s.session().next_frame_index(), 0);  // the fresh session had seen nothing before frame 2
    }
    s.Close().IgnoreError();
    server_.reset();
  }
}

TEST_F(ClientTest, BadArgumentsGiveClearUsageErrors) {
  DEPTH_SKIP_WITHOUT_SHARED_DATA();
  std::string out;
  EXPECT_EQ(Run("", &out), 2);
  EXPECT_NE(out.find("usage"), std::string::npos);
  EXPECT_EQ(Run("frobnicate", &out), 2);
  EXPECT_NE(out.find("unknown command 'frobnicate'"), std::string::npos);
  EXPECT_EQ(Run("stream --out=/tmp/x", &out), 2);
  EXPECT_NE(out.find("needs --input"), std::string::npos);
  EXPECT_EQ(Run("stream --input=/nonexistent.mp4 --out=/tmp/x", &out), 1);
  EXPECT_NE(out.find("does not exist"), std::string::npos);
  EXPECT_EQ(Run("stream --input=" + testing_data::SharedDataDir() +
                    "/video/solidWhiteRight.mp4 --sparse=lines:8 --out=/tmp/x",
                &out),
            1);
  EXPECT_NE(out.find("--sparse needs a KITTI drive"), std::string::npos);
  EXPECT_EQ(
      Run("stream --input=" + testing_data::SharedDataDir() + "/video/solidWhiteRight.mp4 --odometry --out=/tmp/x",
          &out),
      1);
  EXPECT_NE(out.find("--odometry needs a KITTI drive"), std::string::npos);
  Start();
  EXPECT_EQ(Run("health --server=" + Target(), &out), 0) << out;
  EXPECT_NE(out.find("SERVING"), std::string::npos);
  EXPECT_EQ(Run("models --server=" + Target(), &out), 0);
  EXPECT_NE(out.find("selfsup (default)"), std::string::npos) << out;
  EXPECT_EQ(Run("bench --server=" + Target() + " --input=" + testing_data::SharedDataDir() +
                    "/video/solidWhiteRight.mp4 --sessions=2 --frames=4",
                &out),
            0)
      << out;
  EXPECT_NE(out.find("2 sessions x 4 frames"), std::string::npos) << out;
}

}  // namespace
}  // namespace depth
