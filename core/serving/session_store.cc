#include "core/serving/session_store.h"

#include <hiredis/hiredis.h>

#include <cerrno>
#include <cstring>
#include <filesystem>

#include "absl/base/thread_annotations.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "absl/synchronization/mutex.h"
#include "core/util/files.h"

namespace depth {
namespace {

namespace fs = std::filesystem;

// Store keys are session ids (32 hex digits) or other plain names a directory may hold: letters and
// digits only, so no key can name a path outside the store.
absl::Status CheckKey(const std::string& id) {
  if (id.empty() || id.size() > 64) return absl::InvalidArgumentError("session store key must be 1-64 characters");
  for (char c : id) {
    if (!std::isalnum(static_cast<unsigned char>(c))) {
      return absl::InvalidArgumentError("session store key must be letters and digits only");
    }
  }
  return absl::OkStatus();
}

class DirectoryStore final : public SessionStore {
 public:
  explicit DirectoryStore(fs::path dir) : dir_(std::move(dir)) {}
  std::string Describe() const override { return absl::StrCat("directory ", dir_.string()); }
  bool shared() const override { return false; }

  absl::Status Put(const std::string& id, const std::string& blob) override {
    if (absl::Status k = CheckKey(id); !k.ok()) return k;
    std::error_code ec;
    fs::create_directories(dir_, ec);
    // Snapshots hold resume tokens: the directory is the server user's only.
    fs::permissions(dir_, fs::perms::owner_all, fs::perm_options::replace, ec);
    return WritePrivateFile(PathOf(id), blob);
  }

  absl::StatusOr<std::string> Get(const std::string& id) override {
    if (absl::Status k = CheckKey(id); !k.ok()) return k;
    absl::StatusOr<std::string> blob = ReadFile(PathOf(id));
    if (!blob.ok())
      return absl::NotFoundError(absl::StrCat("no snapshot of session ", id.substr(0, 8), " in ", Describe()));
    return blob;
  }

  absl::Status Remove(const std::string& id) override {
    if (absl::Status k = CheckKey(id); !k.ok()) return k;
    std::error_code ec;
    fs::remove(PathOf(id), ec);
    if (ec) return absl::InternalError(absl::StrCat("cannot remove ", PathOf(id), ": ", ec.message()));
    return absl::OkStatus();
  }

  absl::StatusOr<std::vector<std::string>> Ids() override {
    std::vector<std::string> ids;
    std::error_code ec;
    if (!fs::is_directory(dir_, ec)) return ids;
    for (const auto& e : fs::directory_iterator(dir_, ec)) {
      if (e.path().extension() != ".session") continue;
      const std::string stem = e.path().stem().string();
      if (CheckKey(stem).ok()) ids.push_back(stem);
    }
    if (ec) return absl::InternalError(absl::StrCat("cannot list ", dir_.string(), ": ", ec.message()));
    return ids;
  }

 private:
  std::string PathOf(const std::string& id) const { return (dir_ / (id + ".session")).string(); }
  const fs::path dir_;
};

struct ReplyDeleter {
  void operator()(redisReply* r) const { freeReplyObject(r); }
};
using Reply = std::unique_ptr<redisReply, ReplyDeleter>;

class RedisStore final : public SessionStore {
 public:
  RedisStore(std::string host, int port, std::string prefix, SessionStoreOptions options)
      : host_(std::move(host)), port_(port), prefix_(std::move(prefix)), options_(std::move(options)) {}
  ~RedisStore() override {
    if (ctx_) redisFree(ctx_);
  }

  std::string Describe() const override { return absl::StrCat("redis ", host_, ":", port_, " (", prefix_, ")"); }
  bool shared() const override { return true; }

  absl::Status Connect() {
    absl::MutexLock lock(&mutex_);
    return ConnectLocked();
  }

  absl::Status Put(const std::string& id, const std::string& blob) override {
    if (absl::Status k = CheckKey(id); !k.ok()) return k;
    const std::string key = KeyOf(id);
    const std::string ttl = std::to_string(std::max(1, options_.ttl_s));
    absl::StatusOr<Reply> r = Command({"SET", key, blob, "EX", ttl});
    if (!r.ok()) return r.status();
    return absl::OkStatus();
  }

  absl::StatusOr<std::string> Get(const std::string& id) override {
    if (absl::Status k = CheckKey(id); !k.ok()) return k;
    absl::StatusOr<Reply> r = Command({"GET", KeyOf(id)});
    if (!r.ok()) return r.status();
    if ((*r)->type == REDIS_REPLY_NIL) {
      return absl::NotFoundError(absl::StrCat("no snapshot of session ", id.substr(0, 8), " in ", Describe()));
    }
    if ((*r)->type != REDIS_REPLY_STRING)
      return absl::InternalError("redis GET answered something other than a string");
    return std::string((*r)->str, (*r)->len);
  }

  absl::Status Remove(const std::string& id) override {
    if (absl::Status k = CheckKey(id); !k.ok()) return k;
    absl::StatusOr<Reply> r = Command({"DEL", KeyOf(id)});
    return r.ok() ? absl::OkStatus() : r.status();
  }

  absl::StatusOr<std::vector<std::string>> Ids() override {
    std::vector<std::string> ids;
    std::string cursor = "0";
    const std::string pattern = prefix_ + ":*";
    do {
      absl::StatusOr<Reply> r = Command({"SCAN", cursor, "MATCH", pattern, "COUNT", "200"});
      if (!r.ok()) return r.status();
      const redisReply* a = r->get();
      if (a->type != REDIS_REPLY_ARRAY || a->elements != 2 || a->element[0]->type != REDIS_REPLY_STRING ||
          a->element[1]->type != REDIS_REPLY_ARRAY) {
        return absl::InternalError("redis SCAN answered an unexpected shape");
      }
      cursor.assign(a->element[0]->str, a->element[0]->len);
      for (size_t i = 0; i < a->element[1]->elements; ++i) {
        const redisReply* k = a->element[1]->element[i];
        if (k->type == REDIS_REPLY_STRING) ids.push_back(std::string(k->str, k->len).substr(prefix_.size() + 1));
      }
    } while (cursor != "0");
    return ids;
  }

 private:
  std::string KeyOf(const std::string& id) const { return absl::StrCat(prefix_, ":", id); }

  absl::Status ConnectLocked() ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) {
    if (ctx_) {
      redisFree(ctx_);
      ctx_ = nullptr;
    }
    const timeval tv{options_.timeout_ms / 1000, (options_.timeout_ms % 1000) * 1000};
    redisContext* c = redisConnectWithTimeout(host_.c_str(), port_, tv);
    if (c == nullptr) return absl::UnavailableError(absl::StrCat("cannot allocate a redis connection to ", Describe()));
    if (c->err) {
      const std::string why = c->errstr;
      redisFree(c);
      return absl::UnavailableError(absl::StrCat("cannot connect to ", Describe(), ": ", why));
    }
    redisSetTimeout(c, tv);
    ctx_ = c;
    if (!options_.password.empty()) {
      absl::StatusOr<Reply> r = CommandLocked({"AUTH", options_.password});
      if (!r.ok()) {
        redisFree(ctx_);
        ctx_ = nullptr;
        return absl::UnavailableError(absl::StrCat(Describe(), " refused AUTH: ", r.status().message()));
      }
    }
    return absl::OkStatus();
  }

  // One command on the connection, as binary-safe arguments; redis errors are statuses.
  absl::StatusOr<Reply> CommandLocked(const std::vector<std::string>& args) ABSL_EXCLUSIVE_LOCKS_REQUIRED(mutex_) {
    std::vector<const char*> argv;
    std::vector<size_t> lens;
    for (const std::string& a : args) {
      argv.push_back(a.data());
      lens.push_back(a.size());
    }
    auto* raw =
        static_cast<redisReply*>(redisCommandArgv(ctx_, static_cast<int>(args.size()), argv.data(), lens.data()));
    if (raw == nullptr) {
      return absl::UnavailableError(absl::StrCat(Describe(), ": ", ctx_->err ? ctx_->errstr : "no reply"));
    }
    Reply reply(raw);
    if (reply->type == REDIS_REPLY_ERROR) {
      return absl::InternalError(absl::StrCat(Describe(), " ", args[0], ": ", std::string(reply->str, reply->len)));
    }
    return reply;
  }

  // Reconnects once when the connection broke (a restarted redis, an idle timeout).
  absl::StatusOr<Reply> Command(const std::vector<std::string>& args) {
    absl::MutexLock lock(&mutex_);
    if (ctx_ == nullptr || ctx_->err) {
      if (absl::Status s = ConnectLocked(); !s.ok()) return s;
    }
    absl::StatusOr<Reply> r = CommandLocked(args);
    if (r.ok() || !absl::IsUnavailable(r.status())) return r;
    if (absl::Status s = ConnectLocked(); !s.ok()) return s;
    return CommandLocked(args);
  }

  const std::string host_;
  const int port_;
  const std::string prefix_;
  const SessionStoreOptions options_;
  // One connection; a command waits for the one before it (callers are the core's store threads).
  absl::Mutex mutex_;
  redisContext* ctx_ ABSL_GUARDED_BY(mutex_) = nullptr;
};

}  // namespace

absl::StatusOr<std::unique_ptr<SessionStore>> OpenSessionStore(const std::string& spec,
                                                               const SessionStoreOptions& options) {
  if (spec.empty()) return absl::InvalidArgumentError("session store: empty spec");
  if (absl::StartsWith(spec, "redis://")) {
    std::string rest = spec.substr(8);
    std::string prefix = "depth:session";
    if (const size_t slash = rest.find('/'); slash != std::string::npos) {
      if (slash + 1 < rest.size()) prefix = rest.substr(slash + 1);
      rest = rest.substr(0, slash);
    }
    const size_t colon = rest.rfind(':');
    int port = 6379;
    std::string host = rest;
    if (colon != std::string::npos) {
      host = rest.substr(0, colon);
      if (!absl::SimpleAtoi(rest.substr(colon + 1), &port) || port <= 0 || port > 65535) {
        return absl::InvalidArgumentError(absl::StrCat("session store ", spec, ": bad port"));
      }
    }
    if (host.empty()) return absl::InvalidArgumentError(absl::StrCat("session store ", spec, ": no host"));
    if (options.ttl_s <= 0) return absl::InvalidArgumentError("session store TTL must be positive");
    auto store = std::make_unique<RedisStore>(host, port, prefix, options);
    if (absl::Status s = store->Connect(); !s.ok()) return s;
    return store;
  }
  std::string path = spec;
  if (absl::StartsWith(spec, "dir:")) path = spec.substr(4);
  if (path.empty() || absl::StrContains(spec, "://")) {
    return absl::InvalidArgumentError(
        absl::StrCat("session store ", spec, ": expected a directory (dir:/path) or redis://host:port[/prefix]"));
  }
  return std::unique_ptr<SessionStore>(new DirectoryStore(path));
}

}  // namespace depth
