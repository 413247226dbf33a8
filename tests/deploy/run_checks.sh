#!/usr/bin/env bash
# Installs the npm validators once (kubernetes-models, yaml) into HVR_NPM_DIR and runs the checks.
set -euo pipefail
repo="$1"; npmdir="$2"
mkdir -p "$npmdir"
if [ ! -d "$npmdir/node_modules/kubernetes-models" ] || [ ! -d "$npmdir/node_modules/yaml" ]; then
  (cd "$npmdir" && npm install --no-audit --no-fund --silent kubernetes-models@5.1.0 yaml@2 >/dev/null)
fi
HVR_NPM_DIR="$npmdir" node "$repo/tests/deploy/check_manifests.mjs" "$repo"
