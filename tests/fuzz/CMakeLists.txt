# libFuzzer targets over the server's wire decoding (server/frame_codec.cc), built only with
# -DDEPTH_FUZZ=ON and clang (scripts/fuzz.sh, `make fuzz`): coverage-guided, with AddressSanitizer
# and UBSan. frame_codec.cc is compiled into each target so that it is instrumented; the libraries
# it needs (depth::data, depth::grpc_proto) are not.
if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "DEPTH_FUZZ needs clang (scripts/fuzz.sh configures clang-14)")
endif()
foreach(target fuzz_image_decode fuzz_sparse_decode fuzz_stream_request)
  add_executable(${target} ${target}.cc "${PROJECT_SOURCE_DIR}/server/frame_codec.cc")
  target_compile_options(${target} PRIVATE -fsanitize=fuzzer,address,undefined -fno-omit-frame-pointer -g)
  target_link_options(${target} PRIVATE -fsanitize=fuzzer,address,undefined)
  target_link_libraries(${target} PRIVATE depth::data depth::grpc_proto absl::status absl::statusor absl::strings
                        OpenCV::opencv depth::options)
endforeach()
