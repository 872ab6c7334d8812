#!/usr/bin/env bash
# The main job: set up what serving needs (idempotent: the release build, ONNX Runtime's library,
# the web client), then run the motion server with the shipped model on 127.0.0.1:8620 (WebSocket
# sessions on /ws, /healthz, /metrics). Extra arguments go to `serve`.
#
#   bash scripts/run.sh [serve options]
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh --serve
# ONNX Runtime's telemetry uploader stays quiet only when told so here (docs/lsl.md).
export ORT_DISABLE_TELEMETRY="${ORT_DISABLE_TELEMETRY:-1}"
exec "${CARGO_TARGET_DIR:-target}/release/touchwalker-server" serve "$@"
