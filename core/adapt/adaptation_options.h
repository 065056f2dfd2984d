// What a session's online adaptation does and how often (core/adapt/online_adapter.h runs it). No
// LibTorch here: the wire's option parsing (core/serving/frame_codec.h) is torch-free.
#pragma once

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace depth {

struct AdaptationOptions {
  int every_n_frames = 5;  // a step after every n-th answered frame
  int lag_frames = 5;      // a step's weights answer from its newest frame + this (>= 1)
  // A step learns from the last this-many answered frames (>= 3): each with both neighbours among
  // them is a target, in one batch.
  int window_frames = 3;
  // The decoder's finest levels that adapt (5: the whole decoder; 2: the full- and half-resolution
  // stages and their heads). Fewer: less memory, smaller snapshots, cheaper steps.
  int adapted_levels = 2;
  double learning_rate = 3e-5;  // Adam
  // Pull towards the shared weights (mean squared difference over the adapted weights): bounds drift.
  double anchor_weight = 1.0;
  // Streams that send sparse depth: every other point down each image column is kept out of a step's
  // input and learned (berHu), so that a completion model learns to fill, not to copy.
  double sparse_weight = 0.1;  // the berHu term's weight beside view synthesis (1 without a pose network)
};

// INVALID_ARGUMENT naming the field ("adaptation.<field>") that is out of range.
inline absl::Status ValidateAdaptationOptions(const AdaptationOptions& o) {
  auto bad = [](const char* field, auto value, const char* range) {
    return absl::InvalidArgumentError(absl::StrCat("adaptation.", field, " ", value, " must be ", range));
  };
  if (o.every_n_frames < 1 || o.every_n_frames > 1000) return bad("every_n_frames", o.every_n_frames, "in 1..1000");
  if (o.lag_frames < 1 || o.lag_frames > 1000) return bad("lag_frames", o.lag_frames, "in 1..1000");
  if (o.window_frames < 3 || o.window_frames > 16) return bad("window_frames", o.window_frames, "in 3..16");
  if (o.adapted_levels < 1 || o.adapted_levels > 5) return bad("adapted_levels", o.adapted_levels, "in 1..5");
  if (!(o.learning_rate > 0 && o.learning_rate <= 1e-2)) return bad("learning_rate", o.learning_rate, "in (0, 0.01]");
  if (!(o.anchor_weight >= 0 && o.anchor_weight <= 1e6)) return bad("anchor_weight", o.anchor_weight, "in [0, 1e6]");
  if (!(o.sparse_weight >= 0 && o.sparse_weight <= 1e3)) return bad("sparse_weight", o.sparse_weight, "in [0, 1000]");
  return absl::OkStatus();
}

}  // namespace depth
