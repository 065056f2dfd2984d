#include "core/serving/model_registry.h"

#include <filesystem>
#include <iostream>

#include "absl/strings/str_cat.h"
#include "core/model/checkpoint.h"
#include "core/model/inference_precision.h"
#include "core/util/status.h"

namespace depth {
namespace fs = std::filesystem;
namespace {

// One forward pass at each batch size up to `batch` on blank input (and blank sparse depth for
// completion models), from the learned initial state.
void WarmUp(const ServedModel& m, int batch) {
  torch::NoGradGuard no_grad;
  const bool completion = m.header.model().setting() == v1::COMPLETION;
  for (int b = 1; b <= batch; ++b) {
    torch::Tensor x = PrepareInput(torch::zeros({b, 3, m.height(), m.width()}).to(m.device), m.precision);
    torch::Tensor s = completion ? torch::zeros({b, 1, m.height(), m.width()}).to(m.device) : torch::Tensor();
    (void)m.net->forward(x, s, m.net->InitialState(b));
  }
}

}  // namespace

absl::StatusOr<std::shared_ptr<const ServedModel>> LoadServedModel(const std::string& path, const std::string& name,
                                                                   torch::Device device, InferencePrecision precision) {
  DEPTH_ASSIGN_OR_RETURN(LoadedCheckpoint ck, LoadCheckpoint(path, device));
  auto m = std::make_shared<ServedModel>();
  m->name = name;
  m->path = path;
  m->header = ck.header;
  m->version = ck.header.training().model_version().empty() ? fs::path(path).stem().string()
                                                            : ck.header.training().model_version();
  m->device = device;
  m->net = ck.net;
  m->net->eval();
  for (torch::Tensor& p : m->net->parameters()) p.set_requires_grad(false);
  m->precision = precision;
  const v1::Setting setting = ck.header.model().setting();
  if (setting == v1::COMPLETION || (setting == v1::SELF_SUPERVISED && !ck.pose.is_empty())) {
    m->adaptation_weights = std::make_shared<const DecoderWeights>(CopyDecoderWeights(*m->net));
    if (!ck.pose.is_empty()) {
      m->pose = ck.pose;
      m->pose->eval();
      for (torch::Tensor& p : m->pose->parameters()) p.set_requires_grad(false);
      PrepareModule(*m->pose, precision);
    }
  }
  PrepareModule(*m->net, precision);
  return m;
}

std::map<std::string, std::string> ModelRegistry::LoadErrors() const {
  absl::MutexLock lock(&mutex_);
  return load_errors_;
}

absl::StatusOr<int> ModelRegistry::Rescan() {
  std::error_code ec;
  if (!fs::is_directory(directory_, ec))
    return absl::NotFoundError(absl::StrCat("model directory ", directory_, " does not exist"));
  std::vector<fs::path> files;
  for (const auto& e : fs::directory_iterator(directory_, ec)) {
    if (e.is_regular_file() && e.path().extension() == ".ckpt") files.push_back(e.path());
  }
  std::sort(files.begin(), files.end());
  int added = 0;
  std::string last_error;
  for (const fs::path& f : files) {
    const int64_t mtime = static_cast<int64_t>(fs::last_write_time(f, ec).time_since_epoch().count());
    {
      absl::MutexLock lock(&mutex_);
      if (auto it = seen_.find(f.string()); it != seen_.end() && it->second == mtime) continue;
    }
    std::string name = f.stem().string();
    if (size_t at = name.find('@'); at != std::string::npos) name = name.substr(0, at);
    absl::StatusOr<std::shared_ptr<const ServedModel>> m = LoadServedModel(f.string(), name, device_, precision_);
    if (m.ok() && warm_up_batch_ > 0) WarmUp(**m, warm_up_batch_);
    absl::MutexLock lock(&mutex_);
    seen_[f.string()] = mtime;
    if (!m.ok()) {
      last_error = std::string(m.status().message());
      load_errors_[f.string()] = last_error;
      std::cerr << "model registry: skipping " << f << ": " << last_error << "\n";
      continue;
    }
    load_errors_.erase(f.string());
    models_[name].push_back(*m);
    ++added;
  }
  absl::MutexLock lock(&mutex_);
  if (models_.empty()) {
    return absl::NotFoundError(absl::StrCat("no loadable .ckpt model in ", directory_,
                                            last_error.empty() ? "" : absl::StrCat(" (last error: ", last_error, ")")));
  }
  return added;
}

void ModelRegistry::Add(std::shared_ptr<const ServedModel> model) {
  absl::MutexLock lock(&mutex_);
  models_[model->name].push_back(std::move(model));
}

void ModelRegistry::SetDefault(const std::string& name) {
  absl::MutexLock lock(&mutex_);
  default_ = name;
}

std::string ModelRegistry::DefaultName() const {
  absl::MutexLock lock(&mutex_);
  if (!default_.empty()) return default_;
  return models_.empty() ? "" : models_.begin()->first;
}

absl::StatusOr<std::shared_ptr<const ServedModel>> ModelRegistry::Latest(const std::string& name) const {
  const std::string key = name.empty() ? DefaultName() : name;
  absl::MutexLock lock(&mutex_);
  auto it = models_.find(key);
  if (it == models_.end() || it->second.empty()) return absl::NotFoundError(absl::StrCat("unknown model '", key, "'"));
  return it->second.back();
}

absl::StatusOr<std::shared_ptr<const ServedModel>> ModelRegistry::Find(const std::string& name,
                                                                       const std::string& version) const {
  absl::MutexLock lock(&mutex_);
  auto it = models_.find(name);
  if (it != models_.end()) {
    for (const auto& m : it->second)
      if (m->version == version) return m;
  }
  return absl::NotFoundError(absl::StrCat("model '", name, "' version '", version, "' is not loaded"));
}

std::vector<std::shared_ptr<const ServedModel>> ModelRegistry::LatestOfEach() const {
  absl::MutexLock lock(&mutex_);
  std::vector<std::shared_ptr<const ServedModel>> out;
  for (const auto& [name, versions] : models_) out.push_back(versions.back());
  return out;
}

std::vector<std::string> ModelRegistry::Versions(const std::string& name) const {
  absl::MutexLock lock(&mutex_);
  std::vector<std::string> out;
  if (auto it = models_.find(name); it != models_.end())
    for (const auto& m : it->second) out.push_back(m->version);
  return out;
}

}  // namespace depth
