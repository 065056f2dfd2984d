#include "core/data/sources.h"

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include <algorithm>
#include <filesystem>
#include <optional>

#include "absl/strings/str_cat.h"
#include "core/util/status.h"

namespace depth {
namespace fs = std::filesystem;

absl::StatusOr<std::vector<std::string>> ListImageFiles(const std::string& dir) {
  std::vector<std::string> files;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(dir, ec)) {
    const std::string ext = e.path().extension().string();
    if (ext == ".png" || ext == ".jpg" || ext == ".jpeg") files.push_back(e.path().string());
  }
  std::sort(files.begin(), files.end());
  if (files.empty()) return absl::NotFoundError(absl::StrCat(dir, " holds no .png or .jpg images"));
  return files;
}

absl::StatusOr<std::unique_ptr<VideoSource>> VideoSource::Open(const std::string& path,
                                                               const VideoSourceOptions& options) {
  std::unique_ptr<VideoSource> source(new VideoSource());
  source->name_ = fs::path(path).filename().string();
  std::optional<FrameRectifier> rectifier;
  cv::Mat last_grey;
  cv::Size first_size;
  int decoded = 0;
  absl::Status status;
  auto keep = [&](const cv::Mat& bgr) {
    const int index = decoded++;
    cv::Mat rgb;
    cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
    if (options.has_lens) {
      if (!rectifier) {
        absl::StatusOr<FrameRectifier> r =
            options.model_camera ? FrameRectifier::ToCamera(options.lens, rgb.cols, rgb.rows, *options.model_camera)
                                 : FrameRectifier::Create(options.lens, rgb.cols, rgb.rows, options.target_aspect);
        if (!r.ok()) {
          status = r.status();
          return;
        }
        rectifier = std::move(*r);
      }
      rgb = rectifier->Apply(rgb);
    }
    if (options.resize_width > 0 && options.resize_height > 0 &&
        (rgb.cols != options.resize_width || rgb.rows != options.resize_height)) {
      cv::resize(rgb, rgb, cv::Size(options.resize_width, options.resize_height), 0, 0, cv::INTER_AREA);
    }
    if (options.min_frame_difference > 0) {
      cv::Mat grey;
      cv::cvtColor(rgb, grey, cv::COLOR_RGB2GRAY);
      cv::resize(grey, grey, cv::Size(std::max(1, grey.cols / 4), std::max(1, grey.rows / 4)), 0, 0, cv::INTER_AREA);
      if (!last_grey.empty() && cv::norm(grey, last_grey, cv::NORM_L1) / grey.total() < options.min_frame_difference) {
        ++source->skipped_still_;
        return;
      }
      last_grey = grey;
    }
    source->frames_.push_back(rgb);
    source->decoded_index_.push_back(index);
  };
  auto full = [&] { return options.max_frames > 0 && decoded >= options.max_frames; };
  std::error_code ec;
  if (fs::is_directory(path, ec)) {
    DEPTH_ASSIGN_OR_RETURN(const std::vector<std::string> files, ListImageFiles(path));
    for (const std::string& f : files) {
      if (full()) break;
      cv::Mat bgr = cv::imread(f, cv::IMREAD_COLOR);
      if (bgr.empty()) return absl::DataLossError(absl::StrCat("cannot decode image ", f));
      if (first_size.empty()) first_size = bgr.size();
      // One frame size per clip where frames are kept native or share one lens mapping.
      if ((options.resize_width == 0 || options.has_lens) && bgr.size() != first_size) {
        return absl::InvalidArgumentError(
            absl::StrCat("image ", f, " is ", bgr.cols, "x", bgr.rows, ", unlike the first"));
      }
      keep(bgr);
      if (!status.ok()) return status;
    }
    source->fps_ = options.fps > 0 ? options.fps : 10.0;
  } else {
    if (!fs::exists(path, ec)) return absl::NotFoundError(absl::StrCat("video ", path, " does not exist"));
    cv::VideoCapture capture(path);
    if (!capture.isOpened()) return absl::InvalidArgumentError(absl::StrCat("cannot open video ", path));
    const double fps = capture.get(cv::CAP_PROP_FPS);
    source->fps_ = options.fps > 0 ? options.fps : (fps > 0 ? fps : 10.0);
    cv::Mat bgr;
    while (!full() && capture.read(bgr) && status.ok()) keep(bgr);
    if (!status.ok()) return status;
    if (source->frames_.empty()) return absl::DataLossError(absl::StrCat("video ", path, " has no decodable frames"));
  }
  const cv::Mat& first = source->frames_[0];
  if (rectifier) {
    source->camera_ = rectifier->output_camera().Resized(first.cols, first.rows);
    if (rectifier->seen_fraction() < 1) source->seen_ = ResizeSeenMask(rectifier->seen(), first.size());
    return source;
  }
  source->camera_.width = first.cols;
  source->camera_.height = first.rows;
  source->camera_.fx = options.fx_norm * first.cols;
  source->camera_.cx = options.cx_norm * first.cols;
  source->camera_.fy = options.fy_norm * first.rows;
  source->camera_.cy = options.cy_norm * first.rows;
  return source;
}

absl::StatusOr<Frame> VideoSource::LoadFrame(int index) const {
  if (index < 0 || index >= num_frames()) {
    return absl::OutOfRangeError(absl::StrCat(name_, ": frame ", index, " out of range [0, ", num_frames(), ")"));
  }
  Frame f;
  f.id = absl::StrCat(name_, "/", index);
  f.index = index;
  f.timestamp_s = decoded_index_[static_cast<size_t>(index)] / fps_;
  f.rgb = frames_[static_cast<size_t>(index)];
  f.camera = camera_;
  f.seen = seen_;
  return f;
}

absl::StatusOr<std::unique_ptr<FrameRangeSource>> FrameRangeSource::Create(std::shared_ptr<const SequenceSource> base,
                                                                           int first, int last) {
  if (last <= 0) last = base->num_frames();
  if (first < 0 || first >= last || last > base->num_frames()) {
    return absl::InvalidArgumentError(absl::StrCat("frame range [", first, ", ", last, ") invalid for ", base->name(),
                                                   " with ", base->num_frames(), " frames"));
  }
  std::unique_ptr<FrameRangeSource> s(new FrameRangeSource());
  s->name_ = absl::StrCat(base->name(), "[", first, ":", last, "]");
  s->base_ = std::move(base);
  s->first_ = first;
  s->last_ = last;
  return s;
}

absl::StatusOr<Frame> FrameRangeSource::LoadFrame(int index) const {
  if (index < 0 || index >= num_frames()) {
    return absl::OutOfRangeError(absl::StrCat(name_, ": frame ", index, " out of range [0, ", num_frames(), ")"));
  }
  absl::StatusOr<Frame> f = base_->LoadFrame(first_ + index);
  if (f.ok()) f->index = index;
  return f;
}

}  // namespace depth
