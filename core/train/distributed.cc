#include "core/train/distributed.h"

#include <ATen/ATen.h>
#include <torch/csrc/distributed/c10d/ProcessGroupGloo.hpp>
#include <torch/csrc/distributed/c10d/TCPStore.hpp>

#include <cerrno>
#include <cstdlib>
#include <exception>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"

namespace depth {
namespace {

using Clock = std::chrono::steady_clock;

// Reads an integer environment variable into *value; leaves it as it is when unset or empty.
absl::Status ReadIntEnv(const char* name, int* value) {
  const char* text = std::getenv(name);
  if (text == nullptr || *text == '\0') return absl::OkStatus();
  if (!absl::SimpleAtoi(text, value)) {
    return absl::InvalidArgumentError(absl::StrCat(name, "=", text, " is not an integer"));
  }
  return absl::OkStatus();
}

bool IsLoopback(const std::string& host) { return host == "localhost" || host.rfind("127.", 0) == 0 || host == "::1"; }

// c10::Error's message without the C++ backtrace LibTorch appends.
std::string Describe(const std::exception& e) {
  if (const auto* c10 = dynamic_cast<const c10::Error*>(&e)) return c10->what_without_backtrace();
  return e.what();
}

double SecondsSince(Clock::time_point start) { return std::chrono::duration<double>(Clock::now() - start).count(); }

}  // namespace

absl::StatusOr<DistributedOptions> DistributedOptionsFromEnv(DistributedOptions o) {
  for (auto [name, field] : {std::pair{"RANK", &o.rank}, std::pair{"WORLD_SIZE", &o.world_size},
                             std::pair{"LOCAL_RANK", &o.local_rank}, std::pair{"MASTER_PORT", &o.master_port}}) {
    if (absl::Status s = ReadIntEnv(name, field); !s.ok()) return s;
  }
  if (const char* addr = std::getenv("MASTER_ADDR"); addr != nullptr && *addr != '\0') o.master_addr = addr;
  if (absl::Status s = ValidateDistributedOptions(o); !s.ok()) return s;
  return o;
}

absl::Status ValidateDistributedOptions(const DistributedOptions& o) {
  if (o.world_size < 1) return absl::InvalidArgumentError(absl::StrCat("WORLD_SIZE ", o.world_size, " < 1"));
  if (o.rank < 0 || o.rank >= o.world_size) {
    return absl::InvalidArgumentError(
        absl::StrCat("RANK ", o.rank, " outside 0..WORLD_SIZE-1 (", o.world_size - 1, ")"));
  }
  if (o.local_rank < 0) return absl::InvalidArgumentError(absl::StrCat("LOCAL_RANK ", o.local_rank, " < 0"));
  if (o.world_size > 1) {
    if (o.master_port < 1 || o.master_port > 65535) {
      return absl::InvalidArgumentError(absl::StrCat("MASTER_PORT ", o.master_port, " outside 1-65535"));
    }
    if (o.master_addr.empty()) return absl::InvalidArgumentError("MASTER_ADDR is empty");
  }
  if (o.timeout.count() <= 0) return absl::InvalidArgumentError("the collective timeout must be positive");
  if (o.bucket_bytes <= 0) return absl::InvalidArgumentError("bucket_bytes must be positive");
  return absl::OkStatus();
}

DistributedGroup::DistributedGroup(DistributedOptions options) : options_(std::move(options)) {}
DistributedGroup::~DistributedGroup() = default;

std::unique_ptr<DistributedGroup> DistributedGroup::Single() {
  return std::unique_ptr<DistributedGroup>(new DistributedGroup(DistributedOptions{}));
}

absl::StatusOr<std::unique_ptr<DistributedGroup>> DistributedGroup::Connect(const DistributedOptions& options) {
  if (absl::Status s = ValidateDistributedOptions(options); !s.ok()) return s;
  std::unique_ptr<DistributedGroup> g(new DistributedGroup(options));
  if (options.world_size == 1) return g;
  const std::string where = absl::StrCat(options.master_addr, ":", options.master_port);
  auto failed = [&](const char* phase, const std::exception& e) {
    return absl::DeadlineExceededError(
        absl::StrCat("rank ", options.rank, " of ", options.world_size, ": rendezvous at ", where, " failed (", phase,
                     ", waited up to ", options.timeout.count() / 1000,
                     " s; did every rank start, with the same MASTER_ADDR and MASTER_PORT?): ", Describe(e)));
  };
  try {
    c10d::TCPStoreOptions so;
    so.port = static_cast<std::uint16_t>(options.master_port);
    so.isServer = options.rank == 0;
    so.numWorkers = static_cast<std::size_t>(options.world_size);
    so.waitWorkers = true;
    so.timeout = options.timeout;
    g->store_ = c10::make_intrusive<c10d::TCPStore>(options.master_addr, so);
  } catch (const std::exception& e) {
    return failed("store", e);
  }
  try {
    auto go = c10d::ProcessGroupGloo::Options::create(options.timeout);
    // On one machine bind Gloo to loopback; elsewhere to the address this host's name resolves to.
    go->devices.push_back(IsLoopback(options.master_addr) ? c10d::ProcessGroupGloo::createDeviceForHostname("127.0.0.1")
                                                          : c10d::ProcessGroupGloo::createDefaultDevice());
    go->threads = 2;
    g->group_ = c10::make_intrusive<c10d::ProcessGroupGloo>(g->store_, options.rank, options.world_size, go);
  } catch (const std::exception& e) {
    return failed("forming the Gloo group", e);
  }
  return g;
}

absl::Status DistributedGroup::Bucketed(const std::vector<at::Tensor>& tensors, bool broadcast) {
  if (world_size() == 1 || tensors.empty()) return absl::OkStatus();
  const auto start = Clock::now();
  at::NoGradGuard no_grad;  // parameters are written in place
  try {
    // Consecutive tensors of one dtype share a bucket up to bucket_bytes: one collective per bucket.
    std::vector<std::vector<at::Tensor>> buckets;
    int64_t bucket_bytes = 0;
    for (const at::Tensor& t : tensors) {
      TORCH_CHECK(t.is_contiguous(), "collective on a non-contiguous tensor");
      TORCH_CHECK(broadcast || at::isFloatingType(t.scalar_type()), "mean of a non-floating tensor");
      const int64_t bytes = t.numel() * static_cast<int64_t>(t.element_size());
      if (buckets.empty() || buckets.back().front().scalar_type() != t.scalar_type() ||
          bucket_bytes + bytes > options_.bucket_bytes) {
        buckets.emplace_back();
        bucket_bytes = 0;
      }
      buckets.back().push_back(t);
      bucket_bytes += bytes;
      stats_.bytes += bytes;
    }
    // Launch every bucket, then wait: Gloo's threads work on the next bucket while we copy back.
    std::vector<at::Tensor> flats;
    std::vector<c10::intrusive_ptr<c10d::Work>> works;
    for (const auto& bucket : buckets) {
      std::vector<at::Tensor> views;
      for (const at::Tensor& t : bucket) views.push_back(t.view(-1));
      std::vector<at::Tensor> one{views.size() == 1 ? views.front() : at::cat(views)};
      works.push_back(broadcast ? group_->broadcast(one) : group_->allreduce(one));
      flats.push_back(one.front());
      ++stats_.calls;
    }
    for (size_t i = 0; i < buckets.size(); ++i) {
      works[i]->wait(options_.timeout);
      if (!broadcast) flats[i].div_(world_size());
      if (buckets[i].size() == 1) continue;  // reduced in place
      int64_t offset = 0;
      for (const at::Tensor& t : buckets[i]) {
        t.view(-1).copy_(flats[i].narrow(0, offset, t.numel()));
        offset += t.numel();
      }
    }
  } catch (const std::exception& e) {
    return absl::UnavailableError(absl::StrFormat(
        "rank %d of %d: %s failed after %.1f s (another rank died, or did not reach this step within %d s): %s", rank(),
        world_size(), broadcast ? "broadcast" : "all-reduce", SecondsSince(start),
        static_cast<int>(options_.timeout.count() / 1000), Describe(e)));
  }
  stats_.seconds += SecondsSince(start);
  return absl::OkStatus();
}

absl::Status DistributedGroup::Broadcast(const std::vector<at::Tensor>& tensors) { return Bucketed(tensors, true); }

absl::Status DistributedGroup::AllReduceMean(const std::vector<at::Tensor>& tensors) {
  return Bucketed(tensors, false);
}

absl::Status DistributedGroup::AverageGradients(const std::vector<at::Tensor>& parameters) {
  std::vector<at::Tensor> grads;
  for (const at::Tensor& p : parameters) {
    if (p.grad().defined()) grads.push_back(p.grad());
  }
  return Bucketed(grads, false);
}

absl::StatusOr<at::Tensor> DistributedGroup::AllGather(const at::Tensor& local) {
  if (world_size() == 1) return local;
  const auto start = Clock::now();
  try {
    std::vector<at::Tensor> input{local.contiguous()};
    std::vector<std::vector<at::Tensor>> output(1);
    for (int r = 0; r < world_size(); ++r) output[0].push_back(at::empty_like(input[0]));
    group_->allgather(output, input)->wait(options_.timeout);
    ++stats_.calls;
    stats_.seconds += SecondsSince(start);
    return at::cat(output[0], 0);
  } catch (const std::exception& e) {
    return absl::UnavailableError(absl::StrFormat("rank %d of %d: all-gather failed after %.1f s: %s", rank(),
                                                  world_size(), SecondsSince(start), Describe(e)));
  }
}

}  // namespace depth
