# syntax=docker/dockerfile:1
# The TouchWalker motion server as an image: a release build, ONNX Runtime's library, the shipped
# models and the built web client; it runs the command scripts/run.sh runs (`touchwalker-server
# serve`) as a non-root user. Build from the repository root (docs/deploy.md):
#
#   docker build -f docker/Dockerfile -t touchwalker-server .
#   docker run --rm -p 8620:8620 -e TOUCHWALKER_STUDY_TOKEN=lab-7f3a9c21 \
#     -v tw-data:/srv/touchwalker/data touchwalker-server
#
# Targets: `runtime` (the default, the last stage) builds everything in the `build` stage;
# `runtime-from-host` packs this machine's own release build instead (docker/build-from-host.sh).
# docker/compose.yaml runs several of these behind nginx with PostgreSQL; docker/test.sh tests it.

# The build stage's base: an image with rustup (the default), or any Debian bookworm image, where
# rustup and the toolchain are installed from static.rust-lang.org (docker/test.sh builds the
# stage that way from a base made with mmdebstrap).
ARG BUILD_IMAGE=rust:1.95-bookworm

# --- build: the server, ONNX Runtime from its wheel, the web client --------------------------------
FROM ${BUILD_IMAGE} AS build
ARG RUST_VERSION=1.95
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        ca-certificates curl gcc libc6-dev python3 python3-pip nodejs npm \
    && rm -rf /var/lib/apt/lists/*
ENV CARGO_HOME=/usr/local/cargo RUSTUP_HOME=/usr/local/rustup PATH=/usr/local/cargo/bin:$PATH
RUN command -v cargo >/dev/null \
    || { curl --proto '=https' --tlsv1.2 -fsSL -o /tmp/rustup-init \
            https://static.rust-lang.org/rustup/dist/x86_64-unknown-linux-gnu/rustup-init \
        && chmod +x /tmp/rustup-init \
        && /tmp/rustup-init -y --no-modify-path --profile minimal --default-toolchain "$RUST_VERSION" \
        && rm /tmp/rustup-init; }
RUN rustup target add wasm32-unknown-unknown
WORKDIR /src

# The wasm-bindgen CLI at the version client/web pins (as scripts/setup.sh); cached while the pin holds.
COPY client/web/Cargo.toml client/web/Cargo.toml
RUN version=$(sed -n 's/^wasm-bindgen = "=\([0-9.]*\)".*/\1/p' client/web/Cargo.toml) \
    && test -n "$version" && cargo install wasm-bindgen-cli --version "$version"

# ONNX Runtime's shared library, taken from the PyPI wheel of the version the trainer pins (as
# scripts/setup.sh does): the ort crate loads it at run time (ORT_DYLIB_PATH).
COPY models/training/requirements.txt models/training/requirements.txt
RUN version=$(sed -n 's/^onnxruntime==\([0-9.]*\).*/\1/p' models/training/requirements.txt) \
    && test -n "$version" \
    && PIP_BREAK_SYSTEM_PACKAGES=1 pip3 download --no-deps --only-binary=:all: --dest /tmp/wheel "onnxruntime==$version" \
    && python3 -m zipfile -e /tmp/wheel/onnxruntime-*.whl /tmp/wheel/x \
    && mkdir -p /ort/lib \
    && cp "/tmp/wheel/x/onnxruntime/capi/libonnxruntime.so.$version" /ort/lib/ \
    && ln -s "libonnxruntime.so.$version" /ort/lib/libonnxruntime.so \
    && rm -rf /tmp/wheel

# No debug info in the image's binary (the workspace's release profile keeps some for profiling).
ENV CARGO_PROFILE_RELEASE_DEBUG=0 CARGO_PROFILE_RELEASE_STRIP=debuginfo
COPY . .
# The web client needs only three.js and the QR code module (no test dependencies).
RUN cargo build --release --locked -p touchwalker-server \
    && (cd client/web && npm ci --omit=dev --no-audit --no-fund) \
    && bash scripts/build-web.sh

# --- the runtime image without the built parts ----------------------------------------------------
FROM debian:bookworm-slim AS runtime-base
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends ca-certificates curl libstdc++6 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --user-group --home-dir /srv/touchwalker --create-home touchwalker
WORKDIR /srv/touchwalker
COPY docker/healthcheck.sh /usr/local/bin/touchwalker-healthcheck
# The int8 model is what `serve` loads by default; the float model serves as `--model`.
COPY models/motionnet-int8.onnx models/motionnet-int8.json models/motionnet.onnx models/motionnet.json \
     models/joystick-clips.json.gz models/README.md models/
COPY scenes/ scenes/
COPY docs/serve.toml docs/serve.toml
RUN mkdir -p data && chown touchwalker:touchwalker data
# The defaults `serve` has on a lab machine, except: every interface (the container's port is
# what is published; a server on every interface needs TOUCHWALKER_STUDY_TOKEN), and the SQLite
# recording in the data volume. Every other setting is a TOUCHWALKER_* variable (docs/serve.toml);
# Compose sets PostgreSQL for both stores.
ENV ORT_DYLIB_PATH=/srv/touchwalker/.ort/lib/libonnxruntime.so \
    ORT_DISABLE_TELEMETRY=1 \
    TOUCHWALKER_LISTEN=0.0.0.0:8620 \
    TOUCHWALKER_RECORD=/srv/touchwalker/data/recording.db \
    NO_COLOR=1
VOLUME ["/srv/touchwalker/data"]
USER touchwalker
EXPOSE 8620
# /healthz on the address the server listens on (its --listen, else TOUCHWALKER_LISTEN); 503 while
# the stepper is stopped or the instance drains.
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 CMD ["touchwalker-healthcheck"]
# SIGTERM: bye to every client, then exit. SIGUSR1: drain (sessions move to the other instances).
ENTRYPOINT ["touchwalker-server"]
CMD ["serve"]

# --- runtime-from-host: this machine's release build, staged by docker/build-from-host.sh ----------
FROM runtime-base AS runtime-from-host
COPY docker/host-build/touchwalker-server /usr/local/bin/touchwalker-server
COPY docker/host-build/ort/ .ort/lib/
COPY docker/host-build/web/ build/web/

# --- runtime (default): the build stage's outputs -------------------------------------------------
FROM runtime-base AS runtime
COPY --from=build /src/target/release/touchwalker-server /usr/local/bin/touchwalker-server
COPY --from=build /ort/lib/ .ort/lib/
COPY --from=build /src/build/web/ build/web/
