#!/usr/bin/env bash
# Builds the browser client into build/web (what `touchwalker-server serve` serves at /): the
# touchwalker-web crate for wasm32, its JS bindings from wasm-bindgen, the files in
# client/web/www and three.js's module files.
#
#   bash scripts/build-web.sh
#
# Needs the wasm32-unknown-unknown target, wasm-bindgen-cli at the crate's wasm-bindgen version
# and `npm ci` in client/web (scripts/setup.sh does all three, then runs this).
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
TARGET_DIR=${CARGO_TARGET_DIR:-target}
export PATH="${CARGO_HOME:-$HOME/.cargo}/bin:$PATH"
OUT=build/web
fail() { printf 'build-web.sh: error: %s\n' "$*" >&2; exit 1; }

[ -f client/web/node_modules/three/build/three.module.js ] || fail "three.js missing: run \`npm ci\` in client/web (or bash scripts/setup.sh)"
command -v wasm-bindgen >/dev/null || fail "wasm-bindgen not found: run bash scripts/setup.sh"

cargo build -p touchwalker-web --release --target wasm32-unknown-unknown
rm -rf "$OUT.tmp"
mkdir -p "$OUT.tmp/pkg" "$OUT.tmp/vendor"
wasm-bindgen --target web --no-typescript --out-dir "$OUT.tmp/pkg" \
  "$TARGET_DIR/wasm32-unknown-unknown/release/touchwalker_web.wasm"
cp -R client/web/www/. "$OUT.tmp/"
cp client/web/node_modules/three/build/three.module.js client/web/node_modules/three/build/three.core.js \
  client/web/node_modules/three/LICENSE "$OUT.tmp/vendor/"
# The dashboard's QR codes of join links (MIT, Kazuhiko Arase).
cp client/web/node_modules/qrcode-generator/dist/qrcode.mjs "$OUT.tmp/vendor/qrcode.mjs"
rm -rf "$OUT"
mv "$OUT.tmp" "$OUT"
printf 'build-web.sh: %s (wasm %s KiB)\n' "$OUT" "$(( $(stat -c %s "$OUT/pkg/touchwalker_web_bg.wasm") / 1024 ))"
