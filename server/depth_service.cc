#include "server/depth_service.h"

#include <opencv2/imgproc.hpp>

#include <chrono>
#include <iostream>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "core/data/tensors.h"
#include "core/model/model_config.h"
#include "core/util/status.h"

namespace depth::server {
namespace {

int64_t MicrosSince(std::chrono::steady_clock::time_point t) {
  return std::chrono::duration_cast<std::chrono::microseconds>(std::chrono::steady_clock::now() - t).count();
}

v1::QueuePolicy Resolve(v1::QueuePolicy p, v1::QueuePolicy fallback) {
  return p == v1::QUEUE_POLICY_UNSPECIFIED ? fallback : p;
}

void FillModelInfo(const ServedModel& m, const std::vector<std::string>& versions, v1::ModelInfo* info) {
  info->set_name(m.name);
  info->set_version(m.version);
  info->set_setting(SettingName(m.header.model().setting()));
  info->set_variant(VariantName(m.header.model().variant()));
  info->set_input_width(m.width());
  info->set_input_height(m.height());
  info->set_metric(m.metric());
  info->mutable_camera()->set_fx_norm(m.header.training().fx_norm());
  info->mutable_camera()->set_fy_norm(m.header.training().fy_norm());
  info->mutable_camera()->set_cx_norm(m.header.training().cx_norm());
  info->mutable_camera()->set_cy_norm(m.header.training().cy_norm());
  info->set_data_licence(m.header.training().data_licence());
  for (const std::string& v : versions) info->add_loaded_versions(v);
}

}  // namespace

std::string AnonymousIdentity(const std::string& peer) {
  // "ipv4:127.0.0.1:54321" / "ipv6:[::1]:54321": the host, without the port that changes per connection.
  const size_t colon = peer.rfind(':');
  return "anonymous@" + (colon == std::string::npos ? peer : peer.substr(0, colon));
}

grpc::Status ToGrpc(const absl::Status& s) {
  if (s.ok()) return grpc::Status::OK;
  return grpc::Status(static_cast<grpc::StatusCode>(static_cast<int>(s.code())), std::string(s.message()));
}

WorkPool::WorkPool(int threads) {
  for (int i = 0; i < std::max(1, threads); ++i) {
    threads_.emplace_back([this] {
      for (;;) {
        std::function<void()> task;
        {
          std::unique_lock<std::mutex> lock(mutex_);
          wake_.wait(lock, [&] { return stopping_ || !tasks_.empty(); });
          if (tasks_.empty()) return;
          task = std::move(tasks_.front());
          tasks_.pop_front();
        }
        // Tasks turn their own errors into statuses; this only keeps an escaped exception from
        // terminating the process (and every session with it).
        try {
          task();
        } catch (const std::exception& e) {
          std::cerr << "depth_server: a worker task threw: " << e.what() << "\n";
        } catch (...) {
          std::cerr << "depth_server: a worker task threw a non-standard exception\n";
        }
      }
    });
  }
}

WorkPool::~WorkPool() {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    stopping_ = true;
  }
  wake_.notify_all();
  for (std::thread& t : threads_) t.join();
}

void WorkPool::Post(std::function<void()> task) {
  {
    std::lock_guard<std::mutex> lock(mutex_);
    tasks_.push_back(std::move(task));
  }
  wake_.notify_one();
}

DepthServiceImpl::DepthServiceImpl(ModelRegistry& registry, SessionManager& sessions, Batcher& batcher,
                                   ServiceOptions options)
    : registry_(registry), sessions_(sessions), batcher_(batcher), options_(std::move(options)),
      pool_(options_.decode_threads) {}

absl::StatusOr<std::string> DepthServiceImpl::Identity(grpc::CallbackServerContext* ctx) const {
  if (options_.tokens.empty()) return AnonymousIdentity(ctx->peer());
  const auto& md = ctx->client_metadata();
  auto it = md.find("authorization");
  if (it == md.end()) return absl::UnauthenticatedError("missing 'authorization: Bearer <token>' metadata");
  const std::string value(it->second.data(), it->second.size());
  if (!absl::StartsWith(value, "Bearer ")) return absl::UnauthenticatedError("authorization metadata is not a bearer token");
  auto id = options_.tokens.find(value.substr(7));
  if (id == options_.tokens.end()) return absl::UnauthenticatedError("unknown bearer token");
  return id->second;
}

absl::StatusOr<std::shared_ptr<Session>> DepthServiceImpl::OpenFromOptions(const v1::SessionOptions& o,
                                                                            const std::string& owner) {
  if (draining_) return absl::UnavailableError("server is draining: not accepting new sessions");
  DEPTH_RETURN_IF_ERROR(ValidateSessionOptions(o, options_.limits));
  DEPTH_ASSIGN_OR_RETURN(std::shared_ptr<const ServedModel> model, registry_.Latest(o.model()));
  SessionCamera camera{o.camera().fx_norm(), o.camera().fy_norm(), o.camera().cx_norm(), o.camera().cy_norm()};
  absl::StatusOr<std::shared_ptr<Session>> s = sessions_.Create(model, owner, camera);
  if (s.ok()) {
    ++metrics_.sessions_opened;
    std::cerr << "session " << ShortId((*s)->id()) << " opened on " << model->name << "@" << model->version
              << " for " << owner << "\n";
  }
  return s;
}

void DepthServiceImpl::FillInfo(const Session& s, bool with_token, v1::SessionInfo* info) const {
  info->set_session_id(s.id());
  if (with_token) info->set_resume_token(s.resume_token());
  info->set_model(s.model()->name);
  info->set_model_version(s.model()->version);
  std::lock_guard<std::mutex> lock(s.mutex());
  info->set_frames_processed(s.frames_processed);
  info->set_next_frame_index(s.next_frame_index);
  info->set_metric(s.model()->metric());
  info->set_input_width(s.model()->width());
  info->set_input_height(s.model()->height());
}

absl::StatusOr<DepthServiceImpl::Prepared> DepthServiceImpl::Prepare(const v1::Frame& frame, const ServedModel& model) const {
  absl::StatusOr<Prepared> p;
  const absl::Status guarded = CallGuarded("preparing the frame", [&] { p = PrepareUnguarded(frame, model); });
  if (!guarded.ok()) return guarded;
  return p;
}

absl::StatusOr<DepthServiceImpl::Prepared> DepthServiceImpl::PrepareUnguarded(const v1::Frame& frame,
                                                                               const ServedModel& model) const {
  const auto start = std::chrono::steady_clock::now();
  Prepared p;
  DEPTH_ASSIGN_OR_RETURN(cv::Mat rgb, DecodeImage(frame.image(), options_.limits));
  p.width = rgb.cols;
  p.height = rgb.rows;
  cv::Mat resized;
  cv::resize(rgb, resized, cv::Size(model.width(), model.height()), 0, 0, cv::INTER_AREA);
  p.image = ImageToTensor(resized);
  if (model.header.model().setting() == v1::COMPLETION) {
    if (!frame.has_sparse()) return absl::InvalidArgumentError("this completion model needs sparse depth with every frame");
    DEPTH_ASSIGN_OR_RETURN(cv::Mat sparse, DecodeSparse(frame.sparse(), rgb.cols, rgb.rows, options_.limits));
    // Nearest point wins when several input pixels fall on one network pixel.
    cv::Mat small(model.height(), model.width(), CV_32FC1, cv::Scalar(0));
    const double sx = static_cast<double>(model.width()) / rgb.cols, sy = static_cast<double>(model.height()) / rgb.rows;
    for (int y = 0; y < sparse.rows; ++y) {
      for (int x = 0; x < sparse.cols; ++x) {
        const float d = sparse.at<float>(y, x);
        if (d <= 0) continue;
        const int u = std::min(model.width() - 1, static_cast<int>(x * sx)), v = std::min(model.height() - 1, static_cast<int>(y * sy));
        float& t = small.at<float>(v, u);
        if (t == 0 || d < t) t = d;
      }
    }
    p.sparse = MapToTensor(small);
  } else if (frame.has_sparse()) {
    // Validate anyway: a malformed sparse map is a client bug worth reporting.
    DEPTH_RETURN_IF_ERROR(DecodeSparse(frame.sparse(), rgb.cols, rgb.rows, options_.limits).status());
  }
  p.decode_us = MicrosSince(start);
  return p;
}

absl::Status DepthServiceImpl::Encode(const cv::Mat& depth, int out_w, int out_h, v1::DepthFormat format,
                                      v1::DepthFrame* out) const {
  std::string data;
  DEPTH_RETURN_IF_ERROR(CallGuarded("encoding the depth map", [&]() -> absl::Status {
    cv::Mat sized = depth;
    if (depth.cols != out_w || depth.rows != out_h) cv::resize(depth, sized, cv::Size(out_w, out_h), 0, 0, cv::INTER_LINEAR);
    DEPTH_ASSIGN_OR_RETURN(data, EncodeDepth(sized, format));
    return absl::OkStatus();
  }));
  out->set_width(out_w);
  out->set_height(out_h);
  out->set_format(format == v1::DEPTH_FORMAT_UNSPECIFIED ? v1::DEPTH_FLOAT32 : format);
  out->set_data(std::move(data));
  return absl::OkStatus();
}

// ---------------------------------------------------------------------------------------------
// StreamDepth: open or resume, then frames; one response per frame, in order.
namespace {

class StreamReactor final : public grpc::ServerBidiReactor<v1::StreamRequest, v1::StreamResponse> {
 public:
  StreamReactor(DepthServiceImpl* service, grpc::CallbackServerContext* ctx) : service_(service), ctx_(ctx) {
    ++service_->active_streams_;
    absl::StatusOr<std::string> identity = service_->Identity(ctx);
    if (!identity.ok()) {
      Finish(ToGrpc(identity.status()));
      finished_ = true;
      return;
    }
    identity_ = *identity;
    reading_ = true;
    StartRead(&request_);
  }

  void OnReadDone(bool ok) override {
    std::unique_lock<std::mutex> lock(mutex_);
    reading_ = false;
    if (finished_) return;
    if (!ok) {  // the client closed its side or went away
      read_closed_ = true;
      MaybeFinishLocked();
      return;
    }
    switch (request_.kind_case()) {
      case v1::StreamRequest::kOpen:
      case v1::StreamRequest::kResume: {
        if (session_) return FailLocked(absl::FailedPreconditionError("a second open/resume on this stream"));
        absl::StatusOr<std::shared_ptr<Session>> s =
            request_.has_open() ? service_->OpenFromOptions(request_.open().options(), identity_)
                                : service_->sessions_.Resume(request_.resume().session_id(), request_.resume().resume_token(), identity_);
        if (!s.ok()) return FailLocked(s.status());
        session_ = *s;
        {
          // A resumed stream keeps the options the session was opened with.
          std::lock_guard<std::mutex> session_lock(session_->mutex());
          if (request_.has_open()) {
            options_ = request_.open().options();
            session_->client_options = options_.SerializeAsString();
          } else {
            if (!options_.ParseFromString(session_->client_options)) options_.Clear();
            if (request_.resume().has_awaiting_frame_index() &&
                request_.resume().awaiting_frame_index() == session_->last_answered_index) {
              replay_ = session_->last_response;
            }
          }
        }
        policy_ = Resolve(options_.queue_policy(), service_->options_.default_policy);
        service_->sessions_.Attach(session_->id());
        response_.Clear();
        service_->FillInfo(*session_, true, response_.mutable_session());
        StartWriteLocked();
        return;
      }
      case v1::StreamRequest::kFrame: {
        if (!session_) return FailLocked(absl::FailedPreconditionError("frame before the session is opened (send open or resume first)"));
        const int64_t index = request_.frame().frame_index();
        if (absl::Status valid = ValidateFrameIndex(index); !valid.ok()) return FailLocked(valid);
        const int64_t expected = std::max(next_index_, SessionNextIndex());
        if (index < expected) {
          return FailLocked(absl::InvalidArgumentError(absl::StrCat("frame index ", index, " goes backwards (expected >= ", expected, ")")));
        }
        next_index_ = index + 1;
        service_->sessions_.Touch(session_->id());
        if (!in_flight_) {
          StartFrameLocked(request_.frame());
        } else {
          queued_.push_back(request_.frame());
          while (static_cast<int>(queued_.size()) > std::max(1, service_->options_.drop_queue_frames)) {
            dropped_.push_back(queued_.front().frame_index());
            ++service_->metrics_.dropped_frames;
            queued_.pop_front();
          }
        }
        // BLOCK reads the next frame only after this one is answered (gRPC flow control does the rest).
        if (policy_ == v1::DROP_OLDEST) StartReadLocked();
        return;
      }
      default:
        return FailLocked(absl::InvalidArgumentError("empty StreamRequest"));
    }
  }

  void OnWriteDone(bool ok) override {
    std::unique_lock<std::mutex> lock(mutex_);
    writing_ = false;
    if (finished_) return;
    if (!ok) return FailLocked(absl::CancelledError("client stopped reading"));
    const bool was_depth = wrote_depth_;
    wrote_depth_ = false;
    if (!was_depth && !replay_.empty()) {  // the answer a broken stream lost, after the SessionInfo
      response_.Clear();
      response_.mutable_depth()->ParseFromString(replay_);
      replay_.clear();
      StartWriteLocked();
      return;
    }
    if (was_depth) {
      in_flight_ = false;
      if (!queued_.empty()) {
        v1::Frame next = std::move(queued_.front());
        queued_.pop_front();
        StartFrameLocked(next);
      }
    }
    if (read_closed_) return MaybeFinishLocked();
    if (!was_depth || policy_ == v1::BLOCK) StartReadLocked();
  }

  void OnDone() override {
    if (session_) service_->sessions_.Detach(session_->id());
    --service_->active_streams_;
    std::unique_lock<std::mutex> lock(mutex_);
    done_ = true;
    if (pending_tasks_ > 0) return;  // the last frame task deletes the reactor
    lock.unlock();
    delete this;
  }

  // Every frame task ends here, on all paths: the reactor outlives the tasks that point to it.
  void TaskDone(std::unique_lock<std::mutex>& lock) {
    if (--pending_tasks_ == 0 && done_) {
      lock.unlock();
      delete this;
    }
  }

  void OnCancel() override {
    std::lock_guard<std::mutex> lock(mutex_);
    cancelled_ = true;
  }

 private:
  int64_t SessionNextIndex() {
    std::lock_guard<std::mutex> lock(session_->mutex());
    return session_->next_frame_index;
  }

  void StartReadLocked() {
    if (reading_ || finished_ || read_closed_) return;
    reading_ = true;
    StartRead(&request_);
  }

  void StartWriteLocked() {
    writing_ = true;
    StartWrite(&response_);
  }

  void FailLocked(const absl::Status& status) {
    if (finished_) return;
    finished_ = true;
    ++service_->metrics_.stream_errors;
    std::cerr << "stream" << (session_ ? " session " + ShortId(session_->id()) : "") << ": " << status << "\n";
    Finish(ToGrpc(status));
  }

  void MaybeFinishLocked() {
    if (finished_ || in_flight_ || writing_ || !queued_.empty()) return;
    finished_ = true;
    Finish(grpc::Status::OK);
  }

  // Decodes on the pool, infers on the batcher, encodes on the pool, writes from there.
  void StartFrameLocked(const v1::Frame& frame) {
    in_flight_ = true;
    ++pending_tasks_;
    auto shared_frame = std::make_shared<v1::Frame>(frame);
    std::shared_ptr<Session> session = session_;
    const auto received = std::chrono::steady_clock::now();
    service_->pool_.Post([this, shared_frame, session, received] {
      absl::StatusOr<DepthServiceImpl::Prepared> p = service_->Prepare(*shared_frame, *session->model());
      if (p.ok()) {
        std::lock_guard<std::mutex> lock(session->mutex());
        if (session->image_width == 0) {
          session->image_width = p->width;
          session->image_height = p->height;
        } else if (session->image_width != p->width || session->image_height != p->height) {
          p = absl::InvalidArgumentError(absl::StrCat("frame ", shared_frame->frame_index(), " is ", p->width, "x", p->height,
                                                      " but this session's frames are ", session->image_width, "x",
                                                      session->image_height));
        }
      }
      if (!p.ok()) {
        std::unique_lock<std::mutex> lock(mutex_);
        in_flight_ = false;
        FailLocked(p.status());
        return TaskDone(lock);
      }
      InferenceRequest request;
      request.session = session;
      request.image = p->image;
      request.sparse = p->sparse;
      const int width = p->width, height = p->height;
      const int64_t decode_us = p->decode_us;
      request.done = [this, shared_frame, session, width, height, decode_us, received](absl::StatusOr<InferenceResult> r) {
        service_->pool_.Post([this, shared_frame, session, width, height, decode_us, received, r = std::move(r)]() mutable {
          std::unique_lock<std::mutex> lock(mutex_);
          // Counted before the answer is written: a client that has its answer sees it in /metrics.
          if (Respond(*shared_frame, *session, width, height, decode_us, r)) {
            ServingMetrics& m = service_->metrics_;
            ++m.frames;
            m.frame_latency_ms.Observe(MicrosSince(received) / 1000.0);
            m.infer_ms.Observe(r->infer_us / 1000.0);
            m.queue_ms.Observe(r->queue_us / 1000.0);
            m.batch_size.Observe(r->batch_size);
            StartWriteLocked();
          }
          TaskDone(lock);
        });
      };
      service_->batcher_.Submit(std::move(request));
    });
  }

  // Builds the answer into response_; true when the caller should write it (false: the stream
  // failed or had already finished).
  bool Respond(const v1::Frame& frame, Session& session, int width, int height, int64_t decode_us,
               const absl::StatusOr<InferenceResult>& r) {
    if (finished_) return false;
    if (!r.ok()) {
      in_flight_ = false;
      FailLocked(r.status());
      return false;
    }
    {
      std::lock_guard<std::mutex> s(session.mutex());
      session.next_frame_index = frame.frame_index() + 1;
      ++session.frames_processed;
    }
    const auto encode_start = std::chrono::steady_clock::now();
    response_.Clear();
    v1::DepthFrame* out = response_.mutable_depth();
    const int out_w = options_.output_width() > 0 ? options_.output_width() : width;
    const int out_h = options_.output_height() > 0 ? options_.output_height() : height;
    absl::Status s = service_->Encode(TensorToMap(r->depth), out_w, out_h, options_.format(), out);
    if (!s.ok()) {
      in_flight_ = false;
      FailLocked(s);
      return false;
    }
    out->set_frame_index(frame.frame_index());
    out->set_metric(session.model()->metric());
    out->mutable_timing()->set_queue_us(r->queue_us);
    out->mutable_timing()->set_decode_us(decode_us);
    out->mutable_timing()->set_infer_us(r->infer_us);
    out->mutable_timing()->set_batch_size(r->batch_size);
    out->mutable_timing()->set_encode_us(MicrosSince(encode_start));
    for (int64_t d : dropped_) out->add_dropped_frame_indices(d);
    dropped_.clear();
    {
      std::lock_guard<std::mutex> s(session.mutex());
      session.last_response = out->SerializeAsString();
      session.last_answered_index = frame.frame_index();
    }
    wrote_depth_ = true;
    return true;
  }

  DepthServiceImpl* service_;
  grpc::CallbackServerContext* ctx_;
  std::mutex mutex_;
  std::string identity_;
  std::shared_ptr<Session> session_;
  v1::SessionOptions options_;
  v1::QueuePolicy policy_ = v1::BLOCK;
  v1::StreamRequest request_;
  v1::StreamResponse response_;
  std::deque<v1::Frame> queued_;
  std::vector<int64_t> dropped_;
  std::string replay_;
  int64_t next_index_ = 0;
  bool reading_ = false, writing_ = false, wrote_depth_ = false, in_flight_ = false;
  bool read_closed_ = false, finished_ = false, cancelled_ = false, done_ = false;
  int pending_tasks_ = 0;
};

}  // namespace

grpc::ServerBidiReactor<v1::StreamRequest, v1::StreamResponse>* DepthServiceImpl::StreamDepth(grpc::CallbackServerContext* ctx) {
  return new StreamReactor(this, ctx);
}

// ---------------------------------------------------------------------------------------------
// Unary RPCs: quick bookkeeping on the reactor thread; Predict goes through the batcher.
#define DEPTH_UNARY_IDENTITY(ctx, reactor)                         \
  grpc::ServerUnaryReactor* reactor = ctx->DefaultReactor();       \
  absl::StatusOr<std::string> identity = Identity(ctx);            \
  if (!identity.ok()) {                                            \
    reactor->Finish(ToGrpc(identity.status()));                    \
    return reactor;                                                \
  }

grpc::ServerUnaryReactor* DepthServiceImpl::CreateSession(grpc::CallbackServerContext* ctx, const v1::CreateSessionRequest* req,
                                                          v1::SessionInfo* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  absl::StatusOr<std::shared_ptr<Session>> s = OpenFromOptions(req->options(), *identity);
  if (s.ok()) FillInfo(**s, true, resp);
  reactor->Finish(ToGrpc(s.status()));
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::GetSession(grpc::CallbackServerContext* ctx, const v1::GetSessionRequest* req,
                                                       v1::SessionInfo* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  absl::StatusOr<std::shared_ptr<Session>> s = sessions_.Get(req->session_id(), *identity);
  if (s.ok()) FillInfo(**s, false, resp);
  reactor->Finish(ToGrpc(s.status()));
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::ResetSession(grpc::CallbackServerContext* ctx, const v1::ResetSessionRequest* req,
                                                         v1::SessionInfo* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  absl::Status st = sessions_.Reset(req->session_id(), *identity);
  if (st.ok()) {
    absl::StatusOr<std::shared_ptr<Session>> s = sessions_.Get(req->session_id(), *identity);
    if (s.ok()) FillInfo(**s, false, resp);
    st = s.status();
  }
  reactor->Finish(ToGrpc(st));
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::CloseSession(grpc::CallbackServerContext* ctx, const v1::CloseSessionRequest* req,
                                                         v1::CloseSessionResponse* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  absl::StatusOr<bool> existed = sessions_.Close(req->session_id(), *identity);
  if (existed.ok()) resp->set_existed(*existed);
  reactor->Finish(ToGrpc(existed.status()));
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::ExportSession(grpc::CallbackServerContext* ctx, const v1::ExportSessionRequest* req,
                                                          v1::SessionSnapshot* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  absl::StatusOr<std::string> blob = sessions_.Export(req->session_id(), *identity);
  if (blob.ok()) {
    resp->set_blob(*blob);
    auto s = sessions_.Get(req->session_id(), *identity);
    if (s.ok()) resp->set_model_version((*s)->model()->version);
  }
  reactor->Finish(ToGrpc(blob.status()));
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::ImportSession(grpc::CallbackServerContext* ctx, const v1::ImportSessionRequest* req,
                                                          v1::SessionInfo* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  absl::StatusOr<std::shared_ptr<Session>> s =
      draining_ ? absl::UnavailableError("server is draining") : sessions_.Import(req->blob(), registry_, *identity);
  if (s.ok()) FillInfo(**s, true, resp);
  reactor->Finish(ToGrpc(s.status()));
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::ListModels(grpc::CallbackServerContext* ctx, const v1::ListModelsRequest*,
                                                       v1::ListModelsResponse* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  for (const auto& m : registry_.LatestOfEach()) FillModelInfo(*m, registry_.Versions(m->name), resp->add_models());
  resp->set_default_model(registry_.DefaultName());
  reactor->Finish(grpc::Status::OK);
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::GetModelInfo(grpc::CallbackServerContext* ctx, const v1::GetModelInfoRequest* req,
                                                         v1::ModelInfo* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  absl::StatusOr<std::shared_ptr<const ServedModel>> m = registry_.Latest(req->model());
  if (m.ok()) FillModelInfo(**m, registry_.Versions((*m)->name), resp);
  reactor->Finish(ToGrpc(m.status()));
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::Predict(grpc::CallbackServerContext* ctx, const v1::PredictRequest* req,
                                                    v1::DepthFrame* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  if (!v1::DepthFormat_IsValid(req->format())) {
    reactor->Finish(ToGrpc(absl::InvalidArgumentError(
        absl::StrCat("format ", static_cast<int>(req->format()), " is not a DepthFormat"))));
    return reactor;
  }
  absl::StatusOr<std::shared_ptr<const ServedModel>> model = registry_.Latest(req->model());
  if (!model.ok()) {
    reactor->Finish(ToGrpc(model.status()));
    return reactor;
  }
  pool_.Post([this, reactor, req, resp, model = *model] {
    absl::StatusOr<Prepared> p = Prepare(req->frame(), *model);
    if (!p.ok()) return reactor->Finish(ToGrpc(p.status()));
    InferenceRequest r;
    r.model = model;
    r.image = p->image;
    r.sparse = p->sparse;
    const int w = p->width, h = p->height;
    const int64_t decode_us = p->decode_us;
    r.done = [this, reactor, req, resp, model, w, h, decode_us](absl::StatusOr<InferenceResult> result) {
      pool_.Post([this, reactor, req, resp, model, w, h, decode_us, result = std::move(result)] {
        if (!result.ok()) return reactor->Finish(ToGrpc(result.status()));
        const auto start = std::chrono::steady_clock::now();
        absl::Status s = Encode(TensorToMap(result->depth), w, h, req->format(), resp);
        resp->set_frame_index(req->frame().frame_index());
        resp->set_metric(model->metric());
        resp->mutable_timing()->set_queue_us(result->queue_us);
        resp->mutable_timing()->set_decode_us(decode_us);
        resp->mutable_timing()->set_infer_us(result->infer_us);
        resp->mutable_timing()->set_batch_size(result->batch_size);
        resp->mutable_timing()->set_encode_us(MicrosSince(start));
        reactor->Finish(ToGrpc(s));
      });
    };
    batcher_.Submit(std::move(r));
  });
  return reactor;
}

}  // namespace depth::server
