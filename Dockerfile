# roadcalib-server and the roadcalib CLI in one image.
#
#   docker build -t roadcalib:0.1.0 .
#   docker run -d --name roadcalib -p 127.0.0.1:50051:50051 -v roadcalib-registry:/var/lib/roadcalib \
#     roadcalib:0.1.0
#   docker stop -t 30 roadcalib    # SIGTERM: the server drains for ROADCALIB_DRAIN_SECONDS (20 s);
#                                  # docker's default of 10 s would cut the drain short
#
# Stage 1 builds on Debian 12 with the -dev packages of scripts/bootstrap.sh (the one package list
# of the project); stage 2 runs on debian:12-slim with only the runtime shared libraries.

FROM debian:12 AS build
ARG DEBIAN_FRONTEND=noninteractive
WORKDIR /src
# Only bootstrap.sh first, so that the package layer is cached until the package list changes.
COPY scripts/bootstrap.sh scripts/bootstrap.sh
RUN scripts/bootstrap.sh && rm -rf /var/lib/apt/lists/*
COPY . .
RUN cmake -S . -B build -DCMAKE_BUILD_TYPE=Release \
 && cmake --build build -j2 --target roadcalib-server roadcalib \
 && strip build/bin/roadcalib-server build/bin/roadcalib

FROM debian:12-slim
ARG DEBIAN_FRONTEND=noninteractive
LABEL org.opencontainers.image.title="roadcalib" \
      org.opencontainers.image.description="Calibration of roadside sensors and pixel -> WGS84 location, as a gRPC service" \
      org.opencontainers.image.version="0.1.0"

# The Debian packages of the shared libraries the two binaries link directly (readelf -d NEEDED,
# then dpkg -S of each; tests/deploy/check_manifests.sh checks this list against the build tree):
#   libabsl_*.so.20220623 -> libabsl20220623       libGeographicLib.so.23 -> libgeographiclib23
#   libgrpc++{,_reflection}.so.1.51 -> libgrpc++1.51   libgpr.so.29 -> libgrpc29
#   libopencv_{core,imgproc,imgcodecs,calib3d}.so.406 -> libopencv-*406
#   libpcl_{common,io}.so.1.13 -> libpcl-{common,io}1.13   libprotobuf.so.32 -> libprotobuf32
#   libcrypto.so.3 -> libssl3   libyaml-cpp.so.0.7 -> libyaml-cpp0.7   libstdc++.so.6 -> libstdc++6
# (libc6 and libgcc-s1 are in the base image). apt pulls their own dependencies (VTK, through
# libpcl-io1.13, is the big one). Versions are not pinned: a Debian 12 point release keeps the
# sonames, and pinning would break the build at the next security update.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
      libabsl20220623 \
      libgeographiclib23 \
      libgrpc++1.51 \
      libgrpc29 \
      libopencv-calib3d406 \
      libopencv-core406 \
      libopencv-imgcodecs406 \
      libopencv-imgproc406 \
      libpcl-common1.13 \
      libpcl-io1.13 \
      libprotobuf32 \
      libssl3 \
      libstdc++6 \
      libyaml-cpp0.7 \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 roadcalib \
 && useradd --system --uid 10001 --gid 10001 --no-create-home --home-dir /var/lib/roadcalib \
      --shell /usr/sbin/nologin roadcalib \
 && install -d -o 10001 -g 10001 -m 0750 /var/lib/roadcalib

COPY --from=build /src/build/bin/roadcalib-server /src/build/bin/roadcalib /usr/local/bin/
# Fail the build, not the first start, when a runtime library is missing.
RUN ! ldd /usr/local/bin/roadcalib-server /usr/local/bin/roadcalib | grep "not found"

ENV ROADCALIB_LISTEN=0.0.0.0:50051 \
    ROADCALIB_REGISTRY=/var/lib/roadcalib
# The registry (the only state) lives on a volume; a new named volume takes the directory's
# owner (10001) from the image.
VOLUME /var/lib/roadcalib
USER 10001:10001
WORKDIR /var/lib/roadcalib
EXPOSE 50051
# grpc.health.v1 through the CLI: exit 0 only when SERVING (during a drain the listener is closed,
# so the check fails).
# It assumes the default port: change it too when ROADCALIB_LISTEN names another one. --timeout_s
# keeps the check's own deadline (30 s by default) inside docker's --timeout. With TLS, set
# ROADCALIB_TLS_CA_FILE in the container to the CA of the server's certificate (whose SANs must
# hold 127.0.0.1): the check then speaks TLS; the server's own ROADCALIB_TLS_* files are not used.
# With mTLS (--tls_client_ca_file) set ROADCALIB_TLS_CLIENT_CERT_FILE / _KEY_FILE too.
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
  CMD ["roadcalib", "health", "--server", "127.0.0.1:50051", "--timeout_s", "3"]
# The server is PID 1: it handles SIGTERM/SIGINT itself (drain, then exit).
STOPSIGNAL SIGTERM
ENTRYPOINT ["roadcalib-server"]
