// libFuzzer target: a checkpoint file from arbitrary bytes through every check the loader
// applies before it builds a network (ParseCheckpoint: framing, header, model configuration, tensor
// table, byte ranges, INT8 scales, non-finite weights). The input is the file without its trailing
// CRC-32, which is appended here so that mutations get past the checksum to the parser; a wrong
// checksum is refused first, and checkpoint_test covers that.
#include <torch/torch.h>

#include <cstddef>
#include <cstdint>
#include <string>

#include "core/model/checkpoint.h"
#include "core/util/crc32.h"

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  torch::set_num_threads(1);
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  std::string bytes(reinterpret_cast<const char*>(data), size);
  const uint32_t crc = depth::Crc32(bytes.data(), bytes.size());
  bytes.append(reinterpret_cast<const char*>(&crc), sizeof(crc));
  absl::StatusOr<depth::CheckpointContents> contents = depth::ParseCheckpoint(bytes, "fuzz input");
  if (!contents.ok()) return 0;
  // Accepted: every record decoded into a tensor of exactly its declared shape.
  for (const auto& rec : contents->header.tensors()) {
    auto it = contents->tensors.find(rec.name());
    if (it == contents->tensors.end() || it->second.dim() != rec.shape_size()) __builtin_trap();
    for (int d = 0; d < rec.shape_size(); ++d)
      if (it->second.size(d) != rec.shape(d)) __builtin_trap();
  }
  return 0;
}
