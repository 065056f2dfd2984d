// Sessions on a tiny served model, for the unit tests of core/serving (no server, no gRPC).
#pragma once

#include <unistd.h>

#include <filesystem>
#include <memory>
#include <string>

#include "core/serving/model_registry.h"
#include "core/serving/session.h"
#include "tests/serving_test_util.h"

namespace depth::testing_util {

// Loaded once per test binary (the checkpoint file is written and removed again).
inline std::shared_ptr<const ServedModel> TinyModel() {
  static std::shared_ptr<const ServedModel> model = [] {
    namespace fs = std::filesystem;
    const fs::path dir = fs::temp_directory_path() / ("serving_unit_test_" + std::to_string(::getpid()));
    fs::create_directories(dir);
    WriteTinyModel(dir, "m", v1::SELF_SUPERVISED, "v1", 3);
    auto m = LoadServedModel((dir / "m.ckpt").string(), "m", torch::kCPU).value();
    fs::remove_all(dir);
    return m;
  }();
  return model;
}

inline std::shared_ptr<Session> NewSession(QueuePolicy policy = QueuePolicy::kBlock) {
  StreamSettings settings;
  settings.queue_policy = policy;
  return std::make_shared<Session>("0123456789abcdef0123456789abcdef", "token", "owner", TinyModel(), SessionCamera{},
                                   settings);
}

}  // namespace depth::testing_util
