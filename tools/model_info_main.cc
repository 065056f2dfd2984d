// depth_model_info: parameter counts of each component and FLOPs per frame of a model, built from
// flags or read from a checkpoint.
//   depth_model_info --setting=self_supervised --variant=recurrent --height=192 --width=640
//   depth_model_info --checkpoint=models/selfsup.ckpt
//   depth_model_info --checkpoint=out/train/x/final.ckpt --export_serving=deploy/models/x.ckpt --precision=int8
#include <cstdio>
#include <filesystem>
#include <string>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "core/model/checkpoint.h"
#include "core/model/depth_net.h"
#include "core/model/model_config.h"
#include "core/model/pose_net.h"
#include "core/model/torch_threads.h"
#include "core/util/threads.h"

ABSL_FLAG(std::string, checkpoint, "", "Describe this checkpoint instead of a model built from flags");
ABSL_FLAG(std::string, setting, "self_supervised", "supervised | self_supervised | completion");
ABSL_FLAG(std::string, variant, "recurrent", "image_based | recurrent");
ABSL_FLAG(int, height, 192, "Input height (multiple of 32)");
ABSL_FLAG(int, width, 640, "Input width (multiple of 32)");
ABSL_FLAG(int, hidden, 512, "ConvLSTM hidden channels");
ABSL_FLAG(int, kernel, 3, "ConvLSTM kernel size");
ABSL_FLAG(std::string, activation, "elu", "ConvLSTM activation: none | tanh | relu | elu");
ABSL_FLAG(std::string, write_initialised, "",
          "Also write the freshly initialised (untrained) model built from flags to this checkpoint path "
          "(for smoke tests of the serving path; its depth is meaningless)");
ABSL_FLAG(uint64_t, seed, 0, "Initialisation seed for --write_initialised");
ABSL_FLAG(std::string, export_serving, "",
          "With --checkpoint: write the depth network (no optimizer state; the pose network only with "
          "--with_pose) here, for depth_server");
ABSL_FLAG(bool, with_pose, false,
          "--export_serving, --write_initialised: keep the pose network too (self-supervised models: sessions that "
          "send odometry get their metric scale from it; about 12.5 M parameters more)");
ABSL_FLAG(std::string, model_version, "", "--export_serving: set this model version (default: keep the checkpoint's)");
ABSL_FLAG(std::string, precision, "int8", "--export_serving storage: float32 | float16 | int8");

namespace {

void PrintRow(const char* name, int64_t params, int64_t macs) {
  if (macs >= 0) {
    std::printf("  %-22s %12lld params  %8.2f GFLOPs/frame\n", name, static_cast<long long>(params), 2.0 * macs / 1e9);
  } else {
    std::printf("  %-22s %12lld params\n", name, static_cast<long long>(params));
  }
}

// Rewrites a training checkpoint as a serving one: the depth network (with its learned initial state)
// at the chosen storage precision, with the training metadata kept.
int ExportServing(const std::string& in, const std::string& out) {
  const std::string p = absl::GetFlag(FLAGS_precision);
  depth::CheckpointWriteOptions options;
  if (p == "float32")
    options.precision = depth::StoragePrecision::kFloat32;
  else if (p == "float16")
    options.precision = depth::StoragePrecision::kFloat16;
  else if (p == "int8")
    options.precision = depth::StoragePrecision::kInt8;
  else {
    std::fprintf(stderr, "depth_model_info: --precision '%s' (expected float32, float16 or int8)\n", p.c_str());
    return 2;
  }
  absl::StatusOr<depth::LoadedCheckpoint> loaded = depth::LoadCheckpoint(in);
  if (!loaded.ok()) {
    std::fprintf(stderr, "depth_model_info: %s\n", std::string(loaded.status().message()).c_str());
    return 1;
  }
  if (absl::GetFlag(FLAGS_with_pose)) {
    if (loaded->header.model().setting() != depth::v1::SELF_SUPERVISED) {
      std::fprintf(stderr,
                   "depth_model_info: --with_pose: only self-supervised models use a pose network in serving\n");
      return 2;
    }
    if (loaded->pose.is_empty()) {
      std::fprintf(stderr, "depth_model_info: --with_pose: %s holds no pose network\n", in.c_str());
      return 1;
    }
    options.pose = &loaded->pose;
  }
  depth::v1::TrainingMetadata meta = loaded->header.training();
  if (!absl::GetFlag(FLAGS_model_version).empty()) meta.set_model_version(absl::GetFlag(FLAGS_model_version));
  (*meta.mutable_notes())["storage_precision"] = p;
  (*meta.mutable_notes())["exported_from"] = in;
  if (absl::Status s = depth::SaveCheckpoint(out, loaded->net, meta, options); !s.ok()) {
    std::fprintf(stderr, "depth_model_info: %s\n", std::string(s.message()).c_str());
    return 1;
  }
  std::printf("wrote %s (%s, %.1f MB; from %s, %.1f MB)\n", out.c_str(), p.c_str(),
              static_cast<double>(std::filesystem::file_size(out)) / 1e6, in.c_str(),
              static_cast<double>(std::filesystem::file_size(in)) / 1e6);
  return 0;
}

int Run() {
  if (const std::string out = absl::GetFlag(FLAGS_export_serving); !out.empty()) {
    if (absl::GetFlag(FLAGS_checkpoint).empty()) {
      std::fprintf(stderr, "depth_model_info: --export_serving needs --checkpoint\n");
      return 2;
    }
    if (int rc = ExportServing(absl::GetFlag(FLAGS_checkpoint), out); rc != 0) return rc;
  }
  depth::v1::ModelConfig config;
  std::string source = "flags";
  if (const std::string path = absl::GetFlag(FLAGS_checkpoint); !path.empty()) {
    absl::StatusOr<depth::v1::CheckpointHeader> header = depth::ReadCheckpointHeader(path);
    if (!header.ok()) {
      std::fprintf(stderr, "depth_model_info: %s\n", std::string(header.status().message()).c_str());
      return 1;
    }
    config = header->model();
    source = path;
    std::printf("checkpoint %s: model version '%s', written by %s, step %lld, stage %d, data '%s' (%s)\n", path.c_str(),
                header->training().model_version().c_str(), header->training().software_version().c_str(),
                static_cast<long long>(header->training().step()), header->training().stage(),
                header->training().dataset().c_str(), header->training().data_licence().c_str());
  } else {
    depth::v1::Setting setting;
    depth::v1::Variant variant;
    depth::v1::LstmActivation activation;
    for (absl::Status s : {depth::ParseSetting(absl::GetFlag(FLAGS_setting), &setting),
                           depth::ParseVariant(absl::GetFlag(FLAGS_variant), &variant),
                           depth::ParseActivation(absl::GetFlag(FLAGS_activation), &activation)}) {
      if (!s.ok()) {
        std::fprintf(stderr, "depth_model_info: %s\n", std::string(s.message()).c_str());
        return 2;
      }
    }
    config.set_setting(setting);
    config.set_variant(variant);
    config.set_lstm_activation(activation);
    config.set_input_height(absl::GetFlag(FLAGS_height));
    config.set_input_width(absl::GetFlag(FLAGS_width));
    config.set_lstm_hidden_channels(absl::GetFlag(FLAGS_hidden));
    config.set_lstm_kernel_size(absl::GetFlag(FLAGS_kernel));
  }
  config = depth::WithDefaults(config);
  if (absl::Status s = depth::ValidateModelConfig(config); !s.ok()) {
    std::fprintf(stderr, "depth_model_info: %s\n", std::string(s.message()).c_str());
    return 2;
  }

  torch::manual_seed(absl::GetFlag(FLAGS_seed));
  depth::DepthNet net(config);
  depth::PoseNet pose;
  if (const std::string out = absl::GetFlag(FLAGS_write_initialised); !out.empty()) {
    depth::v1::TrainingMetadata meta;
    meta.set_software_version(DEPTH_VERSION);
    meta.set_model_version("untrained-" + depth::SettingName(config.setting()));
    meta.set_dataset("none: freshly initialised, untrained");
    depth::CheckpointWriteOptions options;
    if (absl::GetFlag(FLAGS_with_pose)) options.pose = &pose;
    if (absl::Status s = depth::SaveCheckpoint(out, net, meta, options); !s.ok()) {
      std::fprintf(stderr, "depth_model_info: %s\n", std::string(s.message()).c_str());
      return 1;
    }
    std::printf("wrote untrained checkpoint %s\n", out.c_str());
  }
  const int64_t h = config.input_height(), w = config.input_width();
  std::printf("%s %s model at %lldx%lld (from %s)\n", depth::SettingName(config.setting()).c_str(),
              depth::VariantName(config.variant()).c_str(), static_cast<long long>(h), static_cast<long long>(w),
              source.c_str());
  PrintRow("encoder (ResNet-18)", depth::CountParameters(*net->encoder()), net->encoder()->Macs(h, w));
  if (net->recurrent()) {
    char name[64];
    std::snprintf(name, sizeof(name), "ConvLSTM %dch %dx%d %s", config.lstm_hidden_channels(),
                  config.lstm_kernel_size(), config.lstm_kernel_size(),
                  depth::ActivationName(config.lstm_activation()).c_str());
    PrintRow(name, depth::CountParameters(*net->lstm()), net->lstm()->Macs(h / 32, w / 32));
    PrintRow("learned initial state", net->initial_hidden().numel() + net->initial_cell().numel(), -1);
  }
  PrintRow("decoder", depth::CountParameters(*net->decoder()), net->decoder()->Macs(h, w));
  PrintRow("depth network total", depth::CountParameters(*net), net->Macs());
  PrintRow("pose network", depth::CountParameters(*pose), pose->Macs(h, w));
  std::printf("  (FLOPs = 2 x multiply-accumulates of the convolutions; BN, activations and resampling not counted)\n");
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage("Prints parameter counts and FLOPs per frame of a depth model.");
  absl::ParseCommandLine(argc, argv);
  depth::ConfigureTorchThreads(1);
  return Run();
}
