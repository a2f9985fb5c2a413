# syntax=docker/dockerfile:1
# Multi-stage build: compile in the official Rust image, run as a non-root user in a slim
# image. Nothing is fetched at run time (protobuf is compiled by protox at build time; any
# model weights are embedded in the binary by the pipeline).
FROM rust:1.95-bookworm AS builder
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
# The code-generation target (x86-64-v3) lives in .cargo/config.toml.
COPY .cargo ./.cargo
COPY proto ./proto
COPY src ./src
# Embedded in the binary: the default model (assets/models) and the viewer (assets/viewer).
COPY assets ./assets
RUN cargo build --release --locked --bin pdcmatch \
 && strip target/release/pdcmatch

FROM debian:bookworm-slim
# curl only for the HEALTHCHECK below. The cache directory is created and owned by the user,
# so a named volume mounted on it comes up writable (an empty volume takes the ownership of
# the image's directory).
RUN apt-get update \
 && apt-get install -y --no-install-recommends curl ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --user-group --home-dir /var/lib/pdcmatch --create-home pdcmatch \
 && install -d -o pdcmatch -g pdcmatch -m 0750 /var/lib/pdcmatch/cache
COPY --from=builder /src/target/release/pdcmatch /usr/local/bin/pdcmatch
USER 10001
ENV PDCMATCH_BIND=0.0.0.0:8080 \
    PDCMATCH_CACHE_DIR=/var/lib/pdcmatch/cache \
    PDCMATCH_LOG_FORMAT=json
EXPOSE 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8080/health/live || exit 1
# Exec form so SIGTERM reaches the server (graceful drain).
ENTRYPOINT ["/usr/local/bin/pdcmatch", "serve"]
