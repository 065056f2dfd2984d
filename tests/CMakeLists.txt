# One GoogleTest binary per unit, linking the libraries (never recompiling their sources).
# tests/test_main.cc sets LibTorch's thread count and the data directory for every binary.
add_library(depth_test_main STATIC test_main.cc)
target_link_libraries(depth_test_main PUBLIC depth::core GTest::gtest GTest::gmock PRIVATE depth::options)
target_compile_definitions(depth_test_main PUBLIC
  DEPTH_SHARED_DATA_DEFAULT="${PROJECT_SOURCE_DIR}/../shared/data")
depth_reuse_torch_pch(depth_test_main)

function(depth_add_test name)
  add_executable(${name} ${ARGN})
  target_link_libraries(${name} PRIVATE depth_test_main depth::options depth::tcmalloc)
  depth_reuse_torch_pch(${name})
  # Test code does little work itself (the libraries it calls keep -O3): -O1 compiles the large
  # test files markedly faster.
  if(CMAKE_BUILD_TYPE STREQUAL "Release")
    target_compile_options(${name} PRIVATE -O1)
  endif()
  if(DEPTH_SANITIZE STREQUAL "thread")  # abseil's locks made visible to TSan (see the file)
    target_sources(${name} PRIVATE sanitizer/tsan_absl_sync.cc)
  endif()
  add_test(NAME ${name} COMMAND ${name})
  set_tests_properties(${name} PROPERTIES TIMEOUT 600)
endfunction()

depth_add_test(model_test core/model_test.cc)
depth_add_test(conv_lstm_test core/conv_lstm_test.cc)
depth_add_test(int8_conv_test core/int8_conv_test.cc)
depth_add_test(checkpoint_test core/checkpoint_test.cc)
depth_add_test(geometry_test core/geometry_test.cc)
depth_add_test(metric_scale_test core/metric_scale_test.cc)
depth_add_test(motion_alignment_test core/motion_alignment_test.cc)
depth_add_test(losses_test core/losses_test.cc)
depth_add_test(metrics_test core/metrics_test.cc)
depth_add_test(threads_test core/threads_test.cc)
depth_add_test(kitti_raw_test data/kitti_raw_test.cc)
depth_add_test(depth_fill_test data/depth_fill_test.cc)
depth_add_test(tensors_test data/tensors_test.cc)
depth_add_test(synthetic_test data/synthetic_test.cc)
depth_add_test(sampler_test data/sampler_test.cc)
depth_add_test(lens_camera_test data/lens_camera_test.cc)
# Scoring a drive as another camera filmed it, through the model's own camera (the shipped supervised model).
depth_add_test(camera_view_test eval/camera_view_test.cc)
target_compile_definitions(camera_view_test PRIVATE DEPTH_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
depth_add_test(trainer_test train/trainer_test.cc)
depth_add_test(state_contraction_test train/state_contraction_test.cc)
target_compile_definitions(trainer_test PRIVATE DEPTH_EVAL_BINARY="$<TARGET_FILE:depth_eval>")
add_dependencies(trainer_test depth_eval)
depth_add_test(distributed_test train/distributed_test.cc)
target_compile_definitions(distributed_test PRIVATE DEPTH_TRAINER_BINARY="$<TARGET_FILE:depth_trainer>")
add_dependencies(distributed_test depth_trainer)
depth_add_test(session_test serving/session_test.cc)
target_link_libraries(session_test PRIVATE depth::serving)
depth_add_test(session_store_test serving/session_store_test.cc)
target_link_libraries(session_store_test PRIVATE depth::serving)
depth_add_test(session_stream_test serving/session_stream_test.cc)
target_link_libraries(session_stream_test PRIVATE depth::serving)
depth_add_test(serving_core_test serving/serving_core_test.cc)
target_link_libraries(serving_core_test PRIVATE depth::serving)
depth_add_test(adaptation_test serving/adaptation_test.cc)
target_link_libraries(adaptation_test PRIVATE depth::serving)
depth_add_test(batcher_test serving/batcher_test.cc)
target_link_libraries(batcher_test PRIVATE depth::serving)
depth_add_test(serving_metrics_test serving/metrics_test.cc)
target_link_libraries(serving_metrics_test PRIVATE depth::serving)
# The gRPC server in process, one binary per subject.
foreach(subject IN ITEMS sessions inputs scale security operations)
  depth_add_test(server_${subject}_test server/server_${subject}_test.cc)
  target_link_libraries(server_${subject}_test PRIVATE depth::server depth::client)
  target_compile_definitions(server_${subject}_test PRIVATE DEPTH_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
endforeach()
depth_add_test(reliability_test server/reliability_test.cc)
target_link_libraries(reliability_test PRIVATE depth::server depth::client)
depth_add_test(canonical_camera_test server/canonical_camera_test.cc)
target_link_libraries(canonical_camera_test PRIVATE depth::server)
depth_add_test(client_test client/client_test.cc)
target_link_libraries(client_test PRIVATE depth::server depth::client)
target_compile_definitions(client_test PRIVATE DEPTH_CLIENT_BINARY="$<TARGET_FILE:depth_client>"
                                               DEPTH_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
add_dependencies(client_test depth_client)
add_test(NAME python_client_test COMMAND "${CMAKE_CURRENT_SOURCE_DIR}/client/python_client_test.sh"
         "${CMAKE_BINARY_DIR}" "${PROJECT_SOURCE_DIR}" "${PROJECT_SOURCE_DIR}/../shared/data")
set_tests_properties(python_client_test PROPERTIES TIMEOUT 300 SKIP_RETURN_CODE 77)


# make demo with the shipped models (deploy/models): server, the demo clip and a synthetic drive.
add_test(NAME demo_test COMMAND "${CMAKE_CURRENT_SOURCE_DIR}/demo_test.sh" "${CMAKE_BINARY_DIR}" "${PROJECT_SOURCE_DIR}")
set_tests_properties(demo_test PROPERTIES TIMEOUT 300)

# Two replicas behind nginx sharing a real redis-server: SIGTERM and SIGKILL mid-stream (deploy/proxy).
# Exits 77 (skipped) without redis-server or nginx.
add_test(NAME failover_test COMMAND bash "${CMAKE_CURRENT_SOURCE_DIR}/deploy/failover_test.sh" "${CMAKE_BINARY_DIR}")
set_tests_properties(failover_test PROPERTIES TIMEOUT 300 SKIP_RETURN_CODE 77)

# Faults, scripted (scripts/faults.py, `make faults`): client SIGKILL and resume, server SIGTERM drain
# and restart, server SIGKILL under depth_client, bad checkpoints offered for hot reload; real
# servers on loopback, every answer compared with an uninterrupted session.
add_test(NAME faults_script COMMAND /usr/bin/python3 "${PROJECT_SOURCE_DIR}/scripts/faults.py"
         --build "${CMAKE_BINARY_DIR}" --out "${CMAKE_BINARY_DIR}/faults")
set_tests_properties(faults_script PROPERTIES TIMEOUT 600 SKIP_RETURN_CODE 77
                     ENVIRONMENT "PYTHONPATH=${CMAKE_BINARY_DIR}/python")

add_test(NAME k8s_manifest_check COMMAND /usr/bin/python3 "${PROJECT_SOURCE_DIR}/scripts/check_k8s.py"
         "${PROJECT_SOURCE_DIR}/deploy/k8s")
# Every C++ file is formatted with .clang-format (scripts/format.sh formats them all).
add_test(NAME format_check COMMAND bash "${PROJECT_SOURCE_DIR}/scripts/format.sh" --check)
# The server's OpenMP wait policy from its config, and the environment's winning over it.
add_test(NAME wait_policy_test COMMAND bash "${CMAKE_CURRENT_SOURCE_DIR}/server/wait_policy_test.sh" "${CMAKE_BINARY_DIR}"
         "${PROJECT_SOURCE_DIR}")
set_tests_properties(wait_policy_test PROPERTIES TIMEOUT 300)
# The README's commands run as written (the demo, a server, the CLI, the C++ and Python examples);
# no history (work sessions, issue numbers, dates) in the repository's code and docs.
add_test(NAME readme_test COMMAND bash "${CMAKE_CURRENT_SOURCE_DIR}/docs/readme_test.sh" "${CMAKE_BINARY_DIR}"
         "${PROJECT_SOURCE_DIR}")
set_tests_properties(readme_test PROPERTIES TIMEOUT 900)
# depth_server links neither the trainer nor Gloo (link line and symbols).
add_test(NAME server_link_check COMMAND bash "${CMAKE_CURRENT_SOURCE_DIR}/server/link_check.sh" "${CMAKE_BINARY_DIR}")
# clang's thread-safety analysis of the serving and server sources, in the regular build's flags.
add_test(NAME thread_safety_check COMMAND /usr/bin/python3 "${CMAKE_CURRENT_SOURCE_DIR}/thread_safety_check.py"
         "${CMAKE_BINARY_DIR}" "${PROJECT_SOURCE_DIR}")
add_test(NAME history_check COMMAND bash "${CMAKE_CURRENT_SOURCE_DIR}/docs/history_check.sh" "${PROJECT_SOURCE_DIR}")

# Answers independent of thread count and batch company over 300 frames.
depth_add_test(reproducibility_test serving/reproducibility_test.cc)
target_link_libraries(reproducibility_test PRIVATE depth::serving)
target_compile_definitions(reproducibility_test PRIVATE DEPTH_SOURCE_DIR="${PROJECT_SOURCE_DIR}")

# The bf16 fast path against fp32 with the shipped model (skipped on CPUs without AVX512-BF16).
depth_add_test(precision_test serving/precision_test.cc)
target_link_libraries(precision_test PRIVATE depth::serving)
target_compile_definitions(precision_test PRIVATE DEPTH_SOURCE_DIR="${PROJECT_SOURCE_DIR}")

# ThreadSanitizer builds: the checks that tests/sanitizer/tsan_absl_sync.cc makes abseil's locks
# visible and that tests/sanitizer/tsan.supp silences gRPC's hand-offs, neither hiding real races
# (scripts/sanitize.sh thread runs them first).
if(DEPTH_SANITIZE STREQUAL "thread")
  add_executable(tsan_absl_sync_check sanitizer/tsan_absl_sync_check.cc sanitizer/tsan_absl_sync.cc)
  target_link_libraries(tsan_absl_sync_check PRIVATE absl::synchronization depth::options)
  add_executable(tsan_grpc_check sanitizer/tsan_grpc_check.cc sanitizer/tsan_absl_sync.cc)
  target_link_libraries(tsan_grpc_check PRIVATE gRPC::grpc++ absl::synchronization depth::options)
endif()

# Sanitizers in `make check` (docs/RELIABILITY.md has what runs where, and the times):
#  - asan_suite: every C++ test but those whose work is LibTorch's (trainer_test, distributed_test,
#    reproducibility_test, precision_test) under AddressSanitizer + UBSan, clang-14, in <build>/asan
#    (a second build of core/, server/ and client/, and the fuzz targets);
#  - fuzz_smoke: the five libFuzzer targets (wire decoding, model files, session snapshots), 10 s each
#    from the seed corpora, in the same folder (built by asan_suite);
#  - tsan_serving: the core/serving tests (sessions, streams, store, batcher) and the concurrency
#    cases of the server and client tests (SANITIZE_QUICK: streams, resume, drain, reload, eviction;
#    `make sanitize` runs them whole) under ThreadSanitizer in <build>/tsan, whose build also runs clang's thread-safety analysis (-Werror=thread-safety) over
#    core/serving and server/.
# Any report fails the test.
add_test(NAME asan_suite COMMAND env "SANITIZE_BUILD=${CMAKE_BINARY_DIR}/asan"
         bash "${PROJECT_SOURCE_DIR}/scripts/sanitize.sh" address)
add_test(NAME fuzz_smoke COMMAND env "FUZZ_BUILD=${CMAKE_BINARY_DIR}/asan" FUZZ_SECONDS=10
         bash "${PROJECT_SOURCE_DIR}/scripts/fuzz.sh")
set_tests_properties(fuzz_smoke PROPERTIES DEPENDS asan_suite)
add_test(NAME tsan_serving COMMAND env "SANITIZE_BUILD=${CMAKE_BINARY_DIR}/tsan" SANITIZE_QUICK=1
         bash "${PROJECT_SOURCE_DIR}/scripts/sanitize.sh" thread)
set_tests_properties(asan_suite fuzz_smoke tsan_serving PROPERTIES TIMEOUT 1800)

# Labels: `make test` runs `unit` and `integration`; `make check` runs `make test`, then `slow` and
# `sanitizer` (.ci/run: `make test check`).
#  - unit: one component in process, no network, no shipped model;
#  - integration: servers on loopback, real clients, scripts, the shipped models;
#  - slow: the long reproducibility run and data-parallel training;
#  - sanitizer: the clang builds and runs above (their own build folders).
set(depth_slow_tests reproducibility_test distributed_test)
set(depth_sanitizer_tests asan_suite fuzz_smoke tsan_serving)
set(depth_integration_tests
    server_sessions_test server_inputs_test server_scale_test server_security_test
    server_operations_test reliability_test canonical_camera_test client_test python_client_test
    demo_test readme_test failover_test faults_script trainer_test precision_test wait_policy_test
    thread_safety_check)
# Tests that start servers on loopback (or the demo, on a fixed port) run one at a time; their
# timeouts and latency bounds assume the other core is free of another server.
set(depth_network_tests
    server_sessions_test server_inputs_test server_scale_test server_security_test
    server_operations_test reliability_test canonical_camera_test client_test python_client_test
    demo_test readme_test failover_test faults_script wait_policy_test)
get_property(depth_all_tests DIRECTORY PROPERTY TESTS)
foreach(t IN LISTS depth_all_tests)
  # OpenMP threads that wait sleep instead of spinning: with another test's work on the same
  # cores, a spinning LibTorch thread holds a core its partner needs (docs/RELIABILITY.md).
  set_property(TEST ${t} APPEND PROPERTY ENVIRONMENT "OMP_WAIT_POLICY=PASSIVE")
  if(t IN_LIST depth_sanitizer_tests)
    set(label sanitizer)
  elseif(t IN_LIST depth_slow_tests)
    set(label slow)
  elseif(t IN_LIST depth_integration_tests)
    set(label integration)
  else()
    set(label unit)
  endif()
  set_tests_properties(${t} PROPERTIES LABELS ${label})
  # `make check` runs two lanes (ctest -j 2): the sanitizer builds (each keeps both cores busy)
  # one after another, beside the rest; the sanitizer lane starts first (COST), being the longer.
  if(t MATCHES "^(asan_suite|tsan_serving)$")
    set_tests_properties(${t} PROPERTIES RESOURCE_LOCK sanitizer_lane COST 1000)
  elseif(t IN_LIST depth_network_tests)
    set_tests_properties(${t} PROPERTIES RESOURCE_LOCK network)
  endif()
endforeach()
