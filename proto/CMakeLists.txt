# The wire and file contracts. depth_proto holds the protobuf messages only (no gRPC), so that
# core/ can use them (the serving core the service's messages too) without the RPC stack.
set(DEPTH_PROTO_FILES
  depth/v1/camera.proto
  depth/v1/model.proto
  depth/v1/checkpoint.proto
  depth/v1/training.proto
  depth/v1/session_state.proto
  depth/v1/server_config.proto
  depth/v1/depth_service.proto
)
add_library(depth_proto STATIC)
add_library(depth::proto ALIAS depth_proto)
set(_gen_dir "${CMAKE_CURRENT_BINARY_DIR}/gen")
file(MAKE_DIRECTORY "${_gen_dir}")
protobuf_generate(
  TARGET depth_proto
  LANGUAGE cpp
  PROTOS ${DEPTH_PROTO_FILES}
  IMPORT_DIRS "${CMAKE_CURRENT_SOURCE_DIR}"
  PROTOC_OUT_DIR "${_gen_dir}")
target_include_directories(depth_proto PUBLIC "${_gen_dir}")
target_link_libraries(depth_proto PUBLIC protobuf::libprotobuf PRIVATE depth::options)
set_target_properties(depth_proto PROPERTIES POSITION_INDEPENDENT_CODE ON)

# The gRPC service's stubs: only server/ and client/ link it.
add_library(depth_grpc_proto STATIC)
add_library(depth::grpc_proto ALIAS depth_grpc_proto)
set(_svc_dir "${CMAKE_CURRENT_BINARY_DIR}/gen_grpc")
file(MAKE_DIRECTORY "${_svc_dir}")
protobuf_generate(TARGET depth_grpc_proto LANGUAGE grpc PROTOS depth/v1/depth_service.proto
  GENERATE_EXTENSIONS .grpc.pb.h .grpc.pb.cc
  PLUGIN "protoc-gen-grpc=$<TARGET_FILE:gRPC::grpc_cpp_plugin>"
  IMPORT_DIRS "${CMAKE_CURRENT_SOURCE_DIR}" PROTOC_OUT_DIR "${_svc_dir}")
target_include_directories(depth_grpc_proto PUBLIC "${_svc_dir}")
target_link_libraries(depth_grpc_proto PUBLIC depth::proto gRPC::grpc++ protobuf::libprotobuf PRIVATE depth::options)
