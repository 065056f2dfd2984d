#include "core/serving/session_stream.h"

#include <limits>

namespace depth {

absl::Status ValidateFrameIndex(int64_t index) {
  if (index < 0 || index == std::numeric_limits<int64_t>::max()) {
    return absl::InvalidArgumentError(
        absl::StrCat("frame_index ", index, " outside 0..", std::numeric_limits<int64_t>::max() - 1));
  }
  return absl::OkStatus();
}

}  // namespace depth
