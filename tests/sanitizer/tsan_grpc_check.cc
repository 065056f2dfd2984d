// Checks the gRPC suppressions of tests/sanitizer/tsan.supp (scripts/sanitize.sh thread runs it
// before the server tests and client_test): a callback server on loopback whose handler counts the
// calls it gets, and two client threads calling it. With the count under a std::mutex, TSan must
// stay silent: gRPC's own hand-offs between its threads (invisible to TSan: libgrpc is not
// instrumented) are suppressed. With "racy" the handler counts without the lock: TSan must report
// that race, so the suppressions do not hide a race in code of ours that gRPC calls.
#include <grpcpp/generic/async_generic_service.h>
#include <grpcpp/generic/generic_stub.h>
#include <grpcpp/grpcpp.h>

#include <cstdio>
#include <cstring>
#include <memory>
#include <mutex>
#include <string>
#include <thread>

namespace {

constexpr int kCallsPerThread = 50;
bool racy = false;
std::mutex count_mutex;
int calls = 0;

// One generic call: read the request, count it, echo it back. Like server/depth_service.cc's
// StreamReactor, every callback runs under the reactor's own mutex and OnDone takes it before the
// delete, so gRPC's reads of the reactor in earlier callbacks happen before the delete for TSan too.
class EchoReactor final : public grpc::ServerGenericBidiReactor {
 public:
  EchoReactor() {
    std::lock_guard<std::mutex> l(mutex_);
    StartRead(&message_);
  }
  void OnReadDone(bool ok) override {
    std::lock_guard<std::mutex> l(mutex_);
    if (!ok) {
      Finish(grpc::Status::OK);
      return;
    }
    if (racy) {
      ++calls;  // the deliberate race: another call's reactor, on another gRPC thread, writes it too
    } else {
      std::lock_guard<std::mutex> count(count_mutex);
      ++calls;
    }
    StartWriteAndFinish(&message_, grpc::WriteOptions(), grpc::Status::OK);
  }
  void OnDone() override {
    { std::lock_guard<std::mutex> l(mutex_); }
    delete this;
  }

 private:
  std::mutex mutex_;
  grpc::ByteBuffer message_;
};

class EchoService final : public grpc::CallbackGenericService {
  grpc::ServerGenericBidiReactor* CreateReactor(grpc::GenericCallbackServerContext*) override {
    return new EchoReactor;
  }
};

// A unary call on the caller's own completion queue, as client/depth_stream.cc's CheckHealth makes.
bool Call(grpc::GenericStub& stub) {
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(20));
  grpc::Slice payload(std::string("ping"));
  grpc::ByteBuffer request(&payload, 1), response;
  grpc::Status status;
  grpc::CompletionQueue cq;
  auto call = stub.PrepareUnaryCall(&ctx, "/check.Echo/Call", request, &cq);
  call->StartCall();
  call->Finish(&response, &status, &cq);
  void* tag = nullptr;
  bool ok = false;
  const bool completed = cq.Next(&tag, &ok) && ok;
  cq.Shutdown();
  while (cq.Next(&tag, &ok)) {
  }
  return completed && status.ok();
}

}  // namespace

int main(int argc, char** argv) {
  racy = argc > 1 && std::strcmp(argv[1], "racy") == 0;
  EchoService service;
  int port = 0;
  grpc::ServerBuilder builder;
  builder.AddListeningPort("127.0.0.1:0", grpc::InsecureServerCredentials(), &port);
  builder.RegisterCallbackGenericService(&service);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (!server || port == 0) {
    std::fprintf(stderr, "tsan_grpc_check: no server on loopback\n");
    return 2;
  }
  auto channel = grpc::CreateChannel("127.0.0.1:" + std::to_string(port), grpc::InsecureChannelCredentials());
  bool ok = true;
  std::mutex ok_mutex;
  auto client = [&] {
    grpc::GenericStub stub(channel);
    for (int i = 0; i < kCallsPerThread; ++i) {
      const bool answered = Call(stub);
      std::lock_guard<std::mutex> l(ok_mutex);
      ok = ok && answered;
    }
  };
  std::thread a(client), b(client);
  a.join();
  b.join();
  server->Shutdown(std::chrono::system_clock::now() + std::chrono::seconds(2));
  std::printf("tsan_grpc_check: %d calls counted, all answered: %s\n", calls, ok ? "yes" : "no");
  return ok && calls == 2 * kCallsPerThread ? 0 : 3;
}
