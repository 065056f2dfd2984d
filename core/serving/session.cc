#include "core/serving/session.h"

#include <cmath>

#include <cstring>
#include <random>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "core/model/model_config.h"
#include "core/serving/session_stream.h"
#include "core/util/crc32.h"
#include "core/util/hmac.h"
#include "core/util/status.h"
#include "depth/v1/session_state.pb.h"

namespace depth {

bool IsSessionId(const std::string& id) {
  if (id.size() != 32) return false;
  for (char c : id)
    if (!((c >= '0' && c <= '9') || (c >= 'a' && c <= 'f'))) return false;
  return true;
}

namespace {
std::string KeyId(const std::string& key) { return ToHex(Sha256(key)).substr(0, 16); }
// Why a session is no longer held here when it went to the session store.
constexpr char kHandedOff[] = "handed off to the session store";
}  // namespace

std::string ShortId(const std::string& id) {
  // Enough to tell sessions apart in a log, too little to resume or steal one.
  return id.size() <= 8 ? id : id.substr(0, 8) + "...";
}

double CameraDepthScale(const ServedModel& model, const SessionCamera& camera) {
  return CameraDepthScale(model.header.model(), model.header.training(), camera.fx_norm, camera.fy_norm);
}

CameraIntrinsics SessionIntrinsics(const ServedModel& model, const SessionCamera& c, int width, int height) {
  const v1::TrainingMetadata& trained = model.header.training();
  const bool own = c.fx_norm > 0;
  CameraIntrinsics k;
  k.width = width;
  k.height = height;
  k.fx = (own ? c.fx_norm : trained.fx_norm()) * width;
  k.fy = (own ? c.fy_norm : trained.fy_norm()) * height;
  k.cx = (own ? c.cx_norm : trained.cx_norm()) * width;
  k.cy = (own ? c.cy_norm : trained.cy_norm()) * height;
  return k;
}

std::string RandomHex128() {
  thread_local std::random_device device;
  std::string out;
  for (int i = 0; i < 4; ++i) absl::StrAppend(&out, absl::StrFormat("%08x", static_cast<uint32_t>(device())));
  return out;
}

Session::Session(std::string id, std::string resume_token, std::string owner, std::shared_ptr<const ServedModel> model,
                 SessionCamera camera, StreamSettings settings, std::unique_ptr<OnlineAdapter> adapter)
    : id_(std::move(id)),
      resume_token_(std::move(resume_token)),
      owner_(std::move(owner)),
      model_(std::move(model)),
      camera_(camera),
      settings_(std::move(settings)),
      adapter_(std::move(adapter)) {}

Session::Progress Session::progress() const {
  absl::MutexLock lock(&progress_mutex_);
  return progress_;
}

absl::StatusOr<std::shared_ptr<const Session::CanonicalView>> Session::CanonicalViewFor(int width, int height,
                                                                                        cv::Size model_input,
                                                                                        cv::Size answer) {
  if (!camera_.given()) return std::shared_ptr<const CanonicalView>();
  absl::MutexLock lock(&view_mutex_);
  if (view_ && view_->rectifier.input_size() == cv::Size(width, height) && view_->answer_map.sample.size() == answer &&
      view_->answer_map.depth_size == model_input) {
    return view_;
  }
  const std::optional<CameraIntrinsics> trained =
      TrainedCamera(model_->header.training(), model_input.width, model_input.height);
  // A model file that does not name its training camera gets a crop to its aspect at the frame's focal length.
  absl::StatusOr<FrameRectifier> rectifier =
      trained ? FrameRectifier::ToCamera(LensCameraOf(camera_), width, height, *trained)
              : FrameRectifier::Create(LensCameraOf(camera_), width, height,
                                       static_cast<double>(model_input.width) / model_input.height);
  if (!rectifier.ok()) {
    return absl::InvalidArgumentError(
        absl::StrCat("frames of ", width, "x", height, " and this session's camera: ", rectifier.status().message()));
  }
  auto view = std::make_shared<CanonicalView>(CanonicalView{*std::move(rectifier), {}, camera_});
  view->answer_map = view->rectifier.AnswerMapFor(view->rectifier.BackMap(answer), model_input);
  const CameraIntrinsics& k = view->rectifier.output_camera();
  view->model_camera.fx_norm = static_cast<float>(k.fx_norm());
  view->model_camera.fy_norm = static_cast<float>(k.fy_norm());
  view->model_camera.cx_norm = static_cast<float>(k.cx_norm());
  view->model_camera.cy_norm = static_cast<float>(k.cy_norm());
  view->model_camera.distortion = {};
  view->model_camera.ignore_bottom_norm = 0;
  view_ = view;
  return view_;
}

SessionCamera Session::model_camera() const {
  absl::MutexLock lock(&view_mutex_);
  return view_ ? view_->model_camera : camera_;
}

absl::Status Session::PinImageSize(int64_t frame_index, int width, int height) {
  absl::MutexLock lock(&progress_mutex_);
  if (image_width_ == 0) {
    image_width_ = width;
    image_height_ = height;
    return absl::OkStatus();
  }
  if (image_width_ == width && image_height_ == height) return absl::OkStatus();
  return absl::InvalidArgumentError(absl::StrCat("frame ", frame_index, " is ", width, "x", height,
                                                 " but this session's frames are ", image_width_, "x", image_height_));
}

void Session::CommitAnswer(int64_t frame_index, std::string answer) {
  absl::MutexLock lock(&progress_mutex_);
  progress_.next_frame_index = frame_index + 1;
  ++progress_.frames_processed;
  last_answer_ = std::move(answer);
  last_answered_index_ = frame_index;
}

std::optional<std::string> Session::AnswerFor(int64_t frame_index) const {
  absl::MutexLock lock(&progress_mutex_);
  if (last_answered_index_ != frame_index || last_answer_.empty()) return std::nullopt;
  return last_answer_;
}

void Session::FrameStarted() {
  absl::MutexLock lock(&progress_mutex_);
  ++frames_in_progress_;
}

void Session::FrameEnded() {
  std::vector<std::function<void()>> settled;
  {
    absl::MutexLock lock(&progress_mutex_);
    if (--frames_in_progress_ <= 0) {
      frames_in_progress_ = 0;
      settled.swap(settle_waiters_);
    }
  }
  for (std::function<void()>& then : settled) then();
}

int Session::frames_in_progress() const {
  absl::MutexLock lock(&progress_mutex_);
  return frames_in_progress_;
}

void Session::WhenSettled(std::function<void()> then) {
  {
    absl::MutexLock lock(&progress_mutex_);
    if (frames_in_progress_ > 0) {
      settle_waiters_.push_back(std::move(then));
      return;
    }
  }
  then();
}

absl::Status Session::AdmitOdometry(const OdometryReading& reading) {
  absl::MutexLock lock(&progress_mutex_);
  if (last_reading_) {
    DEPTH_RETURN_IF_ERROR(CheckOdometryFollows(*last_reading_, reading));
  }
  last_reading_ = reading;
  return absl::OkStatus();
}

Session::StateRead Session::ReadState() const {
  absl::MutexLock lock(&state_mutex_);
  return {state_, generation_, previous_};
}

void Session::CountBytesLocked() {
  const int64_t image = previous_ ? static_cast<int64_t>(previous_->image.total() * previous_->image.elemSize()) : 0;
  state_bytes_.store(state_.bytes() + image, std::memory_order_relaxed);
}

void Session::WriteState(uint64_t generation, LstmState state) {
  absl::MutexLock lock(&state_mutex_);
  if (generation != generation_) return;  // reset while this frame was in the forward pass
  state_ = std::move(state);
  ++generation_;
  CountBytesLocked();
}

void Session::RememberFrame(uint64_t generation, OdometryFrame frame) {
  absl::MutexLock lock(&state_mutex_);
  if (generation != generation_) return;
  previous_ = std::move(frame);
  CountBytesLocked();
}

ScaleTracker::State Session::UpdateScale(uint64_t generation, const std::optional<ScaleMeasurement>& measurement) {
  absl::MutexLock lock(&state_mutex_);
  if (generation != generation_) return scale_.state();  // reset while this frame was in the forward pass
  if (measurement) {
    scale_.Update(*measurement);
  } else {
    scale_.Skip();
  }
  return scale_.state();
}

void Session::ResetState() {
  if (adapter_ != nullptr) adapter_->Reset();
  absl::MutexLock lock(&state_mutex_);
  state_ = {};
  scale_ = ScaleTracker();
  previous_.reset();
  ++generation_;
  state_bytes_.store(0, std::memory_order_relaxed);
}

Session::Saved Session::Save() const {
  Saved saved;
  {
    absl::MutexLock lock(&progress_mutex_);
    saved.progress = progress_;
    saved.last_answer = last_answer_;
    saved.last_answered_index = last_answered_index_;
  }
  if (adapter_ != nullptr) saved.adaptation = adapter_->Save();
  absl::MutexLock lock(&state_mutex_);
  saved.state = state_;
  saved.scale = scale_.state();
  return saved;
}

absl::Status Session::Restore(Saved saved) {
  if (saved.adaptation.has_value() != (adapter_ != nullptr)) {
    return absl::InvalidArgumentError("the saved state's adaptation does not match the session's");
  }
  if (adapter_ != nullptr) DEPTH_RETURN_IF_ERROR(adapter_->Restore(*saved.adaptation));
  {
    absl::MutexLock lock(&progress_mutex_);
    progress_ = saved.progress;
    last_answer_ = std::move(saved.last_answer);
    last_answered_index_ = saved.last_answered_index;
  }
  absl::MutexLock lock(&state_mutex_);
  state_ = std::move(saved.state);
  scale_.set_state(saved.scale);
  previous_.reset();
  ++generation_;
  CountBytesLocked();
  return absl::OkStatus();
}

SessionManager::SessionManager(SessionLimits limits, Clock clock, SnapshotKeys keys)
    : limits_(limits), clock_(std::move(clock)), keys_(std::move(keys)) {
  // No configured secret: one of this process only (exports import back here, nowhere else).
  if (keys_.keys.empty()) keys_.keys.push_back(RandomHex128() + RandomHex128());
}

std::string SessionManager::NewId() {
  for (;;) {
    std::string id = RandomHex128();
    if (!sessions_.count(id) && !gone_.count(id)) return id;
  }
}

void SessionManager::MarkGoneLocked(const std::string& id, std::string why) {
  if (gone_.insert_or_assign(id, std::move(why)).second) gone_order_.push_back(id);
  // A server that opens and closes sessions for months must not keep every id: the oldest records
  // go (a late call for such a session gets "unknown session" instead of why it went).
  const size_t keep = std::max<size_t>(kMinGoneRecords, 4 * static_cast<size_t>(std::max(0, limits_.max_sessions)));
  while (gone_order_.size() > keep) {
    gone_.erase(gone_order_.front());
    gone_order_.pop_front();
  }
}

int SessionManager::EvictExpiredLocked(absl::Time now) {
  int evicted = 0;
  for (auto it = sessions_.begin(); it != sessions_.end();) {
    const Entry& e = it->second;
    std::string reason;
    if (e.attached == 0 && e.was_attached && now - e.detached_at > limits_.resume_ttl) {
      reason = "resume TTL expired";
    } else if (now - e.last_active > limits_.idle_timeout) {
      reason = "idle";
    }
    if (reason.empty()) {
      ++it;
      continue;
    }
    MarkGoneLocked(it->first, "evicted: " + reason);
    restored_.erase(it->first);
    ++evictions_[reason];
    it = sessions_.erase(it);
    ++evicted;
  }
  return evicted;
}

int SessionManager::EvictExpired() {
  absl::MutexLock lock(&mutex_);
  return EvictExpiredLocked(clock_());
}

bool SessionManager::ReapOwnDetachedLocked(const std::string& owner) {
  auto oldest = sessions_.end();
  for (auto it = sessions_.begin(); it != sessions_.end(); ++it) {
    const Entry& e = it->second;
    if (e.session->owner() != owner || e.attached > 0 || !e.was_attached) continue;
    if (oldest == sessions_.end() || e.detached_at < oldest->second.detached_at) oldest = it;
  }
  if (oldest == sessions_.end()) return false;
  MarkGoneLocked(oldest->first, "replaced: its identity opened a new session while it waited for a resume");
  restored_.erase(oldest->first);
  ++evictions_["replaced"];
  sessions_.erase(oldest);
  return true;
}

absl::Status SessionManager::AdmitLocked(const std::string& owner, absl::Time now) {
  const int quota = limits_.max_sessions_per_identity > 0 ? limits_.max_sessions_per_identity : limits_.max_sessions;
  int held = 0;
  for (const auto& [id, e] : sessions_) held += e.session->owner() == owner ? 1 : 0;
  // A crashed client's broken streams hold its slots until their resume TTL: reuse them first.
  while ((held >= quota || static_cast<int>(sessions_.size()) >= limits_.max_sessions) &&
         ReapOwnDetachedLocked(owner)) {
    --held;
  }
  if (static_cast<int>(sessions_.size()) >= limits_.max_sessions) {
    return absl::ResourceExhaustedError(
        absl::StrCat("session limit reached (", limits_.max_sessions, " sessions); close one or retry later"));
  }
  if (held >= quota) {
    return absl::ResourceExhaustedError(
        absl::StrCat("this identity holds ", held, " sessions, its limit; close one first"));
  }
  const int free_slots = limits_.max_sessions - static_cast<int>(sessions_.size());
  if (held > 0 && free_slots <= limits_.reserved_for_new_identities) {
    return absl::ResourceExhaustedError(absl::StrCat("the last ", limits_.reserved_for_new_identities,
                                                     " free sessions are kept for identities that hold none; this one "
                                                     "holds ",
                                                     held, ": close one or retry later"));
  }
  if (limits_.creations_per_second > 0) {
    const double burst = std::max(1, limits_.creation_burst);
    auto [it, fresh] = creation_buckets_.try_emplace(owner, Bucket{burst, now});
    Bucket& b = it->second;
    b.tokens = std::min(burst, b.tokens + absl::ToDoubleSeconds(now - b.refilled) * limits_.creations_per_second);
    b.refilled = now;
    if (b.tokens < 1) {
      return absl::ResourceExhaustedError(absl::StrCat("session creation rate limit (", limits_.creations_per_second,
                                                       " per second, burst ", burst, "); retry later"));
    }
    b.tokens -= 1;
  }
  return absl::OkStatus();
}

namespace {
// The session's adapter when its settings ask for adaptation (null otherwise).
absl::StatusOr<std::unique_ptr<OnlineAdapter>> AdapterFor(const ServedModel& model, const StreamSettings& settings) {
  if (!settings.adaptation) return nullptr;
  if (!model.adapts()) {
    return absl::FailedPreconditionError(absl::StrCat(
        "options.adaptation: model ", model.name, "@", model.version,
        " does not support online adaptation (ModelInfo.adaptation: a self-supervised model needs its pose network "
        "in the model file; supervised models do not adapt)"));
  }
  return OnlineAdapter::Create(model.net, model.adaptation_weights, model.pose, model.precision, *settings.adaptation);
}
}  // namespace

absl::Status SessionManager::AdmitAdaptingLocked() const {
  int adapting = 0;
  for (const auto& [id, e] : sessions_) adapting += e.session->adapter() != nullptr ? 1 : 0;
  if (adapting >= limits_.max_adapting_sessions) {
    return absl::ResourceExhaustedError(absl::StrCat(
        "options.adaptation: all ", limits_.max_adapting_sessions,
        " adapting-session slots are in use (server config max_adapting_sessions); open the session without "
        "adaptation, or retry when one closes"));
  }
  return absl::OkStatus();
}

int SessionManager::AdaptingSessions() const {
  absl::MutexLock lock(&mutex_);
  int n = 0;
  for (const auto& [id, e] : sessions_) n += e.session->adapter() != nullptr ? 1 : 0;
  return n;
}

int64_t SessionManager::AdaptationBytes() const {
  absl::MutexLock lock(&mutex_);
  int64_t bytes = 0;
  for (const auto& [id, e] : sessions_)
    if (e.session->adapter() != nullptr) bytes += e.session->adapter()->Bytes();  // lock-free
  return bytes;
}

absl::StatusOr<std::shared_ptr<Session>> SessionManager::Create(std::shared_ptr<const ServedModel> model,
                                                                const std::string& owner, SessionCamera camera,
                                                                StreamSettings settings) {
  {
    absl::MutexLock lock(&mutex_);
    if (settings.adaptation) DEPTH_RETURN_IF_ERROR(AdmitAdaptingLocked());  // before building what it would hold
  }
  DEPTH_ASSIGN_OR_RETURN(std::unique_ptr<OnlineAdapter> adapter, AdapterFor(*model, settings));
  absl::MutexLock lock(&mutex_);
  const absl::Time now = clock_();
  EvictExpiredLocked(now);
  DEPTH_RETURN_IF_ERROR(AdmitLocked(owner, now));
  if (settings.adaptation) DEPTH_RETURN_IF_ERROR(AdmitAdaptingLocked());
  auto s = std::make_shared<Session>(NewId(), RandomHex128(), owner, std::move(model), camera, std::move(settings),
                                     std::move(adapter));
  sessions_[s->id()] = Entry{s, now, 0, false, now};
  return s;
}

absl::StatusOr<std::shared_ptr<Session>> SessionManager::GetLocked(const std::string& id, const std::string& owner) {
  EvictExpiredLocked(clock_());
  auto it = sessions_.find(id);
  if (it == sessions_.end()) {
    auto gone = gone_.find(id);
    return absl::NotFoundError(gone != gone_.end() ? absl::StrCat("session ", ShortId(id), " ", gone->second)
                                                   : absl::StrCat("unknown session ", ShortId(id)));
  }
  if (it->second.session->owner() != owner) {
    return absl::PermissionDeniedError(absl::StrCat("session ", ShortId(id), " belongs to another identity"));
  }
  return it->second.session;
}

absl::StatusOr<std::shared_ptr<Session>> SessionManager::Get(const std::string& id, const std::string& owner) {
  absl::MutexLock lock(&mutex_);
  return GetLocked(id, owner);
}

absl::StatusOr<std::shared_ptr<Session>> SessionManager::ResumeHeld(const std::string& id, const std::string& token,
                                                                    const std::string& owner) {
  absl::MutexLock lock(&mutex_);
  DEPTH_ASSIGN_OR_RETURN(std::shared_ptr<Session> s, GetLocked(id, owner));
  if (!ConstantTimeEqual(s->resume_token(), token)) {
    return absl::PermissionDeniedError(absl::StrCat("wrong resume token for session ", ShortId(id)));
  }
  return s;
}

absl::StatusOr<std::shared_ptr<Session>> SessionManager::Resume(const std::string& id, const std::string& token,
                                                                const std::string& owner, ResumeOrigin* origin) {
  if (origin) *origin = {};
  absl::StatusOr<std::shared_ptr<Session>> held = ResumeHeld(id, token, owner);
  if (held.ok()) {
    absl::MutexLock lock(&mutex_);
    if (auto it = restored_.find(id); it != restored_.end()) {
      if (origin) *origin = {true, it->second};
      restored_.erase(it);
    }
    return held;
  }
  if (!absl::IsNotFound(held.status()) || store_ == nullptr || !IsSessionId(id)) return held;
  {
    // Closed or evicted here: gone for good. Unknown or handed off: another replica may have left it.
    absl::MutexLock lock(&mutex_);
    auto gone = gone_.find(id);
    if (gone != gone_.end() && gone->second != kHandedOff) return held;
  }
  return ResumeFromStore(id, token, owner, origin);
}

absl::Status SessionManager::Reset(const std::string& id, const std::string& owner) {
  DEPTH_ASSIGN_OR_RETURN(std::shared_ptr<Session> s, Get(id, owner));
  s->ResetState();
  return absl::OkStatus();
}

absl::StatusOr<bool> SessionManager::Close(const std::string& id, const std::string& owner) {
  bool held = false;
  {
    absl::MutexLock lock(&mutex_);
    auto it = sessions_.find(id);
    if (it != sessions_.end()) {
      if (it->second.session->owner() != owner) {
        return absl::PermissionDeniedError(absl::StrCat("session ", ShortId(id), " belongs to another identity"));
      }
      sessions_.erase(it);
      MarkGoneLocked(id, "closed");
      held = true;
    }
  }
  if (store_ == nullptr || !IsSessionId(id)) return held;
  return CloseInStore(id, owner, held);
}

void SessionManager::Attach(const std::string& id) {
  absl::MutexLock lock(&mutex_);
  if (auto it = sessions_.find(id); it != sessions_.end()) {
    ++it->second.attached;
    it->second.was_attached = true;
    it->second.last_active = clock_();
  }
}

void SessionManager::Detach(const std::string& id) {
  absl::MutexLock lock(&mutex_);
  if (auto it = sessions_.find(id); it != sessions_.end()) {
    it->second.attached = std::max(0, it->second.attached - 1);
    it->second.detached_at = clock_();
  }
}

void SessionManager::Touch(const std::string& id) {
  absl::MutexLock lock(&mutex_);
  if (auto it = sessions_.find(id); it != sessions_.end()) it->second.last_active = clock_();
}

int SessionManager::size() const {
  absl::MutexLock lock(&mutex_);
  return static_cast<int>(sessions_.size());
}

std::shared_ptr<Session> SessionManager::Find(const std::string& id) const {
  absl::MutexLock lock(&mutex_);
  auto it = sessions_.find(id);
  return it == sessions_.end() ? nullptr : it->second.session;
}

std::vector<std::string> SessionManager::Ids() const {
  absl::MutexLock lock(&mutex_);
  std::vector<std::string> ids;
  for (const auto& [id, e] : sessions_) ids.push_back(id);
  return ids;
}

std::map<std::string, int64_t> SessionManager::EvictionCounts() const {
  absl::MutexLock lock(&mutex_);
  return evictions_;
}

int64_t SessionManager::StateBytes() const {
  absl::MutexLock lock(&mutex_);
  int64_t bytes = 0;
  for (const auto& [id, e] : sessions_) bytes += e.session->state_bytes();  // lock-free per session
  return bytes;
}

namespace {
// A ConvLSTM state tensor is 4-D and at paper size holds 61 k floats; these bounds leave room for
// any model this server could load (and an adapting session's weights and frames) and keep a
// signed-but-wrong snapshot from asking for gigabytes.
constexpr size_t kMaxStateTensorDims = 8;
constexpr int64_t kMaxStateTensorElements = int64_t{1} << 26;

void WriteStateTensor(const StateTensor& t, v1::StateTensor* out) {
  const torch::Tensor v = t.value.to(torch::kCPU, torch::kFloat32).contiguous();
  out->set_name(t.name);
  for (int64_t d : v.sizes()) out->add_shape(d);
  out->set_data(std::string(static_cast<const char*>(v.data_ptr()), static_cast<size_t>(v.numel()) * 4));
}

absl::StatusOr<StateTensor> ReadStateTensor(const v1::StateTensor& t) {
  const std::vector<int64_t> shape(t.shape().begin(), t.shape().end());
  // The element count is bounded as it is formed: dimensions that multiply past int64 would wrap
  // (to 0, say) and pass the size check with no data (fuzz_snapshot_import's corpus keeps a case).
  int64_t n = shape.size() <= kMaxStateTensorDims ? 1 : -1;
  for (int64_t d : shape) n = (n < 0 || d < 0 || (d > 0 && n > kMaxStateTensorElements / d)) ? -1 : n * d;
  if (n < 0 || t.data().size() != static_cast<size_t>(n) * 4) {
    return absl::DataLossError(
        absl::StrCat("session snapshot state tensor '", t.name(), "' has inconsistent shape and size"));
  }
  try {
    return StateTensor{t.name(), torch::from_blob(const_cast<char*>(t.data().data()), shape, torch::kFloat32).clone()};
  } catch (const std::exception& e) {
    return absl::DataLossError(
        absl::StrCat("session snapshot state tensor '", t.name(), "' does not load: ", e.what()));
  }
}

void WriteAdaptation(const AdaptationSnapshot& a, v1::AdaptationState* out) {
  out->set_enabled(true);
  out->set_every_n_frames(a.options.every_n_frames);
  out->set_lag_frames(a.options.lag_frames);
  out->set_window_frames(a.options.window_frames);
  out->set_adapted_levels(a.options.adapted_levels);
  out->set_learning_rate(a.options.learning_rate);
  out->set_anchor_weight(a.options.anchor_weight);
  out->set_sparse_weight(a.options.sparse_weight);
  out->set_next_index(a.next_index);
  out->set_frames_seen(a.frames_seen);
  out->set_steps(a.steps);
  out->set_adam_step(a.adam_step);
  for (const StateTensor& t : a.tensors) WriteStateTensor(t, out->add_tensors());
  for (const AdaptationSnapshot::FrameMeta& f : a.frames) {
    v1::AdaptationFrameMeta* m = out->add_frames();
    m->set_index(f.index);
    m->set_fx(f.camera.fx);
    m->set_fy(f.camera.fy);
    m->set_cx(f.camera.cx);
    m->set_cy(f.camera.cy);
    m->set_width(f.camera.width);
    m->set_height(f.camera.height);
  }
  for (const AdaptationSnapshot::StepMeta& q : a.queued) {
    v1::AdaptationStepMeta* m = out->add_queued();
    m->set_effect_index(q.effect_index);
    for (int64_t i : q.frame_indices) m->add_frame_indices(i);
    m->set_ran(q.ran);
  }
  for (int64_t i : a.window) out->add_window(i);
  out->set_answering(a.answering);
}

AdaptationOptions AdaptationOptionsOf(const v1::AdaptationState& a) {
  AdaptationOptions o;
  o.every_n_frames = a.every_n_frames();
  o.lag_frames = a.lag_frames();
  o.window_frames = a.window_frames();
  o.adapted_levels = a.adapted_levels();
  o.learning_rate = a.learning_rate();
  o.anchor_weight = a.anchor_weight();
  o.sparse_weight = a.sparse_weight();
  return o;
}

absl::StatusOr<AdaptationSnapshot> ReadAdaptation(const v1::AdaptationState& a) {
  AdaptationSnapshot out;
  out.options = AdaptationOptionsOf(a);
  if (absl::Status s = ValidateAdaptationOptions(out.options); !s.ok()) {
    return absl::DataLossError(absl::StrCat("session snapshot ", s.message()));
  }
  if (a.next_index() < 0 || a.frames_seen() < 0 || a.steps() < 0 || a.adam_step() < 0) {
    return absl::DataLossError("session snapshot adaptation counters are negative");
  }
  out.next_index = a.next_index();
  out.frames_seen = a.frames_seen();
  out.steps = a.steps();
  out.adam_step = a.adam_step();
  for (const v1::StateTensor& t : a.tensors()) {
    DEPTH_ASSIGN_OR_RETURN(StateTensor tensor, ReadStateTensor(t));
    out.tensors.push_back(std::move(tensor));
  }
  for (const v1::AdaptationFrameMeta& f : a.frames()) {
    CameraIntrinsics k;
    k.fx = f.fx();
    k.fy = f.fy();
    k.cx = f.cx();
    k.cy = f.cy();
    k.width = f.width();
    k.height = f.height();
    if (!(k.fx > 0 && k.fy > 0 && k.width > 0 && k.height > 0 && std::isfinite(k.cx) && std::isfinite(k.cy))) {
      return absl::DataLossError("session snapshot adaptation frame camera is out of range");
    }
    out.frames.push_back({f.index(), k});
  }
  for (const v1::AdaptationStepMeta& q : a.queued()) {
    out.queued.push_back({q.effect_index(), {q.frame_indices().begin(), q.frame_indices().end()}, q.ran()});
  }
  out.window.assign(a.window().begin(), a.window().end());
  out.answering = a.answering();
  return out;
}
}  // namespace

absl::StatusOr<std::string> SessionManager::Export(const std::string& id, const std::string& owner,
                                                   bool with_resume_token) {
  DEPTH_ASSIGN_OR_RETURN(std::shared_ptr<Session> s, Get(id, owner));
  const Session::Saved saved = s->Save();
  v1::SessionState st;
  st.set_session_id(s->id());
  st.set_model_name(s->model()->name);
  st.set_model_version(s->model()->version);
  st.set_next_frame_index(saved.progress.next_frame_index);
  st.set_frames_processed(saved.progress.frames_processed);
  st.set_owner(s->owner());
  st.set_fx_norm(s->camera().fx_norm);
  st.set_fy_norm(s->camera().fy_norm);
  st.set_cx_norm(s->camera().cx_norm);
  st.set_cy_norm(s->camera().cy_norm);
  if (s->camera().given()) {
    for (float d : s->camera().distortion) st.add_distortion(d);
    st.set_ignore_bottom_norm(s->camera().ignore_bottom_norm);
  }
  st.set_queue_policy(s->settings().queue_policy == QueuePolicy::kDropOldest ? 1 : 0);
  st.set_output_width(s->settings().output_width);
  st.set_output_height(s->settings().output_height);
  st.set_depth_format(s->settings().depth_format);
  st.set_camera_height_m(s->settings().camera_height_m);
  st.set_camera_pitch_deg(s->settings().camera_pitch_deg);
  v1::ScaleTrackerState* scale = st.mutable_scale();
  scale->set_log_scale(saved.scale.log_scale);
  scale->set_weight(saved.scale.weight);
  scale->set_source(static_cast<int>(saved.scale.source));
  scale->set_confidence(saved.scale.confidence);
  scale->set_measurements(saved.scale.measurements);
  if (with_resume_token) {
    st.set_resume_token(s->resume_token());
    st.set_last_response(saved.last_answer);
    st.set_last_answered_index(saved.last_answered_index);
  }
  for (const StateTensor& t : s->model()->net->StateTensors(saved.state)) WriteStateTensor(t, st.add_state());
  if (saved.adaptation) WriteAdaptation(*saved.adaptation, st.mutable_adaptation());
  v1::SessionSnapshotBlob blob;
  blob.set_state(st.SerializeAsString());
  blob.set_crc32(Crc32(blob.state().data(), blob.state().size()));
  blob.set_key_id(KeyId(keys_.keys.front()));
  blob.set_hmac_sha256(HmacSha256(keys_.keys.front(), blob.state()));
  return blob.SerializeAsString();
}

namespace {
// Parses a snapshot and checks its checksum, signature, known fields and id.
absl::StatusOr<v1::SessionState> DecodeSnapshot(const SnapshotKeys& keys, const std::string& bytes) {
  v1::SessionSnapshotBlob blob;
  if (!blob.ParseFromString(bytes)) return absl::InvalidArgumentError("session snapshot is not a SessionSnapshotBlob");
  if (Crc32(blob.state().data(), blob.state().size()) != blob.crc32()) {
    return absl::DataLossError("session snapshot checksum mismatch (corrupted in transit?)");
  }
  const std::string* key = nullptr;
  for (const std::string& k : keys.keys)
    if (KeyId(k) == blob.key_id()) key = &k;
  if (key == nullptr) {
    return absl::PermissionDeniedError("session snapshot is not signed by a key this server holds");
  }
  if (!ConstantTimeEqual(HmacSha256(*key, blob.state()), blob.hmac_sha256())) {
    return absl::PermissionDeniedError("session snapshot signature does not verify (forged or edited)");
  }
  v1::SessionState st;
  if (!st.ParseFromString(blob.state())) return absl::DataLossError("session snapshot state does not parse");
  // Fields this server does not know (the reserved unnamed ConvLSTM layout, or a newer format):
  // refuse rather than silently import the session at its initial state.
  if (!st.GetReflection()->GetUnknownFields(st).empty()) {
    return absl::FailedPreconditionError(
        "session snapshot has fields this server does not know (written by an older or newer server); not imported");
  }
  if (!IsSessionId(st.session_id())) {
    return absl::InvalidArgumentError("session snapshot id is not 32 hex digits");
  }
  return st;
}
}  // namespace

absl::StatusOr<std::shared_ptr<Session>> SessionManager::Import(const std::string& bytes, const ModelRegistry& registry,
                                                                const std::optional<std::string>& owner_opt) {
  DEPTH_ASSIGN_OR_RETURN(v1::SessionState st, DecodeSnapshot(keys_, bytes));
  if (owner_opt && st.owner() != *owner_opt)
    return absl::PermissionDeniedError("session snapshot belongs to another identity");
  const std::string owner = st.owner();
  DEPTH_ASSIGN_OR_RETURN(std::shared_ptr<const ServedModel> model, registry.Find(st.model_name(), st.model_version()));
  Session::Saved saved;
  if (st.state_size() > 0) {
    std::vector<StateTensor> tensors;
    for (const v1::StateTensor& t : st.state()) {
      DEPTH_ASSIGN_OR_RETURN(StateTensor tensor, ReadStateTensor(t));
      tensors.push_back(std::move(tensor));
    }
    absl::StatusOr<LstmState> state = model->net->StateFromTensors(tensors, model->device);
    if (!state.ok()) {
      return absl::FailedPreconditionError(
          absl::StrCat("session snapshot state does not fit the model: ", state.status().message()));
    }
    saved.state = *std::move(state);
  }
  // Signed by a key of ours, and still checked as an open message is: a snapshot written by a
  // buggy or older server must not become a session that crashes on its next frame.
  if (st.next_frame_index() < 0 || st.next_frame_index() > kMaxFrameIndex || st.frames_processed() < 0 ||
      st.frames_processed() > st.next_frame_index() ||
      (!st.last_response().empty() &&
       (st.last_answered_index() < 0 || st.last_answered_index() >= st.next_frame_index()))) {
    return absl::DataLossError("session snapshot frame counters are inconsistent");
  }
  if (st.output_width() < 0 || st.output_width() > limits_.max_output_dimension || st.output_height() < 0 ||
      st.output_height() > limits_.max_output_dimension) {
    return absl::DataLossError(absl::StrCat("session snapshot output size ", st.output_width(), "x", st.output_height(),
                                            " outside 0..", limits_.max_output_dimension));
  }
  if (st.depth_format() < 0 || st.depth_format() > limits_.max_depth_format) {
    return absl::DataLossError(absl::StrCat("session snapshot depth format ", st.depth_format(), " is unknown"));
  }
  if (st.queue_policy() != 0 && st.queue_policy() != 1) {
    return absl::DataLossError(absl::StrCat("session snapshot queue policy ", st.queue_policy(), " is unknown"));
  }
  SessionCamera camera{st.fx_norm(), st.fy_norm(), st.cx_norm(), st.cy_norm()};
  if (st.distortion_size() > static_cast<int>(camera.distortion.size())) {
    return absl::DataLossError(
        absl::StrCat("session snapshot camera has ", st.distortion_size(), " distortion coefficients (at most 5)"));
  }
  for (int i = 0; i < st.distortion_size(); ++i) camera.distortion[static_cast<size_t>(i)] = st.distortion(i);
  camera.ignore_bottom_norm = st.ignore_bottom_norm();
  if (absl::Status s = ValidateClientCamera(camera); !s.ok()) {
    return absl::DataLossError(absl::StrCat("session snapshot ", s.message()));
  }
  saved.progress = {st.next_frame_index(), st.frames_processed()};
  if (!owner_opt && !st.last_response().empty()) {  // the server's own drain snapshot
    saved.last_answer = st.last_response();
    saved.last_answered_index = st.last_answered_index();
  }
  StreamSettings settings;
  settings.queue_policy = st.queue_policy() == 1 ? QueuePolicy::kDropOldest : QueuePolicy::kBlock;
  settings.output_width = st.output_width();
  settings.output_height = st.output_height();
  settings.depth_format = st.depth_format();
  settings.camera_height_m = st.camera_height_m();
  settings.camera_pitch_deg = st.camera_pitch_deg();
  const v1::ScaleTrackerState& scale = st.scale();
  if (!std::isfinite(scale.log_scale()) || !(scale.weight() >= 0) || scale.source() < 0 || scale.source() > 3 ||
      !std::isfinite(settings.camera_height_m) || settings.camera_height_m < 0 || settings.camera_height_m > 100 ||
      !(std::abs(settings.camera_pitch_deg) <= kMaxCameraPitchDeg)) {
    return absl::DataLossError("session snapshot metric scale or camera height or pitch is out of range");
  }
  saved.scale = {scale.log_scale(), scale.weight(), static_cast<ScaleSource>(scale.source()), scale.confidence(),
                 scale.measurements()};
  std::unique_ptr<OnlineAdapter> adapter;
  if (st.adaptation().enabled()) {
    DEPTH_ASSIGN_OR_RETURN(saved.adaptation, ReadAdaptation(st.adaptation()));
    settings.adaptation = saved.adaptation->options;
    absl::StatusOr<std::unique_ptr<OnlineAdapter>> made = AdapterFor(*model, settings);
    if (!made.ok()) {
      return absl::FailedPreconditionError(
          absl::StrCat("session snapshot adapts, but here: ", made.status().message()));
    }
    adapter = *std::move(made);
  }
  // A trusted snapshot (the server's own, from a drain) keeps the token its client holds.
  const std::string token = !owner_opt && !st.resume_token().empty() ? st.resume_token() : RandomHex128();
  const bool adapting = adapter != nullptr;
  auto s = std::make_shared<Session>(st.session_id(), token, owner, model, camera, settings, std::move(adapter));
  // Before the table lock: restoring an adaptation packs its decoders.
  if (absl::Status restored = s->Restore(std::move(saved)); !restored.ok()) {
    return absl::DataLossError(absl::StrCat("session snapshot adaptation does not load: ", restored.message()));
  }
  absl::MutexLock lock(&mutex_);
  EvictExpiredLocked(clock_());
  if (sessions_.count(st.session_id())) {
    return absl::AlreadyExistsError(absl::StrCat("session ", ShortId(st.session_id()), " is already live here"));
  }
  DEPTH_RETURN_IF_ERROR(AdmitLocked(owner, clock_()));
  if (adapting) DEPTH_RETURN_IF_ERROR(AdmitAdaptingLocked());
  gone_.erase(st.session_id());
  sessions_[s->id()] = Entry{s, clock_(), 0, false, clock_()};
  return s;
}

void SessionManager::UseStore(SessionStore* store, const ModelRegistry* registry, int checkpoint_every_frames) {
  store_ = store;
  store_registry_ = registry;
  checkpoint_every_frames_ = std::max(0, checkpoint_every_frames);
}

absl::StatusOr<std::shared_ptr<Session>> SessionManager::ResumeFromStore(const std::string& id,
                                                                         const std::string& token,
                                                                         const std::string& owner,
                                                                         ResumeOrigin* origin) {
  absl::StatusOr<std::string> blob = store_->Get(id);
  if (absl::IsNotFound(blob.status())) {
    return absl::NotFoundError(
        absl::StrCat("unknown session ", ShortId(id), " (not held here, not in the session store)"));
  }
  if (!blob.ok()) return blob.status();  // the store is unreachable: UNAVAILABLE, the client retries
  DEPTH_ASSIGN_OR_RETURN(v1::SessionState st, DecodeSnapshot(keys_, *blob));
  if (st.session_id() != id) {
    return absl::DataLossError(absl::StrCat("the session store's entry for ", ShortId(id), " holds another session"));
  }
  // Checked before the import, so that a wrong token or identity loads nothing.
  if (st.owner() != owner) {
    return absl::PermissionDeniedError(absl::StrCat("session ", ShortId(id), " belongs to another identity"));
  }
  if (st.resume_token().empty() || !ConstantTimeEqual(st.resume_token(), token)) {
    return absl::PermissionDeniedError(absl::StrCat("wrong resume token for session ", ShortId(id)));
  }
  absl::StatusOr<std::shared_ptr<Session>> s = Import(*blob, *store_registry_, std::nullopt);
  if (absl::IsAlreadyExists(s.status())) return ResumeHeld(id, token, owner);  // a concurrent resume loaded it
  if (!s.ok()) return s.status();
  if (origin) {
    origin->from_store = true;
    origin->snapshot_next_frame_index = (*s)->progress().next_frame_index;
  }
  return s;
}

absl::StatusOr<bool> SessionManager::CloseInStore(const std::string& id, const std::string& owner, bool held) {
  absl::StatusOr<std::string> blob = store_->Get(id);
  if (absl::IsNotFound(blob.status())) return held;
  if (!blob.ok()) return blob.status();
  absl::StatusOr<v1::SessionState> st = DecodeSnapshot(keys_, *blob);
  // Only the owner's close removes a snapshot (an unreadable one, under this session's id, too).
  if (st.ok() && st->owner() != owner) {
    return held ? absl::StatusOr<bool>(true)
                : absl::PermissionDeniedError(absl::StrCat("session ", ShortId(id), " belongs to another identity"));
  }
  DEPTH_RETURN_IF_ERROR(store_->Remove(id));
  return true;
}

absl::StatusOr<std::string> SessionManager::HandOffSnapshot(const std::string& id) {
  if (store_ == nullptr) return absl::FailedPreconditionError("no session store to hand the session off to");
  std::shared_ptr<Session> s = Find(id);
  if (s == nullptr) return absl::NotFoundError(absl::StrCat("unknown session ", ShortId(id)));
  return Export(id, s->owner(), /*with_resume_token=*/true);
}

absl::Status SessionManager::StoreHandOff(const std::string& id, const std::string& blob) {
  if (store_ == nullptr) return absl::FailedPreconditionError("no session store to hand the session off to");
  absl::Status put = store_->Put(id, blob);
  if (put.ok() || fallback_ == nullptr) return put;
  if (absl::Status local = fallback_->Put(id, blob); !local.ok()) {
    return absl::UnavailableError(
        absl::StrCat(put.message(), "; the fallback ", fallback_->Describe(), " refused it too: ", local.message()));
  }
  ++fallback_handoffs_;
  return absl::OkStatus();
}

void SessionManager::ReleaseHandedOff(const std::string& id, const Session* session) {
  absl::MutexLock lock(&mutex_);
  if (auto it = sessions_.find(id); it != sessions_.end() && it->second.session.get() == session) {
    sessions_.erase(it);
    MarkGoneLocked(id, kHandedOff);
  }
}

absl::Status SessionManager::HandOff(const std::string& id) {
  const std::shared_ptr<Session> s = Find(id);
  DEPTH_ASSIGN_OR_RETURN(std::string blob, HandOffSnapshot(id));
  DEPTH_RETURN_IF_ERROR(StoreHandOff(id, blob));
  ReleaseHandedOff(id, s.get());
  return absl::OkStatus();
}

int SessionManager::HandOffAll() {
  int written = 0;
  for (const std::string& id : Ids()) written += HandOff(id).ok() ? 1 : 0;
  return written;
}

absl::StatusOr<std::optional<std::string>> SessionManager::SnapshotIfDue(const Session& session) {
  if (store_ == nullptr || checkpoint_every_frames_ <= 0) return std::optional<std::string>();
  const int64_t n = session.progress().frames_processed;
  if (n == 0 || n % checkpoint_every_frames_ != 0) return std::optional<std::string>();
  DEPTH_ASSIGN_OR_RETURN(std::string blob, Export(session.id(), session.owner(), /*with_resume_token=*/true));
  return std::optional<std::string>(std::move(blob));
}

absl::Status SessionManager::StoreCheckpoint(const std::string& id, const std::string& blob) {
  if (store_ == nullptr) return absl::FailedPreconditionError("no session store");
  return store_->Put(id, blob);
}

bool SessionManager::store_shared() const { return store_ != nullptr && store_->shared(); }

int64_t SessionManager::fallback_handoffs() const { return fallback_handoffs_.load(); }

absl::StatusOr<int> SessionManager::RestoreAll(std::vector<std::string>* problems) {
  int restored = 0;
  for (SessionStore* store : {store_shared() ? nullptr : store_, fallback_}) {
    if (store == nullptr) continue;
    DEPTH_ASSIGN_OR_RETURN(int n, RestoreAllFrom(*store, problems));
    restored += n;
  }
  return restored;
}

absl::StatusOr<int> SessionManager::RestoreAllFrom(SessionStore& store, std::vector<std::string>* problems) {
  DEPTH_ASSIGN_OR_RETURN(std::vector<std::string> ids, store.Ids());
  int restored = 0;
  for (const std::string& id : ids) {
    absl::StatusOr<std::string> blob = store.Get(id);
    absl::StatusOr<std::shared_ptr<Session>> s =
        blob.ok() ? Import(*blob, *store_registry_, std::nullopt) : blob.status();
    if (s.ok()) {
      ++restored;
      absl::MutexLock lock(&mutex_);
      restored_[(*s)->id()] = (*s)->progress().next_frame_index;
    } else if (problems) {
      problems->push_back(absl::StrCat(id.substr(0, 8), ": ", s.status().ToString()));
    }
    // Restored (it lives here now) or unusable: either way not left for a second start.
    if (absl::Status r = store.Remove(id); !r.ok() && problems) problems->push_back(r.ToString());
  }
  return restored;
}

}  // namespace depth
