#!/usr/bin/env bash
# Installs what TouchWalker needs on a fresh Debian machine that has rustup/cargo and python3/pip
# (network: crates.io, PyPI, Debian apt, npm), and builds the server and the web client.
# Idempotent: a second run only checks (and rebuilds what changed).
#
#   bash scripts/setup.sh           # everything: serving, the trainer, the tests (scripts/test.sh)
#   bash scripts/setup.sh --serve   # only what `serve` needs (scripts/run.sh): ONNX Runtime's
#                                   # library from its wheel, the server's release build, the web
#                                   # client; no torch, Chromium, PostgreSQL or nginx
#
# Environment:
#   PYTHON                        interpreter to install into (default: python3)
#   TOUCHWALKER_SKIP_CARGO_BUILD  set to 1 to skip the final `cargo build --release --workspace`
#                                 (the web client is still built, by scripts/build-web.sh)
set -euo pipefail

case "${1:-}" in
  "") SERVE_ONLY=0 ;;
  --serve) SERVE_ONLY=1 ;;
  *) printf 'setup.sh: error: unknown argument `%s` (--serve, or none)\n' "$1" >&2; exit 2 ;;
esac
cd "$(dirname "${BASH_SOURCE[0]}")/.."
ROOT=$(pwd)
PYTHON=${PYTHON:-python3}
REQUIREMENTS=models/training/requirements.txt
STUDY_REQUIREMENTS=study-analysis/requirements.txt
TEST_REQUIREMENTS=tests/requirements.txt

step() { printf '\n==> %s\n' "$*"; }
info() { printf '    %s\n' "$*"; }
fail() { printf 'setup.sh: error: %s\n' "$*" >&2; exit 1; }

command -v "$PYTHON" >/dev/null || fail "$PYTHON not found (python3 and pip must be preinstalled)"
command -v cargo >/dev/null || fail "cargo not found (install rustup first: https://rustup.rs)"

# --- 1. Python packages for the trainer, the study analysis and their tests (exact pins) ---------
# Exit status 0 when every `name==version` pin of the file $1 is installed at exactly that version.
pins_satisfied() {
  "$PYTHON" - "$1" <<'EOF'
import sys
from importlib.metadata import PackageNotFoundError, version

missing = []
for line in open(sys.argv[1]):
    line = line.split("#", 1)[0].strip()
    if not line:
        continue
    name, _, wanted = line.partition("==")
    try:
        have = version(name.strip())
    except PackageNotFoundError:
        have = None
    if have != wanted.strip():
        missing.append(f"{name.strip()} (want {wanted.strip()}, have {have or 'none'})")
for m in missing:
    print("    needs", m)
sys.exit(1 if missing else 0)
EOF
}
# Debian's system python refuses pip installs (PEP 668) unless told otherwise.
if [ -f "$("$PYTHON" -c 'import sysconfig; print(sysconfig.get_path("stdlib"))')/EXTERNALLY-MANAGED" ]; then
  info "externally managed python: installing with PIP_BREAK_SYSTEM_PACKAGES=1"
  export PIP_BREAK_SYSTEM_PACKAGES=1
fi
if [ "$SERVE_ONLY" = 1 ]; then
  step "Python packages: none for serving (the trainer's and the tests' come with bash scripts/setup.sh)"
else
  for requirements in "$REQUIREMENTS" "$STUDY_REQUIREMENTS" "$TEST_REQUIREMENTS"; do
    step "Python packages ($requirements)"
    if pins_satisfied "$requirements"; then
      info "all pinned versions already installed"
    else
      info "$PYTHON -m pip install -r $requirements"
      "$PYTHON" -m pip install -r "$requirements"
      pins_satisfied "$requirements" || fail "pip finished but the pinned versions of $requirements are still not all installed"
    fi
  done

  # The study analysis as a package: `touchwalker-study` and `python3 -m touchwalker_study` anywhere
  # (editable: the checkout's code; docs/study-analysis.md).
  step "touchwalker-study (pip install -e study-analysis, no dependencies: they are pinned above)"
  if "$PYTHON" -c 'import sys, touchwalker_study; sys.exit(not touchwalker_study.__file__.startswith(sys.argv[1]))' \
      "$ROOT/study-analysis/" 2>/dev/null; then
    info "installed from this checkout"
  else
    # The installed setuptools builds it; where there is none, pip fetches one.
    "$PYTHON" -m pip install -q --no-deps --no-build-isolation -e study-analysis 2>/dev/null \
      || "$PYTHON" -m pip install -q --no-deps -e study-analysis || fail "pip install -e study-analysis failed"
    info "installed (editable) from $ROOT/study-analysis"
  fi
fi

# --- 2. ONNX Runtime shared library for the server (from the onnxruntime wheel) ------------------
ORT_VERSION=$(sed -n 's/^onnxruntime==\([0-9.]*\).*/\1/p' "$REQUIREMENTS")
[ -n "$ORT_VERSION" ] || fail "no onnxruntime==<version> pin in $REQUIREMENTS"
ORT_NAME="libonnxruntime.so.$ORT_VERSION"
ORT_DIR="$ROOT/.ort/lib"
step "ONNX Runtime $ORT_VERSION -> .ort/lib/$ORT_NAME"
# From the installed onnxruntime package where it is (the trainer's), else from its wheel alone.
ORT_SOURCE="$("$PYTHON" -c 'import onnxruntime, os; print(os.path.dirname(onnxruntime.__file__))' 2>/dev/null || true)/capi/$ORT_NAME"
mkdir -p "$ORT_DIR"
if [ -f "$ORT_SOURCE" ] && cmp -s "$ORT_SOURCE" "$ORT_DIR/$ORT_NAME"; then
  info "already in place"
elif [ -f "$ORT_SOURCE" ]; then
  info "copying $ORT_SOURCE"
  cp -f "$ORT_SOURCE" "$ORT_DIR/$ORT_NAME.tmp"
  mv -f "$ORT_DIR/$ORT_NAME.tmp" "$ORT_DIR/$ORT_NAME"
elif [ "$SERVE_ONLY" = 0 ]; then
  fail "$ORT_SOURCE not found: is onnxruntime==$ORT_VERSION installed from its PyPI wheel?"
elif [ -s "$ORT_DIR/$ORT_NAME" ]; then
  info "already in place"
else
  info "pip download onnxruntime==$ORT_VERSION (the wheel only, not installed)"
  wheel_dir=$(mktemp -d)
  "$PYTHON" -m pip download -q --no-deps --only-binary=:all: --dest "$wheel_dir" "onnxruntime==$ORT_VERSION" \
    || fail "cannot download the onnxruntime==$ORT_VERSION wheel from PyPI"
  "$PYTHON" -m zipfile -e "$wheel_dir"/onnxruntime-*.whl "$wheel_dir/x"
  [ -f "$wheel_dir/x/onnxruntime/capi/$ORT_NAME" ] || fail "the onnxruntime wheel has no onnxruntime/capi/$ORT_NAME"
  mv -f "$wheel_dir/x/onnxruntime/capi/$ORT_NAME" "$ORT_DIR/$ORT_NAME"
  rm -rf "$wheel_dir"
fi
ln -sfn "$ORT_NAME" "$ORT_DIR/libonnxruntime.so"
info "$ORT_DIR/libonnxruntime.so -> $ORT_NAME"

# liblsl for `serve --lsl` (docs/lsl.md), from the pylsl wheel the same way: .lsl/lib/liblsl.so.
LSL_NAME=liblsl.so.1.18.0
LSL_DIR="$ROOT/.lsl/lib"
if [ "$SERVE_ONLY" = 1 ]; then
  step "liblsl: skipped for serving (lsl is off by default; bash scripts/setup.sh brings it)"
else
step "liblsl -> .lsl/lib/$LSL_NAME (from the pylsl wheel)"
LSL_SOURCE="$("$PYTHON" -c 'import pylsl, os; print(os.path.dirname(pylsl.__file__))')/lib/$LSL_NAME"
[ -f "$LSL_SOURCE" ] || fail "$LSL_SOURCE not found: is pylsl (pinned in $TEST_REQUIREMENTS) installed from its PyPI wheel?"
mkdir -p "$LSL_DIR"
if cmp -s "$LSL_SOURCE" "$LSL_DIR/$LSL_NAME"; then
  info "already in place"
else
  info "copying $LSL_SOURCE"
  cp -f "$LSL_SOURCE" "$LSL_DIR/$LSL_NAME.tmp"
  mv -f "$LSL_DIR/$LSL_NAME.tmp" "$LSL_DIR/$LSL_NAME"
fi
ln -sfn "$LSL_NAME" "$LSL_DIR/liblsl.so"
info "$LSL_DIR/liblsl.so -> $LSL_NAME"
fi

# --- 3. Rust toolchain components used by scripts/test.sh ----------------------------------------
step "Rust toolchain: $(cargo --version)"
# rustfmt and clippy for scripts/test.sh only.
components=(rustfmt clippy)
[ "$SERVE_ONLY" = 0 ] || components=()
for component in "${components[@]}"; do
  subcommand=${component/rustfmt/fmt}
  if cargo "$subcommand" --version >/dev/null 2>&1; then
    info "$component present"
  else
    info "rustup component add $component"
    rustup component add "$component" || fail "cannot install the $component component"
  fi
done

# The wasm target: proto/, motion/ and client/ must compile for the browser.
if rustup target list --installed 2>/dev/null | grep -qx wasm32-unknown-unknown; then
  info "wasm32-unknown-unknown target present"
else
  info "rustup target add wasm32-unknown-unknown"
  rustup target add wasm32-unknown-unknown || fail "cannot install the wasm32-unknown-unknown target"
fi

# --- 4. The browser client: wasm-bindgen CLI, npm packages, Chromium for its tests ----------------
# Where `cargo install` puts binaries, so a wasm-bindgen installed here is found.
export PATH="${CARGO_HOME:-$HOME/.cargo}/bin:$PATH"
as_root() { if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi; }
# Installs Debian packages $@ (noninteractive), or fails naming them.
apt_install() {
  info "apt-get install -y $*"
  as_root apt-get update -qq && as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" \
    || fail "cannot install Debian's $*"
}

WASM_BINDGEN_VERSION=$(sed -n 's/^wasm-bindgen = "=\([0-9.]*\)".*/\1/p' client/web/Cargo.toml)
[ -n "$WASM_BINDGEN_VERSION" ] || fail "no wasm-bindgen = \"=<version>\" pin in client/web/Cargo.toml"
step "wasm-bindgen-cli $WASM_BINDGEN_VERSION (the crate's version)"
if [ "$(wasm-bindgen --version 2>/dev/null)" = "wasm-bindgen $WASM_BINDGEN_VERSION" ]; then
  info "present"
else
  info "cargo install wasm-bindgen-cli --version $WASM_BINDGEN_VERSION (about 7 minutes, once)"
  cargo install wasm-bindgen-cli --version "$WASM_BINDGEN_VERSION" \
    || fail "cannot install wasm-bindgen-cli $WASM_BINDGEN_VERSION"
fi

step "Node.js packages (client/web/package-lock.json)"
if ! command -v npm >/dev/null; then
  apt_install nodejs npm
fi
# npm ci when the installed packages are not those of the lock file (a copy of it marks them;
# another marks an install without the test dependencies, which serving does not need).
STAMP=client/web/node_modules/.touchwalker-package-lock.json
SERVE_STAMP=client/web/node_modules/.touchwalker-package-lock.omit-dev.json
if cmp -s client/web/package-lock.json "$STAMP" \
    || { [ "$SERVE_ONLY" = 1 ] && cmp -s client/web/package-lock.json "$SERVE_STAMP"; }; then
  info "node_modules matches the lock file ($(node --version))"
elif [ "$SERVE_ONLY" = 1 ]; then
  info "npm ci --omit=dev in client/web (three.js and the QR code module)"
  (cd client/web && npm ci --omit=dev --no-audit --no-fund) || fail "npm ci failed in client/web"
  cp client/web/package-lock.json "$SERVE_STAMP"
else
  info "npm ci in client/web"
  (cd client/web && npm ci --no-audit --no-fund) || fail "npm ci failed in client/web"
  cp client/web/package-lock.json "$STAMP"
fi

# The tests' programs (scripts/test.sh); serving needs none of them.
if [ "$SERVE_ONLY" = 0 ]; then
  step "Chromium for the browser tests (/usr/bin/chromium)"
  if [ -x /usr/bin/chromium ]; then
    info "present: $(/usr/bin/chromium --version 2>/dev/null | head -1)"
  else
    apt_install chromium
  fi

  step "PostgreSQL for the recording tests (scripts/with-postgres.sh)"
  if ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
    info "present: $(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -1)"
  else
    apt_install postgresql
  fi

  step "nginx for the scale-out tests (tests/scale: the proxy in front of several instances)"
  if [ -x /usr/sbin/nginx ]; then
    info "present: $(/usr/sbin/nginx -v 2>&1)"
  else
    apt_install nginx-light
  fi

fi

# --- 5. Build the workspace (or the server) and the web client -------------------------------------
BUILD=(--workspace)
[ "$SERVE_ONLY" = 0 ] || BUILD=(-p touchwalker-server)
if [ "${TOUCHWALKER_SKIP_CARGO_BUILD:-0}" = 1 ]; then
  step "cargo build --release ${BUILD[*]} (skipped: TOUCHWALKER_SKIP_CARGO_BUILD=1)"
else
  step "cargo build --release ${BUILD[*]}"
  cargo build --release "${BUILD[@]}"
fi
# The web client the server serves at / (build/web); quick when nothing changed.
step "bash scripts/build-web.sh"
bash scripts/build-web.sh

step "setup done"
