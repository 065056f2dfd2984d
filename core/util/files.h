// Whole-file reads and private (mode 0600) atomic writes, for snapshots and keys that hold secrets.
#pragma once

#include <string>

#include "absl/status/statusor.h"

namespace depth {

// NOT_FOUND when the file cannot be opened.
absl::StatusOr<std::string> ReadFile(const std::string& path);
// Writes `bytes` to path (mode 0600, fsynced) through a temporary file in the same directory and a
// rename, so a reader sees the old content or the new one, never a part.
absl::Status WritePrivateFile(const std::string& path, const std::string& bytes);

}  // namespace depth
