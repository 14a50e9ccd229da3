# rth-server with the embedded default checkpoint. Build from the repository root:
#   docker build -f deploy/Dockerfile -t rth-server .
# Listens on all interfaces inside the container (gRPC 50051, HTTP 8080); every
# server flag has an RTH_* environment variable (see the top-level README).

FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY . .
# protoc is not needed (protox compiles proto/ in Rust); no C dependencies.
RUN cargo build --release --locked -p rth-server --bin rth-server

FROM debian:bookworm-slim
# curl only for the HEALTHCHECK; Debian's stable point releases keep it patched.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends curl ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /var/lib/rth --create-home rth
COPY --from=build /src/target/release/rth-server /usr/local/bin/rth-server
USER rth
WORKDIR /var/lib/rth
# Corrections are recorded here; mount a volume to keep them. Other checkpoints:
# mount a directory at /checkpoints and set RTH_CHECKPOINT=/checkpoints/NAME.
VOLUME ["/var/lib/rth"]
ENV RTH_GRPC_ADDR=0.0.0.0:50051 \
    RTH_HTTP_ADDR=0.0.0.0:8080 \
    RTH_CORRECTIONS=/var/lib/rth/corrections.rthc
EXPOSE 50051 8080
# With RTH_TLS_CERT set the port speaks TLS; a local check need not verify the certificate.
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8080/healthz || curl -fsSk https://127.0.0.1:8080/healthz || exit 1
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/rth-server"]
