# Small binaries over core/.
add_executable(depth_model_info model_info_main.cc)
target_link_libraries(depth_model_info PRIVATE depth::core depth::options depth::tcmalloc
  absl::flags absl::flags_parse absl::flags_usage)

add_executable(depth_data data_main.cc)
target_link_libraries(depth_data PRIVATE depth::core depth::options depth::tcmalloc
  absl::flags absl::flags_parse absl::flags_usage)

add_executable(depth_bench_data bench_data_main.cc)
target_link_libraries(depth_bench_data PRIVATE depth::core depth::options depth::tcmalloc absl::flags absl::flags_parse)

add_executable(depth_trainer trainer_main.cc)
target_link_libraries(depth_trainer PRIVATE depth::core depth::options depth::tcmalloc
  absl::flags absl::flags_parse absl::flags_usage)

add_executable(depth_eval eval_main.cc)
target_link_libraries(depth_eval PRIVATE depth::core depth::options depth::tcmalloc
  absl::flags absl::flags_parse absl::flags_usage)

add_executable(depth_bench bench_main.cc)
target_link_libraries(depth_bench PRIVATE depth::core depth::options depth::tcmalloc absl::flags absl::flags_parse)

foreach(tool depth_model_info depth_data depth_bench_data depth_trainer depth_eval depth_bench)
  depth_reuse_torch_pch(${tool})
endforeach()
