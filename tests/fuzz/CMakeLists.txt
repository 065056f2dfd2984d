# libFuzzer targets, built only with -DDEPTH_FUZZ=ON and clang (scripts/fuzz.sh, `make fuzz`;
# `make test` runs them briefly as ctest fuzz_smoke): coverage-guided, with AddressSanitizer and UBSan.
# The source a target is about is compiled into it, so that it alone carries libFuzzer's coverage
# instrumentation; the libraries it needs are linked as they are (with ASan when DEPTH_SANITIZE is
# "address", as scripts/fuzz.sh configures it).
if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "DEPTH_FUZZ needs clang (scripts/fuzz.sh configures clang-14)")
endif()
function(depth_add_fuzzer target covered_source)
  add_executable(${target} ${target}.cc "${PROJECT_SOURCE_DIR}/${covered_source}")
  target_compile_options(${target} PRIVATE -fsanitize=fuzzer,address,undefined -fno-omit-frame-pointer)
  target_link_options(${target} PRIVATE -fsanitize=fuzzer,address,undefined)
  target_link_libraries(${target} PRIVATE ${ARGN} depth::options)
endfunction()
# The server's wire decoding: images, sparse depth, whole StreamRequests.
foreach(target fuzz_image_decode fuzz_sparse_decode fuzz_stream_request)
  depth_add_fuzzer(${target} core/serving/frame_codec.cc depth::data depth::grpc_proto absl::status absl::statusor
                   absl::strings OpenCV::opencv JPEG::JPEG)
endforeach()
# Model files (hot reload takes whatever lands in the model directory) and session snapshots
# (ImportSession, state_dir, the Redis store).
depth_add_fuzzer(fuzz_checkpoint_parse core/model/checkpoint.cc depth::core)
depth_add_fuzzer(fuzz_snapshot_import core/serving/session.cc depth::serving)
