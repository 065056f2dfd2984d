#!/usr/bin/env bash
# Installs the Debian 12 packages the project builds and tests with (--image: and the container
# tools). Idempotent: installs only what is missing, so a second run costs a few dpkg queries.
set -euo pipefail

PACKAGES=(
  build-essential cmake ccache pkg-config git
  # LibTorch, with OpenBLAS built for OpenMP: without it Debian's LibTorch falls back to the
  # reference BLAS and small convolutions become many times slower.
  libtorch-dev libopenblas0-openmp
  # oneDNN's headers (the library is the one LibTorch runs on): int8 convolutions on VNNI.
  libdnnl-dev
  # tcmalloc: glibc malloc makes LibTorch erratic and several times slower on this machine.
  libtcmalloc-minimal4
  # RPC and serialisation.
  libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler
  # Image and video I/O.
  libopencv-core-dev libopencv-imgproc-dev libopencv-imgcodecs-dev libopencv-videoio-dev libopencv-calib3d-dev
  libabsl-dev libgtest-dev libgmock-dev
  # clang-format; the clang builds of scripts/sanitize.sh and scripts/fuzz.sh (tests: asan_suite,
  # fuzz_smoke, tsan_serving; thread-safety analysis, sanitizer and libFuzzer runtimes), which use
  # Ninja to build many test targets at once.
  clang-14 clang-format-14 libclang-rt-14-dev ninja-build
  # Serving metrics (prometheus-cpp core: counters, histograms, the text format).
  prometheus-cpp-dev
  # Test-time certificates for the TLS tests; libcrypto signs session snapshots (HMAC-SHA256).
  openssl libssl-dev
  # JPEG frames decoded by libjpeg-turbo directly (core/serving/frame_codec.cc).
  libjpeg-dev
  # The Python example client and its test.
  python3-grpcio python3-protobuf python3-opencv
  # Data-parallel training: the Gloo headers LibTorch's c10d process group includes.
  libgloo-dev
  # Sessions shared by replicas: the Redis session store (hiredis), and the real Redis and nginx
  # (gRPC proxy, session affinity) that the two-replica failover test runs.
  libhiredis-dev redis-server nginx-light
  # The Kubernetes manifests' check (tests: k8s_manifest_check).
  python3-yaml yamllint
)

# --image: also what `make image` / `make smoke` need (podman and its helpers; not `make test`).
if [ "${1:-}" = "--image" ]; then
  PACKAGES+=(podman buildah runc debootstrap)
fi

missing=()
for p in "${PACKAGES[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done

if [ ${#missing[@]} -eq 0 ]; then
  echo "install-deps: all ${#PACKAGES[@]} packages present"
  exit 0
fi

echo "install-deps: installing ${#missing[@]} missing packages: ${missing[*]}"
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -q
$SUDO apt-get install -y -q --no-install-recommends "${missing[@]}"
