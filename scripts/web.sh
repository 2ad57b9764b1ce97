#!/usr/bin/env bash
# Builds duet's web page into web/dist (the sampling path as wasm32 + wasm-bindgen's JS, the page,
# the default model and the MiniLM files) and serves it on http://127.0.0.1:PORT/.
#   scripts/web.sh [--build-only] [--port 8000]
# Needs what scripts/setup.sh installs: the wasm32 target and wasm-bindgen's CLI at the version
# Cargo.lock holds. Open the page in a browser with WebGPU (a recent Chrome or Edge; Firefox
# and Safari where WebGPU is enabled).
set -euo pipefail
cd "$(dirname "$0")/.."
PORT=8000; SERVE=1
while [ $# -gt 0 ]; do
  case $1 in
    --build-only) SERVE=0 ;;
    --port) PORT=$2; shift ;;
    *) echo "web.sh: unknown argument '$1' (use --build-only, --port N)" >&2; exit 2 ;;
  esac
  shift
done
say() { echo "web: $*"; }

WB_VERSION=$(awk '/^name = "wasm-bindgen"$/ {getline; gsub(/[^0-9.]/, ""); print; exit}' Cargo.lock)
rustup target list --installed 2>/dev/null | grep -qx wasm32-unknown-unknown ||
  { echo "web.sh: the wasm32-unknown-unknown target is missing; run scripts/setup.sh" >&2; exit 1; }
have=$(wasm-bindgen --version 2>/dev/null | awk '{print $2}' || true)
[ "$have" = "$WB_VERSION" ] ||
  { echo "web.sh: wasm-bindgen CLI $WB_VERSION is needed (found '${have:-none}'); run scripts/setup.sh" >&2; exit 1; }
TEXT=models/all-MiniLM-L6-v2; MODEL=weights/default/model.safetensors
for f in "$TEXT/tokenizer.json" "$TEXT/config.json" "$TEXT/model.safetensors" "$MODEL"; do
  [ -s "$f" ] || { echo "web.sh: $f is missing; run scripts/setup.sh" >&2; exit 1; }
done

say "building the wasm32 module"
cargo build -q --release --target wasm32-unknown-unknown -p duet-web
DIST=web/dist
rm -rf "$DIST"; mkdir -p "$DIST/minilm"
wasm-bindgen --target web --no-typescript --out-dir "$DIST/pkg" target/wasm32-unknown-unknown/release/duet_web.wasm
cp web/index.html web/main.js web/style.css "$DIST/"
# The large files as links: the server reads them where setup put them.
ln -s "$PWD/$MODEL" "$DIST/model.safetensors"
for f in tokenizer.json config.json model.safetensors; do ln -s "$PWD/$TEXT/$f" "$DIST/minilm/$f"; done
say "built $DIST ($(du -sh "$DIST/pkg" | cut -f1) of wasm and JS)"
[ "$SERVE" = 1 ] || exit 0
say "serving http://127.0.0.1:$PORT/ (Ctrl-C stops)"
exec python3 -m http.server --bind 127.0.0.1 --directory "$DIST" "$PORT"
