#include "core/serving/batcher.h"

#include <chrono>
#include <cmath>

#include "absl/strings/str_cat.h"
#include "core/geometry/metric_scale.h"
#include "core/geometry/motion_alignment.h"
#include "core/model/torch_threads.h"
#include "core/util/threads.h"

namespace depth {
namespace {

// A frame as the network saw it ([3, H, W] float RGB) as the alignment compares it (AlignmentImage:
// small grey), which an odometry session also keeps for its next frame: converted once per frame.
cv::Mat AlignmentImageOf(const torch::Tensor& chw) {
  const torch::Tensor hwc = chw.to(torch::kCPU, torch::kFloat32).permute({1, 2, 0}).contiguous();
  return AlignmentImage(
      cv::Mat(static_cast<int>(hwc.size(0)), static_cast<int>(hwc.size(1)), CV_32FC3, hwc.data_ptr<float>()));
}

// A self-supervised session's metric scale for this frame: measured on the sparse depth it sent, else
// by its odometry (the motion from its previous odometry frame, found by aligning the two through
// this frame's depth, against the distance travelled), else on the road plane when it gave its camera
// height; the session's tracker smooths it, and the depth (at the model resolution, after the camera
// rescaling) is multiplied by the result once one exists. `image`: this frame as AlignmentImageOf gives
// it, when it carries odometry.
ScaleTracker::State ApplyOnlineScale(const InferenceRequest& request, const Session::StateRead& read,
                                     const cv::Mat& image, torch::Tensor& depth) {
  Session& session = *request.session;
  const cv::Mat predicted(static_cast<int>(depth.size(0)), static_cast<int>(depth.size(1)), CV_32FC1,
                          depth.data_ptr<float>());
  const torch::Tensor points =
      request.sparse.defined() ? request.sparse.to(torch::kCPU, torch::kFloat32).contiguous() : torch::Tensor();
  const cv::Mat sparse_map =
      points.defined() ? cv::Mat(predicted.rows, predicted.cols, CV_32FC1, points.data_ptr<float>()) : cv::Mat();
  const bool height_given = session.settings().camera_height_m > 0;
  const CameraIntrinsics k =
      SessionIntrinsics(*session.model(), session.model_camera(), predicted.cols, predicted.rows);
  std::optional<ScaleMeasurement> odometry;
  // The candidate warps on the threads of the forward pass that just ran (they would spin idle).
  MotionAlignmentOptions alignment;
  alignment.parallel_for = ParallelForOnTorchThreads;
  if (request.odometry && read.previous && sparse_map.empty() && !image.empty()) {
    if (const std::optional<double> travelled = TravelledBetween(read.previous->reading, *request.odometry)) {
      if (const std::optional<AlignedMotion> motion =
              AlignForwardMotion(predicted, read.previous->image, image, k, alignment)) {
        odometry = ScaleFromOdometry(motion->forward, *travelled);
      }
    }
  }
  GroundPlaneOptions plane;
  plane.camera_height_m = session.settings().camera_height_m;
  plane.camera_pitch_deg = session.settings().camera_pitch_deg;
  const std::optional<ScaleMeasurement> m =
      MeasureScale(predicted, sparse_map, height_given ? &k : nullptr, plane, odometry);
  return session.UpdateScale(read.generation, m);
}

const ServedModel* ModelOf(const InferenceRequest& r) { return r.session ? r.session->model().get() : r.model.get(); }
}  // namespace

Batcher::Batcher(BatcherOptions options) : options_(std::move(options)) {
  if (options_.choose_threads_up_to > 1) {
    threads_ = std::make_unique<ThreadCountChooser>(UsableCpus(), options_.choose_threads_up_to);
  }
  for (int i = 0; i < std::max(1, options_.workers); ++i) workers_.emplace_back([this] { Work(); });
}

Batcher::~Batcher() {
  {
    absl::MutexLock lock(&mutex_);
    stopping_ = true;
  }
  wake_.SignalAll();
  for (std::thread& t : workers_) t.join();
}

void Batcher::Submit(InferenceRequest request) {
  {
    absl::MutexLock lock(&mutex_);
    if (!request.session || busy_.insert(request.session.get()).second) {
      queue_.push_back({std::move(request), Now()});
      wake_.Signal();
      return;
    }
  }
  request.done(absl::FailedPreconditionError("this session already has a frame in the forward pass"));
}

std::vector<Batcher::Pending> Batcher::TakeBatchLocked() {
  std::vector<Pending> batch;
  const ServedModel* model = ModelOf(queue_.front().request);
  const bool with_sparse = queue_.front().request.sparse.defined();
  for (auto it = queue_.begin(); it != queue_.end() && static_cast<int>(batch.size()) < options_.max_batch;) {
    // One model version and one input layout per forward pass; at most one request per session
    // (Submit guarantees that).
    if (ModelOf(it->request) == model && it->request.sparse.defined() == with_sparse) {
      batch.push_back(std::move(*it));
      it = queue_.erase(it);
    } else {
      ++it;
    }
  }
  return batch;
}

void Batcher::Work() {
  for (;;) {
    std::vector<Pending> batch;
    {
      absl::MutexLock lock(&mutex_);
      while (!stopping_ && queue_.empty()) wake_.Wait(&mutex_);
      if (queue_.empty()) return;  // stopping and drained
      // Wait for company: up to max_queue_delay after the oldest request, or a full batch.
      const absl::Time deadline = queue_.front().enqueued + options_.max_queue_delay;
      auto enough = [&]() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) {
        const int possible = options_.concurrency ? std::max(1, options_.concurrency()) : options_.max_batch;
        return static_cast<int>(queue_.size()) >= std::min(options_.max_batch, possible);
      };
      // Woken by Submit; re-reads the clock at least every kClockPoll (a test's clock moves on its own).
      constexpr absl::Duration kClockPoll = absl::Milliseconds(5);
      for (absl::Time now = Now(); !stopping_ && !enough() && now < deadline; now = Now()) {
        wake_.WaitWithDeadline(&mutex_, absl::Now() + std::min(deadline - now, kClockPoll));
      }
      if (queue_.empty()) continue;
      batch = TakeBatchLocked();
    }
    const absl::Time start = Now();
    std::vector<InferenceRequest> requests;
    for (Pending& p : batch) {
      // Queue time is known here; RunBatch reports the forward pass.
      const int64_t queue_us = absl::ToInt64Microseconds(start - p.enqueued);
      auto done = std::move(p.request.done);
      p.request.done = [done = std::move(done), queue_us](absl::StatusOr<InferenceResult> r) {
        if (r.ok()) r->queue_us = queue_us;
        done(std::move(r));
      };
      requests.push_back(std::move(p.request));
    }
    RunBatch(std::move(requests));
  }
}

void Batcher::Release(const std::vector<InferenceRequest>& batch) {
  absl::MutexLock lock(&mutex_);
  for (const InferenceRequest& r : batch)
    if (r.session) busy_.erase(r.session.get());
}

OnlineAdapter::Answering Batcher::AdaptedDecoder(const InferenceRequest& request) {
  if (!request.session || request.session->adapter() == nullptr) return {};
  OnlineAdapter& adapter = *request.session->adapter();
  // The serving core waited for the step before the frame came here; a reset in between can only
  // make it ready sooner. Bounded all the same, so that a stuck worker fails the frame.
  const int64_t index = adapter.next_index();
  if (!adapter.WaitReady(index, absl::Seconds(30))) {
    throw std::runtime_error("the adaptation step that answers this frame did not finish within 30 s");
  }
  absl::StatusOr<OnlineAdapter::Answering> answering = adapter.DecoderFor(index);
  if (!answering.ok()) throw std::runtime_error(std::string(answering.status().message()));
  return *std::move(answering);
}

torch::Tensor Batcher::DecodeRows(DepthNetImpl& net, const EncodedFrame& encoded,
                                  const std::vector<OnlineAdapter::Answering>& adapted) {
  std::vector<int64_t> shared;
  for (size_t i = 0; i < adapted.size(); ++i)
    if (adapted[i].decoder == nullptr) shared.push_back(static_cast<int64_t>(i));
  if (shared.size() == adapted.size()) return net.Decode(encoded)[0];
  auto rows = [&](const std::vector<int64_t>& index) {
    const torch::Tensor idx = torch::tensor(index, torch::kLong);
    EncodedFrame part;
    for (const torch::Tensor& f : encoded.features) part.features.push_back(f.index_select(0, idx));
    if (encoded.prior_logit.defined()) part.prior_logit = encoded.prior_logit.index_select(0, idx);
    return part;
  };
  std::vector<torch::Tensor> out(adapted.size());
  if (!shared.empty()) {
    const torch::Tensor d = net.Decode(rows(shared))[0];
    for (size_t k = 0; k < shared.size(); ++k) out[static_cast<size_t>(shared[k])] = d[static_cast<int64_t>(k)];
  }
  for (size_t i = 0; i < adapted.size(); ++i) {
    if (adapted[i].decoder != nullptr) {
      out[i] = net.Decode(rows({static_cast<int64_t>(i)}), adapted[i].decoder.get())[0][0].to(torch::kFloat32);
    }
  }
  for (torch::Tensor& d : out) d = d.to(torch::kFloat32);
  return torch::stack(out);
}

void Batcher::RunBatch(std::vector<InferenceRequest> batch) {
  if (batch.empty()) return;
  const std::shared_ptr<const ServedModel>& model = batch[0].session ? batch[0].session->model() : batch[0].model;
  const bool recurrent = model->net->recurrent();
  // Each session's state as it is now, with its generation: a Reset during the pass wins.
  std::vector<Session::StateRead> reads(batch.size());
  std::vector<LstmState> states;
  for (size_t i = 0; i < batch.size(); ++i) {
    if (batch[i].session) reads[i] = batch[i].session->ReadState();
    states.push_back(reads[i].state);
  }
  const int threads = threads_ ? threads_->Next() : 0;
  if (threads > 0) SetTorchThreadsOfThisThread(threads);
  const auto start = std::chrono::steady_clock::now();
  std::vector<InferenceResult> results(batch.size());
  try {
    torch::NoGradGuard no_grad;
    std::vector<torch::Tensor> images, sparse;
    const bool completion = model->header.model().setting() == v1::COMPLETION;
    for (const InferenceRequest& r : batch) {
      images.push_back(r.image);
      if (completion && r.sparse.defined()) sparse.push_back(r.sparse);
    }
    const torch::Device device = model->device;
    torch::Tensor x = PrepareInput(torch::stack(images).to(device), model->precision);
    torch::Tensor s = sparse.empty() ? torch::Tensor() : torch::stack(sparse).to(device);
    LstmState state = model->net->StackStates(states);
    if (state.defined()) state = {state.h.to(device), state.c.to(device)};
    // Adapting sessions answer from the decoder their adaptation holds at this frame: the encoder
    // (and ConvLSTM) pass stays one batch, the decoders split by session.
    std::vector<OnlineAdapter::Answering> adapted(batch.size());
    for (size_t i = 0; i < batch.size(); ++i) adapted[i] = AdaptedDecoder(batch[i]);
    EncodedFrame encoded = model->net->Encode(x, s, state);
    const torch::Tensor disparity = DecodeRows(*model->net, encoded, adapted);
    DepthNetOutput out;
    out.state = encoded.state;
    torch::Tensor depth = model->net->ToDepth(disparity).to(torch::kCPU, torch::kFloat32);
    for (size_t i = 0; i < batch.size(); ++i) {
      const int64_t row = static_cast<int64_t>(i);
      const double scale = batch[i].session ? CameraDepthScale(*model, batch[i].session->model_camera()) : 1.0;
      results[i].depth = depth[row][0].contiguous();
      if (scale != 1.0) results[i].depth.mul_(scale);
      if (batch[i].session && model->header.model().setting() == v1::SELF_SUPERVISED) {
        const cv::Mat image = batch[i].odometry ? AlignmentImageOf(batch[i].image) : cv::Mat();
        results[i].scale = ApplyOnlineScale(batch[i], reads[i], image, results[i].depth);
        if (results[i].scale->weight > 0) results[i].depth.mul_(std::exp(results[i].scale->log_scale));
        if (batch[i].odometry) batch[i].session->RememberFrame(reads[i].generation, {image, *batch[i].odometry});
      }
      results[i].batch_size = static_cast<int>(batch.size());
      if (recurrent && batch[i].session) {
        // Sessions keep float32 state whatever precision computed it.
        const LstmState next = out.state.Row(row);
        batch[i].session->WriteState(reads[i].generation, {next.h.to(torch::kFloat32), next.c.to(torch::kFloat32)});
      }
      if (batch[i].session && batch[i].session->adapter() != nullptr) {
        // Learned from only now that it is answered: the step's weights answer later frames.
        Session& session = *batch[i].session;
        AdaptationFrame frame;
        frame.image = batch[i].image.unsqueeze(0).to(torch::kCPU, torch::kFloat32);
        if (batch[i].sparse.defined()) frame.sparse = batch[i].sparse.unsqueeze(0).to(torch::kCPU, torch::kFloat32);
        frame.state_before = reads[i].state;
        frame.camera = SessionIntrinsics(*model, session.model_camera(), model->width(), model->height());
        if (session.adapter()->Observe(std::move(frame), adapted[i].generation) && options_.adaptation_due) {
          options_.adaptation_due(batch[i].session);
        }
      }
    }
    // The forward pass and the sessions' online scale (an odometry frame's alignment is a sizeable part).
    const int64_t infer_us =
        std::chrono::duration_cast<std::chrono::microseconds>(std::chrono::steady_clock::now() - start).count();
    for (InferenceResult& r : results) r.infer_us = infer_us;
  } catch (const std::exception& e) {
    Release(batch);
    for (InferenceRequest& r : batch) r.done(absl::InternalError(absl::StrCat("inference failed: ", e.what())));
    return;
  }
  ++batches_;
  frames_ += static_cast<int64_t>(batch.size());
  // Free before answering: a session's next frame may be submitted from inside done.
  Release(batch);
  for (size_t i = 0; i < batch.size(); ++i) batch[i].done(std::move(results[i]));
}

}  // namespace depth
