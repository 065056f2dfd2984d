#include "core/serving/serving_core.h"

#include <chrono>
#include <cmath>
#include <iostream>
#include <optional>
#include <utility>

#include "absl/strings/str_cat.h"
#include "core/model/model_config.h"
#include "core/model/tensors.h"
#include "core/model/torch_threads.h"
#include "core/util/status.h"
#include "core/util/threads.h"

namespace depth {
namespace {

int64_t MicrosSince(std::chrono::steady_clock::time_point t) {
  return std::chrono::duration_cast<std::chrono::microseconds>(std::chrono::steady_clock::now() - t).count();
}

}  // namespace

// A stream's registration: a drain calls the stream through it, and Unregister clears it, so a
// drain never calls a stream that has gone.
class ServingCore::Registration {
 public:
  explicit Registration(Drainable* stream) : stream_(stream) {}
  void HandOffWhenIdle() ABSL_LOCKS_EXCLUDED(mutex_) {
    absl::MutexLock lock(&mutex_);
    if (stream_ != nullptr) stream_->HandOffWhenIdle();
  }
  void Clear() ABSL_LOCKS_EXCLUDED(mutex_) {
    absl::MutexLock lock(&mutex_);
    stream_ = nullptr;
  }

 private:
  absl::Mutex mutex_;
  Drainable* stream_ ABSL_GUARDED_BY(mutex_);
};

struct ServingCore::Prepared {
  ModelInput input;           // at the model's resolution (core/model/tensors.h, shared with training)
  int width = 0, height = 0;  // the decoded image
  int64_t decode_us = 0;
  std::optional<OdometryReading> odometry;             // Frame.odometer_m / speed_mps, checked
  std::shared_ptr<const Session::CanonicalView> view;  // the session's camera mapping, if any
};

// One frame through the pipeline: a stream's (session set) or a Predict's.
struct ServingCore::Job {
  std::shared_ptr<const ServedModel> model;
  std::shared_ptr<Session> session;
  std::shared_ptr<const v1::Frame> frame;
  v1::DepthFormat format = v1::DEPTH_FORMAT_UNSPECIFIED;
  int output_width = 0, output_height = 0;  // 0: the image's
  std::function<absl::Status(int, int)> admit;
  std::function<void(FrameResult)> done;
};

ServingCore::ServingCore(ServingCoreOptions options, Clock clock)
    : options_(std::move(options)), clock_(std::move(clock)) {}

absl::StatusOr<std::unique_ptr<ServingCore>> ServingCore::Create(ServingCoreOptions options,
                                                                 std::unique_ptr<ModelRegistry> registry,
                                                                 SnapshotKeys keys, std::unique_ptr<SessionStore> store,
                                                                 std::unique_ptr<SessionStore> fallback, Clock clock,
                                                                 std::vector<std::string>* problems) {
  if (registry == nullptr) return absl::InvalidArgumentError("the serving core needs a model registry");
  std::unique_ptr<ServingCore> core(new ServingCore(std::move(options), clock));
  ServingCore* c = core.get();
  c->registry_ = std::move(registry);
  c->store_ = std::move(store);
  c->fallback_ = std::move(fallback);
  c->sessions_ = std::make_unique<SessionManager>(c->options_.sessions, clock, std::move(keys));
  c->metrics_ = std::make_unique<ServingMetrics>(*c->sessions_);
  if (c->store_) {
    c->sessions_->UseStore(c->store_.get(), c->registry_.get(), c->options_.snapshot_every_frames);
    if (c->fallback_) c->sessions_->UseFallbackStore(c->fallback_.get());
    c->writer_ = std::make_unique<SnapshotWriter>(
        [c](const std::string& id, const std::string& blob, bool hand_off) {
          return hand_off ? c->sessions_->StoreHandOff(id, blob) : c->sessions_->StoreCheckpoint(id, blob);
        },
        c->options_.max_queued_snapshots,
        [c](const std::string& id, const absl::Status& status) { c->LogStoreError(id, status); });
    // A private store (and the fallback) holds what this server left at its last drain (or crash).
    std::vector<std::string> local_problems;
    DEPTH_ASSIGN_OR_RETURN(int restored, c->sessions_->RestoreAll(problems ? problems : &local_problems));
    if (restored > 0) std::cerr << "depth_server: restored " << restored << " sessions from the session store\n";
  }
  c->store_pool_ = std::make_unique<WorkPool>(2, "depth_server store");
  c->frame_pool_ = std::make_unique<WorkPool>(c->options_.decode_threads, "depth_server");
  BatcherOptions batcher = c->options_.batcher;
  // Streams are the only source of waiting company (Predict calls are one-off): the batcher goes
  // as soon as every open stream has a frame queued.
  batcher.concurrency = [c] { return std::max(1, c->active_streams()); };
  batcher.clock = clock;
  if (c->options_.sessions.max_adapting_sessions > 0) {
    AdaptationWorkerOptions adaptation = c->options_.adaptation;
    adaptation.on_step = [c](bool ok) { c->metrics_->CountAdaptationStep(ok); };
    c->adaptation_ = std::make_unique<AdaptationWorker>(adaptation);
    batcher.adaptation_due = [c](std::shared_ptr<Session> s) { c->adaptation_->Schedule(std::move(s)); };
  }
  c->batcher_ = std::make_unique<Batcher>(batcher);
  c->WarmUpOnBatcher();
  c->last_reload_ = clock();
  if (c->options_.housekeeping_every > absl::ZeroDuration()) {
    c->housekeeping_ = std::thread([c] {
      RunTorchSeriallyOnThisThread();  // model reloads
      while (!c->stop_housekeeping_.WaitForNotificationWithTimeout(c->options_.housekeeping_every)) c->Housekeep();
    });
  }
  return core;
}

ServingCore::~ServingCore() {
  stop_housekeeping_.Notify();
  if (housekeeping_.joinable()) housekeeping_.join();
  batcher_.reset();  // answers what is queued: the answers go to the frame pool
  frame_pool_.reset();
  adaptation_.reset();  // after the pools: a frame waiting for a step must get it
  store_pool_.reset();
  writer_.reset();  // writes what is queued
}

void ServingCore::Housekeep() {
  sessions_->EvictExpired();
  if (options_.reload_every > absl::ZeroDuration() && clock_() - last_reload_ >= options_.reload_every) {
    last_reload_ = clock_();
    absl::StatusOr<int> added = registry_->Rescan();
    if (added.ok() && *added > 0) {
      std::cerr << "depth_server: loaded " << *added << " new model version(s)\n";
      WarmUpOnBatcher();
    }
  }
}

void ServingCore::WarmUpOnBatcher() {
  for (const std::shared_ptr<const ServedModel>& model : registry_->LatestOfEach()) {
    auto done = std::make_shared<absl::Notification>();
    InferenceRequest r;
    r.model = model;
    r.image = torch::zeros({3, model->height(), model->width()});
    if (model->header.model().setting() == v1::COMPLETION)
      r.sparse = torch::zeros({1, model->height(), model->width()});
    r.done = [done](absl::StatusOr<InferenceResult>) { done->Notify(); };
    batcher_->Submit(std::move(r));
    // Bounded: a stuck pass must not hold the server's start; the frames after it would build the kernels.
    (void)done->WaitForNotificationWithTimeout(absl::Seconds(60));
  }
}

void ServingCore::LogStoreError(const std::string& id, const absl::Status& status) {
  metrics_->CountStoreError();
  if (std::optional<int64_t> quiet = store_error_log_.Admit(absl::Now())) {
    std::cerr << "stream session " << ShortId(id) << ": snapshot not stored: " << status
              << (*quiet > 0 ? absl::StrCat(" (", *quiet, " more snapshots failed since the last line)")
                             : std::string())
              << "\n";
  }
}

// --- Sessions ------------------------------------------------------------------------------------

absl::StatusOr<std::shared_ptr<Session>> ServingCore::Open(const v1::SessionOptions& o, const std::string& owner) {
  if (draining_) return absl::UnavailableError("server is draining: not accepting new sessions");
  DEPTH_RETURN_IF_ERROR(ValidateSessionOptions(o, options_.limits));
  DEPTH_ASSIGN_OR_RETURN(std::shared_ptr<const ServedModel> model, registry_->Latest(o.model()));
  StreamSettings settings;
  settings.queue_policy = o.queue_policy() == v1::QUEUE_POLICY_UNSPECIFIED ? options_.default_policy
                          : o.queue_policy() == v1::DROP_OLDEST            ? QueuePolicy::kDropOldest
                                                                           : QueuePolicy::kBlock;
  settings.output_width = o.output_width();
  settings.output_height = o.output_height();
  settings.depth_format = o.format();
  settings.camera_height_m = o.has_camera_height_m() ? o.camera_height_m() : 0;
  settings.camera_pitch_deg = o.camera_pitch_deg();
  DEPTH_ASSIGN_OR_RETURN(settings.adaptation, SessionAdaptation(o));
  if (settings.adaptation && options_.sessions.max_adapting_sessions == 0) {
    return absl::FailedPreconditionError(
        "options.adaptation: this server adapts no sessions (max_adapting_sessions 0)");
  }
  absl::StatusOr<std::shared_ptr<Session>> s = sessions_->Create(model, owner, ClientCameraOf(o.camera()), settings);
  if (s.ok()) {
    metrics_->CountSessionOpened();
    std::cerr << "session " << ShortId((*s)->id()) << " opened on " << model->name << "@" << model->version << " for "
              << owner << "\n";
  }
  return s;
}

void ServingCore::Resume(const std::string& id, const std::string& token, const std::string& owner,
                         std::function<void(absl::StatusOr<Resumed>)> done) {
  store_pool_->Post([this, id, token, owner, done = std::move(done)] {
    // Draining into a store, sessions leave this replica: a resume here would pull one back.
    if (drains_into_store())
      return done(absl::UnavailableError("server is draining: resume the session on another replica"));
    Resumed resumed;
    absl::StatusOr<std::shared_ptr<Session>> s = sessions_->Resume(id, token, owner, &resumed.origin);
    if (!s.ok()) return done(s.status());
    resumed.session = *s;
    std::shared_ptr<Session> session = *s;
    session->WhenSettled([done, resumed] { done(resumed); });
  });
}

void ServingCore::Export(const std::string& id, const std::string& owner,
                         std::function<void(absl::StatusOr<v1::SessionSnapshot>)> done) {
  absl::StatusOr<std::shared_ptr<Session>> s = sessions_->Get(id, owner);
  if (!s.ok()) return done(s.status());
  std::shared_ptr<Session> session = *s;
  frame_pool_->Post([this, session, owner, done = std::move(done)] {
    session->WhenSettled([this, session, owner, done] {
      absl::StatusOr<std::string> blob = sessions_->Export(session->id(), owner);
      if (!blob.ok()) return done(blob.status());
      v1::SessionSnapshot snapshot;
      snapshot.set_blob(std::move(*blob));
      snapshot.set_model_version(session->model()->version);
      done(std::move(snapshot));
    });
  });
}

void ServingCore::Close(const std::string& id, const std::string& owner,
                        std::function<void(absl::StatusOr<bool>)> done) {
  store_pool_->Post([this, id, owner, done = std::move(done)] { done(sessions_->Close(id, owner)); });
}

absl::StatusOr<std::shared_ptr<Session>> ServingCore::Import(const std::string& blob, const std::string& owner) {
  if (draining_) return absl::UnavailableError("server is draining");
  return sessions_->Import(blob, *registry_, owner);
}

void ServingCore::Describe(const Session& s, bool with_token, v1::SessionInfo* info) const {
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
  if (const OnlineAdapter* a = s.adapter(); a != nullptr) {
    info->set_adaptation_steps(a->steps());
    info->set_adaptation_bytes(a->Bytes());
  }
}

void ServingCore::Describe(const ServedModel& m, v1::ModelInfo* info) const {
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
  info->set_adaptation(m.adapts());
  for (const std::string& v : registry_->Versions(m.name)) info->add_loaded_versions(v);
}

// --- Frames --------------------------------------------------------------------------------------

absl::StatusOr<ServingCore::Prepared> ServingCore::Prepare(const v1::Frame& frame, const ServedModel& model,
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

void ServingCore::RunStreamFrame(std::shared_ptr<Session> session, std::shared_ptr<const v1::Frame> frame,
                                 std::function<absl::Status(int, int)> admit, std::function<void(FrameResult)> done) {
  Job job;
  job.model = session->model();
  job.format = static_cast<v1::DepthFormat>(session->settings().depth_format);
  job.output_width = session->settings().output_width;
  job.output_height = session->settings().output_height;
  job.session = std::move(session);
  job.frame = std::move(frame);
  job.admit = std::move(admit);
  job.done = std::move(done);
  RunFrame(std::move(job));
}

void ServingCore::Predict(std::shared_ptr<const v1::PredictRequest> request, std::function<void(FrameResult)> done) {
  FrameResult refused;
  if (!v1::DepthFormat_IsValid(request->format())) {
    refused.status = absl::InvalidArgumentError(
        absl::StrCat("format ", static_cast<int>(request->format()), " is not a DepthFormat"));
    return done(std::move(refused));
  }
  absl::StatusOr<std::shared_ptr<const ServedModel>> model = registry_->Latest(request->model());
  if (!model.ok()) {
    refused.status = model.status();
    return done(std::move(refused));
  }
  Job job;
  job.model = *model;
  job.format = request->format();
  job.frame = std::shared_ptr<const v1::Frame>(request, &request->frame());  // keeps the request alive
  job.done = std::move(done);
  RunFrame(std::move(job));
}

void ServingCore::RunFrame(Job job) {
  if (job.session) job.session->FrameStarted();  // ended on every path, after the answer's callback
  frame_pool_->Post([this, job = std::move(job)]() mutable {
    absl::StatusOr<Prepared> p;
    absl::Status guarded =
        CallGuarded("preparing the frame", [&] { p = Prepare(*job.frame, *job.model, job.session.get()); });
    if (!guarded.ok()) p = guarded;
    if (p.ok() && job.admit) {
      if (absl::Status admitted = job.admit(p->width, p->height); !admitted.ok()) p = admitted;
    }
    if (p.ok()) {
      const int out_w = job.output_width > 0 ? job.output_width : p->width;
      const int out_h = job.output_height > 0 ? job.output_height : p->height;
      // An answer that cannot be sent must be refused before the session's state advances.
      if (absl::Status fits = CheckAnswerFits(job.format, out_w, out_h, options_.limits); !fits.ok()) p = fits;
    }
    if (p.ok() && job.session && p->odometry) {
      if (absl::Status follows = job.session->AdmitOdometry(*p->odometry); !follows.ok()) p = follows;
    }
    if (!p.ok()) {
      FrameResult failed;
      failed.status = p.status();
      job.done(std::move(failed));
      if (job.session) job.session->FrameEnded();
      return;
    }
    if (job.session && job.session->adapter() != nullptr) {
      // The step whose weights answer this frame (a fixed index) must have run: waiting here, on a
      // frame-pool thread, keeps the batcher free for other sessions' frames.
      OnlineAdapter& adapter = *job.session->adapter();
      if (!adapter.ReadyFor(adapter.next_index())) {
        metrics_->CountAdaptationWait();
        // The step may have come with the session (an import, a resume from the store) and never
        // been handed to the worker: hand it over (a second hand-over of a step finds it done).
        if (adaptation_ != nullptr) adaptation_->Schedule(job.session);
        (void)adapter.WaitReady(adapter.next_index(), absl::Seconds(30));
      }
    }
    InferenceRequest request;
    request.session = job.session;
    if (!job.session) request.model = job.model;
    request.image = p->input.image;
    request.sparse = p->input.sparse;
    request.odometry = p->odometry;
    auto prepared = std::make_shared<Prepared>(std::move(*p));
    auto shared_job = std::make_shared<Job>(std::move(job));
    request.done = [this, prepared, shared_job](absl::StatusOr<InferenceResult> r) {
      frame_pool_->Post([this, prepared, shared_job, r = std::move(r)]() mutable {
        Answer(*shared_job, *prepared, std::move(r));
        if (shared_job->session) shared_job->session->FrameEnded();
      });
    };
    batcher_->Submit(std::move(request));
  });
}

// The answer's assembly, one rule for streams and Predict: encoded at the asked size, through the
// session's camera view back onto the frame's pixels, with the metric scale and the timing.
void ServingCore::Answer(const Job& job, const Prepared& p, absl::StatusOr<InferenceResult> r) {
  FrameResult result;
  if (!r.ok()) {
    result.status = r.status();
    return job.done(std::move(result));
  }
  result.state_advanced = job.session != nullptr;
  const auto encode_start = std::chrono::steady_clock::now();
  v1::DepthFrame& out = result.answer;
  const int out_w = job.output_width > 0 ? job.output_width : p.width;
  const int out_h = job.output_height > 0 ? job.output_height : p.height;
  result.depth_at_model = TensorToMap(r->depth);
  // Through the model's own camera: back onto the frame's pixels, NaN where the model saw nothing.
  const cv::Mat depth =
      p.view ? FrameRectifier::MapBack(result.depth_at_model, p.view->answer_map) : result.depth_at_model;
  result.status = EncodeAnswer(depth, out_w, out_h, job.format, &out);
  if (!result.status.ok()) return job.done(std::move(result));
  out.set_frame_index(job.frame->frame_index());
  // A self-supervised session (r->scale) is metric only where a source backs its scale.
  const bool backed = r->scale && r->scale->source != ScaleSource::kNone && r->scale->weight > 0;
  out.set_metric(r->scale ? backed : job.model->metric());
  if (r->scale) {
    v1::MetricScale* scale = out.mutable_scale();
    scale->set_source(backed ? static_cast<v1::ScaleSource>(r->scale->source) : v1::SCALE_SOURCE_NONE);
    scale->set_value(backed ? std::exp(r->scale->log_scale) : 1.0);
    scale->set_confidence(backed ? r->scale->confidence : 0.0);
  }
  out.mutable_timing()->set_queue_us(r->queue_us);
  out.mutable_timing()->set_decode_us(p.decode_us);
  out.mutable_timing()->set_infer_us(r->infer_us);
  out.mutable_timing()->set_batch_size(r->batch_size);
  out.mutable_timing()->set_encode_us(MicrosSince(encode_start));
  job.done(std::move(result));
}

void ServingCore::SnapshotIfDue(const Session& session) {
  if (!writer_) return;
  absl::StatusOr<std::optional<std::string>> blob = sessions_->SnapshotIfDue(session);
  if (!blob.ok()) return LogStoreError(session.id(), blob.status());
  if (*blob) writer_->Checkpoint(session.id(), std::move(**blob));
}

// --- Drain ---------------------------------------------------------------------------------------

void ServingCore::StreamOpened() {
  absl::MutexLock lock(&count_mutex_);
  ++active_streams_;
}

void ServingCore::StreamClosed() {
  absl::MutexLock lock(&count_mutex_);
  if (--active_streams_ <= 0) streams_ended_.SignalAll();
}

int ServingCore::active_streams() const {
  absl::MutexLock lock(&count_mutex_);
  return active_streams_;
}

bool ServingCore::WaitForStreamsToEnd(absl::Time deadline) {
  absl::MutexLock lock(&count_mutex_);
  while (active_streams_ > 0) {
    if (streams_ended_.WaitWithDeadline(&count_mutex_, deadline)) break;  // the deadline passed
  }
  return active_streams_ <= 0;
}

std::shared_ptr<ServingCore::Registration> ServingCore::Register(Drainable* stream) {
  auto registration = std::make_shared<Registration>(stream);
  absl::MutexLock lock(&streams_mutex_);
  streams_.insert(registration);
  return registration;
}

void ServingCore::Unregister(const std::shared_ptr<Registration>& registration) {
  registration->Clear();  // waits for a drain's call into the stream
  absl::MutexLock lock(&streams_mutex_);
  streams_.erase(registration);
}

void ServingCore::StartDraining() {
  draining_ = true;
  if (!sessions_->has_store()) return;
  std::set<std::shared_ptr<Registration>> streams;
  {
    absl::MutexLock lock(&streams_mutex_);
    streams = streams_;
  }
  for (const std::shared_ptr<Registration>& stream : streams) stream->HandOffWhenIdle();
}

void ServingCore::HandOff(std::shared_ptr<Session> session, std::function<void(absl::Status)> done) {
  absl::StatusOr<std::string> blob = writer_
                                         ? sessions_->HandOffSnapshot(session->id())
                                         : absl::FailedPreconditionError("no session store to hand the session off to");
  if (!blob.ok()) {
    return store_pool_->Post([done = std::move(done), status = blob.status()] { done(status); });  // never inline
  }
  const std::string id = session->id();
  writer_->HandOff(id, std::move(*blob), [this, session, done = std::move(done)](absl::Status stored) {
    if (stored.ok()) {
      sessions_->ReleaseHandedOff(session->id(), session.get());
      ++handed_off_;
    }
    done(stored);
  });
}

int ServingCore::FinishDrain() {
  if (!sessions_->has_store()) return 0;
  writer_->Flush();
  return handed_off_ + sessions_->HandOffAll();
}

}  // namespace depth
