// depth_client: the CLI over the client library.
//   depth_client stream --server=HOST:PORT --input=VIDEO|IMAGE_DIR|KITTI_DRIVE --out=DIR [--model=NAME]
//                       [--sparse=lines:64|lines:8|rand:500] [--odometry | --speed_mps=V] [--camera_height_m=M]
//                       [--camera_pitch_deg=D] [--camera=FILE] [--max_frames=N] [--realtime]
//                       [--reconnect_timeout_s=60]
//   depth_client health --server=HOST:PORT [--wait_s=30]
//   depth_client models --server=HOST:PORT
//   depth_client bench  --server=HOST:PORT --input=VIDEO|KITTI_DRIVE [--sparse=lines:8] --sessions=N --frames=M
//   [--fps=10]
// Options for every command: --token, --tls_ca, --tls_cert, --tls_key, --tls_server_name.
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include <grpcpp/generic/generic_stub.h>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_format.h"
#include "absl/strings/str_split.h"
#include "client/depth_stream.h"
#include "core/data/depth_io.h"
#include "core/data/kitti_raw.h"
#include "core/data/lens_camera.h"
#include "core/data/sources.h"
#include "core/data/sparse_pattern.h"

ABSL_FLAG(std::string, server, "127.0.0.1:50051", "Server address host:port");
ABSL_FLAG(std::string, input, "", "Video file, image folder or KITTI raw drive directory");
ABSL_FLAG(std::string, out, "", "Output directory (stream)");
ABSL_FLAG(std::string, model, "", "Model name (default: the server's default)");
ABSL_FLAG(std::string, sparse, "", "KITTI inputs: sparse depth from the scans, lines:L or rand:N");
ABSL_FLAG(bool, odometry, false,
          "KITTI inputs with oxts/: send each frame's OXTS speed with its timestamp (Frame.speed_mps), so a "
          "self-supervised session answers metric depth");
ABSL_FLAG(double, speed_mps, 0,
          "stream, any input: send this constant ground speed in m/s with every frame, timestamped at the input's "
          "frame rate (a video whose speed is known), so a self-supervised session answers metric depth "
          "(0 = not sent)");
ABSL_FLAG(double, camera_height_m, 0,
          "stream, self-supervised models: the camera's height above the road in metres (KITTI: 1.65), so the "
          "server scales depth to metres from the road (0 = not given)");
ABSL_FLAG(double, camera_pitch_deg, 0,
          "stream, with --camera_height_m: the camera's optical axis below the horizon in degrees (0 = level)");
ABSL_FLAG(bool, adapt, false,
          "stream, bench: open the session with online adaptation (the server's defaults; ModelInfo.adaptation)");
ABSL_FLAG(int, max_frames, 0, "Stop after this many frames (0 = all)");
ABSL_FLAG(bool, realtime, false, "Pace frames at the input's frame rate");
ABSL_FLAG(int, sessions, 4, "bench: concurrent sessions");
ABSL_FLAG(int, frames, 50, "bench: frames per session");
ABSL_FLAG(double, fps, 0,
          "bench: each session sends a frame every 1/fps seconds (a camera's rate; late frames go at once); "
          "0 = as fast as answers come");
ABSL_FLAG(std::string, depth_format, "float32", "bench: answer format, float32 | float16 | kitti_png");
ABSL_FLAG(std::string, token, "", "Bearer token");
ABSL_FLAG(std::string, tls_ca, "", "PEM file of the server's CA (enables TLS)");
ABSL_FLAG(std::string, tls_cert, "", "Client certificate (mutual TLS)");
ABSL_FLAG(std::string, tls_key, "", "Client key (mutual TLS)");
ABSL_FLAG(std::string, tls_server_name, "", "Name to expect in the server certificate");
ABSL_FLAG(std::string, camera, "",
          "stream: the input's camera (a depth.v1.LensCamera text proto, as `depth_data calibrate` writes): the "
          "server maps frames into the model's own camera and the answers back; pixels it did not see are 0");
ABSL_FLAG(double, wait_s, 0,
          "health: keep asking for this many seconds until the server answers SERVING (a server starting)");
ABSL_FLAG(double, reconnect_timeout_s, 60,
          "stream, bench: after a broken stream, reconnect and resume for this many seconds before giving up");

namespace fs = std::filesystem;
using depth::client::ConnectionOptions;
using depth::client::DepthStream;

namespace {

int Usage(const std::string& why) {
  std::fprintf(stderr, "depth_client: %s\nusage: depth_client stream|health|models|bench [flags]; --help for flags\n",
               why.c_str());
  return 2;
}

int Fail(const absl::Status& s) {
  std::fprintf(stderr, "depth_client: %s\n", std::string(s.message()).c_str());
  return 1;
}

ConnectionOptions Connection() {
  ConnectionOptions o;
  o.target = absl::GetFlag(FLAGS_server);
  o.token = absl::GetFlag(FLAGS_token);
  o.tls_ca = absl::GetFlag(FLAGS_tls_ca);
  o.tls_cert = absl::GetFlag(FLAGS_tls_cert);
  o.tls_key = absl::GetFlag(FLAGS_tls_key);
  o.tls_server_name = absl::GetFlag(FLAGS_tls_server_name);
  o.reconnect_timeout =
      std::chrono::milliseconds(static_cast<int64_t>(1000 * absl::GetFlag(FLAGS_reconnect_timeout_s)));
  return o;
}

// Frames from a video, an image folder or a KITTI drive, one at a time.
class Input {
 public:
  static absl::StatusOr<std::unique_ptr<Input>> Open(const std::string& path, const std::string& sparse,
                                                     bool odometry) {
    auto in = std::unique_ptr<Input>(new Input());
    std::error_code ec;
    if (fs::is_directory(fs::path(path) / "image_02" / "data", ec)) {
      auto drive = depth::KittiDrive::Open(path);
      if (!drive.ok()) return drive.status();
      in->drive_ = std::move(drive).value();
      in->count_ = in->drive_->num_frames();
      in->fps_ = 10;
    } else if (fs::is_directory(path, ec)) {
      auto files = depth::ListImageFiles(path);
      if (!files.ok()) return files.status();
      in->files_ = std::move(files).value();
      in->count_ = static_cast<int>(in->files_.size());
      in->fps_ = 10;
    } else {
      if (!fs::exists(path, ec)) return absl::NotFoundError("input " + path + " does not exist");
      in->video_.open(path);
      if (!in->video_.isOpened()) return absl::InvalidArgumentError("cannot open video " + path);
      in->count_ = static_cast<int>(in->video_.get(cv::CAP_PROP_FRAME_COUNT));
      in->fps_ = in->video_.get(cv::CAP_PROP_FPS) > 0 ? in->video_.get(cv::CAP_PROP_FPS) : 25;
    }
    if (!sparse.empty()) {
      if (!in->drive_) return absl::InvalidArgumentError("--sparse needs a KITTI drive input (its Velodyne scans)");
      std::string text = sparse;
      text.erase(std::remove(text.begin(), text.end(), ':'), text.end());
      auto pattern = depth::SparsePattern::Parse(text);
      if (!pattern.ok()) return pattern.status();
      in->pattern_ = *pattern;
    }
    if (odometry && !in->drive_) return absl::InvalidArgumentError("--odometry needs a KITTI drive input (its oxts/)");
    in->odometry_ = odometry;
    return in;
  }

  // BGR image, (KITTI with --sparse) the sparse depth at the image size and (KITTI with --odometry) the
  // speed and capture time into `frame`; false at the end.
  absl::StatusOr<bool> Next(cv::Mat* bgr, cv::Mat* sparse, depth::v1::Frame* frame) {
    if (drive_) {
      if (index_ >= count_) return false;
      auto f = drive_->LoadFrame(index_);
      if (!f.ok()) return f.status();
      cv::cvtColor(f->rgb, *bgr, cv::COLOR_RGB2BGR);
      if (odometry_) {
        if (!f->speed_mps) return absl::NotFoundError(absl::StrCat("--odometry: ", f->id, " has no OXTS speed"));
        frame->set_speed_mps(*f->speed_mps);
        frame->set_timestamp_s(f->timestamp_s);
      }
      if (pattern_) {
        auto s = depth::MakeSparseDepth(*f, *pattern_, static_cast<uint64_t>(index_));
        if (!s.ok()) return s.status();
        *sparse = *s;
      }
    } else if (!files_.empty()) {
      if (index_ >= count_) return false;
      *bgr = cv::imread(files_[static_cast<size_t>(index_)], cv::IMREAD_COLOR);
      if (bgr->empty()) return absl::DataLossError("cannot decode " + files_[static_cast<size_t>(index_)]);
    } else if (!video_.read(*bgr)) {
      return false;
    }
    ++index_;
    return true;
  }
  int count() const { return count_; }
  double fps() const { return fps_; }

 private:
  std::unique_ptr<depth::KittiDrive> drive_;
  std::vector<std::string> files_;
  cv::VideoCapture video_;
  std::optional<depth::SparsePattern> pattern_;
  bool odometry_ = false;
  int count_ = 0, index_ = 0;
  double fps_ = 10;
};

std::string Encode(const cv::Mat& image, const char* ext) {
  std::vector<uchar> out;
  cv::imencode(ext, image, out);
  return std::string(out.begin(), out.end());
}

// Sparse depth in metres as the wire's KITTI PNG (uint16, metres x 256, 0 = no point).
std::string EncodeSparse(const cv::Mat& sparse_m) {
  cv::Mat u16;
  sparse_m.convertTo(u16, CV_16UC1, 256.0);
  return Encode(u16, ".png");
}

double Percentile(std::vector<double> v, double p) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[std::min(v.size() - 1, static_cast<size_t>(p / 100.0 * static_cast<double>(v.size())))];
}

int Stream() {
  const std::string input_path = absl::GetFlag(FLAGS_input), out = absl::GetFlag(FLAGS_out);
  if (input_path.empty()) return Usage("stream needs --input");
  if (out.empty()) return Usage("stream needs --out");
  const double speed = absl::GetFlag(FLAGS_speed_mps);
  if (speed != 0 && absl::GetFlag(FLAGS_odometry)) return Usage("--odometry and --speed_mps exclude each other");
  auto input = Input::Open(input_path, absl::GetFlag(FLAGS_sparse), absl::GetFlag(FLAGS_odometry));
  if (!input.ok()) return Fail(input.status());
  auto channel = depth::client::MakeChannel(Connection());
  if (!channel.ok()) return Fail(channel.status());
  DepthStream stream(*channel, Connection());
  depth::v1::SessionOptions options;
  options.set_model(absl::GetFlag(FLAGS_model));
  options.set_format(depth::v1::DEPTH_KITTI_PNG);
  // Any value but 0 goes to the server, whose INVALID_ARGUMENT names the field when it is unusable.
  if (absl::GetFlag(FLAGS_camera_height_m) != 0) options.set_camera_height_m(absl::GetFlag(FLAGS_camera_height_m));
  options.set_camera_pitch_deg(absl::GetFlag(FLAGS_camera_pitch_deg));
  if (absl::GetFlag(FLAGS_adapt)) options.mutable_adaptation()->set_enabled(true);
  if (const std::string file = absl::GetFlag(FLAGS_camera); !file.empty()) {
    absl::StatusOr<depth::v1::LensCamera> camera = depth::ReadLensCameraFile(file);
    if (!camera.ok()) return Fail(camera.status());
    depth::v1::CameraIntrinsics* c = options.mutable_camera();
    c->set_fx_norm(static_cast<float>(camera->fx_norm()));
    c->set_fy_norm(static_cast<float>(camera->fy_norm()));
    c->set_cx_norm(static_cast<float>(camera->cx_norm()));
    c->set_cy_norm(static_cast<float>(camera->cy_norm()));
    for (double d : camera->distortion()) c->add_distortion(static_cast<float>(d));
    c->set_ignore_bottom_norm(static_cast<float>(camera->ignore_bottom_norm()));
  }
  auto info = stream.Open(options);
  if (!info.ok()) return Fail(info.status());
  std::printf("session %s on %s@%s (%s depth, network %dx%d)\n", info->session_id().c_str(), info->model().c_str(),
              info->model_version().c_str(), info->metric() ? "metric" : "relative", info->input_width(),
              info->input_height());
  std::fflush(stdout);  // the session id, for whoever watches a redirected output
  fs::create_directories(fs::path(out) / "depth");
  std::ofstream csv(fs::path(out) / "frames.csv");
  csv << "frame,roundtrip_ms,queue_us,decode_us,infer_us,encode_us,batch_size,metric,scale_source,scale\n";
  cv::VideoWriter video;
  std::vector<double> latencies;
  const int max_frames = absl::GetFlag(FLAGS_max_frames);
  const int total =
      max_frames > 0 ? (*input)->count() > 0 ? std::min(max_frames, (*input)->count()) : max_frames : (*input)->count();
  const auto start = std::chrono::steady_clock::now();
  int sent = 0;
  for (;;) {
    if (max_frames > 0 && sent >= max_frames) break;
    cv::Mat bgr, sparse;
    depth::v1::Frame frame;
    frame.set_frame_index(sent);
    frame.set_timestamp_s(sent / (*input)->fps());
    // Any value but 0 goes to the server, whose INVALID_ARGUMENT names the field when it is unusable.
    if (speed != 0) frame.set_speed_mps(speed);
    absl::StatusOr<bool> more = (*input)->Next(&bgr, &sparse, &frame);
    if (!more.ok()) return Fail(more.status());
    if (!*more) break;
    if (absl::GetFlag(FLAGS_realtime)) {
      std::this_thread::sleep_until(start +
                                    std::chrono::microseconds(static_cast<int64_t>(1e6 * sent / (*input)->fps())));
    }
    frame.mutable_image()->set_jpeg(Encode(bgr, ".jpg"));
    if (!sparse.empty()) frame.mutable_sparse()->set_kitti_png(EncodeSparse(sparse));
    const auto t0 = std::chrono::steady_clock::now();
    const int lost_before = stream.lost_sessions(), restores_before = stream.store_restores();
    auto depth = stream.Send(frame);
    if (!depth.ok()) return Fail(depth.status());
    if (stream.lost_sessions() != lost_before)
      std::fprintf(stderr, "\nwarning: %s\n", stream.lost_session_note().c_str());
    if (stream.store_restores() != restores_before) std::fprintf(stderr, "\nnote: %s\n", stream.store_note().c_str());
    const double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    latencies.push_back(ms);
    const std::string stem = absl::StrFormat("%010d", sent);
    std::ofstream(fs::path(out) / "depth" / (stem + ".png"), std::ios::binary) << depth->data();
    cv::Mat raw = cv::imdecode(
        cv::Mat(1, static_cast<int>(depth->data().size()), CV_8UC1, const_cast<char*>(depth->data().data())),
        cv::IMREAD_ANYDEPTH);
    cv::Mat metres;
    raw.convertTo(metres, CV_32FC1, 1.0 / 256.0);
    depth::ColorizeOptions co;
    if (!depth->metric()) {  // relative depth: colour its own range, label the bar near / far
      co.relative = true;
      double lo = 0, hi = 0;
      cv::minMaxLoc(metres, &lo, &hi, nullptr, nullptr, metres > 0);
      co.min_depth = static_cast<float>(std::max(lo, 1e-3));
      co.max_depth = static_cast<float>(std::max(hi, lo * 1.01 + 1e-3));
    }
    cv::Mat side;
    cv::hconcat(bgr, depth::ColorizeDepth(metres, co), side);
    if (!video.isOpened()) {
      video.open((fs::path(out) / "depth_video.avi").string(), cv::VideoWriter::fourcc('M', 'J', 'P', 'G'),
                 (*input)->fps(), side.size());
      if (!video.isOpened()) return Fail(absl::InternalError("cannot write " + out + "/depth_video.avi"));
    }
    video.write(side);
    const auto& t = depth->timing();
    csv << absl::StrFormat("%d,%.3f,%d,%d,%d,%d,%d,%d,%s,%.6g\n", sent, ms, t.queue_us(), t.decode_us(), t.infer_us(),
                           t.encode_us(), t.batch_size(), depth->metric() ? 1 : 0,
                           depth::v1::ScaleSource_Name(depth->scale().source()), depth->scale().value());
    csv.flush();  // a row per answered frame as it comes (progress for whoever watches the file)
    ++sent;
    const double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    std::fprintf(stderr, "\r  frame %d/%d  %.1f fps  last %.0f ms", sent, total, sent / elapsed, ms);
  }
  const double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  std::fprintf(stderr, "\n");
  (void)stream.Close(true);
  std::printf(
      "%d frames in %.1f s (%.2f fps); round trip p50 %.1f ms, p95 %.1f ms, p99 %.1f ms; reconnects %d, replays %d, "
      "sessions lost %d, restored from the store %d (answered frames not in state %lld)\n",
      sent, elapsed, sent / std::max(elapsed, 1e-9), Percentile(latencies, 50), Percentile(latencies, 95),
      Percentile(latencies, 99), stream.reconnects(), stream.replays(), stream.lost_sessions(), stream.store_restores(),
      static_cast<long long>(stream.frames_not_in_state()));
  std::printf("wrote %s/depth/*.png (KITTI uint16), %s/depth_video.avi, %s/frames.csv\n", out.c_str(), out.c_str(),
              out.c_str());
  return sent > 0 ? 0 : Fail(absl::DataLossError("the input had no frames"));
}

int Health() {
  auto channel = depth::client::MakeChannel(Connection());
  if (!channel.ok()) return Fail(channel.status());
  const double wait_s = absl::GetFlag(FLAGS_wait_s);
  if (wait_s < 0 || !std::isfinite(wait_s)) return Usage("--wait_s must be >= 0");
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(wait_s);
  absl::StatusOr<int> code = depth::client::CheckHealth(*channel, Connection());
  // A server that is still loading its models refuses connections or answers NOT_SERVING.
  while ((!code.ok() || *code != 1) && std::chrono::steady_clock::now() < deadline) {
    std::this_thread::sleep_for(std::chrono::milliseconds(200));
    code = depth::client::CheckHealth(*channel, Connection());
  }
  if (!code.ok()) return Fail(code.status());
  std::printf("%s\n", *code == 1 ? "SERVING" : *code == 2 ? "NOT_SERVING" : "UNKNOWN");
  return *code == 1 ? 0 : 1;
}

int Models() {
  auto channel = depth::client::MakeChannel(Connection());
  if (!channel.ok()) return Fail(channel.status());
  auto stub = depth::v1::DepthService::NewStub(*channel);
  grpc::ClientContext ctx;
  depth::client::Prepare(&ctx, Connection(), std::chrono::milliseconds(5000));
  depth::v1::ListModelsResponse r;
  grpc::Status s = stub->ListModels(&ctx, depth::v1::ListModelsRequest(), &r);
  if (!s.ok()) return Fail(depth::client::FromGrpc(s));
  for (const auto& m : r.models()) {
    std::printf("%s%s  version %s  %s %s  %dx%d  %s%s  licence: %s\n", m.name().c_str(),
                m.name() == r.default_model() ? " (default)" : "", m.version().c_str(), m.setting().c_str(),
                m.variant().c_str(), m.input_width(), m.input_height(), m.metric() ? "metric" : "relative",
                m.odometry() ? " (metric with odometry)" : "", m.data_licence().c_str());
  }
  return 0;
}

int Bench() {
  const std::string input_path = absl::GetFlag(FLAGS_input);
  if (input_path.empty()) return Usage("bench needs --input (a video or image folder)");
  const int sessions = absl::GetFlag(FLAGS_sessions), frames = absl::GetFlag(FLAGS_frames);
  if (sessions < 1 || frames < 1) return Usage("--sessions and --frames must be >= 1");
  const double fps = absl::GetFlag(FLAGS_fps);
  if (!(fps >= 0) || !std::isfinite(fps)) return Usage("--fps must be >= 0");
  const std::string format_name = absl::GetFlag(FLAGS_depth_format);
  depth::v1::DepthFormat format = depth::v1::DEPTH_FLOAT32;
  if (format_name == "float16") {
    format = depth::v1::DEPTH_FLOAT16;
  } else if (format_name == "kitti_png") {
    format = depth::v1::DEPTH_KITTI_PNG;
  } else if (format_name != "float32") {
    return Usage("--depth_format must be float32, float16 or kitti_png");
  }
  auto input = Input::Open(input_path, absl::GetFlag(FLAGS_sparse), false);
  if (!input.ok()) return Fail(input.status());
  // Frames encoded once (JPEG, and with --sparse the scan as a KITTI PNG), then sent in a loop.
  std::vector<std::string> jpegs, sparse_pngs;
  cv::Mat bgr, sparse;
  depth::v1::Frame unused;
  while (static_cast<int>(jpegs.size()) < frames) {
    auto more = (*input)->Next(&bgr, &sparse, &unused);
    if (!more.ok()) return Fail(more.status());
    if (!*more) break;
    jpegs.push_back(Encode(bgr, ".jpg"));
    if (!sparse.empty()) sparse_pngs.push_back(EncodeSparse(sparse));
  }
  if (jpegs.empty()) return Fail(absl::DataLossError("no frames in the input"));
  auto channel = depth::client::MakeChannel(Connection());
  if (!channel.ok()) return Fail(channel.status());
  std::mutex m;
  std::vector<double> latencies, batch_sizes, queue_ms, decode_ms, infer_ms, encode_ms;
  std::string error;
  const auto start = std::chrono::steady_clock::now();
  std::vector<std::thread> threads;
  for (int k = 0; k < sessions; ++k) {
    threads.emplace_back([&, k] {
      DepthStream stream(*channel, Connection());
      depth::v1::SessionOptions o;
      o.set_model(absl::GetFlag(FLAGS_model));
      o.set_format(format);
      if (absl::GetFlag(FLAGS_adapt)) o.mutable_adaptation()->set_enabled(true);
      if (auto info = stream.Open(o); !info.ok()) {
        std::lock_guard<std::mutex> l(m);
        error = std::string(info.status().message());
        return;
      }
      // Paced sessions start spread over one frame interval, as independent cameras would.
      const auto paced_start =
          std::chrono::steady_clock::now() + std::chrono::duration_cast<std::chrono::steady_clock::duration>(
                                                 std::chrono::duration<double>(fps > 0 ? k / (fps * sessions) : 0.0));
      for (int i = 0; i < frames; ++i) {
        if (fps > 0) {
          std::this_thread::sleep_until(paced_start + std::chrono::duration_cast<std::chrono::steady_clock::duration>(
                                                          std::chrono::duration<double>(i / fps)));
        }
        depth::v1::Frame f;
        f.set_frame_index(i);
        f.mutable_image()->set_jpeg(jpegs[static_cast<size_t>(i) % jpegs.size()]);
        if (!sparse_pngs.empty())
          f.mutable_sparse()->set_kitti_png(sparse_pngs[static_cast<size_t>(i) % sparse_pngs.size()]);
        const auto t0 = std::chrono::steady_clock::now();
        auto d = stream.Send(f);
        const double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
        std::lock_guard<std::mutex> l(m);
        if (!d.ok()) {
          error = std::string(d.status().message());
          return;
        }
        latencies.push_back(ms);
        batch_sizes.push_back(d->timing().batch_size());
        queue_ms.push_back(static_cast<double>(d->timing().queue_us()) / 1000);
        decode_ms.push_back(static_cast<double>(d->timing().decode_us()) / 1000);
        infer_ms.push_back(static_cast<double>(d->timing().infer_us()) / 1000);
        encode_ms.push_back(static_cast<double>(d->timing().encode_us()) / 1000);
      }
      (void)stream.Close(true);
    });
  }
  for (auto& t : threads) t.join();
  if (!error.empty()) return Fail(absl::InternalError(error));
  const double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  double mean_batch = 0;
  for (double b : batch_sizes) mean_batch += b / static_cast<double>(batch_sizes.size());
  std::printf(
      "%d sessions x %d frames: %.2f frames/s total; latency p50 %.1f ms, p95 %.1f ms, p99 %.1f ms; mean batch %.2f\n",
      sessions, frames, static_cast<double>(latencies.size()) / elapsed, Percentile(latencies, 50),
      Percentile(latencies, 95), Percentile(latencies, 99), mean_batch);
  // The server's own account (medians): what the round trip spends beyond decode + forward + encode
  // is gRPC, the queue and the client.
  const double work = Percentile(decode_ms, 50) + Percentile(infer_ms, 50) + Percentile(encode_ms, 50);
  std::printf(
      "server p50: queue %.1f ms, decode %.1f ms, forward %.1f ms (batch shared), encode %.1f ms; "
      "round trip p50 / (decode + forward + encode) = %.2f\n",
      Percentile(queue_ms, 50), Percentile(decode_ms, 50), Percentile(infer_ms, 50), Percentile(encode_ms, 50),
      Percentile(latencies, 50) / work);
  // One line for scripts (scripts/capacity_bench.py, scripts/contention_bench.py).
  std::printf(
      "bench: sessions=%d frames=%d fps=%.1f frames_per_s=%.2f p50_ms=%.2f p95_ms=%.2f p99_ms=%.2f "
      "infer_p50_ms=%.2f infer_p95_ms=%.2f mean_batch=%.2f\n",
      sessions, frames, fps, static_cast<double>(latencies.size()) / elapsed, Percentile(latencies, 50),
      Percentile(latencies, 95), Percentile(latencies, 99), Percentile(infer_ms, 50), Percentile(infer_ms, 95),
      mean_batch);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage("depth_client stream|health|models|bench [flags]");
  std::vector<char*> args = absl::ParseCommandLine(argc, argv);
  if (args.size() != 2) return Usage(args.size() < 2 ? "missing command" : "one command at a time");
  const std::string command = args[1];
  if (command == "stream") return Stream();
  if (command == "health") return Health();
  if (command == "models") return Models();
  if (command == "bench") return Bench();
  return Usage("unknown command '" + command + "'");
}
