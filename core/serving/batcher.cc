#include "core/serving/batcher.h"

#include <chrono>
#include <set>

#include "absl/strings/str_cat.h"

namespace depth {

Batcher::Batcher(BatcherOptions options) : options_(options) {
  for (int i = 0; i < std::max(1, options_.workers); ++i) workers_.emplace_back([this] { Work(); });
}

Batcher::~Batcher() {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    stopping_ = true;
  }
  wake_.notify_all();
  for (std::thread& t : workers_) t.join();
}

void Batcher::Submit(InferenceRequest request) {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    queue_.push_back({std::move(request), absl::Now()});
  }
  wake_.notify_one();
}

void Batcher::Work() {
  for (;;) {
    std::vector<Pending> batch;
    {
      std::unique_lock<std::mutex> lock(mutex_);
      wake_.wait(lock, [&] { return stopping_ || !queue_.empty(); });
      if (queue_.empty()) return;  // stopping and drained
      // Wait for company: up to max_queue_delay after the oldest request, or a full batch.
      const absl::Time deadline = queue_.front().enqueued + options_.max_queue_delay;
      auto enough = [&] {
        const int possible = options_.concurrency ? std::max(1, options_.concurrency()) : options_.max_batch;
        return static_cast<int>(queue_.size()) >= std::min(options_.max_batch, possible);
      };
      while (!stopping_ && !enough() && absl::Now() < deadline) {
        wake_.wait_for(lock, std::chrono::microseconds(absl::ToInt64Microseconds(deadline - absl::Now()) + 1));
      }
      if (queue_.empty()) continue;
      const ServedModel* model = queue_.front().request.session ? queue_.front().request.session->model().get()
                                                                : queue_.front().request.model.get();
      std::set<const Session*> sessions;
      for (auto it = queue_.begin(); it != queue_.end() && static_cast<int>(batch.size()) < options_.max_batch;) {
        const InferenceRequest& r = it->request;
        const ServedModel* m = r.session ? r.session->model().get() : r.model.get();
        const bool same_shape = batch.empty() || (r.sparse.defined() == batch[0].request.sparse.defined());
        if (m == model && same_shape && (!r.session || sessions.insert(r.session.get()).second)) {
          batch.push_back(std::move(*it));
          it = queue_.erase(it);
        } else {
          ++it;
        }
      }
    }
    const absl::Time start = absl::Now();
    std::vector<InferenceRequest> requests;
    std::vector<int64_t> queue_us;
    for (Pending& p : batch) {
      queue_us.push_back(absl::ToInt64Microseconds(start - p.enqueued));
      requests.push_back(std::move(p.request));
    }
    // RunBatch reports infer time; queue time is added through the callbacks' wrapper.
    for (size_t i = 0; i < requests.size(); ++i) {
      auto done = std::move(requests[i].done);
      const int64_t q = queue_us[i];
      requests[i].done = [done, q](absl::StatusOr<InferenceResult> r) {
        if (r.ok()) r->queue_us = q;
        done(std::move(r));
      };
    }
    RunBatch(std::move(requests));
  }
}

void Batcher::RunBatch(std::vector<InferenceRequest> batch) {
  if (batch.empty()) return;
  const std::shared_ptr<const ServedModel>& model = batch[0].session ? batch[0].session->model() : batch[0].model;
  // Hold every session's lock for the step: its state is read and written here only.
  std::vector<std::unique_lock<std::mutex>> locks;
  for (const InferenceRequest& r : batch)
    if (r.session) locks.emplace_back(r.session->mutex());
  const auto start = std::chrono::steady_clock::now();
  std::vector<InferenceResult> results(batch.size());
  try {
    torch::NoGradGuard no_grad;
    std::vector<torch::Tensor> images, sparse, hs, cs;
    const bool recurrent = model->net->recurrent();
    LstmState initial;
    if (recurrent) initial = model->net->InitialState(1);
    for (const InferenceRequest& r : batch) {
      images.push_back(r.image);
      if (r.sparse.defined()) sparse.push_back(r.sparse);
      if (recurrent) {
        const bool fresh = !r.session || !r.session->state.h.defined();
        hs.push_back(fresh ? initial.h : r.session->state.h);
        cs.push_back(fresh ? initial.c : r.session->state.c);
      }
    }
    const torch::Device device = model->device;
    torch::Tensor x = torch::stack(images).to(device);
    torch::Tensor s = sparse.empty() ? torch::Tensor() : torch::stack(sparse).to(device);
    LstmState state;
    if (recurrent) state = {torch::cat(hs).to(device), torch::cat(cs).to(device)};
    DepthNetOutput out = model->net->forward(x, s, state);
    torch::Tensor depth = model->net->ToDepth(out.disparities[0]).to(torch::kCPU);
    const int64_t infer_us =
        std::chrono::duration_cast<std::chrono::microseconds>(std::chrono::steady_clock::now() - start).count();
    for (size_t i = 0; i < batch.size(); ++i) {
      const double scale = batch[i].session ? CameraDepthScale(*model, batch[i].session->camera()) : 1.0;
      results[i].depth = depth[static_cast<int64_t>(i)][0].contiguous();
      if (scale != 1.0) results[i].depth.mul_(scale);
      results[i].batch_size = static_cast<int>(batch.size());
      results[i].infer_us = infer_us;
      if (recurrent && batch[i].session) {
        batch[i].session->state = {out.state.h.narrow(0, static_cast<int64_t>(i), 1).clone(),
                                   out.state.c.narrow(0, static_cast<int64_t>(i), 1).clone()};
      }
    }
  } catch (const std::exception& e) {
    locks.clear();
    for (InferenceRequest& r : batch) r.done(absl::InternalError(absl::StrCat("inference failed: ", e.what())));
    return;
  }
  locks.clear();
  ++batches_;
  frames_ += static_cast<int64_t>(batch.size());
  for (size_t i = 0; i < batch.size(); ++i) batch[i].done(std::move(results[i]));
}

}  // namespace depth
