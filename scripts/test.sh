#!/usr/bin/env bash
# The whole test suite: setup, Rust formatting, lints and tests, a short fuzz run, the web client's
# browser tests, the Python tests (the trainer's, tests/network, tests/reliability), then the
# image and the Compose stack with podman (docker/test.sh).
# Stops at (and exits non-zero on) the first failure.
#
#   bash scripts/test.sh
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
ROOT=$(pwd)
PYTHON=${PYTHON:-python3}

# Each stage's wall time, printed as it ends and again as a table at the end (and on failure).
STARTED=$SECONDS STAGE_STARTED=$SECONDS STAGE="" TIMES=()
stage_done() {
  [ -n "$STAGE" ] || return 0
  TIMES+=("$(printf '%6ds  %s' $((SECONDS - STAGE_STARTED)) "$STAGE")")
  printf '    (%ds)\n' $((SECONDS - STAGE_STARTED))
  STAGE=""
}
step() { stage_done; STAGE_STARTED=$SECONDS STAGE="$*"; printf '\n==> %s\n' "$*"; }
stage_times() { printf '\nstage times:\n'; printf '%s\n' "${TIMES[@]}"; printf '%6ds  total\n' $((SECONDS - STARTED)); }
trap 'status=$?; if [ $status -ne 0 ]; then stage_done; stage_times; printf "\ntest.sh: FAILED (exit %s) in: %s\n" "$status" "${CURRENT:-setup}" >&2; fi' EXIT

CURRENT="scripts/setup.sh"
step "$CURRENT"
bash scripts/setup.sh

# The ONNX Runtime library setup.sh put in place (the server also looks there by default).
export ORT_DYLIB_PATH="${ORT_DYLIB_PATH:-$ROOT/.ort/lib/libonnxruntime.so}"
# ONNX Runtime's telemetry uploader quiet in every test (docs/lsl.md).
export ORT_DISABLE_TELEMETRY="${ORT_DISABLE_TELEMETRY:-1}"

CURRENT="cargo fmt --all --check"
step "$CURRENT"
cargo fmt --all --check

CURRENT="cargo clippy --workspace --all-targets -- -D warnings"
step "$CURRENT"
cargo clippy --workspace --all-targets -- -D warnings

CURRENT="cargo check (proto, motion, client) --target wasm32-unknown-unknown"
step "$CURRENT"
cargo check -p touchwalker-proto -p touchwalker-motion -p touchwalker-client --target wasm32-unknown-unknown

CURRENT="cargo test --workspace --release (beside a throwaway PostgreSQL: scripts/with-postgres.sh)"
step "$CURRENT"
bash scripts/with-postgres.sh cargo test --workspace --release

CURRENT="scripts/fuzz.sh 10 (every fuzz target for 10 s: a smoke run that keeps CI under 45 min; the long run: docs/reliability.md)"
step "$CURRENT"
bash scripts/fuzz.sh 10

export TOUCHWALKER_SERVER="${TOUCHWALKER_SERVER:-${CARGO_TARGET_DIR:-$ROOT/target}/release/touchwalker-server}"
CURRENT="node --test client/web/tests/ (the web client in headless Chromium; screenshots in build/test-artifacts/web)"
step "$CURRENT"
(cd client/web && node --test tests/)

CURRENT="$PYTHON -m pytest -q models/training/tests tests (TOUCHWALKER_SERVER=$TOUCHWALKER_SERVER)"
step "$CURRENT"
"$PYTHON" -m pytest -q models/training/tests tests

CURRENT="docker/test.sh (the image and the Compose stack, with Debian's podman)"
step "$CURRENT"
bash docker/test.sh

stage_done
CURRENT=""
stage_times
printf '\n==> all tests passed\n'
