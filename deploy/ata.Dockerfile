# syntax=docker/dockerfile:1
# The ata middleware: `ata serve` on a slim Debian runtime, with the ONNX Runtime library from
# the PyPI onnxruntime==1.23.2 wheel (for `--backend onnx:PATH`).
#
#   docker build -f deploy/ata.Dockerfile -t ata .            (from the repository root)
#   docker run --rm -p 127.0.0.1:50051:50051 -e ATA_BACKEND=grpc://policy-host:50052 ata
#
# Configuration is by ATA_* environment variables (see `ata serve --help`) or a TOML file
# mounted at /etc/ata/ata.toml with ATA_CONFIG=/etc/ata/ata.toml.

ARG RUST_IMAGE=rust:1.95-bookworm
ARG PYTHON_IMAGE=python:3.11-slim-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

# 1. Build the `ata` binary (release, locked dependencies).
FROM ${RUST_IMAGE} AS build
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p ata \
    && install -m 0755 target/release/ata /usr/local/bin/ata

# 2. The ONNX Runtime shared library, from the PyPI wheel (no other binary download).
FROM ${PYTHON_IMAGE} AS ort
RUN pip install --no-cache-dir --no-deps --target /tmp/ort onnxruntime==1.23.2 \
    && mkdir -p /opt/onnxruntime \
    && cp /tmp/ort/onnxruntime/capi/libonnxruntime.so.1.23.2 /opt/onnxruntime/

# 3. Runtime: the binary, the library, a non-root user.
FROM ${RUNTIME_IMAGE}
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 ata \
    && useradd --system --uid 10001 --gid ata --no-create-home --shell /usr/sbin/nologin ata \
    && mkdir -p /etc/ata /run/ata && chown ata:ata /run/ata
COPY --from=build /usr/local/bin/ata /usr/local/bin/ata
COPY --from=ort /opt/onnxruntime/ /opt/onnxruntime/
ENV ORT_DYLIB_PATH=/opt/onnxruntime/libonnxruntime.so.1.23.2 \
    ATA_LISTEN=0.0.0.0:50051 \
    ATA_METRICS_LISTEN=0.0.0.0:9464 \
    ATA_LOG_FORMAT=json
USER 10001:10001
EXPOSE 50051 9464
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=5s --timeout=3s --start-period=10s --retries=3 \
    CMD ["ata", "health", "--addr", "127.0.0.1:50051"]
ENTRYPOINT ["ata"]
CMD ["serve"]
