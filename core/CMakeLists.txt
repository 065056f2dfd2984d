# One library per folder of core/, each depending only on libraries listed before it:
#
#   depth::util                            depth::losses   geometry
#   depth::data      util                  depth::adapt    model, losses
#   depth::geometry  data                  depth::eval     model, adapt
#   depth::model     geometry              depth::train    eval, losses
#                                          depth::serving  model, adapt
#
# util and data have no LibTorch (the client and the data tools link them alone); the rest do.
# depth::core is every library but serving, for the tools and tests that train or evaluate.

add_library(depth_util_lib STATIC
  util/crc32.cc
  util/files.cc
  util/random.cc
  util/hmac.cc
  util/heap_stats.cc
  util/threads.cc
  util/thread_count_chooser.cc
)
add_library(depth::util ALIAS depth_util_lib)
target_include_directories(depth_util_lib PUBLIC "${PROJECT_SOURCE_DIR}")
target_compile_definitions(depth_util_lib PUBLIC DEPTH_VERSION="${PROJECT_VERSION}")
target_link_libraries(depth_util_lib PUBLIC absl::status absl::statusor absl::strings absl::str_format Threads::Threads
  PRIVATE OpenSSL::Crypto ${CMAKE_DL_LIBS} depth::options)

add_library(depth_data_lib STATIC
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
target_link_libraries(depth_data_lib PUBLIC depth::util depth::proto OpenCV::opencv PRIVATE depth::options)

# The first library with LibTorch owns the precompiled <torch/torch.h> that every later one reuses.
add_library(depth_geometry_lib STATIC
  geometry/camera.cc
  geometry/pose.cc
  geometry/metric_scale.cc
  geometry/motion_alignment.cc
)
add_library(depth::geometry ALIAS depth_geometry_lib)
target_compile_options(depth_geometry_lib PUBLIC ${TORCH_CXX_FLAGS})
# at::parallel_for in our own code (fast_kernels.cc, the decoder, the batcher's alignment) is a header
# template: it splits work over LibTorch's OpenMP threads only where the including file is compiled
# with OpenMP, and otherwise runs the whole range on the calling thread. PUBLIC: the targets that
# reuse the precompiled header must be compiled alike. GCC only: clang's OpenMP would bring LLVM's
# runtime beside the libgomp LibTorch runs on, and ThreadSanitizer cannot see an OpenMP runtime's
# hand-offs, so the clang sanitizer and fuzzing builds keep those loops serial.
target_compile_options(depth_geometry_lib PUBLIC $<$<CXX_COMPILER_ID:GNU>:-fopenmp>)
target_link_libraries(depth_geometry_lib PUBLIC depth::data ${TORCH_LIBRARIES} PRIVATE depth::options)
if(DEPTH_PRECOMPILE_TORCH)
  target_precompile_headers(depth_geometry_lib PRIVATE <torch/torch.h>)
endif()

add_library(depth_model_lib STATIC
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
  model/int8_conv.cc
  model/tensors.cc
  model/torch_threads.cc
)
add_library(depth::model ALIAS depth_model_lib)
depth_reuse_torch_pch(depth_model_lib)
# omp_set_num_threads (model/torch_threads.cc): the OpenMP runtime LibTorch runs its kernels on.
find_library(GOMP_LIBRARY NAMES gomp libgomp.so.1 REQUIRED)
# oneDNN (libdnnl-dev): the library LibTorch itself runs on, called directly for int8 convolutions.
find_library(DNNL_LIBRARY NAMES dnnl REQUIRED)
find_path(DNNL_INCLUDE_DIR oneapi/dnnl/dnnl.hpp REQUIRED)
target_include_directories(depth_model_lib PRIVATE ${DNNL_INCLUDE_DIR})
target_link_libraries(depth_model_lib PUBLIC depth::geometry ${GOMP_LIBRARY} PRIVATE ${DNNL_LIBRARY} depth::options)

add_library(depth_losses_lib STATIC
  losses/photometric.cc
  losses/berhu.cc
  losses/objectives.cc
)
add_library(depth::losses ALIAS depth_losses_lib)
depth_reuse_torch_pch(depth_losses_lib)
target_link_libraries(depth_losses_lib PUBLIC depth::geometry PRIVATE depth::options)

# Online adaptation of a stream's decoder (sessions, depth_eval --adapt).
add_library(depth_adapt_lib STATIC
  adapt/online_adapter.cc
)
add_library(depth::adapt ALIAS depth_adapt_lib)
depth_reuse_torch_pch(depth_adapt_lib)
target_link_libraries(depth_adapt_lib PUBLIC depth::model depth::losses PRIVATE depth::options)

add_library(depth_eval_lib STATIC
  eval/metrics.cc
  eval/evaluator.cc
  eval/cropped_camera_source.cc
  eval/plot.cc
)
add_library(depth::eval ALIAS depth_eval_lib)
depth_reuse_torch_pch(depth_eval_lib)
target_link_libraries(depth_eval_lib PUBLIC depth::adapt depth::model PRIVATE depth::options)

# The trainer, with data-parallel training over LibTorch's c10d Gloo process group.
add_library(depth_train_lib STATIC
  train/training_config.cc
  train/batch_loader.cc
  train/trainer.cc
  train/state_contraction.cc
  train/distributed.cc
)
add_library(depth::train ALIAS depth_train_lib)
depth_reuse_torch_pch(depth_train_lib)
target_link_libraries(depth_train_lib PUBLIC depth::eval depth::losses depth::model PRIVATE depth::options)

add_library(depth_core_lib INTERFACE)
add_library(depth::core ALIAS depth_core_lib)
target_link_libraries(depth_core_lib INTERFACE depth::train depth::eval depth::adapt depth::losses depth::model depth::geometry
  depth::data depth::util)

# Serving: the serving core, sessions, model registry, batching, the session store (no gRPC:
# server/ maps RPCs onto it). Never the trainer.
add_library(depth_serving_lib STATIC
  serving/model_registry.cc
  serving/session.cc
  serving/session_stream.cc
  serving/batcher.cc
  serving/metrics.cc
  serving/session_store.cc
  serving/snapshot_writer.cc
  serving/frame_codec.cc
  serving/work_pool.cc
  serving/adaptation_worker.cc
  serving/serving_core.cc
)
add_library(depth::serving ALIAS depth_serving_lib)
depth_reuse_torch_pch(depth_serving_lib)
depth_thread_safety_analysis(depth_serving_lib)
target_link_libraries(depth_serving_lib PUBLIC depth::adapt depth::model absl::time absl::synchronization prometheus-cpp::core
  PRIVATE OpenSSL::Crypto JPEG::JPEG ${HIREDIS_LINK_LIBRARIES} depth::options)
# hiredis's headers without its pkg-config -D_FILE_OFFSET_BITS=64 (a no-op on 64-bit Linux, but a
# macro that would keep these files from reusing the precompiled header).
target_include_directories(depth_serving_lib SYSTEM PRIVATE ${HIREDIS_INCLUDE_DIRS})
