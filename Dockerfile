# Build image for the project on Debian 12 (the same packages scripts/install-deps.sh installs on
# a developer machine). It builds the libraries, tools, server and clients; it has no serving stage
# (runtime image, health check, non-root user) yet: that is the open container/deployment issue.
FROM debian:bookworm AS build
COPY scripts/install-deps.sh /src/scripts/install-deps.sh
RUN bash /src/scripts/install-deps.sh && rm -rf /var/lib/apt/lists/*
COPY . /src
RUN cmake -S /src -B /build -DCMAKE_BUILD_TYPE=Release -DDEPTH_BUILD_TESTS=OFF \
 && cmake --build /build -j "$(nproc)"
