#include "core/serving/session_stream.h"

#include <limits>

namespace depth {

absl::Status ValidateFrameIndex(int64_t index) {
  if (index < 0 || index > kMaxFrameIndex) {
    return absl::InvalidArgumentError(absl::StrCat("frame_index ", index, " outside 0..", kMaxFrameIndex));
  }
  return absl::OkStatus();
}

}  // namespace depth
