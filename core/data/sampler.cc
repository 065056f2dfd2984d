#include "core/data/sampler.h"

#include <algorithm>

#include "absl/strings/str_cat.h"

namespace depth {

namespace {
template <typename T>
void Shuffle(std::vector<T>* v, uint64_t seed) {
  SplitMix64 g{seed};
  for (size_t i = v->size(); i > 1; --i) std::swap((*v)[i - 1], (*v)[g.Below(i)]);
}
}  // namespace

int FirstUsableFrame(bool neighbours) { return neighbours ? 1 : 0; }
int UsableFrames(int n, bool neighbours) { return std::max(0, neighbours ? n - 2 : n); }

std::vector<FrameRef> Stage1Epoch(const std::vector<int>& lengths, bool neighbours, uint64_t seed, int epoch) {
  std::vector<FrameRef> refs;
  for (size_t s = 0; s < lengths.size(); ++s) {
    const int first = FirstUsableFrame(neighbours);
    for (int i = 0; i < UsableFrames(lengths[s], neighbours); ++i) refs.push_back({static_cast<int>(s), first + i});
  }
  Shuffle(&refs, MixSeed(seed, 1, static_cast<uint64_t>(epoch)));
  return refs;
}

absl::StatusOr<Stage2Epoch> PlanStage2Epoch(const std::vector<int>& lengths, const Stage2Options& options,
                                            uint64_t seed, int epoch) {
  if (options.length < 1 || options.batch_size < 1) {
    return absl::InvalidArgumentError("stage 2 needs a sub-sequence length and batch size of at least 1");
  }
  std::vector<SubSequence> all;
  for (size_t s = 0; s < lengths.size(); ++s) {
    const int usable = UsableFrames(lengths[s], options.neighbours);
    const int count = usable / options.length;
    if (count == 0) continue;
    const int spare = usable - count * options.length;
    SplitMix64 g{MixSeed(seed, 2, static_cast<uint64_t>(epoch), s)};
    const int offset = static_cast<int>(g.Below(static_cast<uint64_t>(spare) + 1));
    for (int k = 0; k < count; ++k) {
      all.push_back(
          {static_cast<int>(s), FirstUsableFrame(options.neighbours) + offset + k * options.length, options.length});
    }
  }
  if (all.size() < static_cast<size_t>(options.batch_size)) {
    return absl::FailedPreconditionError(absl::StrCat("stage 2 needs at least ", options.batch_size,
                                                      " sub-sequences of ", options.length, " frames; the data has ",
                                                      all.size()));
  }
  Shuffle(&all, MixSeed(seed, 3, static_cast<uint64_t>(epoch)));
  Stage2Epoch plan;
  const size_t b = static_cast<size_t>(options.batch_size);
  for (size_t i = 0; i + b <= all.size(); i += b)
    plan.groups.emplace_back(all.begin() + static_cast<long>(i), all.begin() + static_cast<long>(i + b));
  plan.dropped_subsequences = static_cast<int>(all.size() % b);
  return plan;
}

}  // namespace depth
