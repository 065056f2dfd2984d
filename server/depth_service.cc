#include "server/depth_service.h"

#include <grpcpp/support/proto_buffer_reader.h>
#include <grpcpp/support/proto_buffer_writer.h>

#include <opencv2/imgproc.hpp>

#include <chrono>
#include <cmath>
#include <iostream>
#include <optional>
#include <utility>

#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "core/data/tensors.h"
#include "core/model/model_config.h"
#include "core/serving/session_stream.h"
#include "core/util/status.h"
#include "core/util/threads.h"

namespace depth::server {
namespace {

int64_t MicrosSince(std::chrono::steady_clock::time_point t) {
  return std::chrono::duration_cast<std::chrono::microseconds>(std::chrono::steady_clock::now() - t).count();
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
  info->set_odometry(m.odometry());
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
      RunTorchSeriallyOnThisThread();  // frames' tensors; the batcher's thread runs the forward passes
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
    : registry_(registry),
      sessions_(sessions),
      batcher_(batcher),
      options_(std::move(options)),
      metrics_(sessions),
      pool_(options_.decode_threads) {}

absl::StatusOr<std::string> DepthServiceImpl::Identity(grpc::CallbackServerContext* ctx) const {
  if (options_.tokens.empty()) return AnonymousIdentity(ctx->peer());
  const auto& md = ctx->client_metadata();
  auto it = md.find("authorization");
  if (it == md.end()) return absl::UnauthenticatedError("missing 'authorization: Bearer <token>' metadata");
  const std::string value(it->second.data(), it->second.size());
  if (!absl::StartsWith(value, "Bearer "))
    return absl::UnauthenticatedError("authorization metadata is not a bearer token");
  auto id = options_.tokens.find(value.substr(7));
  if (id == options_.tokens.end()) return absl::UnauthenticatedError("unknown bearer token");
  return id->second;
}

absl::StatusOr<std::shared_ptr<Session>> DepthServiceImpl::OpenFromOptions(const v1::SessionOptions& o,
                                                                           const std::string& owner) {
  if (draining_) return absl::UnavailableError("server is draining: not accepting new sessions");
  DEPTH_RETURN_IF_ERROR(ValidateSessionOptions(o, options_.limits));
  DEPTH_ASSIGN_OR_RETURN(std::shared_ptr<const ServedModel> model, registry_.Latest(o.model()));
  const SessionCamera camera = ClientCameraOf(o.camera());
  StreamSettings settings;
  const v1::QueuePolicy policy =
      o.queue_policy() == v1::QUEUE_POLICY_UNSPECIFIED ? options_.default_policy : o.queue_policy();
  settings.queue_policy = policy == v1::DROP_OLDEST ? QueuePolicy::kDropOldest : QueuePolicy::kBlock;
  settings.output_width = o.output_width();
  settings.output_height = o.output_height();
  settings.depth_format = o.format();
  settings.camera_height_m = o.has_camera_height_m() ? o.camera_height_m() : 0;
  settings.camera_pitch_deg = o.camera_pitch_deg();
  absl::StatusOr<std::shared_ptr<Session>> s = sessions_.Create(model, owner, camera, settings);
  if (s.ok()) {
    metrics_.CountSessionOpened();
    std::cerr << "session " << ShortId((*s)->id()) << " opened on " << model->name << "@" << model->version << " for "
              << owner << "\n";
  }
  return s;
}

void DepthServiceImpl::FillInfo(const Session& s, bool with_token, v1::SessionInfo* info) const {
  info->set_session_id(s.id());
  if (with_token) info->set_resume_token(s.resume_token());
  info->set_model(s.model()->name);
  info->set_model_version(s.model()->version);
  const Session::Progress progress = s.progress();  // the short lock: never waits for a forward pass
  info->set_frames_processed(progress.frames_processed);
  info->set_next_frame_index(progress.next_frame_index);
  info->set_metric(s.model()->metric());
  info->set_input_width(s.model()->width());
  info->set_input_height(s.model()->height());
}

absl::StatusOr<DepthServiceImpl::Prepared> DepthServiceImpl::Prepare(const v1::Frame& frame, const ServedModel& model,
                                                                     Session* session) const {
  absl::StatusOr<Prepared> p;
  const absl::Status guarded = CallGuarded("preparing the frame", [&] { p = PrepareUnguarded(frame, model, session); });
  if (!guarded.ok()) return guarded;
  return p;
}

absl::StatusOr<DepthServiceImpl::Prepared> DepthServiceImpl::PrepareUnguarded(const v1::Frame& frame,
                                                                              const ServedModel& model,
                                                                              Session* session) const {
  const auto start = std::chrono::steady_clock::now();
  Prepared p;
  DEPTH_ASSIGN_OR_RETURN(p.odometry, ReadOdometry(frame));
  const cv::Size decode_at_least = options_.reduced_jpeg_decode ? cv::Size(model.width(), model.height()) : cv::Size();
  DEPTH_ASSIGN_OR_RETURN(DecodedImage image, DecodeImage(frame.image(), options_.limits, decode_at_least));
  p.width = image.width;
  p.height = image.height;
  cv::Mat sparse;
  if (frame.has_sparse()) {
    // Decoded even where the model ignores it: a malformed sparse map is a client bug worth reporting.
    DEPTH_ASSIGN_OR_RETURN(sparse, DecodeSparse(frame.sparse(), image.width, image.height, options_.limits));
  }
  const bool completion = model.header.model().setting() == v1::COMPLETION;
  if (completion && sparse.empty()) {
    return absl::InvalidArgumentError("this completion model needs sparse depth with every frame");
  }
  // A supervised model has no use for it; a self-supervised session measures its metric scale on it.
  const bool wants_sparse = completion || model.header.model().setting() == v1::SELF_SUPERVISED;
  cv::Mat rgb = image.rgb;
  if (session != nullptr) {
    const StreamSettings& settings = session->settings();
    const cv::Size answer(settings.output_width > 0 ? settings.output_width : image.width,
                          settings.output_height > 0 ? settings.output_height : image.height);
    DEPTH_ASSIGN_OR_RETURN(
        p.view, session->CanonicalViewFor(rgb.cols, rgb.rows, cv::Size(model.width(), model.height()), answer));
  }
  if (p.view) {
    rgb = p.view->rectifier.Apply(rgb);
    if (wants_sparse && !sparse.empty()) sparse = p.view->rectifier.MapSparse(sparse);
  }
  p.input = PrepareModelInput(rgb, wants_sparse ? sparse : cv::Mat(), model.width(), model.height());
  p.decode_us = MicrosSince(start);
  return p;
}

absl::Status DepthServiceImpl::Encode(const cv::Mat& depth, int out_w, int out_h, v1::DepthFormat format,
                                      v1::DepthFrame* out) const {
  std::string data;
  DEPTH_RETURN_IF_ERROR(CallGuarded("encoding the depth map", [&]() -> absl::Status {
    DEPTH_ASSIGN_OR_RETURN(data, EncodeDepth(depth, cv::Size(out_w, out_h), format));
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

// A resume or an export of `session` waits (up to 10 s, on the calling gRPC thread: one forward
// pass, normally) until no frame of it is between decode and committed answer, so that what it
// reports or saves includes that frame; UNAVAILABLE "<what> again" if one still is.
absl::Status WaitForFramesToSettle(const Session& session, absl::string_view what) {
  constexpr absl::Duration kSettleTimeout = absl::Seconds(10);
  if (session.FramesSettled(kSettleTimeout)) return absl::OkStatus();
  return absl::UnavailableError(
      absl::StrCat("session ", ShortId(session.id()), " still has a frame in the forward pass after ",
                   absl::FormatDuration(kSettleTimeout), " (the server is overloaded): ", what, " again"));
}

// The answer a session keeps for replay, compact: the DepthFrame as sent, except that `data` holds
// the model-resolution float32 depth it was encoded from and `format` is left unset (a sent answer
// always has one). 123 KB instead of 1.9 MB for a 1242x375 float32 answer from a 320x96 model, in
// memory and in snapshots; ExpandAnswer re-encodes it to the same bytes (the encoding is
// deterministic). An answer kept whole (its format set, as a snapshot may hold it) passes through
// unchanged.
std::string CompactAnswer(v1::DepthFrame& sent, const torch::Tensor& depth_at_model) {
  std::string encoded = std::move(*sent.mutable_data());
  const v1::DepthFormat format = sent.format();
  const torch::Tensor d = depth_at_model.to(torch::kFloat32).contiguous();
  sent.set_data(std::string(static_cast<const char*>(d.data_ptr()), static_cast<size_t>(d.numel()) * sizeof(float)));
  sent.clear_format();
  std::string compact = sent.SerializeAsString();
  sent.set_data(std::move(encoded));
  sent.set_format(format);
  return compact;
}

class StreamReactor final : public grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>,
                            public DepthServiceImpl::Drainable {
 public:
  StreamReactor(DepthServiceImpl* service, grpc::CallbackServerContext* ctx) : service_(service) {
    ++service_->active_streams_;
    absl::StatusOr<std::string> identity = service_->Identity(ctx);
    if (!identity.ok()) {
      Finish(ToGrpc(identity.status()));
      finished_ = true;
      return;
    }
    identity_ = *identity;
    reading_ = true;
    StartRead(&raw_request_);
    service_->Register(this);
    if (service_->draining() && service_->sessions_.has_store()) HandOffWhenIdle();  // a drain began meanwhile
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
    {
      grpc::ProtoBufferReader reader(&raw_request_);
      const bool parsed = request_.ParseFromZeroCopyStream(&reader);
      raw_request_.Clear();
      if (!parsed) {
        return FailLocked(absl::InvalidArgumentError(
            "the stream's message does not parse as a depth.v1.StreamRequest (truncated or not protobuf)"));
      }
    }
    switch (request_.kind_case()) {
      case v1::StreamRequest::kOpen:
      case v1::StreamRequest::kResume: {
        if (stream_) return FailLocked(absl::FailedPreconditionError("a second open/resume on this stream"));
        // Draining into a store, sessions leave this replica: a resume here would pull one back.
        if (request_.has_resume() && service_->draining() && service_->sessions_.has_store()) {
          return FailLocked(absl::UnavailableError("server is draining: resume the session on another replica"));
        }
        SessionManager::ResumeOrigin origin;
        absl::StatusOr<std::shared_ptr<Session>> s =
            request_.has_open() ? service_->OpenFromOptions(request_.open().options(), identity_)
                                : service_->sessions_.Resume(request_.resume().session_id(),
                                                             request_.resume().resume_token(), identity_, &origin);
        if (!s.ok()) return FailLocked(s.status());
        // A stream that broke may still have a frame in the forward pass: its answer goes into the
        // progress and replay below, and a resent frame is not refused as a second one in flight.
        if (request_.has_resume()) {
          if (absl::Status settled = WaitForFramesToSettle(**s, "resume"); !settled.ok()) return FailLocked(settled);
        }
        stream_.emplace(*s, service_->options_.drop_queue_frames);
        const bool awaiting = request_.has_resume() && request_.resume().has_awaiting_frame_index();
        if (awaiting) replay_ = stream_->ReplayFor(request_.resume().awaiting_frame_index());
        service_->sessions_.Attach((*s)->id());
        response_.Clear();
        v1::SessionInfo* info = response_.mutable_session();
        service_->FillInfo(**s, true, info);
        if (origin.from_store) {
          info->set_restored_from_store(true);
          if (awaiting) {
            info->set_frames_not_in_state(
                std::max<int64_t>(0, request_.resume().awaiting_frame_index() - origin.snapshot_next_frame_index));
          }
          service_->metrics_.CountStoreRestore(info->frames_not_in_state());
          std::cerr << "stream session " << ShortId((*s)->id()) << ": loaded from the session store at frame "
                    << origin.snapshot_next_frame_index << " (" << info->frames_not_in_state()
                    << " answered frames not in its state)\n";
        }
        StartWriteLocked();
        return;
      }
      case v1::StreamRequest::kFrame: {
        if (!stream_)
          return FailLocked(
              absl::FailedPreconditionError("frame before the session is opened (send open or resume first)"));
        // Not admitted: the client resends it where it resumes.
        if (handoff_requested_ && stream_->idle() && !writing_ && HandOffLocked()) return;
        const int64_t index = request_.frame().frame_index();
        absl::StatusOr<SessionStream<v1::Frame>::Admission> admitted =
            stream_->Admit(index, std::move(*request_.mutable_frame()));
        if (!admitted.ok()) return FailLocked(admitted.status());
        service_->sessions_.Touch(stream_->session()->id());
        service_->metrics_.CountDropped(admitted->dropped);
        if (admitted->start) StartFrameLocked(std::move(*admitted->start));
        if (stream_->ReadsAhead()) StartReadLocked();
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
    const bool was_depth = std::exchange(wrote_depth_, false);
    if (!was_depth && replay_) {  // the answer a broken stream lost, after the SessionInfo
      response_.Clear();
      v1::DepthFrame* depth = response_.mutable_depth();
      absl::Status expanded = depth->ParseFromString(*replay_) ? ExpandAnswer(*stream_->session(), depth)
                                                               : absl::DataLossError("the kept answer does not parse");
      replay_.reset();
      if (!expanded.ok()) return FailLocked(expanded);
      StartWriteLocked();
      return;
    }
    if (was_depth) {
      if (std::optional<v1::Frame> next = stream_->AnswerWritten()) StartFrameLocked(std::move(*next));
    }
    if (handoff_requested_ && stream_ && stream_->idle() && HandOffLocked()) return;
    if (read_closed_) return MaybeFinishLocked();
    if (!was_depth || !stream_->ReadsAhead()) StartReadLocked();
  }

  // DepthServiceImpl::Drainable, called by a drain (without the service's stream lock held here).
  void HandOffWhenIdle() override {
    std::unique_lock<std::mutex> lock(mutex_);
    if (finished_) return;
    handoff_requested_ = true;
    if (!writing_ && (!stream_ || stream_->idle())) HandOffLocked();
  }

  void OnDone() override {
    service_->Unregister(this);
    if (stream_) service_->sessions_.Detach(stream_->session()->id());
    --service_->active_streams_;
    std::unique_lock<std::mutex> lock(mutex_);
    done_ = true;
    if (pending_tasks_ > 0) return;  // the last frame task deletes the reactor
    lock.unlock();
    delete this;
  }

 private:
  // Every frame task ends here, on all paths: the reactor outlives the tasks that point to it.
  void TaskDone(std::unique_lock<std::mutex>& lock) {
    if (--pending_tasks_ == 0 && done_) {
      lock.unlock();
      delete this;
    }
  }

  void StartReadLocked() {
    if (reading_ || finished_ || read_closed_) return;
    reading_ = true;
    StartRead(&raw_request_);
  }

  void StartWriteLocked() {
    writing_ = true;
    bool own_buffer = false;
    raw_response_.Clear();
    if (!grpc::GenericSerialize<grpc::ProtoBufferWriter, v1::StreamResponse>(response_, &raw_response_, &own_buffer)
             .ok()) {
      writing_ = false;
      return FailLocked(absl::InternalError("cannot serialize the answer"));
    }
    StartWrite(&raw_response_);
  }

  void FailLocked(const absl::Status& status) {
    if (stream_) stream_->Abandon();
    if (finished_) return;
    finished_ = true;
    service_->metrics_.CountStreamError();
    std::cerr << "stream" << (stream_ ? " session " + ShortId(stream_->session()->id()) : "") << ": " << status << "\n";
    Finish(ToGrpc(status));
  }

  // Drain into the session store: nothing in flight, so the session's state is its last answer's.
  // Returns whether the stream ended; false when the store failed, and the stream is then served on
  // until the drain deadline, as without a store.
  bool HandOffLocked() {
    if (finished_) return true;
    if (stream_) {
      absl::Status s = service_->sessions_.HandOff(stream_->session()->id());
      if (!s.ok()) {
        std::cerr << "stream session " << ShortId(stream_->session()->id()) << ": cannot hand off: " << s << "\n";
        handoff_requested_ = false;
        return false;
      }
      ++service_->handed_off_;
    }
    finished_ = true;
    Finish(ToGrpc(absl::UnavailableError("server is draining: the session is in the session store; resume it")));
    return true;
  }

  void MaybeFinishLocked() {
    if (finished_ || writing_ || (stream_ && !stream_->idle())) return;
    finished_ = true;
    Finish(grpc::Status::OK);
  }

  // Decodes on the pool, infers on the batcher, encodes on the pool, writes from there.
  void StartFrameLocked(v1::Frame frame) {
    ++pending_tasks_;
    auto shared_frame = std::make_shared<const v1::Frame>(std::move(frame));
    std::shared_ptr<Session> session = stream_->session();
    session->FrameStarted();  // ended below on every path, after the answer is committed
    service_->pool_.Post([this, shared_frame, session] {
      absl::StatusOr<DepthServiceImpl::Prepared> p = service_->Prepare(*shared_frame, *session->model(), session.get());
      std::unique_lock<std::mutex> lock(mutex_);
      if (p.ok()) {
        if (absl::Status size = stream_->CheckImageSize(shared_frame->frame_index(), p->width, p->height); !size.ok())
          p = size;
      }
      if (p.ok()) {
        const StreamSettings& settings = session->settings();
        if (absl::Status fits = CheckAnswerFits(static_cast<v1::DepthFormat>(settings.depth_format),
                                                settings.output_width > 0 ? settings.output_width : p->width,
                                                settings.output_height > 0 ? settings.output_height : p->height,
                                                service_->options_.limits);
            !fits.ok())
          p = fits;
      }
      if (p.ok() && p->odometry) {
        if (absl::Status follows = session->AdmitOdometry(*p->odometry); !follows.ok()) p = follows;
      }
      if (!p.ok()) {
        FailLocked(p.status());
        session->FrameEnded();
        return TaskDone(lock);
      }
      lock.unlock();
      InferenceRequest request;
      request.session = session;
      request.image = p->input.image;
      request.sparse = p->input.sparse;
      request.odometry = p->odometry;
      const int width = p->width, height = p->height;
      const int64_t decode_us = p->decode_us;
      std::shared_ptr<const Session::CanonicalView> view = p->view;
      request.done = [this, shared_frame, session, width, height, decode_us, view](absl::StatusOr<InferenceResult> r) {
        service_->pool_.Post([this, shared_frame, session, width, height, decode_us, view, r = std::move(r)]() mutable {
          std::unique_lock<std::mutex> lock(mutex_);
          if (Respond(*shared_frame, *session, view.get(), width, height, decode_us, r)) {
            StartWriteLocked();
            // The periodic snapshot (bounded loss if this replica dies), written while the answer goes out.
            if (absl::Status c = service_->sessions_.CheckpointIfDue(*session); !c.ok()) {
              service_->metrics_.CountStoreError();
              if (std::optional<int64_t> quiet = service_->store_error_log_.Admit(absl::Now())) {
                std::cerr << "stream session " << ShortId(session->id()) << ": snapshot not stored: " << c
                          << (*quiet > 0 ? absl::StrCat(" (", *quiet, " more snapshots failed since the last line)")
                                         : std::string())
                          << "\n";
              }
            }
          }
          session->FrameEnded();
          TaskDone(lock);
        });
      };
      service_->batcher_.Submit(std::move(request));
    });
  }

  // A kept answer back to the bytes that were sent (see CompactAnswer).
  absl::Status ExpandAnswer(const Session& session, v1::DepthFrame* kept) const {
    if (kept->format() != v1::DEPTH_FORMAT_UNSPECIFIED) return absl::OkStatus();  // kept whole
    const int w = session.model()->width(), h = session.model()->height();
    if (kept->data().size() != static_cast<size_t>(w) * static_cast<size_t>(h) * sizeof(float)) {
      return absl::DataLossError("the kept answer does not hold this model's depth");
    }
    const cv::Mat depth = cv::Mat(h, w, CV_32FC1, const_cast<char*>(kept->data().data())).clone();
    return service_->Encode(depth, kept->width(), kept->height(),
                            static_cast<v1::DepthFormat>(session.settings().depth_format), kept);
  }

  // Builds the answer into response_ and commits it; true when the caller should write it (false:
  // the stream failed or had already finished). A stream that ended while its frame was in the
  // forward pass still commits the answer: the state has advanced, and a resume replays it.
  bool Respond(const v1::Frame& frame, const Session& session, const Session::CanonicalView* view, int width,
               int height, int64_t decode_us, const absl::StatusOr<InferenceResult>& r) {
    if (!r.ok()) {
      FailLocked(r.status());
      return false;
    }
    const auto encode_start = std::chrono::steady_clock::now();
    const StreamSettings& settings = session.settings();
    response_.Clear();
    v1::DepthFrame* out = response_.mutable_depth();
    const int out_w = settings.output_width > 0 ? settings.output_width : width;
    const int out_h = settings.output_height > 0 ? settings.output_height : height;
    cv::Mat depth = TensorToMap(r->depth);
    // Through the model's own camera: back onto the frame's pixels, NaN where the model saw nothing.
    if (view != nullptr) depth = FrameRectifier::MapBack(depth, view->answer_map);
    absl::Status s = service_->Encode(depth, out_w, out_h, static_cast<v1::DepthFormat>(settings.depth_format), out);
    if (!s.ok()) {
      stream_->Commit("");  // the state has advanced: so must the session's frame counter
      FailLocked(s);
      return false;
    }
    out->set_frame_index(frame.frame_index());
    // A self-supervised session (r->scale) is metric only where a source backs its scale.
    const bool backed = r->scale && r->scale->source != ScaleSource::kNone && r->scale->weight > 0;
    out->set_metric(r->scale ? backed : session.model()->metric());
    if (r->scale) {
      v1::MetricScale* scale = out->mutable_scale();
      scale->set_source(backed ? static_cast<v1::ScaleSource>(r->scale->source) : v1::SCALE_SOURCE_NONE);
      scale->set_value(backed ? std::exp(r->scale->log_scale) : 1.0);
      scale->set_confidence(backed ? r->scale->confidence : 0.0);
    }
    out->mutable_timing()->set_queue_us(r->queue_us);
    out->mutable_timing()->set_decode_us(decode_us);
    out->mutable_timing()->set_infer_us(r->infer_us);
    out->mutable_timing()->set_batch_size(r->batch_size);
    out->mutable_timing()->set_encode_us(MicrosSince(encode_start));
    for (int64_t d : stream_->TakeDropped()) out->add_dropped_frame_indices(d);
    const absl::Duration latency = stream_->Commit(CompactAnswer(*out, r->depth));
    if (finished_) return false;
    // Counted before the answer is written: a client that has its answer sees it in /metrics.
    service_->metrics_.ObserveFrame(absl::ToDoubleMilliseconds(latency), r->infer_us / 1000.0, r->queue_us / 1000.0,
                                    r->batch_size);
    wrote_depth_ = true;
    return true;
  }

  DepthServiceImpl* service_;
  std::mutex mutex_;
  std::string identity_;
  std::optional<SessionStream<v1::Frame>> stream_;  // once the session is opened or resumed
  v1::StreamRequest request_;
  v1::StreamResponse response_;
  grpc::ByteBuffer raw_request_, raw_response_;  // the wire's bytes (StreamDepth is a raw method)
  std::optional<std::string> replay_;
  bool reading_ = false, writing_ = false, wrote_depth_ = false;
  bool read_closed_ = false, finished_ = false, done_ = false;
  bool handoff_requested_ = false;  // a drain into the store: hand off once idle
  int pending_tasks_ = 0;
};

}  // namespace

void DepthServiceImpl::Register(Drainable* stream) {
  std::lock_guard<std::mutex> lock(streams_mutex_);
  streams_.insert(stream);
}

void DepthServiceImpl::Unregister(Drainable* stream) {
  std::lock_guard<std::mutex> lock(streams_mutex_);
  streams_.erase(stream);
}

void DepthServiceImpl::StartDraining() {
  draining_ = true;
  if (!sessions_.has_store()) return;
  std::lock_guard<std::mutex> lock(streams_mutex_);
  for (Drainable* stream : streams_) stream->HandOffWhenIdle();
}

grpc::ServerBidiReactor<grpc::ByteBuffer, grpc::ByteBuffer>* DepthServiceImpl::StreamDepth(
    grpc::CallbackServerContext* ctx) {
  return new StreamReactor(this, ctx);
}

// ---------------------------------------------------------------------------------------------
// Unary RPCs: quick bookkeeping on the reactor thread; Predict goes through the batcher.
// `reactor` is the name the macro declares: it cannot be parenthesised.
// NOLINTBEGIN(bugprone-macro-parentheses)
#define DEPTH_UNARY_IDENTITY(ctx, reactor)                     \
  grpc::ServerUnaryReactor* reactor = (ctx)->DefaultReactor(); \
  absl::StatusOr<std::string> identity = Identity(ctx);        \
  if (!identity.ok()) {                                        \
    reactor->Finish(ToGrpc(identity.status()));                \
    return reactor;                                            \
  }
// NOLINTEND(bugprone-macro-parentheses)

grpc::ServerUnaryReactor* DepthServiceImpl::CreateSession(grpc::CallbackServerContext* ctx,
                                                          const v1::CreateSessionRequest* req, v1::SessionInfo* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  absl::StatusOr<std::shared_ptr<Session>> s = OpenFromOptions(req->options(), *identity);
  if (s.ok()) FillInfo(**s, true, resp);
  reactor->Finish(ToGrpc(s.status()));
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::GetSession(grpc::CallbackServerContext* ctx,
                                                       const v1::GetSessionRequest* req, v1::SessionInfo* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  absl::StatusOr<std::shared_ptr<Session>> s = sessions_.Get(req->session_id(), *identity);
  if (s.ok()) FillInfo(**s, false, resp);
  reactor->Finish(ToGrpc(s.status()));
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::ResetSession(grpc::CallbackServerContext* ctx,
                                                         const v1::ResetSessionRequest* req, v1::SessionInfo* resp) {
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

grpc::ServerUnaryReactor* DepthServiceImpl::CloseSession(grpc::CallbackServerContext* ctx,
                                                         const v1::CloseSessionRequest* req,
                                                         v1::CloseSessionResponse* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  absl::StatusOr<bool> existed = sessions_.Close(req->session_id(), *identity);
  if (existed.ok()) resp->set_existed(*existed);
  reactor->Finish(ToGrpc(existed.status()));
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::ExportSession(grpc::CallbackServerContext* ctx,
                                                          const v1::ExportSessionRequest* req,
                                                          v1::SessionSnapshot* resp) {
  DEPTH_UNARY_IDENTITY(ctx, reactor);
  absl::StatusOr<std::shared_ptr<Session>> s = sessions_.Get(req->session_id(), *identity);
  // A frame in the forward pass has written its state before its answer advances the counters: an
  // export in between would carry the state after that frame with the index before it, and the
  // imported session would apply the resent frame twice.
  absl::Status settled = s.ok() ? WaitForFramesToSettle(**s, "export") : s.status();
  absl::StatusOr<std::string> blob = settled.ok() ? sessions_.Export(req->session_id(), *identity) : settled;
  if (blob.ok()) {
    resp->set_blob(*blob);
    resp->set_model_version((*s)->model()->version);
  }
  reactor->Finish(ToGrpc(blob.status()));
  return reactor;
}

grpc::ServerUnaryReactor* DepthServiceImpl::ImportSession(grpc::CallbackServerContext* ctx,
                                                          const v1::ImportSessionRequest* req, v1::SessionInfo* resp) {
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

grpc::ServerUnaryReactor* DepthServiceImpl::GetModelInfo(grpc::CallbackServerContext* ctx,
                                                         const v1::GetModelInfoRequest* req, v1::ModelInfo* resp) {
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
    reactor->Finish(ToGrpc(
        absl::InvalidArgumentError(absl::StrCat("format ", static_cast<int>(req->format()), " is not a DepthFormat"))));
    return reactor;
  }
  absl::StatusOr<std::shared_ptr<const ServedModel>> model = registry_.Latest(req->model());
  if (!model.ok()) {
    reactor->Finish(ToGrpc(model.status()));
    return reactor;
  }
  pool_.Post([this, reactor, req, resp, model = *model] {
    absl::StatusOr<Prepared> p = Prepare(req->frame(), *model);
    if (p.ok()) {
      if (absl::Status fits = CheckAnswerFits(req->format(), p->width, p->height, options_.limits); !fits.ok())
        p = fits;
    }
    if (!p.ok()) return reactor->Finish(ToGrpc(p.status()));
    InferenceRequest r;
    r.model = model;
    r.image = p->input.image;
    r.sparse = p->input.sparse;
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
