# The gRPC layer: a thin service over core/serving, and the depth_server binary.
add_library(depth_server_lib STATIC depth_service.cc stream_reactor.cc server_runtime.cc metrics_http.cc
  listener_watchdog.cc)
add_library(depth::server ALIAS depth_server_lib)
depth_thread_safety_analysis(depth_server_lib)
depth_reuse_torch_pch(depth_server_lib)
target_link_libraries(depth_server_lib PUBLIC depth::serving depth::grpc_proto gRPC::grpc++ gRPC::grpc++_reflection
  PRIVATE depth::options)

add_executable(depth_server server_main.cc)
target_link_libraries(depth_server PRIVATE depth::server depth::options depth::tcmalloc
  absl::flags absl::flags_parse absl::flags_usage)
depth_reuse_torch_pch(depth_server)
