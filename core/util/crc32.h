// CRC-32 (IEEE 802.3, the zlib/PNG polynomial), used to detect corrupted files.
#pragma once

#include <cstddef>
#include <cstdint>

namespace depth {

// Continues a CRC-32 over `size` bytes; start with crc = 0.
uint32_t Crc32(const void* data, size_t size, uint32_t crc = 0);

}  // namespace depth
