// Shared by the server and client tests: a tiny recurrent model with a non-trivial learned initial
// state, written as <dir>/<name>.ckpt.
#pragma once

#include <gtest/gtest.h>
#include <torch/torch.h>

#include <unistd.h>

#include <filesystem>
#include <memory>
#include <string>

#include "core/model/checkpoint.h"
#include "core/model/model_config.h"
#include "core/serving/model_registry.h"

namespace depth::testing_util {

// The training camera is KITTI's (fx 0.58, fy 1.92 of the image size; principal point centred).
// with_pose: the file holds a pose network too (what online adaptation of a self-supervised model needs).
inline void WriteTinyModel(const std::filesystem::path& dir, const std::string& name, v1::Setting setting,
                           const std::string& version, uint64_t seed, bool with_pose = false) {
  v1::ModelConfig c;
  c.set_setting(setting);
  c.set_variant(v1::RECURRENT);
  c.set_input_height(64);
  c.set_input_width(96);
  c.set_lstm_hidden_channels(8);
  torch::manual_seed(seed);
  DepthNet net(WithDefaults(c));
  {
    torch::NoGradGuard g;
    net->initial_hidden().uniform_(-0.5, 0.5);
    net->initial_cell().uniform_(-0.5, 0.5);
  }
  v1::TrainingMetadata meta;
  meta.set_model_version(version);
  meta.set_fx_norm(0.58f);
  meta.set_fy_norm(1.92f);
  meta.set_cx_norm(0.5f);
  meta.set_cy_norm(0.5f);
  CheckpointWriteOptions options;
  PoseNet pose{nullptr};
  if (with_pose) {
    pose = PoseNet();
    options.pose = &pose;
  }
  ASSERT_TRUE(SaveCheckpoint((dir / (name + ".ckpt")).string(), net, meta, options).ok());
}

// A folder of its own (under the temp directory, removed at the end) holding the tiny
// self-supervised model "m", and a registry that has loaded it.
class TinyModelRegistry {
 public:
  explicit TinyModelRegistry(const std::string& tag)
      : dir_(std::filesystem::temp_directory_path() / (tag + "_" + std::to_string(::getpid()))) {
    std::filesystem::create_directories(dir_);
    WriteTinyModel(dir_, "m", v1::SELF_SUPERVISED, "v1", 3);
    registry_ = std::make_unique<ModelRegistry>(dir_.string(), torch::kCPU);
    EXPECT_TRUE(registry_->Rescan().ok());
  }
  ~TinyModelRegistry() { std::filesystem::remove_all(dir_); }
  ModelRegistry& registry() { return *registry_; }
  std::shared_ptr<const ServedModel> model() { return registry_->Latest("m").value(); }

 private:
  std::filesystem::path dir_;
  std::unique_ptr<ModelRegistry> registry_;
};

}  // namespace depth::testing_util
