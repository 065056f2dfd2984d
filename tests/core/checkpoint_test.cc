#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "core/model/checkpoint.h"
#include "core/model/model_config.h"
#include "core/util/crc32.h"

namespace depth {
namespace {

namespace fs = std::filesystem;

std::string ReadAll(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::ostringstream s;
  s << in.rdbuf();
  return s.str();
}

void WriteAll(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

class CheckpointTest : public testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() / ("depth_ckpt_test_" + std::to_string(::getpid()));
    fs::create_directories(dir_);
    v1::ModelConfig c;
    c.set_setting(v1::COMPLETION);
    c.set_variant(v1::RECURRENT);
    c.set_input_height(64);
    c.set_input_width(64);
    c.set_lstm_hidden_channels(16);
    config_ = WithDefaults(c);
    net_ = DepthNet(config_);
    // Non-trivial weights, BN statistics and initial state, so a round trip proves something.
    torch::NoGradGuard no_grad;
    for (auto& p : net_->parameters()) p.normal_();
    net_->train();
    net_->forward(torch::rand({2, 3, 64, 64}), torch::rand({2, 1, 64, 64}) * 20, net_->InitialState(2));
    metadata_.set_model_version("test-v1");
    metadata_.set_software_version(DEPTH_VERSION);
    metadata_.set_step(1234);
    metadata_.set_stage(2);
    metadata_.set_fx_norm(0.58f);
    metadata_.set_data_licence("synthetic, project's own");
    (*metadata_.mutable_notes())["command"] = "unit test";
  }
  void TearDown() override { fs::remove_all(dir_); }

  std::string Path(const std::string& name) const { return (dir_ / name).string(); }

  std::string SaveDefault(const std::string& name) {
    const std::string path = Path(name);
    CheckpointWriteOptions options;
    options.pose = &pose_;
    options.extra["optimizer.step"] = torch::tensor({int64_t{77}});
    absl::Status s = SaveCheckpoint(path, net_, metadata_, options);
    EXPECT_TRUE(s.ok()) << s;
    return path;
  }

  fs::path dir_;
  v1::ModelConfig config_;
  DepthNet net_{nullptr};
  PoseNet pose_;
  v1::TrainingMetadata metadata_;
};

TEST_F(CheckpointTest, RoundTripIsBitExact) {
  const std::string path = SaveDefault("model.ckpt");
  absl::StatusOr<LoadedCheckpoint> loaded = LoadCheckpoint(path);
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  EXPECT_EQ(loaded->header.model().SerializeAsString(), config_.SerializeAsString());
  EXPECT_EQ(loaded->header.training().model_version(), "test-v1");
  EXPECT_EQ(loaded->header.training().step(), 1234);
  EXPECT_EQ(loaded->header.training().notes().at("command"), "unit test");

  const auto original = net_->named_parameters();
  const auto restored = loaded->net->named_parameters();
  ASSERT_EQ(original.size(), restored.size());
  for (const auto& p : original) {
    EXPECT_TRUE(torch::equal(p.value(), restored[p.key()])) << p.key();
  }
  const auto original_buffers = net_->named_buffers();
  const auto restored_buffers = loaded->net->named_buffers();
  for (const auto& b : original_buffers) {
    EXPECT_TRUE(torch::equal(b.value(), restored_buffers[b.key()])) << b.key();
  }
  EXPECT_TRUE(torch::equal(net_->initial_hidden(), loaded->net->initial_hidden()));
  ASSERT_FALSE(loaded->pose.is_empty());
  for (const auto& p : pose_->named_parameters()) {
    EXPECT_TRUE(torch::equal(p.value(), loaded->pose->named_parameters()[p.key()])) << p.key();
  }
  ASSERT_EQ(loaded->extra.count("optimizer.step"), 1u);
  EXPECT_EQ(loaded->extra["optimizer.step"].item<int64_t>(), 77);

  // Same outputs in inference mode.
  net_->eval();
  loaded->net->eval();
  torch::NoGradGuard no_grad;
  const torch::Tensor image = torch::rand({1, 3, 64, 64}), sparse = torch::rand({1, 1, 64, 64}) * 30;
  EXPECT_TRUE(torch::equal(net_->forward(image, sparse, net_->InitialState(1)).disparities[0],
                           loaded->net->forward(image, sparse, loaded->net->InitialState(1)).disparities[0]));
}

TEST_F(CheckpointTest, Float16StorageHalvesTheFileAndRoundsWeights) {
  const std::string full = SaveDefault("full.ckpt");
  CheckpointWriteOptions options;
  options.precision = StoragePrecision::kFloat16;
  const std::string half = Path("half.ckpt");
  ASSERT_TRUE(SaveCheckpoint(half, net_, metadata_, options).ok());
  const auto full_size = fs::file_size(full), half_size = fs::file_size(half);
  EXPECT_LT(half_size, full_size * 0.45);  // the full file also holds the pose network
  absl::StatusOr<LoadedCheckpoint> loaded = LoadCheckpoint(half);
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  EXPECT_TRUE(loaded->pose.is_empty());
  for (const auto& p : net_->named_parameters()) {
    const torch::Tensor restored = loaded->net->named_parameters()[p.key()];
    EXPECT_EQ(restored.dtype(), torch::kFloat32);
    EXPECT_TRUE(torch::equal(restored, p.value().to(torch::kFloat16).to(torch::kFloat32))) << p.key();
  }
}

TEST_F(CheckpointTest, Int8StorageQuartersWeightsWithinHalfAStepOfEachChannel) {
  CheckpointWriteOptions half_options, int8_options;
  half_options.precision = StoragePrecision::kFloat16;
  int8_options.precision = StoragePrecision::kInt8;
  const std::string half = Path("half8.ckpt"), q8 = Path("q8.ckpt");
  ASSERT_TRUE(SaveCheckpoint(half, net_, metadata_, half_options).ok());
  ASSERT_TRUE(SaveCheckpoint(q8, net_, metadata_, int8_options).ok());
  EXPECT_LT(fs::file_size(q8), fs::file_size(half) * 0.6);
  absl::StatusOr<LoadedCheckpoint> loaded = LoadCheckpoint(q8);
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  for (const auto& p : net_->named_parameters()) {
    const torch::Tensor restored = loaded->net->named_parameters()[p.key()];
    if (p.value().numel() >= 4096) {
      // Within half a step of each output channel's own range (per-channel scales).
      const torch::Tensor w = p.value().reshape({p.value().size(0), -1});
      const torch::Tensor step = w.abs().amax(1, /*keepdim=*/true) / 127.0;
      const torch::Tensor err = (restored.reshape_as(w) - w).abs();
      EXPECT_TRUE((err <= 0.5 * step * 1.001 + 1e-12).all().item<bool>()) << p.key();  // float rounding of the division
    } else {
      EXPECT_TRUE(torch::equal(restored, p.value().to(torch::kFloat16).to(torch::kFloat32))) << p.key();
    }
  }
}

TEST_F(CheckpointTest, TruncatedFileGivesDataLoss) {
  const std::string path = SaveDefault("model.ckpt");
  const std::string bytes = ReadAll(path);
  for (size_t keep : {size_t{0}, size_t{10}, size_t{30}, bytes.size() / 2, bytes.size() - 1}) {
    WriteAll(path, bytes.substr(0, keep));
    absl::StatusOr<LoadedCheckpoint> loaded = LoadCheckpoint(path);
    ASSERT_FALSE(loaded.ok()) << "kept " << keep << " bytes";
    EXPECT_EQ(loaded.status().code(), absl::StatusCode::kDataLoss) << loaded.status();
    EXPECT_NE(loaded.status().message().find(path), std::string::npos) << loaded.status();
  }
}

TEST_F(CheckpointTest, FlippedBitGivesChecksumError) {
  const std::string path = SaveDefault("model.ckpt");
  std::string bytes = ReadAll(path);
  for (size_t at : {size_t{25}, bytes.size() / 3, bytes.size() - 10}) {
    std::string corrupted = bytes;
    corrupted[at] ^= 0x10;
    WriteAll(path, corrupted);
    absl::StatusOr<LoadedCheckpoint> loaded = LoadCheckpoint(path);
    ASSERT_FALSE(loaded.ok()) << "flip at " << at;
    EXPECT_EQ(loaded.status().code(), absl::StatusCode::kDataLoss);
    EXPECT_NE(loaded.status().message().find("checksum"), std::string::npos) << loaded.status();
  }
}

TEST_F(CheckpointTest, NotACheckpointAndMissingFile) {
  const std::string path = Path("notes.txt");
  WriteAll(path, "this is a text file, long enough to have a header and a checksum");
  EXPECT_EQ(LoadCheckpoint(path).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(LoadCheckpoint(Path("absent.ckpt")).status().code(), absl::StatusCode::kNotFound);
}

TEST_F(CheckpointTest, ConfigThatDoesNotMatchTheWeightsIsRejected) {
  const std::string path = SaveDefault("model.ckpt");
  const std::string bytes = ReadAll(path);
  // Rewrite the header with a different hidden size and a valid checksum: the framing is fine,
  // only the configuration disagrees with the stored tensors.
  uint64_t header_size = 0;
  std::memcpy(&header_size, bytes.data() + 12, sizeof(header_size));
  v1::CheckpointHeader header;
  ASSERT_TRUE(header.ParseFromArray(bytes.data() + 20, static_cast<int>(header_size)));
  header.mutable_model()->set_lstm_hidden_channels(24);
  const std::string new_header = header.SerializeAsString();
  std::string file = bytes.substr(0, 12);
  const uint64_t new_size = new_header.size();
  file.append(reinterpret_cast<const char*>(&new_size), sizeof(new_size));
  file += new_header;
  file += bytes.substr(20 + header_size, bytes.size() - 4 - 20 - header_size);
  const uint32_t crc = Crc32(file.data(), file.size());
  file.append(reinterpret_cast<const char*>(&crc), sizeof(crc));
  WriteAll(path, file);

  absl::StatusOr<LoadedCheckpoint> loaded = LoadCheckpoint(path);
  ASSERT_FALSE(loaded.ok());
  EXPECT_EQ(loaded.status().code(), absl::StatusCode::kFailedPrecondition);
  EXPECT_NE(loaded.status().message().find("shape"), std::string::npos) << loaded.status();
}

TEST_F(CheckpointTest, HeaderOnlyReadForTools) {
  const std::string path = SaveDefault("model.ckpt");
  absl::StatusOr<v1::CheckpointHeader> header = ReadCheckpointHeader(path);
  ASSERT_TRUE(header.ok()) << header.status();
  EXPECT_TRUE(header->has_pose_net());
  EXPECT_EQ(header->model().lstm_hidden_channels(), 16);
  EXPECT_GT(header->tensors_size(), 100);
}

// A checkpoint's bytes framed as the loader expects: magic, version 1, header length, header,
// payload, CRC-32 of everything before it.
std::string Framed(const v1::CheckpointHeader& header, const std::string& payload) {
  const std::string h = header.SerializeAsString();
  std::string file("RDEPTHCK", 8);
  const uint32_t version = 1;
  const uint64_t length = h.size();
  file.append(reinterpret_cast<const char*>(&version), 4).append(reinterpret_cast<const char*>(&length), 8);
  file += h + payload;
  const uint32_t crc = Crc32(file.data(), file.size());
  return file.append(reinterpret_cast<const char*>(&crc), 4);
}

v1::CheckpointHeader SmallHeader() {
  v1::CheckpointHeader header;
  v1::ModelConfig* m = header.mutable_model();
  m->set_setting(v1::SELF_SUPERVISED);
  m->set_variant(v1::RECURRENT);
  m->set_input_height(64);
  m->set_input_width(96);
  return header;
}

// Hostile tensor tables of the kind tests/fuzz/fuzz_checkpoint_parse.cc feeds the parser, each
// refused or read without undefined behaviour.
TEST(ParseCheckpoint, EmptyHugeAndNonFiniteTensorsAreHandled) {
  {  // an empty tensor (no storage): read as empty, not a memcpy to null (which UBSan reports)
    v1::CheckpointHeader header = SmallHeader();
    v1::TensorRecord* rec = header.add_tensors();
    rec->set_name("extra.empty");
    rec->set_dtype(v1::FLOAT32);
    rec->add_shape(0);
    rec->add_shape(3);
    auto contents = ParseCheckpoint(Framed(header, ""), "empty");
    ASSERT_TRUE(contents.ok()) << contents.status();
    EXPECT_EQ(contents->tensors.at("extra.empty").numel(), 0);
  }
  {  // dimensions whose product wraps past 2^64 to a small byte count
    v1::CheckpointHeader header = SmallHeader();
    v1::TensorRecord* rec = header.add_tensors();
    rec->set_name("extra.wrap");
    rec->set_dtype(v1::FLOAT32);
    rec->add_shape(int64_t{1} << 62);
    rec->add_shape(4);
    rec->set_size_bytes(0);
    auto contents = ParseCheckpoint(Framed(header, ""), "wrap");
    EXPECT_EQ(contents.status().code(), absl::StatusCode::kDataLoss) << contents.status();
    EXPECT_NE(contents.status().message().find("impossibly large"), std::string::npos) << contents.status();
  }
  {  // a NaN weight (a diverged run) is refused; the same value in optimizer state is kept
    for (const char* name : {"depth.decoder.w", "extra.adam"}) {
      v1::CheckpointHeader header = SmallHeader();
      v1::TensorRecord* rec = header.add_tensors();
      rec->set_name(name);
      rec->set_dtype(v1::FLOAT32);
      rec->add_shape(2);
      rec->set_size_bytes(8);
      const float values[2] = {1.0f, std::nanf("")};
      auto contents = ParseCheckpoint(Framed(header, std::string(reinterpret_cast<const char*>(values), 8)), name);
      if (std::string(name).rfind("depth.", 0) == 0) {
        EXPECT_EQ(contents.status().code(), absl::StatusCode::kDataLoss) << contents.status();
      } else {
        EXPECT_TRUE(contents.ok()) << contents.status();
      }
    }
  }
}

TEST(Crc32, KnownVector) {
  // The standard check value of CRC-32/ISO-HDLC.
  EXPECT_EQ(Crc32("123456789", 9), 0xCBF43926u);
  // Incremental use gives the same result.
  EXPECT_EQ(Crc32("6789", 4, Crc32("12345", 5)), 0xCBF43926u);
}

}  // namespace
}  // namespace depth
