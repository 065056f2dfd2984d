# The client library (for vehicle code) and the depth_client CLI. No LibTorch: the generated stubs,
# OpenCV, abseil and the torch-free data library (KITTI inputs, sparse patterns, depth PNGs).
add_library(depth_client_lib STATIC depth_stream.cc)
add_library(depth::client ALIAS depth_client_lib)
target_include_directories(depth_client_lib PUBLIC "${PROJECT_SOURCE_DIR}")
target_link_libraries(depth_client_lib PUBLIC depth::grpc_proto gRPC::grpc++ absl::status absl::statusor
  PRIVATE depth::options)

add_executable(depth_client client_main.cc)
target_link_libraries(depth_client PRIVATE depth::client depth::data OpenCV::opencv depth::options
  absl::flags absl::flags_parse absl::flags_usage absl::str_format)
