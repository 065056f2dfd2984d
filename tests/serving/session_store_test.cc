// The session store: the local directory and a real redis-server (started by the test on a free
// loopback port), and SessionManager handing sessions off to it and resuming them elsewhere.
#include "core/serving/session_store.h"

#include <fcntl.h>
#include <gtest/gtest.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <filesystem>
#include <thread>

#include "core/serving/session.h"
#include "tests/serving_session_util.h"

namespace depth {
namespace {

namespace fs = std::filesystem;
using testing_util::TinyModel;

const char* kRedis = "/usr/bin/redis-server";

int FreePort() {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in a{};
  a.sin_family = AF_INET;
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  ::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a);
  socklen_t len = sizeof a;
  ::getsockname(fd, reinterpret_cast<sockaddr*>(&a), &len);
  ::close(fd);
  return ntohs(a.sin_port);
}

// A redis-server of this test only: no persistence, loopback, its own port.
class RedisProcess {
 public:
  explicit RedisProcess(int port, const std::string& password = "") : port_(port) {
    pid_ = ::fork();
    if (pid_ == 0) {
      const int null = ::open("/dev/null", O_WRONLY);
      ::dup2(null, 1);  // redis logs its start-up to stdout
      const std::string p = std::to_string(port);
      if (password.empty()) {
        ::execl(kRedis, kRedis, "--port", p.c_str(), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no", "--dir",
                "/tmp", "--loglevel", "warning", static_cast<char*>(nullptr));
      } else {
        ::execl(kRedis, kRedis, "--port", p.c_str(), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no", "--dir",
                "/tmp", "--loglevel", "warning", "--requirepass", password.c_str(), static_cast<char*>(nullptr));
      }
      ::_exit(127);
    }
    // Up within 5 s (bounded): a connection is accepted.
    for (int i = 0; i < 100; ++i) {
      const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
      sockaddr_in a{};
      a.sin_family = AF_INET;
      a.sin_port = htons(static_cast<uint16_t>(port));
      a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
      const bool up = ::connect(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0;
      ::close(fd);
      if (up) return;
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
  }
  ~RedisProcess() {
    ::kill(pid_, SIGKILL);
    ::waitpid(pid_, nullptr, 0);
  }
  std::string spec(const std::string& prefix = "") const {
    return "redis://127.0.0.1:" + std::to_string(port_) + (prefix.empty() ? "" : "/" + prefix);
  }

 private:
  int port_;
  pid_t pid_ = -1;
};

class TempDir {
 public:
  TempDir() : path_(fs::temp_directory_path() / ("session_store_test_" + std::to_string(::getpid()))) {
    fs::create_directories(path_);
  }
  ~TempDir() { fs::remove_all(path_); }
  const fs::path& path() const { return path_; }

 private:
  fs::path path_;
};

// What every store must do.
void ExerciseStore(SessionStore& store) {
  const std::string id = "0123456789abcdef0123456789abcdef";
  EXPECT_TRUE(absl::IsNotFound(store.Get(id).status()));
  const std::string blob("binary\0blob\xff", 12);  // binary-safe
  ASSERT_TRUE(store.Put(id, blob).ok());
  EXPECT_EQ(store.Get(id).value(), blob);
  ASSERT_TRUE(store.Put(id, "second").ok());  // replaces
  EXPECT_EQ(store.Get(id).value(), "second");
  const std::vector<std::string> ids = store.Ids().value();
  EXPECT_EQ(ids, std::vector<std::string>{id});
  ASSERT_TRUE(store.Remove(id).ok());
  EXPECT_TRUE(store.Remove(id).ok()) << "idempotent";
  EXPECT_TRUE(absl::IsNotFound(store.Get(id).status()));
  // No key can name a path or another key space.
  EXPECT_TRUE(absl::IsInvalidArgument(store.Put("../../etc/x", "x")));
  EXPECT_TRUE(absl::IsInvalidArgument(store.Get("a:b").status()));
}

TEST(SessionStore, ADirectoryKeepsPrivateFilesPerSession) {
  TempDir dir;
  auto store = OpenSessionStore("dir:" + (dir.path() / "s").string()).value();
  EXPECT_FALSE(store->shared());
  ExerciseStore(*store);
  ASSERT_TRUE(store->Put("0123456789abcdef0123456789abcdef", "secret").ok());
  struct stat st {};
  ASSERT_EQ(::stat((dir.path() / "s" / "0123456789abcdef0123456789abcdef.session").c_str(), &st), 0);
  EXPECT_EQ(st.st_mode & 0777, 0600u) << "snapshots hold resume tokens";
  ASSERT_EQ(::stat((dir.path() / "s").c_str(), &st), 0);
  EXPECT_EQ(st.st_mode & 0777, 0700u);
}

TEST(SessionStore, SpecsAreCheckedAndAnUnreachableRedisIsUnavailable) {
  EXPECT_TRUE(absl::IsInvalidArgument(OpenSessionStore("").status()));
  EXPECT_TRUE(absl::IsInvalidArgument(OpenSessionStore("memcached://x:1").status()));
  EXPECT_TRUE(absl::IsInvalidArgument(OpenSessionStore("redis://:6379").status()));
  EXPECT_TRUE(absl::IsInvalidArgument(OpenSessionStore("redis://127.0.0.1:99999").status()));
  SessionStoreOptions o;
  o.timeout_ms = 300;
  const absl::Status down = OpenSessionStore("redis://127.0.0.1:" + std::to_string(FreePort()), o).status();
  EXPECT_TRUE(absl::IsUnavailable(down)) << down;
}

TEST(SessionStore, ARealRedisStoresReplacesListsAndRemoves) {
  if (::access(kRedis, X_OK) != 0) GTEST_SKIP() << "redis-server is not installed (scripts/install-deps.sh)";
  RedisProcess redis(FreePort());
  auto store = OpenSessionStore(redis.spec("test:sessions"));
  ASSERT_TRUE(store.ok()) << store.status();
  EXPECT_TRUE((*store)->shared());
  ExerciseStore(**store);
  // Another prefix is another key space on the same server.
  auto other = OpenSessionStore(redis.spec("other")).value();
  ASSERT_TRUE((*store)->Put("0123456789abcdef0123456789abcdef", "x").ok());
  EXPECT_TRUE(absl::IsNotFound(other->Get("0123456789abcdef0123456789abcdef").status()));
  EXPECT_TRUE(other->Ids().value().empty());
}

TEST(SessionStore, RedisReconnectsAfterARestartAndChecksThePassword) {
  if (::access(kRedis, X_OK) != 0) GTEST_SKIP() << "redis-server is not installed (scripts/install-deps.sh)";
  const int port = FreePort();
  std::unique_ptr<SessionStore> store;
  {
    RedisProcess redis(port, "pw-of-this-test");
    SessionStoreOptions wrong;
    wrong.password = "wrong";
    EXPECT_TRUE(absl::IsUnavailable(OpenSessionStore(redis.spec(), wrong).status()));
    SessionStoreOptions right;
    right.password = "pw-of-this-test";
    store = OpenSessionStore(redis.spec(), right).value();
    ASSERT_TRUE(store->Put("0123456789abcdef0123456789abcdef", "before").ok());
  }
  // Redis is gone: a clear UNAVAILABLE, no crash.
  EXPECT_TRUE(absl::IsUnavailable(store->Get("0123456789abcdef0123456789abcdef").status()));
  RedisProcess again(port, "pw-of-this-test");
  ASSERT_TRUE(store->Put("0123456789abcdef0123456789abcdef", "after").ok()) << "reconnected and re-authenticated";
  EXPECT_EQ(store->Get("0123456789abcdef0123456789abcdef").value(), "after");
}

// Two replicas' session managers sharing a store and the snapshot key.
struct Replicas {
  explicit Replicas(SessionStore* store, int checkpoint_every = 0) {
    registry.Add(TinyModel());
    for (auto* m : {&a, &b}) m->UseStore(store, &registry, checkpoint_every);
  }
  static SnapshotKeys Keys() { return SnapshotKeys{{std::string(32, 'k')}}; }
  ModelRegistry registry{"unused", torch::kCPU};
  SessionManager a{{}, [] { return absl::Now(); }, Keys()};
  SessionManager b{{}, [] { return absl::Now(); }, Keys()};
};

TEST(SessionManager, AHandedOffSessionResumesOnAnotherReplicaWithItsStateTokenAndLastAnswer) {
  TempDir dir;
  auto store = OpenSessionStore((dir.path() / "store").string()).value();
  Replicas r(store.get());
  auto s = r.a.Create(TinyModel(), "owner").value();
  const LstmState initial = TinyModel()->net->InitialState(1);
  const LstmState state{initial.h * 3, initial.c * 3};
  s->WriteState(s->ReadState().generation, state);
  s->CommitAnswer(0, "answer 0");
  s->CommitAnswer(1, "answer 1");
  ASSERT_TRUE(r.a.HandOff(s->id()).ok());
  EXPECT_EQ(r.a.size(), 0);
  // Replica A let it go: a resume there goes to the store too (it is shared in this test).
  EXPECT_TRUE(absl::IsPermissionDenied(r.b.Resume(s->id(), "wrong token", "owner").status()));
  EXPECT_TRUE(absl::IsPermissionDenied(r.b.Resume(s->id(), s->resume_token(), "someone else").status()));
  EXPECT_EQ(r.b.size(), 0) << "a refused resume loads nothing";
  // A snapshot filed under another session's id is not that session.
  const std::string other = "ffffffffffffffffffffffffffffffff";
  ASSERT_TRUE(store->Put(other, store->Get(s->id()).value()).ok());
  EXPECT_TRUE(absl::IsDataLoss(r.b.Resume(other, s->resume_token(), "owner").status()));
  SessionManager::ResumeOrigin origin;
  auto resumed = r.b.Resume(s->id(), s->resume_token(), "owner", &origin);
  ASSERT_TRUE(resumed.ok()) << resumed.status();
  EXPECT_TRUE(origin.from_store);
  EXPECT_EQ(origin.snapshot_next_frame_index, 2);
  EXPECT_EQ((*resumed)->progress().frames_processed, 2);
  EXPECT_EQ((*resumed)->AnswerFor(1).value(), "answer 1") << "the replay copy travels";
  EXPECT_TRUE(torch::equal((*resumed)->ReadState().state.h, state.h));
  EXPECT_TRUE(torch::equal((*resumed)->ReadState().state.c, state.c));
  // Held now: the next resume finds it here, not in the store.
  EXPECT_FALSE(r.b.Resume(s->id(), s->resume_token(), "owner", &origin).value() == nullptr);
  EXPECT_FALSE(origin.from_store);
}

// The periodic snapshot as the serving core takes and writes it (there, on its snapshot writer).
absl::Status CheckpointIfDue(SessionManager& sessions, const Session& s) {
  absl::StatusOr<std::optional<std::string>> blob = sessions.SnapshotIfDue(s);
  if (!blob.ok()) return blob.status();
  return *blob ? sessions.StoreCheckpoint(s.id(), **blob) : absl::OkStatus();
}

TEST(SessionManager, PeriodicSnapshotsBoundTheLossAndCloseRemovesTheStoredCopy) {
  TempDir dir;
  auto store = OpenSessionStore((dir.path() / "store").string()).value();
  Replicas r(store.get(), /*checkpoint_every=*/3);
  auto s = r.a.Create(TinyModel(), "owner").value();
  for (int i = 0; i < 7; ++i) {
    s->CommitAnswer(i, "a" + std::to_string(i));
    ASSERT_TRUE(CheckpointIfDue(r.a, *s).ok());
  }
  // Replica A "dies" holding the session (no hand-off): B resumes from the snapshot after frame 5.
  SessionManager::ResumeOrigin origin;
  auto resumed = r.b.Resume(s->id(), s->resume_token(), "owner", &origin);
  ASSERT_TRUE(resumed.ok()) << resumed.status();
  EXPECT_TRUE(origin.from_store);
  EXPECT_EQ(origin.snapshot_next_frame_index, 6) << "snapshots after 3 and 6 answered frames";
  EXPECT_EQ((*resumed)->progress().frames_processed, 6);
  EXPECT_TRUE(r.b.Close(s->id(), "owner").value());
  EXPECT_TRUE(absl::IsNotFound(store->Get(s->id()).status())) << "a closed session leaves no snapshot behind";
  EXPECT_TRUE(absl::IsNotFound(r.b.Resume(s->id(), s->resume_token(), "owner").status()));
}

TEST(SessionManager, AClosedSessionIsNotResurrectedFromTheStoreOnTheReplicaThatClosedIt) {
  TempDir dir;
  auto store = OpenSessionStore((dir.path() / "store").string()).value();
  Replicas r(store.get(), 1);
  auto s = r.a.Create(TinyModel(), "owner").value();
  s->CommitAnswer(0, "a0");
  ASSERT_TRUE(CheckpointIfDue(r.a, *s).ok());
  ASSERT_TRUE(store->Get(s->id()).ok());
  // Someone else cannot remove the stored copy through a replica that does not hold it.
  EXPECT_TRUE(absl::IsPermissionDenied(r.b.Close(s->id(), "intruder").status()));
  ASSERT_TRUE(store->Get(s->id()).ok());
  ASSERT_TRUE(r.a.Close(s->id(), "owner").value());
  EXPECT_TRUE(absl::IsNotFound(r.a.Resume(s->id(), s->resume_token(), "owner").status()));
}

TEST(SessionManager, APrivateStoreIsRestoredWholeAtStartAndEmptied) {
  TempDir dir;
  auto store = OpenSessionStore((dir.path() / "store").string()).value();
  Replicas r(store.get());
  auto s1 = r.a.Create(TinyModel(), "owner").value();
  auto s2 = r.a.Create(TinyModel(), "other").value();
  EXPECT_EQ(r.a.HandOffAll(), 2);
  ASSERT_TRUE(store->Put("garbage", "not a snapshot").ok());
  std::vector<std::string> problems;
  EXPECT_EQ(r.b.RestoreAll(&problems).value(), 2);
  EXPECT_EQ(problems.size(), 1u) << "the unusable snapshot is named";
  EXPECT_TRUE(store->Ids().value().empty());
  EXPECT_TRUE(r.b.Resume(s1->id(), s1->resume_token(), "owner").ok());
  EXPECT_TRUE(r.b.Resume(s2->id(), s2->resume_token(), "other").ok());
}

TEST(SessionManager, ResumeAcrossReplicasThroughARealRedis) {
  if (::access(kRedis, X_OK) != 0) GTEST_SKIP() << "redis-server is not installed (scripts/install-deps.sh)";
  RedisProcess redis(FreePort());
  auto store = OpenSessionStore(redis.spec()).value();
  Replicas r(store.get());
  auto s = r.a.Create(TinyModel(), "owner").value();
  s->CommitAnswer(0, std::string(2 << 20, 'x'));  // a full-size answer: megabytes through redis
  ASSERT_TRUE(r.a.HandOff(s->id()).ok());
  SessionManager::ResumeOrigin origin;
  auto resumed = r.b.Resume(s->id(), s->resume_token(), "owner", &origin);
  ASSERT_TRUE(resumed.ok()) << resumed.status();
  EXPECT_TRUE(origin.from_store);
  EXPECT_EQ((*resumed)->AnswerFor(0)->size(), size_t{2} << 20);
}

// A drain while Redis is down: the hand-off goes to the local fallback directory instead of being
// lost, and the next start (here: another manager over that directory) restores it.
TEST(SessionManager, AHandOffWhileRedisIsDownGoesToTheFallbackDirectory) {
  if (::access(kRedis, X_OK) != 0) GTEST_SKIP() << "redis-server is not installed (scripts/install-deps.sh)";
  TempDir dir;
  auto fallback = OpenSessionStore((dir.path() / "state").string()).value();
  auto redis = std::make_unique<RedisProcess>(FreePort());
  SessionStoreOptions quick;
  quick.timeout_ms = 300;
  auto store = OpenSessionStore(redis->spec(), quick).value();
  ASSERT_TRUE(store->shared());
  Replicas r(store.get());
  r.a.UseFallbackStore(fallback.get());
  auto s = r.a.Create(TinyModel(), "owner").value();
  s->CommitAnswer(0, "answer 0");
  redis.reset();  // SIGKILL: the store is down
  ASSERT_TRUE(r.a.HandOff(s->id()).ok());
  EXPECT_EQ(r.a.fallback_handoffs(), 1);
  EXPECT_EQ(fallback->Ids().value().size(), 1u);

  SessionManager next{{}, [] { return absl::Now(); }, Replicas::Keys()};
  next.UseStore(store.get(), &r.registry, 0);  // the shared store, still down
  next.UseFallbackStore(fallback.get());
  std::vector<std::string> problems;
  EXPECT_EQ(next.RestoreAll(&problems).value(), 1);
  EXPECT_TRUE(problems.empty());
  auto resumed = next.Resume(s->id(), s->resume_token(), "owner");
  ASSERT_TRUE(resumed.ok()) << resumed.status();
  EXPECT_EQ(*(*resumed)->AnswerFor(0), "answer 0");
  EXPECT_TRUE(fallback->Ids().value().empty()) << "restored once, not left for a second start";
}

}  // namespace
}  // namespace depth
