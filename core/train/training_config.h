// The trainer's configuration: text-proto loading with defaults and validation, and the data sources
// a config names.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "core/data/frame.h"
#include "depth/v1/training.pb.h"

namespace depth {

// Parses a text-proto TrainingConfig file; errors name the file and the line.
absl::StatusOr<v1::TrainingConfig> ReadTrainingConfig(const std::string& path);
absl::StatusOr<v1::TrainingConfig> ParseTrainingConfig(const std::string& text, const std::string& origin = "config");

// Fills zero fields with the documented defaults (paper values), model included.
v1::TrainingConfig WithDefaults(v1::TrainingConfig config);
// Checks a config after WithDefaults: model, data, schedule, sparse pattern, device.
absl::Status ValidateTrainingConfig(const v1::TrainingConfig& config);

using SourceList = std::vector<std::shared_ptr<const SequenceSource>>;
// Opens the sources a list of DataSource messages names; synthetic scenes render at the model
// resolution, video frames are kept at it.
absl::StatusOr<SourceList> OpenSources(const google::protobuf::RepeatedPtrField<v1::DataSource>& sources,
                                       const v1::ModelConfig& model);

// Where the training data came from and its licence, for checkpoint metadata.
std::string DescribeData(const google::protobuf::RepeatedPtrField<v1::DataSource>& sources, std::string* licence);

}  // namespace depth
