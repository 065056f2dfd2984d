# The wire and file contracts. depth_proto holds the protobuf messages only (no gRPC), so that
# core/ can use the model and checkpoint messages without depending on the RPC stack.
set(DEPTH_PROTO_FILES
  depth/v1/model.proto
  depth/v1/checkpoint.proto
  depth/v1/training.proto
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
