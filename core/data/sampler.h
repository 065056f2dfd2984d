// Which frames a training epoch visits, in which order (paper Sec. IV, two-stage training).
//   Stage 1: independent samples, a frame t with its neighbours t-1 and t+1, fully shuffled.
//   Stage 2: sub-sequences of L consecutive frames (paper: 30), non-overlapping, dealt to B lanes so a
//            batch steps B sub-sequences forward one frame at a time.
// Torch-free and deterministic: the same seed and epoch give the same plan on every machine.
#pragma once

#include <cstdint>
#include <vector>

#include "absl/status/statusor.h"
#include "core/util/random.h"

namespace depth {

struct FrameRef {
  int sequence = 0;
  int frame = 0;
};

// Frames usable as a sample centre: with `neighbours`, those that have both t-1 and t+1.
int FirstUsableFrame(bool neighbours);
int UsableFrames(int sequence_length, bool neighbours);

// Stage 1: every usable frame of every sequence once per epoch, in a seeded random order.
std::vector<FrameRef> Stage1Epoch(const std::vector<int>& sequence_lengths, bool neighbours, uint64_t seed, int epoch);

struct SubSequence {
  int sequence = 0;
  int start = 0;  // first frame
  int length = 0;
};

struct Stage2Options {
  int length = 30;     // L
  int batch_size = 4;  // B lanes
  bool neighbours = true;
};

// Stage 2: each sequence cut into non-overlapping sub-sequences of `length` usable frames, starting at a
// per-epoch offset so that the remainder (< L frames) falls elsewhere each epoch; all sub-sequences
// shuffled and grouped B at a time (a last incomplete group is dropped). Group g is batches
// g*L .. g*L+L-1: lane b of step s is frame start+s of the group's b-th sub-sequence.
struct Stage2Epoch {
  std::vector<std::vector<SubSequence>> groups;  // each of batch_size sub-sequences
  int dropped_subsequences = 0;
};
absl::StatusOr<Stage2Epoch> PlanStage2Epoch(const std::vector<int>& sequence_lengths, const Stage2Options& options,
                                            uint64_t seed, int epoch);

}  // namespace depth
