# The client library (for vehicle code) and the depth_client CLI. No LibTorch: the generated stubs,
# OpenCV, abseil and the torch-free data library (KITTI inputs, sparse patterns, depth PNGs).
add_library(depth_client_lib STATIC depth_stream.cc)
add_library(depth::client ALIAS depth_client_lib)
target_include_directories(depth_client_lib PUBLIC "${PROJECT_SOURCE_DIR}")
target_link_libraries(depth_client_lib PUBLIC depth::grpc_proto gRPC::grpc++ OpenCV::opencv absl::status absl::statusor
  PRIVATE depth::data depth::options)

add_executable(depth_client client_main.cc)
# tcmalloc: each float32 answer is megabytes, and glibc maps and faults in fresh pages for every one,
# which lengthens every round trip (docs/PERFORMANCE.md).
target_link_libraries(depth_client PRIVATE depth::client depth::data OpenCV::opencv depth::options depth::tcmalloc
  absl::flags absl::flags_parse absl::flags_usage absl::str_format)

# The README's C++ example (tests/docs/readme_test.sh checks that the README shows this file).
add_executable(stream_video_example examples/stream_video.cc)
target_link_libraries(stream_video_example PRIVATE depth::client OpenCV::opencv depth::options depth::tcmalloc)

# Python stubs for client/python (Debian's grpc_python_plugin; runtime: python3-grpcio, python3-protobuf).
find_program(GRPC_PYTHON_PLUGIN grpc_python_plugin)
if(GRPC_PYTHON_PLUGIN)
  set(_py_out "${CMAKE_BINARY_DIR}/python")
  add_custom_command(
    OUTPUT "${_py_out}/depth/v1/depth_service_pb2.py" "${_py_out}/depth/v1/depth_service_pb2_grpc.py"
    COMMAND ${CMAKE_COMMAND} -E make_directory "${_py_out}"
    COMMAND protobuf::protoc -I "${PROJECT_SOURCE_DIR}/proto" --python_out "${_py_out}" --grpc_python_out "${_py_out}"
            "--plugin=protoc-gen-grpc_python=${GRPC_PYTHON_PLUGIN}" depth/v1/depth_service.proto
    DEPENDS "${PROJECT_SOURCE_DIR}/proto/depth/v1/depth_service.proto"
    COMMENT "Python stubs for the depth service")
  add_custom_target(depth_python_stubs ALL DEPENDS "${_py_out}/depth/v1/depth_service_pb2_grpc.py")
endif()
