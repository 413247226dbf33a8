#!/usr/bin/env bash
# hvr set-up: installs missing Debian 12 packages (idempotent), configures and builds.
#   tools/setup.sh build   install + configure + build (default)
#   tools/setup.sh demo    ... then render the embedded default avatar -> out/demo.exr, out/demo.png (+ mesh preview)
#   tools/setup.sh test    ... then run the whole test suite (ctest)
# Environment: HVR_BUILD_DIR (default build), HVR_JOBS (default nproc), HVR_SANITIZE (e.g. address,undefined),
#   HVR_ISA (pinned ISA baseline, default x86-64-v3), HVR_NO_TESTS=1 (build without the test suite).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
mode="${1:-build}"
build="${HVR_BUILD_DIR:-build}"
jobs="${HVR_JOBS:-$(nproc)}"

# One source of truth for packages (the Dockerfile and CI use this script).
packages=(
  build-essential cmake pkg-config zlib1g-dev libssl-dev
  libembree-dev libtbb-dev libeigen3-dev
  libopenexr-dev libimath-dev libpng-dev libturbojpeg0-dev openimageio-tools
  libgrpc++-dev libgrpc-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler
  nlohmann-json3-dev libcli11-dev libtinygltf-dev
  libgtest-dev libgmock-dev libbenchmark-dev libdnnl-dev libcpp-httplib-dev libopenvdb-dev
  libboost-dev  # OpenVDB's headers include Boost's, and libopenvdb-dev does not depend on them
)
test_packages=(openssl python3-numpy python3-torch python3-scipy python3-pil libopenblas0-pthread python3-grpcio python3-protobuf python3-yaml python3-pip python3-setuptools clang clang-format)

need=()
want=("${packages[@]}")
[ "$mode" = test ] && want+=("${test_packages[@]}")
for p in "${want[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need+=("$p")
done
# The viewer's browser test (tests/viewer): Chromium, and node + npm unless some node is installed.
if [ "$mode" = test ]; then
  command -v chromium >/dev/null || need+=(chromium)
  command -v node >/dev/null || need+=(nodejs)
  command -v npm >/dev/null || need+=(npm)
fi
if [ "${#need[@]}" -gt 0 ]; then
  echo "hvr setup: installing ${need[*]}"
  sudo_cmd=""; [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

cmake_args=(-S . -B "$build" -DCMAKE_BUILD_TYPE=Release -DHVR_ISA="${HVR_ISA:-x86-64-v3}")
[ -n "${HVR_SANITIZE:-}" ] && cmake_args+=("-DHVR_SANITIZE=${HVR_SANITIZE}")
[ -n "${HVR_NO_TESTS:-}" ] && cmake_args+=("-DHVR_BUILD_TESTS=OFF")
cmake "${cmake_args[@]}" >/dev/null
if [ "$mode" = demo ]; then
  cmake --build "$build" -j "$jobs" --target hvr   # the demo needs only the CLI
else
  cmake --build "$build" -j "$jobs"
fi

case "$mode" in
  build) ;;
  demo)
    mkdir -p out
    # The embedded default avatar (trained by tools/hvrtools/fit.py on a synthetic video of the default
    # hand, docs/training.md) through the full neural pipeline; the mesh preview beside it.
    "$build/client/hvr" render --avatar assets/avatars/default_right.avatar.safetensors \
      --pose assets/poses/demo.pose.json --sampling fast --out out/demo.exr --png out/demo.png
    "$build/client/hvr" render --mode mesh --hand assets/hands/webxr_right.hand.safetensors \
      --pose assets/poses/demo.pose.json --out out/demo_mesh.exr --png out/demo_mesh.png
    ;;
  test)
    # puppeteer-core (drives Chromium in the viewer test) from the npm registry, once per build dir;
    # without it the test skips and says why.
    if [ ! -d "$build/viewer-test/node_modules/puppeteer-core" ]; then
      npm install --prefix "$build/viewer-test" --no-audit --no-fund --silent puppeteer-core@22.15.0 >/dev/null 2>&1 ||
        echo "hvr setup: npm could not install puppeteer-core; the viewer browser test will skip"
    fi
    cd "$build" && ctest --output-on-failure -j "$jobs"
    ;;
  *) echo "usage: tools/setup.sh [build|demo|test]" >&2; exit 2 ;;
esac
