# Images of the driving evolution service. Build from the repository root:
#
#   docker build -f deploy/Dockerfile --target coordinator -t driving-coordinator .
#   docker build -f deploy/Dockerfile --target worker      -t driving-worker .
#
# With a registry the defaults pull the public rust and debian images. Without one (this
# project's machines), make local base images first and name them:
#
#   bash deploy/make-base-image.sh
#   docker build -f deploy/Dockerfile --target worker \
#     --build-arg BUILDER_IMAGE=driving-builder:bookworm \
#     --build-arg RUNTIME_IMAGE=driving-base:bookworm -t driving-worker .
#
# The builder stage compiles everything once; the two runtime stages copy only the binaries
# onto a minimal Debian (glibc and libgcc_s are all they link), run as uid 10001, and carry a
# health check. deploy/Dockerfile.dockerignore keeps target dirs and .git out of the context.
ARG BUILDER_IMAGE=rust:1.95-slim-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM ${BUILDER_IMAGE} AS build
WORKDIR /src
# Only the workspace's manifests and crates (not deploy/ or docs), so that editing those does
# not invalidate the compile step's cache.
COPY Cargo.toml Cargo.lock ./
COPY support support
COPY proto proto
COPY sim sim
COPY model model
COPY coordinator coordinator
COPY worker worker
COPY tests tests
# The local builder image sets CARGO_NET_OFFLINE=true and carries the crates; the public rust
# image downloads them. Cargo.lock pins both to the same versions.
RUN cargo build --release --locked -p coordinator -p worker -p model \
 && mkdir -p /out \
 && cp target/release/coordinator target/release/worker target/release/pipeline \
       target/release/model /out/ \
 && (strip /out/* 2>/dev/null || true)

FROM ${RUNTIME_IMAGE} AS runtime-base
# A fixed non-root user; /data is the run directory (bundle, checkpoints, history), created
# here so that a fresh named volume mounted there belongs to that user.
RUN (getent group app >/dev/null || groupadd --gid 10001 app) \
 && (getent passwd app >/dev/null || useradd --uid 10001 --gid 10001 --home-dir /home/app --create-home --shell /usr/sbin/nologin app) \
 && mkdir -p /data && chown 10001:10001 /data
WORKDIR /home/app
ENV RUST_LOG=info

# The coordinator: CMA-ES and the gRPC service (50051) with Prometheus metrics (9100).
FROM runtime-base AS coordinator
COPY --from=build /out/coordinator /usr/local/bin/coordinator
USER 10001:10001
EXPOSE 50051 9100
# The Status RPC on the gRPC port (COORDINATOR_TOKEN comes from the container's environment).
# Kubernetes probes the standard grpc.health.v1 service directly (deploy/k8s).
HEALTHCHECK --interval=10s --timeout=5s --start-period=10s --retries=3 \
  CMD ["coordinator", "status", "--connect", "http://127.0.0.1:50051"]
ENTRYPOINT ["coordinator"]
CMD ["serve", "--help"]

# Workers: the driving worker, the one-process pipeline, the model tool (init-bundle, inspect)
# and `coordinator` for its built-in objective workers and the health probe.
FROM runtime-base AS worker
COPY --from=build /out/worker /out/pipeline /out/model /out/coordinator /usr/local/bin/
USER 10001:10001
ENV COORDINATOR_URL=http://coordinator:50051
# Healthy while the worker's coordinator answers (a worker without one has nothing to do).
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
  CMD ["sh", "-c", "exec coordinator status --connect \"$COORDINATOR_URL\" >/dev/null"]
ENTRYPOINT ["worker"]
CMD ["run", "--help"]
