// depth_bench: the in-process depth step (what the server's batcher runs per forward pass), timed
// per network size, variant, batch, thread count and precision, next to the machine's ceiling
// measured in the same run (one large convolution at the same precision and thread count).
//
//   depth_bench [--sizes=paper,shipped] [--variants=recurrent,image] [--batches=1,8]
//               [--threads=1,2] [--precisions=fp32,bf16] [--steps=20] [--breakdown]
//   depth_bench --train [--sizes=paper] [--batches=4] [--threads=2] [--precisions=fp32,bf16] [--steps=10]
//
// --breakdown adds, per configuration, the encoder, ConvLSTM and decoder timed on their own (the
// profile behind the step time). --train times a stage-2 training step instead:
// the self-supervised recurrent model with its pose network, view-synthesis loss over two
// neighbours at four scales, backward and Adam, the state carried from the previous step, on
// random images, per --precisions (bf16: the trainer's mixed precision, forward passes under
// autocast); scripts/bench_peer.py --train is its peer.
//
// paper: 192x640, ConvLSTM 512 (Patil et al.); shipped: 96x320, ConvLSTM 128 (deploy/models).
// The network is randomly initialised (speed does not depend on the weights). A recurrent step
// carries its state from the previous step, as a session does.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <string>
#include <thread>
#include <vector>

#include <torch/csrc/autograd/profiler_legacy.h>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/status/status.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_split.h"
#include "core/data/sources.h"
#include "core/geometry/camera.h"
#include "core/model/checkpoint.h"
#include "core/model/depth_net.h"
#include "core/model/inference_precision.h"
#include "core/model/model_config.h"
#include "core/model/packed_conv.h"
#include "core/model/torch_threads.h"
#include "core/train/batch_loader.h"
#include "core/train/trainer.h"
#include "core/train/training_config.h"
#include "core/util/threads.h"

ABSL_FLAG(std::string, sizes, "paper,shipped", "network sizes: paper (192x640, ConvLSTM 512), shipped (96x320, 128)");
ABSL_FLAG(std::string, variants, "recurrent,image", "recurrent and/or image");
ABSL_FLAG(std::string, settings, "selfsup",
          "selfsup (camera only) and/or completion (camera + 8-line sparse depth, classical-fill prior, as shipped)");
ABSL_FLAG(std::string, batches, "1,8", "batch sizes");
ABSL_FLAG(std::string, threads, "1,2", "LibTorch intra-op thread counts");
ABSL_FLAG(std::string, precisions, "fp32,bf16",
          "fp32, bf16 (bf16 convolution weights + channels_last; needs AVX512-BF16), int8 (int8 convolutions; "
          "needs AVX512-VNNI too)");
ABSL_FLAG(bool, breakdown, false, "also time the encoder, ConvLSTM and decoder separately");
ABSL_FLAG(std::string, profile, "",
          "write a Chrome trace (LibTorch's profiler) of the timed steps of each configuration to "
          "<this>.<size>.<variant>.b<batch>.t<threads>.<precision>.json; scripts/profile_summary.py sums it by op");
ABSL_FLAG(std::string, checkpoint, "",
          "time this model file's network (its trained weights and configuration) instead of a freshly initialised "
          "one of --sizes (then give one size and variant: the rows are labelled with them)");
ABSL_FLAG(int, gap_us, 0,
          "idle this long before each timed step (a server between frames: OpenMP's threads stop spinning, caches "
          "go cold)");
ABSL_FLAG(int, steps, 20, "timed steps per configuration (after 3 warm-up steps)");
ABSL_FLAG(bool, train, false,
          "time a stage-2 training step (self-supervised, recurrent, depth + pose networks, Adam) per size, batch "
          "and thread count instead of the inference step");

namespace {
using Clock = std::chrono::steady_clock;

std::vector<std::string> List(const std::string& flag) { return absl::StrSplit(flag, ',', absl::SkipEmpty()); }

double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

// Milliseconds per call of fn: the median of `steps` after 3 warm-ups.
template <typename Fn>
double TimeMs(int steps, Fn&& fn) {
  for (int i = 0; i < 3; ++i) fn();
  std::vector<double> ms;
  const int gap_us = absl::GetFlag(FLAGS_gap_us);
  for (int i = 0; i < steps; ++i) {
    if (gap_us > 0) std::this_thread::sleep_for(std::chrono::microseconds(gap_us));
    const auto t = Clock::now();
    fn();
    ms.push_back(std::chrono::duration<double, std::milli>(Clock::now() - t).count());
  }
  return Median(ms);
}

// GFLOP/s of one large 3x3 convolution (256 -> 256 channels at 48x160, 9.1 GFLOP), the kind of
// work that reaches oneDNN's best: the ceiling a network of 3x3 convolutions can approach. Packed as
// the network's convolutions are, so that the ceiling is the same operator at its best shape.
double CeilingGflops(depth::InferencePrecision precision, int steps) {
  torch::NoGradGuard no_grad;
  torch::nn::Conv2d conv(torch::nn::Conv2dOptions(256, 256, 3).padding(1));
  const torch::Tensor x = depth::PrepareInput(torch::rand({1, 256, 48, 160}), precision);
  const depth::PackedConv packed = depth::PackedConv::Pack(
      *conv, nullptr, /*relu=*/false, {x.scalar_type(), precision == depth::InferencePrecision::kInt8});
  const double flop = 2.0 * 256 * 256 * 9 * 48 * 160;
  const double ms = TimeMs(steps, [&] { packed(x); });
  return flop / (ms * 1e6);
}

// --train: one stage-2 optimisation step of the trainer, median of `steps` after 3 warm-ups.
int TrainBench(int steps) {
  std::printf(
      "depth_bench --train: stage-2 step (self-supervised recurrent, depth + pose nets, Adam; bf16 = forward "
      "passes under autocast), median of %d steps\n",
      steps);
  std::printf("%-8s %5s %7s %-5s %10s %10s\n", "size", "batch", "threads", "prec", "step ms", "ms/sample");
  for (const std::string& threads_flag : List(absl::GetFlag(FLAGS_threads))) {
    int threads = 1;
    if (!absl::SimpleAtoi(threads_flag, &threads) || threads < 1) return 2;
    for (const std::string& size : List(absl::GetFlag(FLAGS_sizes))) {
      for (const std::string& batch_flag : List(absl::GetFlag(FLAGS_batches))) {
        for (const std::string& precision : List(absl::GetFlag(FLAGS_precisions))) {
          int batch = 1;
          if (!absl::SimpleAtoi(batch_flag, &batch) || batch < 1) return 2;
          const bool paper = size == "paper";
          const int h = paper ? 192 : 96, w = paper ? 640 : 320;
          absl::StatusOr<depth::v1::TrainingConfig> config = depth::ParseTrainingConfig(
              "model { setting: SELF_SUPERVISED variant: RECURRENT } train { synthetic { sequences: 1 frames: 64 } } "
              "stage1_epochs: 0 stage2_epochs: 1 subsequence_length: 8 workers: 1 disable_augmentation: true "
              "out_dir: \"unused\"");
          if (!config.ok()) return 2;
          config->mutable_model()->set_input_height(h);
          config->mutable_model()->set_input_width(w);
          config->mutable_model()->set_lstm_hidden_channels(paper ? 512 : 128);
          config->set_batch_size(batch);
          config->set_threads(threads);
          config->set_precision(precision);
          *config = depth::WithDefaults(*config);
          absl::StatusOr<depth::SourceList> sources = depth::OpenSources(config->train(), config->model());
          if (!sources.ok()) return 2;
          absl::StatusOr<std::unique_ptr<depth::Trainer>> trainer = depth::Trainer::Create(*config, *sources, {});
          if (absl::IsFailedPrecondition(trainer.status())) {  // bf16 on a CPU without AVX512-BF16
            std::printf("%-8s %5d %7d %-5s skipped: %s\n", size.c_str(), batch, threads, precision.c_str(),
                        std::string(trainer.status().message()).c_str());
            continue;
          }
          if (!trainer.ok()) {
            std::fprintf(stderr, "depth_bench: %s\n", std::string(trainer.status().message()).c_str());
            return 1;
          }
          depth::ConfigureTorchThreads(threads);
          depth::Batch b;
          b.image = torch::rand({batch, 3, h, w});
          b.target = b.image.clone();
          b.prev = torch::rand({batch, 3, h, w});
          b.next = torch::rand({batch, 3, h, w});
          b.prev_target = b.prev.clone();
          b.next_target = b.next.clone();
          b.K = depth::IntrinsicsMatrix({}, w, h).unsqueeze(0).repeat({batch, 1, 1});  // KITTI's camera
          absl::Status failed;
          const auto step = [&] {
            absl::StatusOr<depth::LossBreakdown> loss = (*trainer)->Step(b, 2);
            if (!loss.ok()) failed = loss.status();
            b.sequence_start = false;  // later steps carry the state, as stage 2 does
            ++b.step;
          };
          const double ms = TimeMs(steps, step);
          if (!failed.ok()) {
            std::fprintf(stderr, "depth_bench: %s\n", std::string(failed.message()).c_str());
            return 1;
          }
          std::printf("%-8s %5d %7d %-5s %10.1f %10.1f\n", size.c_str(), batch, threads, precision.c_str(), ms,
                      ms / batch);
          std::fflush(stdout);
          if (const std::string profile = absl::GetFlag(FLAGS_profile); !profile.empty()) {
            const std::string path =
                profile + ".train." + size + ".b" + batch_flag + ".t" + threads_flag + "." + precision + ".json";
            {
              torch::autograd::profiler::RecordProfile record(path);
              for (int i = 0; i < steps; ++i) step();
            }
            std::printf("  profile: %s\n", path.c_str());
          }
        }
      }
    }
  }
  return 0;
}

// One network (setting, size, variant) at every --batches, one row each, with its profile and
// breakdown when asked. Returns 2 on a bad batch flag.
int BenchNetwork(bool completion, const std::string& size, const std::string& variant,
                 depth::InferencePrecision precision, const std::string& precision_name, int threads,
                 const std::string& threads_flag, double ceiling, int steps) {
  const std::string setting = completion ? "completion" : "selfsup";
  depth::v1::ModelConfig c;
  c.set_setting(completion ? depth::v1::COMPLETION : depth::v1::SELF_SUPERVISED);
  c.set_classical_fill_prior(completion);
  c.set_variant(variant == "image" ? depth::v1::IMAGE_BASED : depth::v1::RECURRENT);
  const bool paper = size == "paper";
  c.set_input_height(paper ? 192 : 96);
  c.set_input_width(paper ? 640 : 320);
  c.set_lstm_hidden_channels(paper ? 512 : 128);
  depth::DepthNet net(depth::WithDefaults(c));
  if (const std::string file = absl::GetFlag(FLAGS_checkpoint); !file.empty()) {
    absl::StatusOr<depth::LoadedCheckpoint> loaded = depth::LoadCheckpoint(file);
    if (!loaded.ok()) {
      std::fprintf(stderr, "depth_bench: %s\n", std::string(loaded.status().message()).c_str());
      return 2;
    }
    net = loaded->net;
    c = net->config();
  }
  net->eval();
  torch::NoGradGuard no_grad;
  depth::PrepareModule(*net, precision);
  for (const std::string& batch_flag : List(absl::GetFlag(FLAGS_batches))) {
    int batch = 1;
    if (!absl::SimpleAtoi(batch_flag, &batch) || batch < 1) return 2;
    torch::Tensor image = depth::PrepareInput(torch::rand({batch, 3, c.input_height(), c.input_width()}), precision);
    // Completion: 8 scan lines' worth of points (every 12th row, every other column), 5-80 m.
    torch::Tensor sparse;
    if (completion) {
      sparse = torch::zeros({batch, 1, c.input_height(), c.input_width()});
      sparse.slice(2, 0, c.input_height(), 12).slice(3, 0, c.input_width(), 2).uniform_(5, 80);
    }
    depth::LstmState state = net->StateOrInitial({}, batch);
    const auto step = [&] {
      depth::DepthNetOutput out = net->forward(image, sparse, state);
      torch::Tensor depth = net->ToDepth(out.disparities[0]).to(torch::kFloat32);
      if (out.state.defined()) state = out.state;
    };
    const double ms = TimeMs(steps, step);
    const double gflops = 2.0 * static_cast<double>(net->Macs()) * batch / (ms * 1e6);
    std::printf("%-10s %-8s %-9s %5d %7d %-5s %10.2f %9.2f %8.1f %8.1f %8.0f%%\n", setting.c_str(), size.c_str(),
                variant.c_str(), batch, threads, precision_name.c_str(), ms, ms / batch, gflops, ceiling,
                100 * gflops / ceiling);
    if (const std::string profile = absl::GetFlag(FLAGS_profile); !profile.empty()) {
      const std::string path = profile + (completion ? ".completion." : ".") + size + "." + variant + ".b" +
                               batch_flag + ".t" + threads_flag + "." + precision_name + ".json";
      {
        torch::autograd::profiler::RecordProfile record(path);
        for (int i = 0; i < steps; ++i) step();
      }
      std::printf("  profile: %s\n", path.c_str());
    }
    if (absl::GetFlag(FLAGS_breakdown) && !completion) {  // the encoder alone takes no sparse input here
      const torch::Tensor input = image.to(net->ComputeDtype());
      std::vector<torch::Tensor> features = net->encoder()->forward(input, {});
      const double encoder_ms = TimeMs(steps, [&] { net->encoder()->forward(input, {}); });
      double lstm_ms = 0;
      if (net->recurrent()) {
        lstm_ms = TimeMs(steps, [&] { net->lstm()->forward(features[4], state); });
        features[4] = net->lstm()->forward(features[4], state).first.to(net->ComputeDtype());
      }
      const double decoder_ms = TimeMs(steps, [&] { net->decoder()->forward(features); });
      std::printf("  breakdown: encoder %.2f ms, ConvLSTM %.2f ms, decoder %.2f ms (sum %.2f)\n", encoder_ms, lstm_ms,
                  decoder_ms, encoder_ms + lstm_ms + decoder_ms);
    }
    std::fflush(stdout);
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  absl::ParseCommandLine(argc, argv);
  const int steps = std::max(1, absl::GetFlag(FLAGS_steps));
  if (absl::GetFlag(FLAGS_train)) return TrainBench(steps);
  std::printf("depth_bench: median of %d steps; GFLOP/s = 2 x MACs x batch / time\n", steps);
  std::printf("%-10s %-8s %-9s %5s %7s %-5s %10s %9s %8s %8s %9s\n", "setting", "size", "variant", "batch", "threads",
              "prec", "step ms", "ms/frame", "GFLOP/s", "ceiling", "% of ceil");
  for (const std::string& threads_flag : List(absl::GetFlag(FLAGS_threads))) {
    int threads = 1;
    if (!absl::SimpleAtoi(threads_flag, &threads) || threads < 1) {
      std::fprintf(stderr, "depth_bench: --threads %s is not a count\n", threads_flag.c_str());
      return 2;
    }
    depth::ConfigureTorchThreads(threads);
    for (const std::string& precision_name : List(absl::GetFlag(FLAGS_precisions))) {
      absl::StatusOr<depth::InferencePrecision> precision = depth::ParseInferencePrecision(precision_name);
      if (!precision.ok()) {
        std::fprintf(stderr, "depth_bench: %s\n", std::string(precision.status().message()).c_str());
        return 2;
      }
      if (absl::Status usable = depth::CheckPrecisionSupported(*precision); !usable.ok()) {
        std::printf("%s: skipped (%s)\n", precision_name.c_str(), std::string(usable.message()).c_str());
        continue;
      }
      const double ceiling = CeilingGflops(*precision, steps);
      for (const std::string& setting : List(absl::GetFlag(FLAGS_settings))) {
        const bool completion = setting == "completion";
        if (!completion && setting != "selfsup") {
          std::fprintf(stderr, "depth_bench: --settings %s is not selfsup or completion\n", setting.c_str());
          return 2;
        }
        for (const std::string& size : List(absl::GetFlag(FLAGS_sizes))) {
          for (const std::string& variant : List(absl::GetFlag(FLAGS_variants))) {
            if (const int rc = BenchNetwork(completion, size, variant, *precision, precision_name, threads,
                                            threads_flag, ceiling, steps);
                rc != 0) {
              return rc;
            }
          }
        }
      }
    }
  }
  return 0;
}
