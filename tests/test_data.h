// Where tests find the project's shared real data (../shared/data from the project root, or
// $DEPTH_SHARED_DATA).
#pragma once

#include <cstdlib>
#include <filesystem>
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

// Skips the running test (or, in SetUpTestSuite, the suite) with a message when the shared real
// data is not there (a machine without ../shared/data): its tests cannot say anything then.
#define DEPTH_SKIP_WITHOUT_SHARED_DATA()                                               \
  do {                                                                                 \
    if (!std::filesystem::exists(::depth::testing_data::KittiRawRoot())) {             \
      GTEST_SKIP() << "shared data missing: " << ::depth::testing_data::KittiRawRoot() \
                   << " (the project's ../shared/data, or set DEPTH_SHARED_DATA)";     \
    }                                                                                  \
  } while (0)
