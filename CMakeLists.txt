cmake_minimum_required(VERSION 3.25)
project(recurrent_depth VERSION 0.1.0 LANGUAGES CXX)

# ---------------------------------------------------------------------------------------------
# Build options
option(DEPTH_BUILD_TESTS "Build the GoogleTest suite" ON)
# DEPTH_SANITIZE: "address" (AddressSanitizer + UBSan) or "thread" (ThreadSanitizer) over our own
# code, for clang builds (scripts/sanitize.sh); ON means "address". LibTorch, gRPC and OpenCV are
# not instrumented.
set(DEPTH_SANITIZE "" CACHE STRING "Sanitizer for our code: address (ASan + UBSan), thread (TSan) or empty")
option(DEPTH_FUZZ "Build the libFuzzer targets of tests/fuzz (clang; scripts/fuzz.sh)" OFF)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

# <torch/torch.h> dominates the compile time of every file that includes it; precompiled once into
# depth_geometry_lib's header (the first library with LibTorch, core/CMakeLists.txt) and reused by every
# target built on it, it is parsed once, which shortens a build from nothing markedly.
option(DEPTH_PRECOMPILE_TORCH "Precompile <torch/torch.h> once for all targets with LibTorch" ON)
# Targets with LibTorch reuse its precompiled <torch/torch.h> (same compiler flags: no own copy).
function(depth_reuse_torch_pch target)
  if(DEPTH_PRECOMPILE_TORCH)
    target_precompile_headers(${target} REUSE_FROM depth_geometry_lib)
  endif()
endfunction()

# A warm ccache hit costs almost nothing next to compiling a file that includes <torch/torch.h>. With the
# precompiled header ccache needs to be told that its definitions and timestamps are part of the
# key it hashes (sloppiness), or it compiles every such file afresh.
find_program(CCACHE_PROGRAM ccache)
if(CCACHE_PROGRAM)
  set(CMAKE_CXX_COMPILER_LAUNCHER
      /usr/bin/env "CCACHE_SLOPPINESS=pch_defines,time_macros,include_file_mtime,include_file_ctime" "${CCACHE_PROGRAM}")
endif()

list(APPEND CMAKE_MODULE_PATH "${CMAKE_CURRENT_SOURCE_DIR}/cmake")

# ---------------------------------------------------------------------------------------------
# Dependencies (all from Debian 12's archive; scripts/install-deps.sh installs them)
find_package(Threads REQUIRED)
find_package(JPEG REQUIRED)             # libjpeg-turbo: frames decoded scaled, straight to RGB (core/serving/frame_codec.cc)
find_package(OpenSSL REQUIRED)           # libcrypto: HMAC-SHA256 of session snapshots (core/util/hmac.h)
find_package(Torch REQUIRED)
# LibTorch's c10d Gloo process group (core/train/distributed.cc) includes Gloo's headers.
find_path(GLOO_INCLUDE_DIR gloo/context.h)
if(NOT GLOO_INCLUDE_DIR)
  message(FATAL_ERROR "gloo/context.h not found: install libgloo-dev (scripts/install-deps.sh)")
endif()
find_package(Protobuf REQUIRED)          # Debian ships no protobuf CMake config: CMake's module.
find_package(absl CONFIG REQUIRED)
find_package(gRPC CONFIG REQUIRED)       # gRPC::grpc++ (server/ and client/ only)
find_package(prometheus-cpp CONFIG REQUIRED)  # prometheus-cpp::core: the serving metrics (core/serving/metrics.h)
find_package(PkgConfig REQUIRED)
pkg_check_modules(HIREDIS REQUIRED IMPORTED_TARGET hiredis)  # the Redis session store (core/serving/session_store.h)
find_package(OpenCVModules REQUIRED)     # cmake/FindOpenCVModules.cmake: only the modules we use.

# ---------------------------------------------------------------------------------------------
# Common compile options: C++17 and warnings, for every target of ours.
add_library(depth_options INTERFACE)
add_library(depth::options ALIAS depth_options)
target_compile_features(depth_options INTERFACE cxx_std_17)
# -pthread for every target of ours (gRPC's add it anyway): one set of flags, so that all of them can
# reuse the precompiled header (GCC refuses it where _REENTRANT differs).
target_compile_options(depth_options INTERFACE -Wall -Wextra -Wno-unused-parameter -pthread)
if(DEPTH_SANITIZE STREQUAL "address" OR DEPTH_SANITIZE STREQUAL "ON")
  # Any undefined behaviour stops the test that hit it (no recovery), so a report cannot scroll by.
  set(DEPTH_SANITIZER_FLAGS -fsanitize=address,undefined -fno-sanitize-recover=undefined)
elseif(DEPTH_SANITIZE STREQUAL "thread")
  set(DEPTH_SANITIZER_FLAGS -fsanitize=thread)
elseif(DEPTH_SANITIZE AND NOT DEPTH_SANITIZE STREQUAL "OFF")
  message(FATAL_ERROR "DEPTH_SANITIZE is address, thread or empty, not '${DEPTH_SANITIZE}'")
endif()
# Clang's static thread-safety analysis of the lock annotations (ABSL_GUARDED_BY and friends) over
# the serving code; `depth_thread_safety_analysis(target)` in a TSan build, where clang compiles it
# anyway. The GCC build has no such analysis: ctest thread_safety_check runs clang's over the same
# sources with this build's flags (tests/thread_safety_check.py).
function(depth_thread_safety_analysis target)
  if(DEPTH_SANITIZE STREQUAL "thread")
    target_compile_options(${target} PRIVATE -Wthread-safety -Werror=thread-safety)
  endif()
endfunction()
if(DEPTH_SANITIZER_FLAGS)
  target_compile_options(depth_options INTERFACE ${DEPTH_SANITIZER_FLAGS} -fno-omit-frame-pointer)
  target_link_options(depth_options INTERFACE ${DEPTH_SANITIZER_FLAGS})
endif()

# tcmalloc for every binary and test: with glibc malloc LibTorch is erratic and several times
# slower here. Debian ships no unversioned .so symlink, so link the full path, and keep the linker
# from dropping it (nothing references its symbols directly).
set(DEPTH_TCMALLOC "/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4" CACHE FILEPATH "tcmalloc")
add_library(depth_tcmalloc INTERFACE)
add_library(depth::tcmalloc ALIAS depth_tcmalloc)
if(EXISTS "${DEPTH_TCMALLOC}" AND NOT DEPTH_SANITIZER_FLAGS)
  target_link_libraries(depth_tcmalloc INTERFACE "-Wl,--no-as-needed" "${DEPTH_TCMALLOC}" "-Wl,--as-needed")
elseif(NOT DEPTH_SANITIZER_FLAGS)  # a sanitizer brings its own allocator
  message(WARNING "tcmalloc not linked (${DEPTH_TCMALLOC}); LibTorch will be slower")
endif()

add_subdirectory(proto)
add_subdirectory(core)
add_subdirectory(tools)
add_subdirectory(server)
add_subdirectory(client)
if(DEPTH_FUZZ)
  add_subdirectory(tests/fuzz)
endif()

if(DEPTH_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  add_subdirectory(tests)
endif()
