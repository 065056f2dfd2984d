#include "core/model/checkpoint.h"

#include <cmath>
#include <cstring>
#include <fstream>
#include <limits>
#include <sstream>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "core/model/model_config.h"
#include "core/util/crc32.h"
#include "core/util/status.h"

namespace depth {
namespace {

constexpr char kMagic[8] = {'R', 'D', 'E', 'P', 'T', 'H', 'C', 'K'};
constexpr uint32_t kFormatVersion = 1;
constexpr size_t kPrefixBytes = sizeof(kMagic) + sizeof(uint32_t) + sizeof(uint64_t);
constexpr size_t kCrcBytes = sizeof(uint32_t);
// Header sizes beyond this mean a corrupted length field, not a real model.
constexpr uint64_t kMaxHeaderBytes = 64ull << 20;

v1::TensorDType ToProtoDType(torch::ScalarType t) {
  switch (t) {
    case torch::kFloat32:
      return v1::FLOAT32;
    case torch::kFloat16:
      return v1::FLOAT16;
    case torch::kBFloat16:
      return v1::BFLOAT16;
    case torch::kInt64:
      return v1::INT64;
    case torch::kUInt8:
      return v1::UINT8;
    case torch::kInt8:
      return v1::INT8;
    default:
      return v1::DTYPE_UNSPECIFIED;
  }
}

absl::StatusOr<torch::ScalarType> FromProtoDType(v1::TensorDType t) {
  switch (t) {
    case v1::FLOAT32:
      return torch::kFloat32;
    case v1::FLOAT16:
      return torch::kFloat16;
    case v1::BFLOAT16:
      return torch::kBFloat16;
    case v1::INT64:
      return torch::kInt64;
    case v1::UINT8:
      return torch::kUInt8;
    case v1::INT8:
      return torch::kInt8;
    default:
      return absl::DataLossError(absl::StrCat("unknown tensor dtype ", t));
  }
}

template <typename T>
void AppendRaw(std::string* out, T value) {
  out->append(reinterpret_cast<const char*>(&value), sizeof(T));
}

template <typename T>
T ReadRaw(const std::string& in, size_t offset) {
  T value;
  std::memcpy(&value, in.data() + offset, sizeof(T));
  return value;
}

// Named parameters and buffers of a module, with a prefix: the tensors a checkpoint stores.
std::vector<std::pair<std::string, torch::Tensor>> StateTensors(const torch::nn::Module& module,
                                                                const std::string& prefix) {
  std::vector<std::pair<std::string, torch::Tensor>> out;
  for (const auto& p : module.named_parameters()) out.emplace_back(prefix + p.key(), p.value());
  for (const auto& b : module.named_buffers()) out.emplace_back(prefix + b.key(), b.value());
  return out;
}

absl::StatusOr<std::string> ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot open checkpoint '", path, "'"));
  std::ostringstream buffer;
  buffer << in.rdbuf();
  if (in.bad()) return absl::DataLossError(absl::StrCat("error reading checkpoint '", path, "'"));
  return buffer.str();
}

// Verifies framing and checksum; on success fills the header and the payload offset.
absl::Status ParseFrame(const std::string& path, const std::string& bytes, v1::CheckpointHeader* header,
                        size_t* payload_offset, size_t* payload_size) {
  if (bytes.size() < kPrefixBytes + kCrcBytes) {
    return absl::DataLossError(absl::StrCat("checkpoint '", path, "' is truncated: ", bytes.size(), " bytes"));
  }
  if (std::memcmp(bytes.data(), kMagic, sizeof(kMagic)) != 0) {
    return absl::InvalidArgumentError(absl::StrCat("'", path, "' is not a recurrent-depth checkpoint (bad magic)"));
  }
  const uint32_t version = ReadRaw<uint32_t>(bytes, sizeof(kMagic));
  if (version != kFormatVersion) {
    return absl::FailedPreconditionError(absl::StrCat("checkpoint '", path, "' has format version ", version,
                                                      "; this build reads version ", kFormatVersion));
  }
  const uint64_t header_size = ReadRaw<uint64_t>(bytes, sizeof(kMagic) + sizeof(uint32_t));
  if (header_size > kMaxHeaderBytes || kPrefixBytes + header_size + kCrcBytes > bytes.size()) {
    return absl::DataLossError(absl::StrCat("checkpoint '", path, "' is truncated or corrupted: header of ",
                                            header_size, " bytes in a file of ", bytes.size()));
  }
  const uint32_t stored_crc = ReadRaw<uint32_t>(bytes, bytes.size() - kCrcBytes);
  const uint32_t actual_crc = Crc32(bytes.data(), bytes.size() - kCrcBytes);
  if (stored_crc != actual_crc) {
    return absl::DataLossError(absl::StrCat("checkpoint '", path, "' is corrupted or truncated: checksum mismatch"));
  }
  if (!header->ParseFromArray(bytes.data() + kPrefixBytes, static_cast<int>(header_size))) {
    return absl::DataLossError(absl::StrCat("checkpoint '", path, "' has an unreadable header"));
  }
  *payload_offset = kPrefixBytes + header_size;
  *payload_size = bytes.size() - kCrcBytes - *payload_offset;
  return absl::OkStatus();
}

// Copies one stored tensor out of the payload after checking its type and byte range.
absl::StatusOr<torch::Tensor> ReadTensor(const std::string& path, const v1::TensorRecord& rec, const std::string& bytes,
                                         size_t payload_offset, size_t payload_size) {
  DEPTH_ASSIGN_OR_RETURN(torch::ScalarType dtype, FromProtoDType(rec.dtype()));
  std::vector<int64_t> shape(rec.shape().begin(), rec.shape().end());
  uint64_t numel = 1;
  for (int64_t s : shape) {
    if (s < 0)
      return absl::DataLossError(
          absl::StrCat("checkpoint '", path, "' tensor '", rec.name(), "' has a negative dimension"));
    // A product past 2^64 would wrap and could match a small byte count.
    if (s > 0 && numel > std::numeric_limits<uint64_t>::max() / static_cast<uint64_t>(s))
      return absl::DataLossError(absl::StrCat("checkpoint '", path, "' tensor '", rec.name(), "' is impossibly large"));
    numel *= static_cast<uint64_t>(s);
  }
  if (rec.offset() > payload_size || rec.size_bytes() > payload_size - rec.offset() ||
      rec.size_bytes() != numel * torch::elementSize(dtype)) {
    return absl::DataLossError(absl::StrCat("checkpoint '", path, "' tensor '", rec.name(), "' has a bad byte range"));
  }
  torch::Tensor t = torch::empty(shape, torch::TensorOptions().dtype(dtype));
  // An empty tensor has no storage (data_ptr null), and memcpy from or to null is undefined even
  // for zero bytes (fuzz_checkpoint_parse's corpus keeps such a file).
  if (rec.size_bytes() > 0) std::memcpy(t.data_ptr(), bytes.data() + payload_offset + rec.offset(), rec.size_bytes());
  if (dtype == torch::kInt8) {
    const auto bad_scale = [](float s) { return !(s > 0) || !std::isfinite(s); };
    const bool per_channel = rec.channel_scales_size() > 0;
    bool ok = per_channel ? (!shape.empty() && rec.channel_scales_size() == shape[0]) : !bad_scale(rec.scale());
    for (float s : rec.channel_scales()) ok = ok && !bad_scale(s);
    if (!ok)
      return absl::DataLossError(absl::StrCat("checkpoint '", path, "' tensor '", rec.name(), "' has bad INT8 scales"));
    if (per_channel) {
      std::vector<int64_t> scale_shape(shape.size(), 1);
      scale_shape[0] = shape[0];
      const torch::Tensor scales =
          torch::tensor(std::vector<float>(rec.channel_scales().begin(), rec.channel_scales().end())).view(scale_shape);
      t = t.to(torch::kFloat32).mul_(scales);
    } else {
      t = t.to(torch::kFloat32).mul_(rec.scale());
    }
  }
  return t;
}

// Copies the stored tensors named `prefix + name` into `module`'s parameters and buffers.
absl::Status LoadInto(const std::string& path, const std::map<std::string, torch::Tensor>& stored,
                      torch::nn::Module& module, const std::string& prefix) {
  torch::NoGradGuard no_grad;
  size_t expected = 0;
  for (auto& [name, target] : StateTensors(module, prefix)) {
    ++expected;
    auto it = stored.find(name);
    if (it == stored.end()) {
      return absl::FailedPreconditionError(
          absl::StrCat("checkpoint '", path, "' has no tensor '", name, "' that its model configuration requires"));
    }
    if (it->second.sizes() != target.sizes()) {
      return absl::FailedPreconditionError(absl::StrCat(
          "checkpoint '", path, "' tensor '", name, "' has shape [", absl::StrJoin(it->second.sizes(), ","),
          "], the model expects [", absl::StrJoin(target.sizes().vec(), ","), "]"));
    }
    target.copy_(it->second.to(target.dtype()));
  }
  size_t present = 0;
  for (const auto& [name, t] : stored) {
    if (name.rfind(prefix, 0) == 0) ++present;
  }
  if (present != expected) {
    return absl::FailedPreconditionError(absl::StrCat("checkpoint '", path, "' holds ", present, " '", prefix,
                                                      "' tensors, the configured model has ", expected));
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status SaveCheckpoint(const std::string& path, DepthNet& net, const v1::TrainingMetadata& training,
                            const CheckpointWriteOptions& options) {
  return CallGuarded("saving checkpoint", [&]() -> absl::Status {
    v1::CheckpointHeader header;
    *header.mutable_model() = net->config();
    *header.mutable_training() = training;
    header.set_has_pose_net(options.pose != nullptr);

    auto tensors = StateTensors(*net, "depth.");
    if (options.pose != nullptr) {
      auto pose_tensors = StateTensors(**options.pose, "pose.");
      tensors.insert(tensors.end(), pose_tensors.begin(), pose_tensors.end());
    }
    const size_t num_model_tensors = tensors.size();
    for (const auto& [name, t] : options.extra) tensors.emplace_back("extra." + name, t);

    std::string payload;
    for (size_t i = 0; i < tensors.size(); ++i) {
      torch::Tensor t = tensors[i].second.detach().to(torch::kCPU).contiguous();
      std::vector<float> channel_scales;
      if (options.precision != StoragePrecision::kFloat32 && i < num_model_tensors && t.is_floating_point()) {
        if (options.precision == StoragePrecision::kInt8 && t.numel() >= 4096 && t.dim() >= 1) {
          // One step per output channel: a tensor-wide step is set by the widest channel and
          // rounds narrow channels coarsely (docs/RESULTS.md compares the two).
          const torch::Tensor max_abs = t.abs().reshape({t.size(0), -1}).amax(1).to(torch::kFloat32);
          const torch::Tensor scales =
              torch::where(max_abs > 0, max_abs / 127.0, torch::ones_like(max_abs)).contiguous();
          channel_scales.assign(scales.data_ptr<float>(), scales.data_ptr<float>() + scales.numel());
          std::vector<int64_t> scale_shape(static_cast<size_t>(t.dim()), 1);
          scale_shape[0] = t.size(0);
          t = t.div(scales.view(scale_shape)).round().clamp(-127, 127).to(torch::kInt8).contiguous();
        } else {
          t = t.to(torch::kFloat16);
        }
      }
      const v1::TensorDType dtype = ToProtoDType(t.scalar_type());
      if (dtype == v1::DTYPE_UNSPECIFIED) {
        return absl::InvalidArgumentError(
            absl::StrCat("tensor '", tensors[i].first, "' has unsupported type ", c10::toString(t.scalar_type())));
      }
      v1::TensorRecord* rec = header.add_tensors();
      rec->set_name(tensors[i].first);
      rec->set_dtype(dtype);
      for (int64_t s : t.sizes()) rec->add_shape(s);
      rec->set_offset(payload.size());
      rec->set_size_bytes(t.numel() * t.element_size());
      for (float s : channel_scales) rec->add_channel_scales(s);
      payload.append(static_cast<const char*>(t.data_ptr()), rec->size_bytes());
    }

    std::string header_bytes;
    if (!header.SerializeToString(&header_bytes)) return absl::InternalError("cannot serialise checkpoint header");
    std::string file;
    file.reserve(kPrefixBytes + header_bytes.size() + payload.size() + kCrcBytes);
    file.append(kMagic, sizeof(kMagic));
    AppendRaw<uint32_t>(&file, kFormatVersion);
    AppendRaw<uint64_t>(&file, header_bytes.size());
    file += header_bytes;
    file += payload;
    AppendRaw<uint32_t>(&file, Crc32(file.data(), file.size()));

    const std::string tmp = path + ".tmp";
    {
      std::ofstream out(tmp, std::ios::binary | std::ios::trunc);
      if (!out) return absl::PermissionDeniedError(absl::StrCat("cannot write '", tmp, "'"));
      out.write(file.data(), static_cast<std::streamsize>(file.size()));
      out.flush();
      if (!out) return absl::DataLossError(absl::StrCat("short write to '", tmp, "' (disk full?)"));
    }
    if (std::rename(tmp.c_str(), path.c_str()) != 0) {
      return absl::PermissionDeniedError(absl::StrCat("cannot rename '", tmp, "' to '", path, "'"));
    }
    return absl::OkStatus();
  });
}

absl::StatusOr<v1::CheckpointHeader> ReadCheckpointHeader(const std::string& path) {
  DEPTH_ASSIGN_OR_RETURN(std::string bytes, ReadFile(path));
  v1::CheckpointHeader header;
  size_t offset = 0, size = 0;
  DEPTH_RETURN_IF_ERROR(ParseFrame(path, bytes, &header, &offset, &size));
  return header;
}

absl::StatusOr<CheckpointContents> ParseCheckpoint(const std::string& bytes, const std::string& path) {
  CheckpointContents contents;
  size_t payload_offset = 0, payload_size = 0;
  DEPTH_RETURN_IF_ERROR(ParseFrame(path, bytes, &contents.header, &payload_offset, &payload_size));
  if (absl::Status s = ValidateModelConfig(WithDefaults(contents.header.model())); !s.ok()) {
    return absl::FailedPreconditionError(
        absl::StrCat("checkpoint '", path, "' has an invalid model config: ", s.message()));
  }
  DEPTH_RETURN_IF_ERROR(CallGuarded("reading checkpoint tensors", [&]() -> absl::Status {
    for (const auto& rec : contents.header.tensors()) {
      if (contents.tensors.count(rec.name())) {
        return absl::DataLossError(absl::StrCat("checkpoint '", path, "' holds tensor '", rec.name(), "' twice"));
      }
      DEPTH_ASSIGN_OR_RETURN(torch::Tensor t, ReadTensor(path, rec, bytes, payload_offset, payload_size));
      // NaN or infinite weights are a diverged run: served, they would answer NaN depth.
      const bool network_tensor = rec.name().rfind("depth.", 0) == 0 || rec.name().rfind("pose.", 0) == 0;
      if (network_tensor && t.is_floating_point() && !torch::isfinite(t).all().item<bool>()) {
        return absl::DataLossError(absl::StrCat("checkpoint '", path, "' tensor '", rec.name(),
                                                "' holds NaN or infinite values (a diverged training run?)"));
      }
      contents.tensors.emplace(rec.name(), std::move(t));
    }
    return absl::OkStatus();
  }));
  return contents;
}

absl::StatusOr<LoadedCheckpoint> LoadCheckpoint(const std::string& path, const torch::Device& device) {
  DEPTH_ASSIGN_OR_RETURN(CheckpointContents contents, [&]() -> absl::StatusOr<CheckpointContents> {
    DEPTH_ASSIGN_OR_RETURN(std::string bytes, ReadFile(path));
    return ParseCheckpoint(bytes, path);  // the file's bytes are let go once decoded
  }());
  LoadedCheckpoint loaded;
  loaded.header = std::move(contents.header);
  const v1::ModelConfig config = WithDefaults(loaded.header.model());
  absl::Status status = CallGuarded("loading checkpoint", [&]() -> absl::Status {
    loaded.net = DepthNet(config);
    DEPTH_RETURN_IF_ERROR(LoadInto(path, contents.tensors, *loaded.net, "depth."));
    if (loaded.header.has_pose_net()) {
      loaded.pose = PoseNet();
      DEPTH_RETURN_IF_ERROR(LoadInto(path, contents.tensors, *loaded.pose, "pose."));
      loaded.pose->to(device);
    }
    for (auto& [name, t] : contents.tensors) {
      if (name.rfind("extra.", 0) == 0) loaded.extra[name.substr(6)] = t;
    }
    loaded.net->to(device);
    return absl::OkStatus();
  });
  if (!status.ok()) return status;
  return loaded;
}

}  // namespace depth
