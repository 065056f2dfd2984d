// Streams a video through a depth session and prints each frame's depth at the image centre.
// Usage: stream_video HOST:PORT VIDEO
#include <cstdio>
#include <cstring>
#include <opencv2/videoio.hpp>

#include "client/depth_stream.h"

static int Fail(const absl::Status& status) {
  std::fprintf(stderr, "stream_video: %s\n", status.ToString().c_str());
  return 1;
}

int main(int argc, char** argv) {
  if (argc != 3) {
    std::fprintf(stderr, "usage: stream_video HOST:PORT VIDEO\n");
    return 2;
  }
  depth::client::ConnectionOptions connection;
  connection.target = argv[1];
  auto channel = depth::client::MakeChannel(connection);
  if (!channel.ok()) return Fail(channel.status());

  depth::client::DepthStream stream(*channel, connection);
  depth::v1::SessionOptions options;  // the server's default model, float32 metres or units
  options.set_format(depth::v1::DEPTH_FLOAT32);
  auto session = stream.Open(options);
  if (!session.ok()) return Fail(session.status());

  cv::VideoCapture video(argv[2]);
  cv::Mat bgr;
  for (int64_t index = 0; video.read(bgr); ++index) {
    auto depth = stream.SendImage(index, bgr);  // reconnects and resumes if the connection drops
    if (!depth.ok()) return Fail(depth.status());
    float centre;  // row-major float32, depth->width() x depth->height()
    std::memcpy(&centre, depth->data().data() + 4 * (depth->height() / 2 * depth->width() + depth->width() / 2), 4);
    std::printf("frame %lld: %.2f %s at the centre\n", static_cast<long long>(index), centre,
                depth->metric() ? "m" : "(relative)");
  }
  return stream.Close().ok() ? 0 : 1;
}
