# The README's commands. `make test` on a fresh Debian 12 machine installs what is missing,
# configures, builds and runs the whole suite.
BUILD_DIR ?= build
BUILD_TYPE ?= Release
JOBS ?= $(shell nproc)

.PHONY: all deps configure build test check demo fuzz sanitize soak faults image smoke clean

all: build

deps:
	bash scripts/install-deps.sh

$(BUILD_DIR)/CMakeCache.txt:
	cmake -S . -B $(BUILD_DIR) -DCMAKE_BUILD_TYPE=$(BUILD_TYPE)

configure: $(BUILD_DIR)/CMakeCache.txt

build: deps configure
	cmake --build $(BUILD_DIR) -j $(JOBS)

# The unit and integration tests (ctest labels; tests/CMakeLists.txt says which is which).
test: build
	cd $(BUILD_DIR) && ctest --output-on-failure -j 2 -L '^(unit|integration)$$'

# Every test: `make test`, then the slow ones (reproducibility over 300 frames, data-parallel
# training) and the sanitizer builds (ASan + UBSan suite, fuzzing smoke, TSan serving) in two lanes.
# CI runs `make test check` (.ci/run): the README's test command, then the rest.
check: test
	cd $(BUILD_DIR) && ctest --output-on-failure -j 2 -L '^(slow|sanitizer)$$'

# Starts the server with the shipped models, streams a clip (VIDEO=path or KITTI=drive to choose),
# writes out/demo and stops the server.
demo: build
	VIDEO="$(VIDEO)" KITTI="$(KITTI)" bash scripts/demo.sh

# libFuzzer targets over the wire decoding, model files and session snapshots (clang, ASan + UBSan),
# FUZZ_SECONDS per target (default 60); `make check` runs all five for 10 s each (ctest fuzz_smoke,
# in the folder of ctest asan_suite).
fuzz: deps
	FUZZ_SECONDS="$(FUZZ_SECONDS)" bash scripts/fuzz.sh

# Our code's tests under AddressSanitizer + UBSan (build-asan/) and ThreadSanitizer (build-tsan/),
# clang-14 (scripts/sanitize.sh). `make check` runs both: the ASan part whole (ctest asan_suite) and
# the TSan part with the server and client tests' concurrency cases only (ctest tsan_serving,
# SANITIZE_QUICK); docs/RELIABILITY.md says what runs where and how long.
sanitize: deps
	bash scripts/sanitize.sh address
	bash scripts/sanitize.sh thread

# Faults, scripted (scripts/faults.py): client and server killed mid-stream, drain and restart,
# bad checkpoints for hot reload; summary in out/faults. `make test` runs it too (ctest faults_script).
faults: build
	PYTHONPATH=$(BUILD_DIR)/python /usr/bin/python3 scripts/faults.py --build $(BUILD_DIR)

# Load and soak (scripts/soak.py): 64 streams x 300 frames beside never-reading, idle and
# decompression-bomb clients; RSS and tcmalloc's heap over time, and a summary, in out/soak. Not part of `make test`.
soak: build
	PYTHONPATH=$(BUILD_DIR)/python /usr/bin/python3 scripts/soak.py --build $(BUILD_DIR)

# The container image (podman; see docs/DEPLOYMENT.md) and its end-to-end check; not part of
# `make test` (the image builds from source, which takes long).
image:
	bash scripts/install-deps.sh --image
	bash deploy/build_image.sh

smoke: build
	bash scripts/install-deps.sh --image
	bash deploy/smoke_test.sh

clean:
	rm -rf $(BUILD_DIR)
