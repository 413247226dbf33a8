#!/usr/bin/env bash
# Sanitizer runs (docs/reliability.md):
#   tools/sanitize.sh asan   the whole ctest suite built with ASan + UBSan (build-asan)
#   tools/sanitize.sh tsan   the in-process service tests built with TSan (build-tsan)
# Environment: HVR_JOBS (default nproc), CTEST_ARGS (extra ctest arguments, e.g. "-LE slow").
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
mode="${1:-asan}"
jobs="${HVR_JOBS:-$(nproc)}"
[ -n "${HVR_NO_SETUP:-}" ] || bash tools/setup.sh build >/dev/null  # packages and the normal build (its fixtures serve tsan)
case "$mode" in
  asan)
    cmake -S . -B build-asan -DCMAKE_BUILD_TYPE=RelWithDebInfo -DHVR_SANITIZE=address,undefined >/dev/null
    cmake --build build-asan -j "$jobs"
    export ASAN_OPTIONS="detect_leaks=1:abort_on_error=1:strict_string_checks=1:detect_stack_use_after_return=1"
    export UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1"
    export LSAN_OPTIONS="suppressions=$here/tests/sanitizers/lsan.supp"
    cd build-asan && ctest --output-on-failure -j "$jobs" ${CTEST_ARGS:-}
    ;;
  tsan)
    cmake -S . -B build-tsan -DCMAKE_BUILD_TYPE=RelWithDebInfo -DHVR_SANITIZE=thread >/dev/null
    cmake --build build-tsan -j "$jobs" --target hvr_tests_service
    # The test avatar comes from the normal build's fixture (made by ctest there).
    [ -f build/fixtures/avatar/avatar.safetensors ] || (cd build && ctest -R "fixture\.(hd_hand|avatar)" >/dev/null)
    mkdir -p build-tsan/fixtures && cp -r build/fixtures/avatar build-tsan/fixtures/
    # TBB serial (HVR_TEST_SERIAL: TSan cannot see inside the uninstrumented libtbb, so TBB workers
    # would show as races in the renderer's scratch buffers) and every deadline x20 for TSan's
    # ~60x slower renders (HVR_TEST_TIME_SCALE); about 45 minutes on 2 cores.
    # ignore_noninstrumented_modules: accesses that the uninstrumented libraries (gRPC, protobuf,
    # libstdc++) make through intercepted calls such as memcpy are not checked (their other side is
    # invisible to TSan anyway; checking and suppressing them made a 5 MB frame's read take > 20 min).
    export TSAN_OPTIONS="halt_on_error=1:second_deadlock_stack=1:ignore_noninstrumented_modules=1:suppressions=$here/tests/sanitizers/tsan.supp"
    HVR_TEST_SERIAL=1 HVR_TEST_TIME_SCALE=20 build-tsan/tests/hvr_tests_service
    ;;
  *) echo "usage: tools/sanitize.sh asan|tsan" >&2; exit 2 ;;
esac
