#include "core/serving/session_stream.h"

#include <limits>

#include "core/serving/frame_codec.h"

namespace depth {

absl::Status ValidateFrameIndex(int64_t index) {
  if (index < 0 || index > kMaxFrameIndex) {
    return absl::InvalidArgumentError(absl::StrCat("frame_index ", index, " outside 0..", kMaxFrameIndex));
  }
  return absl::OkStatus();
}

std::string CompactAnswer(v1::DepthFrame& sent, const cv::Mat& depth_at_model) {
  std::string encoded = std::move(*sent.mutable_data());
  const v1::DepthFormat format = sent.format();
  cv::Mat d = depth_at_model;  // float32 from the pipeline: copied only if it is not
  if (d.type() != CV_32FC1) d.convertTo(d, CV_32FC1);
  if (!d.isContinuous()) d = d.clone();
  sent.set_data(std::string(reinterpret_cast<const char*>(d.data), d.total() * sizeof(float)));
  sent.clear_format();
  std::string compact = sent.SerializeAsString();
  sent.set_data(std::move(encoded));
  sent.set_format(format);
  return compact;
}

absl::Status ExpandAnswer(const Session& session, v1::DepthFrame* kept) {
  if (kept->format() != v1::DEPTH_FORMAT_UNSPECIFIED) return absl::OkStatus();  // kept whole
  const int w = session.model()->width(), h = session.model()->height();
  if (kept->data().size() != static_cast<size_t>(w) * static_cast<size_t>(h) * sizeof(float)) {
    return absl::DataLossError("the kept answer does not hold this model's depth");
  }
  const cv::Mat depth = cv::Mat(h, w, CV_32FC1, const_cast<char*>(kept->data().data())).clone();
  return EncodeAnswer(depth, kept->width(), kept->height(),
                      static_cast<v1::DepthFormat>(session.settings().depth_format), kept);
}

}  // namespace depth
