# syntax=docker/dockerfile:1
#
# evadrive-server container image. Build from the repository root (the context is the repo):
#
#   docker build -f deploy/Dockerfile -t evadrive-server:0.1.0 .                  # CPU (default target)
#   docker build -f deploy/Dockerfile --target gpu -t evadrive-server:0.1.0-gpu .  # GPU nodes (Vulkan)
#   docker build -f deploy/Dockerfile --target model --build-arg MODEL_DIR=models/paper \
#       -t evadrive-model-paper:0.1.0 .                                           # a model as an image
#
# Or package a server binary built outside (no Rust toolchain in the build; same runtime stage):
#
#   cargo build --release -p evadrive-server && mkdir -p dist && cp target/release/evadrive-server dist/
#   docker build -f deploy/Dockerfile --target prebuilt --build-context dist=dist -t evadrive-server:0.1.0 .
#
# The binary must be built for the image's Debian release (glibc) or older: bookworm here.
# Stages: chef (toolchain + cargo-chef) -> planner (recipe.json) -> builder (cached dependency
# layer, then the server) ; runtime-base (debian:bookworm-slim, non-root, no server yet) ;
# runtime = runtime-base + the builder's binary ; prebuilt = runtime-base + the `dist` context's
# binary ; gpu (runtime + Vulkan loader) ; model. See deploy/README.md. tests/deploy/
# test_container.py builds the prebuilt target with podman and runs it.

ARG RUST_VERSION=1.95
ARG DEBIAN_RELEASE=bookworm

# ---------------------------------------------------------------- build: toolchain + cargo-chef
FROM rust:${RUST_VERSION}-slim-${DEBIAN_RELEASE} AS chef
ARG CARGO_CHEF_VERSION=0.1.77
RUN cargo install cargo-chef --locked --version "${CARGO_CHEF_VERSION}"
WORKDIR /src

# ---------------------------------------------------------------- build: dependency recipe
FROM chef AS planner
COPY . .
RUN cargo chef prepare --recipe-path recipe.json

# ---------------------------------------------------------------- build: dependencies, then the server
FROM chef AS builder
# Cargo features of evadrive-server (e.g. "wgpu" once that backend lands), same for cook and build.
ARG EVADRIVE_FEATURES=""
COPY --from=planner /src/recipe.json recipe.json
# This layer only changes when Cargo.toml/Cargo.lock change: dependencies stay cached.
RUN cargo chef cook --release --locked -p evadrive-server \
        ${EVADRIVE_FEATURES:+--features "${EVADRIVE_FEATURES}"} --recipe-path recipe.json
COPY . .
# proto/build.rs (crate evadrive-proto) compiles the .proto files with protox (no protoc);
# models/demo is embedded with include_bytes!.
RUN cargo build --release --locked -p evadrive-server \
        ${EVADRIVE_FEATURES:+--features "${EVADRIVE_FEATURES}"} \
    && install -m 0755 target/release/evadrive-server /usr/local/bin/evadrive-server

# ---------------------------------------------------------------- runtime, without the server
FROM debian:${DEBIAN_RELEASE}-slim AS runtime-base
LABEL org.opencontainers.image.title="evadrive-server" \
      org.opencontainers.image.description="EvaDrive planning head over gRPC (native + KServe v2)" \
      org.opencontainers.image.licenses="Apache-2.0"
RUN groupadd --system --gid 10001 evadrive \
    && useradd --system --uid 10001 --gid evadrive --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin evadrive \
    && mkdir -p /models
# Configuration is by environment (every flag has an EVADRIVE_* variable; see deploy/README.md).
# EVADRIVE_MODEL is unset: the model embedded in the binary is served. Mount another model folder
# (manifest.json, actor.safetensors, critic.safetensors) under /models, read-only, and set
# EVADRIVE_MODEL=/models/<name>. /models is a mount point, not a VOLUME: an anonymous volume
# would hold nothing.
ENV EVADRIVE_ADDR=0.0.0.0:50051 \
    EVADRIVE_METRICS_ADDR=0.0.0.0:9090 \
    EVADRIVE_BACKEND=cpu \
    EVADRIVE_LOG_JSON=true
EXPOSE 50051 9090
USER 10001:10001
# `evadrive-server probe` asks /readyz on the metrics port, which reports the same state as
# grpc.health.v1 for service "": SERVING only after the model loaded and a warm-up batch ran,
# NOT_SERVING while draining. The server probes itself, so the image carries no second binary
# (no grpc_health_probe to build from Go and patch), and the probe works whatever TLS or token
# the gRPC port has. Kubernetes uses its own gRPC probes instead (deploy/k8s).
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["/usr/local/bin/evadrive-server", "probe"]
# SIGTERM drains: health goes NOT_SERVING, admitted requests finish, exit 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/evadrive-server"]

# ---------------------------------------------------------------- runtime (CPU)
FROM runtime-base AS runtime
COPY --from=builder --chmod=0755 /usr/local/bin/evadrive-server /usr/local/bin/evadrive-server

# ---------------------------------------------------------------- runtime from a prebuilt binary
# `--build-context dist=<folder holding evadrive-server>` replaces this empty stage.
FROM scratch AS dist
FROM runtime-base AS prebuilt
COPY --from=dist --chmod=0755 evadrive-server /usr/local/bin/evadrive-server

# ---------------------------------------------------------------- runtime (GPU nodes, Vulkan)
# Only the Vulkan loader lives in the image. The NVIDIA driver, its Vulkan ICD
# (/etc/vulkan/icd.d/nvidia_icd.json) and libGLX_nvidia come from the host through the NVIDIA
# container toolkit, which mounts them when the "graphics" capability is asked for:
#   docker run --gpus all -e NVIDIA_DRIVER_CAPABILITIES=compute,graphics,utility ...
FROM runtime AS gpu
# The user is a plain uid (10001:10001, made in the runtime stage) so that Kubernetes
# runAsNonRoot can check it.
USER 0:0
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libvulkan1 \
    && rm -rf /var/lib/apt/lists/*
# (DL3008, unpinned apt version: the debian:bookworm-slim tag pins the release; exact package
# versions disappear from the archive with each security update, which would break rebuilds.)
ENV NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,graphics,utility \
    EVADRIVE_BACKEND=auto
USER 10001:10001

# ---------------------------------------------------------------- a model folder as an image
# For models too large for a ConfigMap: an initContainer copies /model into an emptyDir
# (deploy/k8s/overlays/model-image). Never the default target (it is not the last stage).
FROM busybox:1.37 AS model
ARG MODEL_DIR=models/paper
COPY ${MODEL_DIR} /model
RUN chmod -R a+rX /model
USER 10001:10001

# The default target is the CPU runtime.
FROM runtime
