#!/bin/bash
# The CLI's shipped defaults: `hvr render` with no --avatar renders the default avatar (the same pixels
# as naming it), `--mode mesh` with no --hand the default hand, and a mesh render given --avatar is
# refused by name; the default sampling is fast (the README demo's); one avatar name (the file stem)
# in the render line, the EXR header and `hvr avatars`, and --avatar takes it; --version on both binaries and in the header.
# Usage: defaults.sh SOURCE_DIR BINARY_DIR
set -euo pipefail
src=$1; bin=$2
hvr=$bin/client/hvr
t=$(mktemp -d); trap 'rm -rf "$t"' EXIT
"$hvr" render --size 16 --out "$t/default.exr" > "$t/default.log"
"$hvr" render --size 16 --sampling fast --avatar "$src/assets/avatars/default_right.avatar.safetensors" --out "$t/named.exr" > /dev/null
grep -q "neural default_right 16x16 sampling fast" "$t/default.log" || { echo "FAIL: no default-avatar render line:"; cat "$t/default.log"; exit 1; }
idiff -fail 0 -failpercent 0 "$t/default.exr" "$t/named.exr" > "$t/idiff.log" || { echo "FAIL: default != named avatar"; cat "$t/idiff.log"; exit 1; }
"$hvr" render --mode mesh --size 16 --out "$t/mesh.exr" > "$t/mesh.log"
"$hvr" render --mode mesh --size 16 --hand "$src/assets/hands/webxr_right.hand.safetensors" --out "$t/mesh_named.exr" > /dev/null
idiff -fail 0 -failpercent 0 "$t/mesh.exr" "$t/mesh_named.exr" > "$t/idiff.log" || { echo "FAIL: default != named hand"; cat "$t/idiff.log"; exit 1; }
if "$hvr" render --mode mesh --avatar x --out "$t/x.exr" 2> "$t/err.log"; then echo "FAIL: mesh render with --avatar accepted"; exit 1; fi
grep -q -- "--avatar is for --mode neural" "$t/err.log" || { echo "FAIL: message:"; cat "$t/err.log"; exit 1; }
fail() { echo "FAIL: $*"; exit 1; }
ver=$("$hvr" --version)
[[ "$ver" =~ ^hvr\ [0-9]+\.[0-9]+\.[0-9]+ ]] || fail "hvr --version printed '$ver'"
sver=$("$bin/server/hvr-server" --version)
[ "$sver" = "hvr-server ${ver#hvr }" ] || fail "hvr-server --version '$sver' differs from '$ver'"
iinfo -v "$t/default.exr" > "$t/header.txt"
grep -q "hvr/version: \"${ver#hvr }\"" "$t/header.txt" || { cat "$t/header.txt"; fail "EXR header lacks hvr/version ${ver#hvr }"; }
grep -q 'hvr/avatar: "default_right"' "$t/header.txt" || fail "EXR header avatar is not default_right"
grep -q 'hvr/sampling: "fast (calibrated proxy shell' "$t/header.txt" || fail "EXR header sampling is not the calibrated fast mode"
"$hvr" avatars > "$t/avatars.txt"
grep -q "^  default_right  *right  *18514 vertices" "$t/avatars.txt" || { cat "$t/avatars.txt"; fail "hvr avatars does not list default_right"; }
# --avatar takes the name hvr avatars prints (the same pixels as the file); an unknown one is an error
# that lists the shipped names.
"$hvr" render --size 16 --avatar default_right --out "$t/byname.exr" > /dev/null
idiff -fail 0 -failpercent 0 "$t/default.exr" "$t/byname.exr" > "$t/idiff.log" || { cat "$t/idiff.log"; fail "--avatar default_right != the file"; }
if "$hvr" render --size 16 --avatar default-right --out "$t/y.exr" 2> "$t/err.log"; then fail "--avatar default-right accepted"; fi
grep -q -- "--avatar 'default-right': no such file, and no shipped avatar of that name (shipped avatars, by name: default_right;" "$t/err.log" || { cat "$t/err.log"; fail "unknown avatar name: message"; }
[ ! -e "$t/y.exr" ] || fail "an output was written for an unknown avatar"
echo "PASS: default avatar and hand render the shipped assets; --mode mesh --avatar refused; version, names (--avatar NAME too) and default sampling agree"
