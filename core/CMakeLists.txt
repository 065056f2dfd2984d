# depth_data_lib (depth::data): the torch-free part of core/data (readers, generator, samplers, depth I/O), so that
# tools and clients that never run a network can use it without LibTorch.
add_library(depth_data_lib STATIC
  util/crc32.cc
  util/files.cc
  util/random.cc
  data/frame.cc
  data/client_camera.cc
  data/depth_io.cc
  data/kitti_raw.cc
  data/sparse_pattern.cc
  data/depth_fill.cc
  data/synthetic.cc
  data/sampler.cc
  data/augment.cc
  data/sources.cc
  data/lens_camera.cc
)
add_library(depth::data ALIAS depth_data_lib)
target_include_directories(depth_data_lib PUBLIC "${PROJECT_SOURCE_DIR}")
target_link_libraries(depth_data_lib PUBLIC depth::proto OpenCV::opencv absl::status absl::statusor absl::strings absl::str_format
  PRIVATE depth::options)

# depth_core: the library everything else is built on (model, geometry, losses, eval; data and
# serving follow). No gRPC here.
add_library(depth_core STATIC
  util/threads.cc
  util/thread_count_chooser.cc
  model/model_config.cc
  model/resnet_encoder.cc
  model/conv_lstm.cc
  model/depth_decoder.cc
  model/fast_kernels.cc
  model/pose_net.cc
  model/depth_net.cc
  model/checkpoint.cc
  model/inference_precision.cc
  model/packed_conv.cc
  geometry/camera.cc
  geometry/pose.cc
  geometry/metric_scale.cc
  geometry/motion_alignment.cc
  losses/photometric.cc
  losses/berhu.cc
  losses/objectives.cc
  eval/metrics.cc
  eval/evaluator.cc
  eval/plot.cc
  data/tensors.cc
  data/batch_loader.cc
  train/training_config.cc
  train/trainer.cc
  train/state_contraction.cc
  train/distributed.cc
)
add_library(depth::core ALIAS depth_core)
target_include_directories(depth_core PUBLIC "${PROJECT_SOURCE_DIR}")
target_compile_options(depth_core PUBLIC ${TORCH_CXX_FLAGS})
# at::parallel_for in our own code (fast_kernels.cc, the decoder, the batcher's alignment) is a header
# template: it splits work over LibTorch's OpenMP threads only where the including file is compiled
# with OpenMP, and otherwise runs the whole range on the calling thread. PUBLIC: the targets that
# reuse depth_core's precompiled header must be compiled alike. GCC only: clang's OpenMP would bring
# LLVM's runtime beside the libgomp LibTorch runs on, and ThreadSanitizer cannot see an OpenMP
# runtime's hand-offs, so the clang sanitizer and fuzzing builds keep those loops serial.
target_compile_options(depth_core PUBLIC $<$<CXX_COMPILER_ID:GNU>:-fopenmp>)
# omp_set_num_threads (util/threads.cc): the OpenMP runtime LibTorch runs its kernels on.
find_library(GOMP_LIBRARY NAMES gomp libgomp.so.1 REQUIRED)
target_link_libraries(depth_core PUBLIC ${GOMP_LIBRARY})
target_link_libraries(depth_core
  PUBLIC
    depth::data
    depth::proto
    ${TORCH_LIBRARIES}
    OpenCV::opencv
    absl::status absl::statusor absl::strings
    Threads::Threads
  PRIVATE
    depth::options)
target_compile_definitions(depth_core PUBLIC DEPTH_VERSION="${PROJECT_VERSION}")
if(DEPTH_PRECOMPILE_TORCH)
  target_precompile_headers(depth_core PRIVATE <torch/torch.h>)
endif()

# Serving: sessions, model registry and the batching engine (no gRPC: server/ wraps them).
add_library(depth_serving STATIC
  serving/model_registry.cc
  serving/session.cc
  serving/session_stream.cc
  serving/batcher.cc
  serving/metrics.cc
  serving/session_store.cc
  serving/snapshot_writer.cc
  serving/frame_codec.cc
  serving/serving_core.cc
  util/work_pool.cc
  util/hmac.cc
  util/heap_stats.cc
)
add_library(depth::serving ALIAS depth_serving)
depth_reuse_torch_pch(depth_serving)
depth_thread_safety_analysis(depth_serving)
target_link_libraries(depth_serving PUBLIC depth::core absl::time absl::synchronization prometheus-cpp::core
  PRIVATE OpenSSL::Crypto ${HIREDIS_LINK_LIBRARIES} ${CMAKE_DL_LIBS} depth::options)
# hiredis's headers without its pkg-config -D_FILE_OFFSET_BITS=64 (a no-op on 64-bit Linux, but a
# macro that would keep these files from reusing depth_core's precompiled header).
target_include_directories(depth_serving SYSTEM PRIVATE ${HIREDIS_INCLUDE_DIRS})
