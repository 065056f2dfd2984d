# recurrent depth: depth_server and depth_client in a slim Debian 12 runtime image.
#  - build: Debian's -dev packages (scripts/install-deps.sh), the server and client built from source.
#  - runtime: the runtime libraries only, the binaries, the shipped models and a default config;
#    non-root user, gRPC on 50051, Prometheus metrics on 9090, health checked with depth_client.
# Built here with podman (deploy/build_image.sh: no Docker engine on this machine); `docker build .`
# builds the same file unchanged.
FROM debian:bookworm AS build
COPY scripts/install-deps.sh /src/scripts/install-deps.sh
RUN bash /src/scripts/install-deps.sh && rm -rf /var/lib/apt/lists/*
COPY . /src
RUN cmake -S /src -B /build -DCMAKE_BUILD_TYPE=Release -DDEPTH_BUILD_TESTS=OFF \
 && cmake --build /build -j "$(nproc)" --target depth_server depth_client \
 && strip /build/server/depth_server /build/client/depth_client

FROM debian:bookworm AS runtime
# What the two binaries link (readelf -d): LibTorch with OpenMP OpenBLAS (without it Debian's
# LibTorch falls back to the reference BLAS), oneDNN (the int8 convolutions; LibTorch's own),
# tcmalloc, gRPC, protobuf, five OpenCV modules, abseil, prometheus-cpp, hiredis, libcrypto.
RUN apt-get update -q \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
      libtorch1.13 libdnnl2 libopenblas0-openmp libtcmalloc-minimal4 libgrpc++1.51 libprotobuf32 \
      libopencv-core406 libopencv-imgproc406 libopencv-imgcodecs406 libopencv-videoio406 libopencv-calib3d406 \
      libabsl20220623 libprometheus-cpp-core1.0 libhiredis0.14 libssl3 \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/archives/*.deb \
 && useradd --system --uid 10001 --create-home --home-dir /var/lib/depth depth
COPY --from=build /build/server/depth_server /build/client/depth_client /usr/local/bin/
COPY deploy/models/ /opt/depth/models/
COPY deploy/container/server.textproto /etc/depth/server.textproto
USER depth
WORKDIR /var/lib/depth
EXPOSE 50051 9090
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
  CMD ["depth_client", "health", "--server=127.0.0.1:50051"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["depth_server"]
CMD ["--config=/etc/depth/server.textproto"]
