// Where tests find the project's shared real data (../shared/data from the project root, or
// $DEPTH_SHARED_DATA).
#pragma once

#include <cstdlib>
#include <string>

namespace depth::testing_data {

inline std::string SharedDataDir() {
  if (const char* env = std::getenv("DEPTH_SHARED_DATA"); env != nullptr && *env != '\0') return env;
  return DEPTH_SHARED_DATA_DEFAULT;
}

inline std::string KittiRawRoot() { return SharedDataDir() + "/kitti_raw"; }
inline std::string SharedDriveDir() { return KittiRawRoot() + "/2011_09_26/2011_09_26_drive_sfnd_sync"; }
// The real training drive (JPEG frames, full-elevation scans, OXTS).
inline std::string TrainingDriveDir() { return KittiRawRoot() + "/2011_09_26/2011_09_26_drive_0005_sync"; }

}  // namespace depth::testing_data
