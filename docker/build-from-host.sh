#!/usr/bin/env bash
# Builds the image's `runtime-from-host` target from this machine's own release build (what
# `bash scripts/run.sh` built: the server, ONNX Runtime's library in .ort/lib, the web client in
# build/web), without the build stage: quick, and needs no Rust image. The binary goes in without
# its debug info. Extra arguments go to `<engine> build` (e.g. `-t name`).
#
#   bash docker/build-from-host.sh [-t touchwalker-server] [build options]
#
# Environment: ENGINE (default: docker if it answers, else podman).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
fail() { printf 'build-from-host.sh: error: %s\n' "$*" >&2; exit 1; }

server=${CARGO_TARGET_DIR:-target}/release/touchwalker-server
[ -x "$server" ] || fail "$server missing: run bash scripts/run.sh (or cargo build --release -p touchwalker-server)"
ort=$(readlink -f .ort/lib/libonnxruntime.so 2>/dev/null) || true
[ -f "$ort" ] || fail ".ort/lib/libonnxruntime.so missing: run bash scripts/setup.sh --serve"
[ -f build/web/index.html ] || fail "build/web missing: run bash scripts/build-web.sh"
if [ -z "${ENGINE:-}" ]; then
  if docker info >/dev/null 2>&1; then ENGINE=docker; else ENGINE=podman; fi
fi

stage=docker/host-build
rm -rf "$stage"
trap 'rm -rf "$stage"' EXIT
mkdir -p "$stage/ort"
objcopy --strip-debug "$server" "$stage/touchwalker-server"
cp "$ort" "$stage/ort/"
ln -s "$(basename "$ort")" "$stage/ort/libonnxruntime.so"
cp -R build/web "$stage/web"
extra=()
# podman: the Docker image format keeps the HEALTHCHECK (the OCI format has none).
[ "$ENGINE" != podman ] || extra=(--format docker)
"$ENGINE" build "${extra[@]}" -f docker/Dockerfile --target runtime-from-host "$@" .
