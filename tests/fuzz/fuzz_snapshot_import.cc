// libFuzzer target: session snapshots (ImportSession's blob, a drain's state_dir file,
// a Redis store entry) from arbitrary bytes through SessionManager::Import. The first input byte
// picks the mode: bit 0 set, the rest is a SessionState that this harness signs with the server's
// key (as a snapshot written by a buggy or older server would be), so mutations reach every field
// check after the signature; bit 0 clear, the rest is the whole blob as a client would send it (a
// forgery must stop at the checksum or signature). Bit 1 picks a client's import (owner given)
// or the server's own restore (owner trusted from the snapshot). An accepted snapshot must give a
// session whose settings obey the open message's rules and that exports again.
//
// Seeds: DEPTH_FUZZ_WRITE_SEEDS=<dir> makes the harness write a signed state and a whole blob of a
// real session, and a signed state of an adapting one, to <dir> at start-up
// (tests/fuzz/corpus/fuzz_snapshot_import was made so).
#include <torch/torch.h>

#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <fstream>
#include <memory>
#include <optional>
#include <string>

#include "core/adapt/online_adapter.h"
#include "core/model/model_config.h"
#include "core/serving/model_registry.h"
#include "core/serving/session.h"
#include "core/util/crc32.h"
#include "core/util/hmac.h"
#include "depth/v1/session_state.pb.h"

namespace {

constexpr int kMaxOutput = 512;
const std::string kKey(32, 'k');

struct Harness {
  depth::ModelRegistry registry{"", torch::kCPU};
  std::unique_ptr<depth::SessionManager> sessions;
  std::string key_id;
};

Harness* MakeHarness() {
  torch::set_num_threads(1);
  auto* h = new Harness;
  depth::v1::ModelConfig c;
  c.set_setting(depth::v1::SELF_SUPERVISED);
  c.set_variant(depth::v1::RECURRENT);
  c.set_input_height(64);
  c.set_input_width(96);
  c.set_lstm_hidden_channels(4);
  auto model = std::make_shared<depth::ServedModel>();
  model->name = "fuzz";
  model->version = "v1";
  *model->header.mutable_model() = depth::WithDefaults(c);
  model->header.mutable_training()->set_model_version("v1");
  model->net = depth::DepthNet(model->header.model());
  model->net->eval();
  // It adapts online too (a pose network and the decoder's weights), so that snapshots of adapting
  // sessions are imported and checked as well.
  model->adaptation_weights = std::make_shared<const depth::DecoderWeights>(depth::CopyDecoderWeights(*model->net));
  model->pose = depth::PoseNet();
  model->pose->eval();
  h->registry.Add(model);
  depth::SessionLimits limits;
  limits.max_sessions = 4;
  limits.max_output_dimension = kMaxOutput;
  h->sessions = std::make_unique<depth::SessionManager>(
      limits, [] { return absl::Now(); }, depth::SnapshotKeys{{kKey}});

  // One real session's snapshot: the key id to sign with, and the seeds.
  depth::StreamSettings settings;
  settings.output_width = 320;
  settings.output_height = 96;
  settings.camera_height_m = 1.65;
  auto s = h->sessions->Create(model, "owner", depth::SessionCamera{0.58f, 1.92f, 0.5f, 0.5f}, settings);
  if (!s.ok()) std::abort();
  const depth::LstmState initial = model->net->InitialState(1);  // a streamed session's state is stored
  (*s)->WriteState((*s)->ReadState().generation, {initial.h + 1, initial.c - 1});
  auto blob_bytes = h->sessions->Export((*s)->id(), "owner", /*with_resume_token=*/true);
  depth::v1::SessionSnapshotBlob blob;
  if (!blob_bytes.ok() || !blob.ParseFromString(*blob_bytes)) std::abort();
  h->key_id = blob.key_id();
  (void)h->sessions->Close((*s)->id(), "owner");

  // An adapting session with every part of its adaptation in the snapshot: a window of frames, a
  // step in effect and one that ran but waits for its frame.
  depth::StreamSettings adapting = settings;
  adapting.adaptation = depth::AdaptationOptions{};
  adapting.adaptation->every_n_frames = 1;
  adapting.adaptation->lag_frames = 2;
  adapting.adaptation->adapted_levels = 1;  // a seed under libFuzzer's 1 MB input limit
  auto a = h->sessions->Create(model, "owner", depth::SessionCamera{}, adapting);
  if (!a.ok()) std::abort();
  depth::OnlineAdapter& adapter = *(*a)->adapter();
  for (int i = 0; i < 5; ++i) {
    depth::AdaptationFrame f;
    f.image = torch::rand({1, 3, 64, 96});
    f.state_before = initial;
    f.camera = depth::CameraIntrinsics{55.7, 122.9, 48, 32, 96, 64};
    if (!adapter.DecoderFor(adapter.next_index()).ok()) std::abort();
    if (adapter.Observe(f, 0) && !adapter.RunStep().ok()) std::abort();
  }
  auto adapting_bytes = h->sessions->Export((*a)->id(), "owner", /*with_resume_token=*/true);
  depth::v1::SessionSnapshotBlob adapting_blob;
  if (!adapting_bytes.ok() || !adapting_blob.ParseFromString(*adapting_bytes)) std::abort();
  (void)h->sessions->Close((*a)->id(), "owner");
  if (const char* dir = std::getenv("DEPTH_FUZZ_WRITE_SEEDS")) {
    std::ofstream(std::string(dir) + "/signed_state", std::ios::binary) << '\x01' << blob.state();
    std::ofstream(std::string(dir) + "/signed_state_trusted", std::ios::binary) << '\x03' << blob.state();
    std::ofstream(std::string(dir) + "/whole_blob", std::ios::binary) << '\x00' << *blob_bytes;
    std::ofstream(std::string(dir) + "/signed_adapting_state", std::ios::binary) << '\x01' << adapting_blob.state();
  }
  return h;
}

Harness& Get() {
  static Harness* h = MakeHarness();
  return *h;
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  Get();
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size == 0) return 0;
  Harness& h = Get();
  const std::string rest(reinterpret_cast<const char*>(data) + 1, size - 1);
  std::string bytes = rest;
  if (data[0] & 1) {
    depth::v1::SessionSnapshotBlob blob;
    blob.set_state(rest);
    blob.set_crc32(depth::Crc32(rest.data(), rest.size()));
    blob.set_key_id(h.key_id);
    blob.set_hmac_sha256(depth::HmacSha256(kKey, rest));
    bytes = blob.SerializeAsString();
  }
  const std::optional<std::string> owner = (data[0] & 2) ? std::nullopt : std::optional<std::string>("owner");
  auto s = h.sessions->Import(bytes, h.registry, owner);
  if (!s.ok()) return 0;
  const depth::StreamSettings& st = (*s)->settings();
  if (st.output_width < 0 || st.output_width > kMaxOutput || st.output_height < 0 || st.output_height > kMaxOutput ||
      !depth::ValidateClientCamera((*s)->camera()).ok())
    __builtin_trap();
  const std::string id = (*s)->id(), who = (*s)->owner();
  if (!h.sessions->Export(id, who).ok()) __builtin_trap();
  if (!h.sessions->Close(id, who).ok()) __builtin_trap();
  return 0;
}
