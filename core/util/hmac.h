// HMAC-SHA256 (OpenSSL's libcrypto) for data that must prove where it came from: session
// snapshots are signed with a server secret so that a forged or edited one is refused.
#pragma once

#include <string>

namespace depth {

// 32-byte HMAC-SHA256 of `data` under `key`.
std::string HmacSha256(const std::string& key, const std::string& data);
// SHA-256 of `data`, 32 bytes.
std::string Sha256(const std::string& data);
// Equal length and bytes, in time independent of where they differ.
bool ConstantTimeEqual(const std::string& a, const std::string& b);
// Lower-case hexadecimal.
std::string ToHex(const std::string& bytes);

}  // namespace depth
