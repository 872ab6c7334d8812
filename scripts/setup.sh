#!/usr/bin/env bash
# Installs what TouchWalker needs on a fresh Debian machine that has rustup/cargo and python3/pip
# (network: crates.io, PyPI, Debian apt, npm). Idempotent: a second run only checks.
#
#   bash scripts/setup.sh
#
# Environment:
#   PYTHON                        interpreter to install into (default: python3)
#   TOUCHWALKER_SKIP_CARGO_BUILD  set to 1 to skip the final `cargo build --release --workspace`
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
ROOT=$(pwd)
PYTHON=${PYTHON:-python3}
REQUIREMENTS=models/training/requirements.txt

step() { printf '\n==> %s\n' "$*"; }
info() { printf '    %s\n' "$*"; }
fail() { printf 'setup.sh: error: %s\n' "$*" >&2; exit 1; }

command -v "$PYTHON" >/dev/null || fail "$PYTHON not found (python3 and pip must be preinstalled)"
command -v cargo >/dev/null || fail "cargo not found (install rustup first: https://rustup.rs)"

# --- 1. Python packages for the trainer and its tests (exact pins) -------------------------------
step "Python packages ($REQUIREMENTS)"
# Exit status 0 when every `name==version` pin is installed at exactly that version.
pins_satisfied() {
  "$PYTHON" - "$REQUIREMENTS" <<'EOF'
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
if pins_satisfied; then
  info "all pinned versions already installed"
else
  # Debian's system python refuses pip installs (PEP 668) unless told otherwise.
  if [ -f "$("$PYTHON" -c 'import sysconfig; print(sysconfig.get_path("stdlib"))')/EXTERNALLY-MANAGED" ]; then
    info "externally managed python: installing with PIP_BREAK_SYSTEM_PACKAGES=1"
    export PIP_BREAK_SYSTEM_PACKAGES=1
  fi
  info "$PYTHON -m pip install -r $REQUIREMENTS"
  "$PYTHON" -m pip install -r "$REQUIREMENTS"
  pins_satisfied || fail "pip finished but the pinned versions are still not all installed"
fi

# --- 2. ONNX Runtime shared library for the server (from the onnxruntime wheel) ------------------
ORT_VERSION=$(sed -n 's/^onnxruntime==\([0-9.]*\).*/\1/p' "$REQUIREMENTS")
[ -n "$ORT_VERSION" ] || fail "no onnxruntime==<version> pin in $REQUIREMENTS"
ORT_NAME="libonnxruntime.so.$ORT_VERSION"
ORT_DIR="$ROOT/.ort/lib"
step "ONNX Runtime $ORT_VERSION -> .ort/lib/$ORT_NAME"
ORT_SOURCE="$("$PYTHON" -c 'import onnxruntime, os; print(os.path.dirname(onnxruntime.__file__))')/capi/$ORT_NAME"
[ -f "$ORT_SOURCE" ] || fail "$ORT_SOURCE not found: is onnxruntime==$ORT_VERSION installed from its PyPI wheel?"
mkdir -p "$ORT_DIR"
if cmp -s "$ORT_SOURCE" "$ORT_DIR/$ORT_NAME"; then
  info "already in place"
else
  info "copying $ORT_SOURCE"
  cp -f "$ORT_SOURCE" "$ORT_DIR/$ORT_NAME.tmp"
  mv -f "$ORT_DIR/$ORT_NAME.tmp" "$ORT_DIR/$ORT_NAME"
fi
ln -sfn "$ORT_NAME" "$ORT_DIR/libonnxruntime.so"
info "$ORT_DIR/libonnxruntime.so -> $ORT_NAME"

# --- 3. Rust toolchain components used by scripts/test.sh ----------------------------------------
step "Rust toolchain: $(cargo --version)"
for component in rustfmt clippy; do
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

# --- later: browser client build ----------------------------------------------------------------
# TODO(client issue): cargo install wasm-bindgen-cli --version <the wasm-bindgen crate's version>
# TODO(client issue): npm ci in client/web (playwright-core for the browser tests)

# --- later: end-to-end browser tests -------------------------------------------------------------
# TODO(e2e issue): apt-get install -y chromium

# --- 4. Build the workspace -------------------------------------------------------------------
if [ "${TOUCHWALKER_SKIP_CARGO_BUILD:-0}" = 1 ]; then
  step "cargo build --release --workspace (skipped: TOUCHWALKER_SKIP_CARGO_BUILD=1)"
else
  step "cargo build --release --workspace"
  cargo build --release --workspace
fi

step "setup done"
