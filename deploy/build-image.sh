#!/usr/bin/env bash
# Builds hvr's container image with podman and tests it: size, the CLI and the server inside it.
#   deploy/build-image.sh [TAG]     (default localhost/hvr:dev; run as root on Debian 12)
# Works without a registry: the Debian base image is made here with debootstrap from the mirror the
# machine's apt sources already use, imported as localhost/debian:12 (once; reused after).
# Environment: HVR_IMAGE_MAX_MB (default 250), HVR_ISA (build arg, default x86-64-v3), HVR_IMAGE_CHECK_ONLY=1
# (test an image already built under TAG, skip the build).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
tag="${1:-localhost/hvr:dev}"
max_mb="${HVR_IMAGE_MAX_MB:-250}"
say() { echo "build-image: $*" >&2; }

need=()
command -v podman >/dev/null || need+=(podman)
command -v debootstrap >/dev/null || need+=(debootstrap)
if [ "${#need[@]}" -gt 0 ]; then
  say "installing ${need[*]}"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

if ! podman image exists localhost/debian:12; then
  mirror="$(grep -hoE '^(URIs:|deb) +https?://[^ ]+' /etc/apt/sources.list.d/*.sources /etc/apt/sources.list 2>/dev/null |
            awk '{print $2}' | grep -m1 debian || true)"
  mirror="${mirror:-http://deb.debian.org/debian}"
  base="$(mktemp -d /var/tmp/hvr-debian.XXXXXX)"
  say "debootstrap --variant=minbase bookworm from $mirror"
  debootstrap --variant=minbase bookworm "$base" "$mirror" >/dev/null
  tar -C "$base" -c . | podman import - localhost/debian:12 >/dev/null
  rm -rf "$base"
fi

if [ -z "${HVR_IMAGE_CHECK_ONLY:-}" ]; then
  say "podman build -t $tag (the build stage runs tools/setup.sh build)"
  t0=$(date +%s)
  podman build --isolation chroot --network host --build-arg DEBIAN=localhost/debian:12 \
    --build-arg HVR_ISA="${HVR_ISA:-x86-64-v3}" -f "$here/deploy/Dockerfile" -t "$tag" "$here" >/tmp/hvr-image-build.log 2>&1 ||
    { tail -30 /tmp/hvr-image-build.log >&2; say "podman build failed (log: /tmp/hvr-image-build.log)"; exit 1; }
  say "built in $(( $(date +%s) - t0 )) s"
fi

bytes="$(podman image inspect "$tag" --format '{{.Size}}')"
mb=$(( bytes / 1000000 ))
say "image size: $mb MB (limit $max_mb MB)"

# Smoke test: podman run fails on these machines on rlimits, so the image is mounted and its binaries
# run by chroot as uid 10001 with a scratch /tmp (the image itself stays read-only).
mnt="$(podman image mount "$tag")"
scratch="$(mktemp -d /var/tmp/hvr-smoke.XXXXXX)"
chmod 1777 "$scratch"
mount --bind "$scratch" "$mnt/tmp"
server_pid=""
cleanup() {
  if [ -n "$server_pid" ]; then kill "$server_pid" 2>/dev/null; wait "$server_pid" 2>/dev/null; fi
  umount "$mnt/tmp" 2>/dev/null
  podman image unmount "$tag" >/dev/null 2>&1
  rm -rf "$scratch"
  return 0
}
trap cleanup EXIT
set +e  # from here each check reports and the script ends with their verdict
in_image() { chroot --userspec=10001:10001 "$mnt" "$@"; }
fail=0
step() {  # step NAME CMD...: run a check inside the image, say what failed
  if ! "$@" >"$scratch/step.log" 2>&1; then say "FAILED: $*"; tail -5 "$scratch/step.log" >&2; fail=1; else tail -1 "$scratch/step.log" >&2; fi
}
step in_image /usr/local/bin/hvr --version
step in_image /usr/local/bin/hvr render --size 64 --out /tmp/local.exr --png /tmp/local.png
step in_image /bin/sh -c 'tar --help 2>&1 | head -1 && kill -l | head -1 && echo "busybox: sh, tar, kill"'
port=$(( 50300 + RANDOM % 500 ))
in_image /usr/local/bin/hvr-server --listen "127.0.0.1:$port" >"$scratch/server.log" 2>&1 &
server_pid=$!
for _ in $(seq 1 100); do grep -q "listening" "$scratch/server.log" 2>/dev/null && break; sleep 0.1; done
step in_image /usr/local/bin/hvr avatars --server "127.0.0.1:$port"
step in_image /usr/local/bin/hvr render --server "127.0.0.1:$port" --size 64 --out /tmp/remote.exr
# Local and served renders of one request: the same pixels (headers differ in the source they name).
if command -v oiiotool >/dev/null; then
  if oiiotool "$scratch/local.exr" "$scratch/remote.exr" --diff >/dev/null; then say "local and served frames: identical pixels"
  else say "local and served frames differ"; fail=1; fi
fi
[ -s "$scratch/local.png" ] || { say "no PNG preview"; fail=1; }
[ "$mb" -le "$max_mb" ] || { say "image is $mb MB, above $max_mb MB"; fail=1; }
[ "$fail" -eq 0 ] && say "PASS: $tag, $mb MB, CLI and server work as uid 10001" || say "FAIL"
exit "$fail"
