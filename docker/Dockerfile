# syntax=docker/dockerfile:1
# The TouchWalker motion server as an image: a release build, ONNX Runtime's library, the shipped
# model and the built web client; it runs the command scripts/run.sh runs (`touchwalker-server
# serve`) as a non-root user. Build from the repository root:
#
#   docker build -f docker/Dockerfile -t touchwalker-server .
#   docker run --rm -p 8620:8620 -v tw-data:/srv/touchwalker/data touchwalker-server
#
# docker/compose.yaml runs several of these behind nginx with PostgreSQL (docs/deploy.md).

ARG RUST_VERSION=1.95

# --- build: the server, ONNX Runtime from its wheel, the web client --------------------------------
FROM rust:${RUST_VERSION}-bookworm AS build
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3 python3-pip nodejs npm \
    && rm -rf /var/lib/apt/lists/*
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

COPY . .
RUN cargo build --release --locked -p touchwalker-server \
    && (cd client/web && npm ci --no-audit --no-fund) \
    && bash scripts/build-web.sh

# --- runtime: what `serve` needs and nothing else --------------------------------------------------
FROM debian:bookworm-slim AS runtime
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends ca-certificates curl libstdc++6 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --user-group --home-dir /srv/touchwalker --create-home touchwalker
WORKDIR /srv/touchwalker
COPY --from=build /src/target/release/touchwalker-server /usr/local/bin/touchwalker-server
COPY --from=build /ort/lib/ .ort/lib/
COPY --from=build /src/models/motionnet.onnx /src/models/motionnet.json /src/models/joystick-clips.json.gz /src/models/README.md models/
COPY --from=build /src/build/web/ build/web/
COPY --from=build /src/scenes/ scenes/
COPY --from=build /src/docs/serve.toml docs/serve.toml
RUN mkdir -p data && chown touchwalker:touchwalker data
# The defaults `serve` has on a lab machine, except: every interface (the container's port is
# what is published), and the SQLite recording in the data volume. Every other setting is a
# TOUCHWALKER_* variable (docs/serve.toml); Compose sets PostgreSQL for both stores.
ENV ORT_DYLIB_PATH=/srv/touchwalker/.ort/lib/libonnxruntime.so \
    TOUCHWALKER_LISTEN=0.0.0.0:8620 \
    TOUCHWALKER_RECORD=/srv/touchwalker/data/recording.db \
    NO_COLOR=1
VOLUME ["/srv/touchwalker/data"]
USER touchwalker
EXPOSE 8620
# 503 while the stepper is stopped or the instance drains.
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8620/healthz || exit 1
# SIGTERM: bye to every client, then exit. SIGUSR1: drain (sessions move to the other instances).
ENTRYPOINT ["touchwalker-server"]
CMD ["serve"]
