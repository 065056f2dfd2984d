#!/usr/bin/env bash
# Builds the container image from the repository's Dockerfile with podman (no Docker engine or
# registry here). When debian:bookworm is not in local storage, makes it first from Debian's archive
# (debootstrap --variant=minbase bookworm + podman import).
# Usage: deploy/build_image.sh [TAG]   (default recurrent-depth:latest; IMAGE_BUILD_ARGS adds podman flags)
set -euo pipefail
cd "$(dirname "$0")/.."
tag=${1:-recurrent-depth:latest}
for tool in podman; do command -v "$tool" > /dev/null || { echo "build_image: $tool is not installed (apt-get install podman buildah runc debootstrap)" >&2; exit 1; }; done
start=$(date +%s)
if ! podman image exists docker.io/library/debian:bookworm && ! podman image exists debian:bookworm; then
  command -v debootstrap > /dev/null || { echo "build_image: debootstrap is not installed" >&2; exit 1; }
  rootfs=$(mktemp -d /tmp/bookworm-rootfs.XXXXXX)
  # Only the directory mktemp made above (never whatever a caller's environment names).
  trap 'case "$rootfs" in /tmp/bookworm-rootfs.??????) rm -rf -- "$rootfs" ;; esac' EXIT
  echo "build_image: making debian:bookworm with debootstrap (minbase) in $rootfs"
  debootstrap --variant=minbase bookworm "$rootfs" http://deb.debian.org/debian > /tmp/build_image_debootstrap.log
  cat > "$rootfs/etc/apt/sources.list" << 'SOURCES'
deb http://deb.debian.org/debian bookworm main
deb http://deb.debian.org/debian bookworm-updates main
deb http://deb.debian.org/debian-security bookworm-security main
SOURCES
  rm -rf "$rootfs/var/cache/apt/archives/"*.deb "$rootfs/var/lib/apt/lists/"*
  tar -C "$rootfs" -c . | podman import - docker.io/library/debian:bookworm
  echo "build_image: base image made in $(($(date +%s) - start)) s"
fi
# chroot isolation and the docker format (OCI drops HEALTHCHECK), host network for apt.
podman build --isolation=chroot --format docker --network=host ${IMAGE_BUILD_ARGS:-} -t "$tag" .
size=$(podman image inspect --format '{{.Size}}' "$tag")
echo "build_image: $tag built in $(($(date +%s) - start)) s; size $((size / 1000000)) MB"
