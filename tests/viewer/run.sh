#!/bin/bash
# ctest viewer.browser: starts hvr-server with the HTTP side port on free ports, then drives the viewer
# page in headless Chromium (tests/viewer/viewer_test.js). Skips (exit 77) with a message where Chromium,
# node or puppeteer-core (installed by `tools/setup.sh test` into build/viewer-test) is missing.
# Usage: run.sh BUILD_DIR SOURCE_DIR
set -u
build=$1 src=$2
modules=$build/viewer-test/node_modules
chromium=${CHROMIUM:-/usr/bin/chromium}
if [ ! -x "$chromium" ] || ! command -v node > /dev/null || [ ! -d "$modules/puppeteer-core" ]; then
  echo "SKIP: the viewer browser test needs Chromium ($chromium), node and puppeteer-core in $modules (tools/setup.sh test installs them)"
  exit 77
fi
work=$(mktemp -d)
trap 'kill $pid 2> /dev/null; wait $pid 2> /dev/null; rm -rf "$work"' EXIT
mkdir -p "$work/avatars"
cp "$src/assets/avatars/default_right.avatar.safetensors" "$work/avatars/"
"$build/server/hvr-server" --listen 127.0.0.1:0 --http 127.0.0.1:0 --avatars "$work/avatars" 2> "$work/server.log" &
pid=$!
for _ in $(seq 100); do
  port=$(sed -n 's/.*(http port \([0-9]*\)).*/\1/p' "$work/server.log")
  [ -n "$port" ] && break
  sleep 0.1
done
if [ -z "$port" ]; then
  cat "$work/server.log"
  echo "FAIL: hvr-server did not report its HTTP port"
  exit 1
fi
NODE_PATH=$modules node "$src/tests/viewer/viewer_test.js" "http://127.0.0.1:$port/" "$build/client/hvr" \
  "$work/avatars/default_right.avatar.safetensors" "$work"
