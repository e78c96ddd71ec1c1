# syntax=docker/dockerfile:1
# The HTTP service in a container.
#   docker build -t ablation-planner .
#   docker run --rm -p 8080:8080 -v ablation-data:/data ablation-planner
# Configuration through the environment (see README "Configuration"), e.g.
#   -e ABLATION_WORKERS=4 -e ABLATION_API_KEY=... -e ABLATION_CORS_ORIGIN=https://planner.example

# ---- build ---------------------------------------------------------------------------
# Any stable Rust >= 1.89 (std::fs::File::try_lock locks the data directory).
FROM rust:1-bookworm AS build
WORKDIR /src
# Dependencies first: this layer is reused while only the sources change.
COPY Cargo.toml Cargo.lock ./
# The target CPU baseline (x86-64-v2 on x86-64; README "Set up"): before any crate builds.
COPY .cargo .cargo
# Stand-ins for the sources (and the bench targets Cargo.toml names, which the image does not
# build), so that this layer holds the dependencies alone.
RUN mkdir -p src benches \
 && echo 'fn main() {}' > src/main.rs \
 && touch src/lib.rs \
 && echo 'fn main() {}' > benches/kernels.rs \
 && echo 'fn main() {}' > benches/multi_instance.rs \
 && cargo build --release --locked --bin ablation-planner \
 && rm -rf src
COPY src src
# Built into the binary: the OpenAPI document (include_str!) and the UI (rust-embed;
# build.rs re-embeds it when static/ changes).
COPY build.rs build.rs
COPY openapi openapi
COPY static static
RUN touch src/main.rs src/lib.rs \
 && cargo build --release --locked --bin ablation-planner \
 && strip target/release/ablation-planner

# ---- runtime -------------------------------------------------------------------------
FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends curl \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --user-group --home-dir /data --no-create-home \
      --shell /usr/sbin/nologin ablation \
 && mkdir -p /data /app \
 && chown ablation:ablation /data
COPY --from=build /src/target/release/ablation-planner /usr/local/bin/ablation-planner
WORKDIR /app
ENV ABLATION_BIND=0.0.0.0:8080 \
    ABLATION_DATA_DIR=/data \
    RUST_LOG=info
USER ablation:ablation
EXPOSE 8080
# Jobs and sessions (SQLite, WAL) live here: mount a volume to keep them across containers.
VOLUME ["/data"]
HEALTHCHECK --interval=30s --timeout=3s --start-period=10s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
# SIGTERM drains open requests and puts running jobs back on the queue.
STOPSIGNAL SIGTERM
ENTRYPOINT ["ablation-planner"]
CMD ["serve"]
